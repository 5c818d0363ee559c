"""Cost of each effect over the nominal rollout (issue 13, item 6), side by side in one run.

For a ring of six point masses under Arcak's law (RK4, ``linear=False``, batch 256) and a ring of
six two-link arms under Prop. 2 (batch 64), ``simulate`` for ``--t-final`` seconds at
``dt = 1e-3`` (save every 100 steps): the nominal closed loop, then each effect of
:mod:`netpbc.effects` alone and all of them together. Times are the best of 5 runs after a
compiling call; the ratio is over the nominal run of the same network in the same process
(timed first and again last; the smaller counts).
Target: a delay buffer does not double the nominal cost.

    python benchmarks/effects.py            # 2 s horizon
    python benchmarks/effects.py --quick    # smoke run
"""

from __future__ import annotations

import argparse

import _bench as bench


def cases(fx, E: int):
    on = [[1.0] * E, [1.0 if k % 2 else 0.0 for k in range(E)]]
    return [
        ("nominal", ()),
        ("Saturation(5)", (fx.Saturation(5.0),)),
        ("Switching (2 graphs)", (fx.Switching([0.0, 0.5], on),)),
        ("SampledData(5 ms)", (fx.SampledData(0.005),)),
        ("MeasurementNoise (1 kHz sensor)", (fx.MeasurementNoise(1e-3, 1e-3, period=1e-3),)),
        ("Delay(20 ms)", (fx.Delay(0.02),)),
        ("Delay(20 +- 10 ms, 1 Hz)", (fx.Delay(0.02, amplitude=0.01, frequency=1.0),)),
        ("PacketLoss(0.2, 10 ms)", (fx.PacketLoss(0.2, 0.01),)),
        ("all six", (fx.Saturation(5.0), fx.Switching([0.0, 0.5], on), fx.SampledData(0.005),
                     fx.MeasurementNoise(1e-3, 1e-3, period=1e-3), fx.Delay(0.02), fx.PacketLoss(0.2, 0.01))),
    ]


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--t-final", type=float, default=2.0)
    ap.add_argument("--quick", action="store_true", help="smoke run: 0.2 s horizon, small batches")
    ap.add_argument("--no-write", action="store_true", help="do not write benchmarks/RESULTS.md")
    args = ap.parse_args(argv)
    bench.enable_x64()
    import jax
    import numpy as np

    import netpbc as npc
    from netpbc import effects as fx

    t_final = 0.2 if args.quick else args.t_final
    nets = [
        ("6 point masses, Arcak", npc.Network(npc.Graph.ring(6), npc.models.PointMass(1.0, dim=1),
                                              npc.controllers.ArcakDiffusive(K=4.0, K_z=2.0)), 1, 16 if args.quick else 256),
        ("6 two-link arms, Prop. 2", npc.Network(npc.Graph.ring(6), npc.models.TwoLinkArm(),
                                                 npc.controllers.BacksteppingSync(), npc.reference.Constant([0.3, -0.2])),
         2, 8 if args.quick else 64),
    ]
    rows, out = [], {}
    for title, net, n, B in nets:
        rng = np.random.default_rng(0)
        q0, v0 = rng.uniform(-0.5, 0.5, (B, 6, n)), rng.uniform(-0.3, 0.3, (B, 6, n))
        walls, firsts = {}, {}
        order = cases(fx, net.num_edges)
        for name, effs in order + order[:1]:  # the nominal run again at the end: the smaller time counts
            this = net.replace(effects=effs)
            run = lambda: npc.simulate(this, q0, v0, t_final=t_final, dt=1e-3, save_every=100, check_dt="off",  # noqa: E731
                                       method=npc.steppers.RK4(), key=jax.random.key(0))
            _, first, _ = bench.timed(run)
            _, wall, _, reps = bench.best_of(run, k=5, budget_s=30.0)
            walls[name] = min(wall, walls.get(name, float("inf")))
            firsts.setdefault(name, first)
            print(title, name, f"{wall:.4f}", flush=True)
        base = walls["nominal"]
        for name, _ in order:
            wall = walls[name]
            rows.append([title, name, B, bench.fmt(firsts[name]), bench.fmt(1e3 * wall), f"{wall / base:.2f}x"])
            out[f"{title}: {name}"] = {"wall_s": wall, "ratio": wall / base, "first_s": firsts[name]}
    md = (f"### cost of each effect over the nominal rollout ({bench.machine()})\n\n"
          f"{t_final:g} s at dt = 1e-3 (RK4, save every 100 steps); best of 5 after a compiling call; ratio over the "
          "nominal run of the same network in this run.\n\n"
          + bench.table(["network", "effect", "batch", "first call s (compile)", "run ms", "vs nominal"], rows))
    print(md)
    if not args.no_write and not args.quick:
        bench.write_section("effects", md)
        bench.save_json("effects", {"machine": bench.machine_dict(), "results": out})
    return out


if __name__ == "__main__":
    main()
