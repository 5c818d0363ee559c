"""Issue 25 item 4 for arms: a plain ``simulate`` of a small batch of 7-joint arms uses every core.

A ring of six iiwa14-like arms (``rigid_body.iiwa14()``) under Cor. 1 with ``K = InertiaScaled(12)``,
RK4 at ``dt = 1e-3`` for 1 s, ``B`` initial conditions: the default call (``Execution()``: two
threads from two samples, since each arm sample's field is large, :func:`netpbc.parallel.heavy_samples`)
against ``Execution(threads=1)``, in one process, first call and the best of three warm calls each,
alternating; and the largest difference between the two trajectories (0: the same numbers).
Writes the block ``<!-- arm_threads:start -->`` of benchmarks/RESULTS.md.

    python benchmarks/arm_threads.py            # about 2 minutes on 2 cores
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _bench as bench  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batches", default="4,64")
    ap.add_argument("--no-write", action="store_true")
    args = ap.parse_args()
    bench.enable_x64()
    import jax
    import numpy as np

    import netpbc as npc
    import rigid_body as rb
    from netpbc.parallel import Execution

    model = npc.models.from_mjcf(rb.iiwa14(), warn_constraints=False)
    N, n = 6, model.dim
    net = npc.Network(npc.Graph.ring(N), model,
                      npc.controllers.SlotineLiSync(Pi=3.5, Delta=1.0, K=npc.gains.InertiaScaled(12.0)), 0.2)
    rng = np.random.default_rng(0)
    rows = []
    for B in (int(b) for b in args.batches.split(",")):
        q0 = 0.2 + rng.uniform(-0.3, 0.3, (B, N, n))
        v0 = rng.uniform(-0.2, 0.2, (B, N, n))
        times, outs = {}, {}
        for rep in range(4):
            for name, ex in (("default", Execution()), ("one thread", Execution(threads=1))):
                t = time.perf_counter()
                r = npc.simulate_with(ex, net, q0, v0, t_final=1.0, dt=1e-3, save_every=10, check_dt="off")
                jax.block_until_ready(r.q)
                times.setdefault(name, []).append(time.perf_counter() - t)
                outs[name] = np.asarray(r.q)
        d = float(np.nanmax(np.abs(outs["default"] - outs["one thread"])))
        warm = {k: min(v[1:]) for k, v in times.items()}
        rows.append([B, bench.fmt(times["default"][0]), bench.fmt(warm["default"]), bench.fmt(times["one thread"][0]),
                     bench.fmt(warm["one thread"]), f"{warm['one thread'] / warm['default']:.2f}x", f"{d:.1e}"])
    md = "\n".join([
        "### A plain `simulate` of a few arms on every core (issue 25 item 4)",
        "",
        f"`python benchmarks/arm_threads.py`: {bench.machine()}. Ring of six iiwa14-like arms, Cor. 1, "
        "`K = InertiaScaled(12)`, RK4 dt = 1e-3, 1 s, saved every 10 steps; first call (compile included) and best of "
        "three warm calls, the two alternating in one process.",
        "",
        bench.table(["samples", "default first (s)", "default warm (s)", "one thread first (s)", "one thread warm (s)",
                     "speed-up (warm)", "max difference"], rows, align="rrrrrrr"),
    ])
    print(md)
    if not args.no_write:
        bench.write_section("arm_threads", md)


if __name__ == "__main__":
    main()
