"""Certify at scale (issue 11, item 6): a ring of six MJCF arms, one trajectory, every saved point.

Times, on this checkout: ``simulate`` of a ring of six arms (Prop. 2, README gains, a constant
reference) for ``--t-final`` seconds at ``dt = 1e-3``, then ``certify`` of that trajectory
(first call: compilation included; second call: the run). ``certify`` evaluates ``dS/dt`` by a
JVP, the closed form and ``S`` at each saved point in one ``lax.map`` program with no batched
LAPACK (unrolled Cholesky solves; ``lambda_max(M)`` from the model's bound, eigenvalues at the
saved points on the host). Target: certify in seconds on 2 cores for six 7-joint arms over 10 s.

    python benchmarks/certify_ring.py                                  # examples/three_link_arm.xml, 2 s
    python benchmarks/certify_ring.py --mjcf panda.xml --t-final 10 --save-every 25
"""

from __future__ import annotations

import argparse

import _bench as bench


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--mjcf", default=str(bench.ROOT / "examples" / "three_link_arm.xml"))
    ap.add_argument("--t-final", type=float, default=2.0)
    ap.add_argument("--save-every", type=int, default=5)
    ap.add_argument("--no-write", action="store_true", help="do not write benchmarks/RESULTS.md")
    args = ap.parse_args(argv)
    bench.enable_x64()
    import numpy as np

    import netpbc as npc

    model = npc.models.from_mjcf(args.mjcf)
    n = model.dim
    net = npc.Network(npc.Graph.ring(6), model, npc.controllers.BacksteppingSync(), npc.reference.Constant(np.zeros(n)))
    rng = np.random.default_rng(0)
    q0, v0 = rng.uniform(-0.5, 0.5, (6, n)), rng.uniform(-0.3, 0.3, (6, n))
    steps = int(round(args.t_final / 1e-3))
    sim = lambda: npc.simulate(net, q0, v0, dt=1e-3, num_steps=steps, save_every=args.save_every, check_dt="off")  # noqa: E731
    traj, sim_first, _ = bench.timed(sim)
    cert, cert_first, cert_cpu = bench.timed(npc.certify, net, traj)
    _, cert_again, _ = bench.timed(npc.certify, net, traj)
    T = int(np.asarray(traj.t).shape[0])
    row = [model.name, n, T, bench.fmt(sim_first), bench.fmt(cert_first), bench.fmt(cert_again),
           bench.fmt(cert_cpu / max(cert_first, 1e-9)), "holds" if cert.all_hold else "FAILS",
           bench.fmt(float(cert.beta_tight)), bench.fmt(float(cert.measured_rate))]
    md = (f"### certify a ring of six arms ({bench.machine()})\n\n"
          + bench.table(["model", "n", "saved points", "simulate s (first)", "certify s (first)", "certify s (again)",
                         "cores busy", "certificate", "beta_tight", "measured"], [row]))
    print(md)
    if not args.no_write:
        bench.write_section("certify_ring", md)
    return {"certify_first_s": cert_first, "certify_again_s": cert_again, "saved_points": T, "holds": cert.all_hold}


if __name__ == "__main__":
    main()
