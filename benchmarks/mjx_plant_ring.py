"""What ``plant="mjx"`` and ``backend="mjx"`` cost on 7-joint arms (issue 11, items 3 and 6).

Model: the Panda-like 7-joint arm of ``benchmarks/rigid_body.py`` (``panda_limited``: the link
inertias of Gaz et al. 2019, Franka's joint limits, armature 0.1, motors with ctrl/force ranges),
MJCF ``integrator="RK4"``.

1. ``backend="mjx"``: one ``M(q)`` + bias at a batch of 1 and per state at a batch of 256
   (compiled once; best of 20), with and without :func:`netpbc.models.mjx_support.unfused_mjx_scans`
   (MJX's tree scans fused by XLA recompute every level above each element).
2. ``plant="mjx"``: a ring of six arms under ``BacksteppingSync`` (Pi = 3, Delta = 1, K = 8),
   ``Sinusoid(0.5, 1)``, one initial condition, dt = 1e-3, ``--seconds`` of simulated time:
   first call (trace + compile + run) and a second call (run only).

    python benchmarks/mjx_plant_ring.py [--seconds 1] [--backend mjx] [--skip-backend]

Measured 2026-12-17 (on the same arm with diagonal link inertias) on the 2-core development
machine, shared with other jobs (load 4-10, so compile times are upper bounds), float64:

====================================================  ===========  ===========  ==============
backend="mjx", 7-joint arm, M(q) + bias               compile+run  batch of 1   batch of 256
====================================================  ===========  ===========  ==============
MJX as is (fused scans)                               30 s         5.8 ms       52.5 ms/state
``unfused_mjx_scans`` (netpbc)                        14 s         0.078 ms     4.5 us/state
====================================================  ===========  ===========  ==============

``plant_step`` of six arms (``vmap``): RK4 compile 40 s, 1.4 ms per step; Euler 16 s, 0.41 ms
(limits on; RK4 without limits: 34 s, 0.72 ms). ``plant="mjx"`` ring of six arms, law on
``backend="mjx"``, 1 s at dt = 1e-3: first call 172 s (compile), second 3.1 s. The compile is
MJX's ``step`` (RK4 unrolls four ``forward`` passes and the constraint solver) plus the law's
pipeline; ``integrator="Euler"`` compiles about 2.5x faster.
"""

from __future__ import annotations

import argparse
import contextlib
import sys
import time
import warnings
from pathlib import Path

from rigid_body import panda_limited


def panda_xml() -> str:
    """The Panda-like arm of benchmarks/rigid_body.py with joint limits and motor ranges."""
    return panda_limited()


def best(fn, *args, k=20):
    import jax

    jax.block_until_ready(fn(*args))
    out = []
    for _ in range(k):
        t = time.perf_counter()
        jax.block_until_ready(fn(*args))
        out.append(time.perf_counter() - t)
    return min(out)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=1.0)
    ap.add_argument("--backend", default="auto", help="the law's backend (auto = netpbc's kernel, or mjx)")
    ap.add_argument("--skip-backend", action="store_true", help="skip part 1 (the backend='mjx' timings)")
    args = ap.parse_args(argv)
    import jax

    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp
    import numpy as np

    import netpbc as npc
    from netpbc.models import mjx_backend

    warnings.simplefilter("ignore")
    m = npc.models.from_mjcf(panda_xml(), backend="mjx")
    for label, guard in () if args.skip_backend else (("unfused (netpbc)", True), ("MJX as is", False)):
        ctx = contextlib.nullcontext if guard else _no_guard(mjx_backend)
        with ctx():
            one = jax.jit(lambda m, q: (m.mass(q), m.bias(q, q)))
            many = jax.jit(lambda m, Q: jax.vmap(lambda q: (m.mass(q), m.bias(q, q)))(Q))
            q = jnp.full(7, 0.1)
            Q = jnp.full((256, 7), 0.1)
            t = time.perf_counter()
            jax.block_until_ready(one(m, q))
            c1 = time.perf_counter() - t
            print(f"backend='mjx' {label}: M + bias, compile+run {c1:.1f} s, batch 1 {best(one, m, q) * 1e3:.3f} ms, "
                  f"batch 256 {best(many, m, Q, k=3) / 256 * 1e6:.1f} us/state", flush=True)
    net = npc.Network(npc.Graph.ring(6), npc.models.from_mjcf(panda_xml(), backend=args.backend),
                      npc.controllers.BacksteppingSync(Pi=3.0, Delta=1.0, K=8.0), npc.reference.Sinusoid(0.5, 1.0))
    rng = np.random.default_rng(0)
    q0 = rng.uniform(-0.3, 0.3, (6, 7))
    steps = int(round(args.seconds / 1e-3))
    calls = []
    for k in range(2):
        t = time.perf_counter()
        traj = npc.simulate(net, q0, np.zeros_like(q0), dt=1e-3, num_steps=steps, save_every=steps // 10,
                            plant="mjx", check_dt="off")
        jax.block_until_ready(traj.q)
        calls.append(time.perf_counter() - t)
        print(f"plant='mjx' (law: backend={net.model.backend!r}), ring of six 7-joint arms, {args.seconds:g} s at "
              f"dt = 1e-3, call {k + 1}: "
              f"{calls[-1]:.1f} s (ok = {bool(np.all(traj.ok))})", flush=True)
    if args.seconds == 1.0 and args.backend == "auto":
        sys.path.insert(0, str(Path(__file__).resolve().parent))
        import _bench as bench

        bench.write_section("mjx_plant_ring", "\n".join([
            "## `plant=\"mjx\"` with joint limits: a ring of six 7-joint arms (issue 25 item 6)",
            "",
            f"`python benchmarks/mjx_plant_ring.py --skip-backend`: {bench.machine()}.",
            "",
            "Panda-like arm (`panda_limited`: Franka's joint limits, armature 0.1, MJCF `integrator=\"RK4\"`), "
            "`BacksteppingSync(Pi=3, Delta=1, K=8)` on netpbc's kernel, `Sinusoid(0.5, 1)`, 1 s at dt = 1e-3 "
            "(1,000 `mjx.step`s of six arms), fresh process, no compilation cache. Target: first call <= 60 s.",
            "",
            bench.table(["call", "time (s)", "<= 60 s"], [["first (trace + compile + run)", bench.fmt(calls[0]),
                                                         bench.verdict(calls[0] <= 60)],
                                                        ["second (run)", bench.fmt(calls[1]), ""]], align="lrl"),
            "",
            "The block-start torque used to come from a whole first step peeled off the block's loop, so "
            "every step (RK4's four MJX forward passes and the constraint solver) was compiled twice; it is "
            "now a step whose new state is discarded, which XLA's dead-code elimination cuts down to the "
            "law's first evaluation (88.7 s before, same machine, same hour).",
        ]))
    return 0


def _no_guard(mjx_backend):
    @contextlib.contextmanager
    def ctx():
        saved = mjcf.unfused_mjx_scans
        mjcf.unfused_mjx_scans = contextlib.nullcontext
        try:
            yield
        finally:
            mjcf.unfused_mjx_scans = saved

    return ctx


if __name__ == "__main__":
    raise SystemExit(main())
