"""Throughput of the core against an older one, side by side in one run (issue 12, item 1;
issue 23: the layered core against the one before it, ``--old 3a612b6``).

Before: ``simulate`` split a batch of 128+ samples over one Python thread per core inside the
call (``workers``). Now ``simulate`` is one pure JAX program (one core's worth of XLA CPU
work), and several cores come from an explicit layer: :func:`netpbc.executors.simulate_sharded`
in a process with one CPU device per core (``netpbc.parallel.use_cpu_devices``), or the sweep's
executor (threads over devices, unchanged).

Each measurement runs in a fresh process (``--impl``): ``old`` imports the tree of commit
``--old`` (default 3a612b6, the core before the layers of issue 23; a5d71fd is the one with threads
inside ``simulate``), extracted with ``git archive`` into a temporary directory, and calls
``simulate`` with its default ``workers`` (all cores); ``new`` is this checkout's ``simulate``
(one device); ``new-sharded`` is ``simulate_sharded`` over ``--devices`` CPU devices; ``new-per-device`` (tsit5
only) the same with ``shard="per_device"``, one shared-step solve per device;
``new-threads`` is ``simulate_threaded`` (the pure ``simulate`` in threads, one device);
``new-procs`` is :class:`netpbc.executors.ProcessPool` with ``--devices`` worker processes (started
before the clock). Old and new alternate ``--repeats`` times, every implementation once per round
(the machine may be shared and noisy: compare within a round); each process reports the best of 3
timed calls after one compiling call. Throughput = trajectories per second of wall time, compile
excluded; "vs old" is the median over rounds of the ratio to that round's old run, with its
range.

Cases (float64):

* ``pm``: the paper's Section 5 ring of six point masses, Prop. 1, 4096 samples, 2 s at
  dt = 1e-3, saved every 0.1 s (the transition-matrix stepper);
* ``pm-sparse``: the same with ``linear=False`` (the RK4 stepper);
* ``arms``: six unequal TwoLinkArms on a ring, Prop. 2, sinusoid, 1024 samples, 1 s at 1e-3;
* ``arms-tsit5``: the same with ``method="tsit5"``, rtol = atol = 1e-8;
* ``sweep``: ``netpbc.sweep`` of 2048 point-mass samples, 1 s at 1e-3, all default metrics;
* ``kernel``: benchmarks/kernel.py's problem at 10 000 samples for 2 s (Prop. 1, the default
  transition-matrix path) and ``kernel-sparse`` (the RK4 stepper);
* ``panda-ring``: benchmarks/rigid_body.py's ring of six Panda-like MJCF arms (the recursive
  kernel), Cor. 1, one initial condition, 10 s at dt = 1e-3 (trajectories/s of that one run; its
  compile in the compile column);
* ``panda-ct``: the kernel alone, ``computed_torque_dynamics`` of the Panda-like arm vmapped at a
  batch of 1,024 states (states/s in the throughput column).

Both trees are driven through their own API (``linear=False`` / ``method=RK4()``, ``rtol=`` /
``Tsit5(rtol=)``, ``netpbc.parallel`` / ``netpbc.executors``), detected in the worker.

    python benchmarks/pure_core.py                   # all cases, 2 rounds, ~6 min on 2 cores
    python benchmarks/pure_core.py --cases arms --repeats 3
    python benchmarks/pure_core.py --impls old,new --cases pm,pm-sparse,arms,arms-tsit5,kernel,panda-ring,panda-ct
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
CASES = ("pm", "pm-sparse", "arms", "arms-tsit5", "sweep", "kernel", "kernel-sparse", "panda-ring", "panda-ct")


IMPLS = ("old", "new", "new-sharded", "new-per-device", "new-threads", "new-procs")


def worker(case: str, impl: str, devices: int) -> dict:
    if impl in ("new-sharded", "new-per-device"):
        import netpbc.parallel as par

        par.use_cpu_devices(devices)
    import jax

    jax.config.update("jax_enable_x64", True)
    import numpy as np

    import netpbc as npc

    layered = hasattr(npc.steppers, "Tsit5")  # the layered core (issue 23) or an older one
    if layered:
        import netpbc.executors as ex
    else:
        import netpbc.parallel as ex
    sparse = {"method": npc.steppers.RK4()} if layered else {"linear": False}
    tsit5 = ({"method": npc.steppers.Tsit5(rtol=1e-8, atol=1e-8)} if layered
             else {"method": "tsit5", "rtol": 1e-8, "atol": 1e-8})
    rng = np.random.default_rng(0)
    if case == "panda-ct":
        sys.path.insert(0, str(ROOT / "benchmarks"))
        import rigid_body

        model = npc.models.from_mjcf(rigid_body.panda(), warn_constraints=False)
        n, B = model.dim, 1024
        Q, V, A, W, F = (jax.numpy.asarray(rng.uniform(-1, 1, (B, n))) for _ in range(5))
        fn = jax.jit(jax.vmap(lambda q, v, a, w, f: model.computed_torque_dynamics(q, v, a, w, f)))
        call = lambda: fn(Q, V, A, W, F)  # noqa: E731
    elif case == "panda-ring":
        sys.path.insert(0, str(ROOT / "benchmarks"))
        import rigid_body

        model = npc.models.from_mjcf(rigid_body.panda(), warn_constraints=False)
        net = npc.Network(npc.Graph.ring(6), model, npc.controllers.SlotineLiSync(), npc.reference.Sinusoid(0.5, 1.0))
        q0, v0 = rng.uniform(-0.5, 0.5, (6, model.dim)), rng.uniform(-0.2, 0.2, (6, model.dim))
        B = 1
        call = lambda: npc.simulate(net, q0, v0, 10.0, 1e-3, save_every=100, check_dt="off").q  # noqa: E731
    else:
        if case.startswith("pm") or case in ("sweep", "kernel", "kernel-sparse"):
            net = npc.Network(npc.Graph.ring(6), npc.models.PointMass(dim=1),
                              npc.controllers.ArtificialSpring(Pi=3.5, K=12.0, K_zeta=5.0, zeta_d=0.05), 0.36)
            B, tf, every = (10_000, 2.0, 100) if case.startswith("kernel") else (4096, 2.0, 100)
            kw = sparse if case in ("pm-sparse", "kernel-sparse") else {}
            q0, v0 = rng.uniform(-1, 1, (B, 6, 1)), rng.uniform(-0.5, 0.5, (B, 6, 1))
        else:
            m1 = np.array([1.0, 1.3, 0.8, 1.1, 1.2, 0.9])
            model = npc.models.TwoLinkArm(m1=m1, m2=0.8 * m1, lc1=0.5, lc2=0.45, I1=0.1 * m1, I2=0.07 * m1)
            net = npc.Network(npc.Graph.ring(6), model, npc.controllers.BacksteppingSync(Pi=3.5, Delta=1.0, K=12.0),
                              npc.reference.Sinusoid(0.5, 1.0))
            B, tf, every = 1024, 1.0, 100
            kw = tsit5 if case == "arms-tsit5" else {}
            q0, v0 = rng.uniform(-1, 1, (B, 6, 2)), rng.uniform(-0.5, 0.5, (B, 6, 2))
        if case == "sweep":
            from netpbc import sampling

            samples = sampling.initial_conditions(net, num=2048, seed=0)
            call = lambda: npc.sweep(net, samples, t_final=1.0, dt=1e-3, progress=False)  # noqa: E731
            B = 2048
        elif impl == "new-sharded":
            call = lambda: ex.simulate_sharded(net, q0, v0, tf, 1e-3, save_every=every, check_dt="off", **kw).q  # noqa: E731
        elif impl == "new-per-device":
            call = lambda: ex.simulate_sharded(net, q0, v0, tf, 1e-3, save_every=every, check_dt="off",  # noqa: E731
                                               shard="per_device", **kw).q
        elif impl == "new-threads":
            call = lambda: ex.simulate_threaded(net, q0, v0, tf, 1e-3, save_every=every, check_dt="off", **kw).q  # noqa: E731
        elif impl == "new-procs":
            pool = ex.ProcessPool(devices)
            pool.start()
            call = lambda: pool.simulate(net, q0, v0, tf, 1e-3, save_every=every, check_dt="off", **kw).q  # noqa: E731
        else:
            call = lambda: npc.simulate(net, q0, v0, tf, 1e-3, save_every=every, check_dt="off", **kw).q  # noqa: E731
    t = time.perf_counter()
    jax.block_until_ready(call())
    first = time.perf_counter() - t
    best = float("inf")
    for _ in range(3):
        t = time.perf_counter()
        jax.block_until_ready(call())
        best = min(best, time.perf_counter() - t)
    return {"case": case, "impl": impl, "traj_per_s": B / best, "wall_s": best, "compile_s": first - best,
            "devices": devices if impl == "new-procs" else jax.device_count()}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", default=",".join(CASES))
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--devices", type=int, default=len(os.sched_getaffinity(0)))
    ap.add_argument("--old", default="3a612b6")
    ap.add_argument("--worker", nargs=2, metavar=("CASE", "IMPL"))
    ap.add_argument("--no-write", action="store_true")
    ap.add_argument("--impls", default=",".join(IMPLS), help="implementations to time (default all)")
    args = ap.parse_args(argv)
    if args.worker:
        print("RESULT " + json.dumps(worker(*args.worker, args.devices)), flush=True)
        return
    old = Path(tempfile.mkdtemp(prefix="netpbc-old-"))
    subprocess.run(f"git -C {ROOT} archive {args.old} netpbc tuning | tar -x -C {old}", shell=True, check=True)
    res: dict = {}
    for case in args.cases.split(","):
        for _ in range(args.repeats):
            for impl in [i for i in IMPLS if i in args.impls.split(",")]:
                if (case in ("sweep", "panda-ring", "panda-ct") or case.startswith("kernel")) and impl not in ("old", "new"):
                    continue
                if impl == "new-per-device" and case != "arms-tsit5":  # the same program as new-sharded
                    continue
                env = dict(os.environ, EQX_ON_ERROR="nan", PYTHONPATH=str(old if impl == "old" else ROOT))
                out = subprocess.run([sys.executable, __file__, "--worker", case, impl, "--devices", str(args.devices)],
                                     capture_output=True, text=True, env=env, cwd=str(ROOT))
                line = [ln for ln in out.stdout.splitlines() if ln.startswith("RESULT ")]
                if not line:
                    print(case, impl, "FAILED", out.stderr[-1500:], flush=True)
                    continue
                r = json.loads(line[0][7:])
                print(r, flush=True)
                res.setdefault((case, impl), []).append(r)
    rows = ["| case | implementation | devices | trajectories/s (median of rounds) | compile (s) | vs old (median of rounds, range) |",
            "|---|---|---|---|---|---|"]
    for case in args.cases.split(","):
        base = res.get((case, "old"))
        b = statistics.median(r["traj_per_s"] for r in base) if base else None
        for impl in IMPLS:
            rs = res.get((case, impl))
            if not rs:
                continue
            tp = statistics.median(r["traj_per_s"] for r in rs)
            ratios = [r["traj_per_s"] / o["traj_per_s"] for r, o in zip(rs, base or [])]
            label = {"old": f"old `simulate` ({args.old})", "new": "new `simulate` (one device)",
                     "new-sharded": "new `executors.simulate_sharded`",
                     "new-per-device": "new `executors.simulate_sharded(shard=\"per_device\")` (one shared-step solve per device)",
                     "new-threads": "new `executors.simulate_threaded` (explicit thread executor)",
                     "new-procs": "new `executors.ProcessPool` (worker processes)"}[impl]
            if case == "panda-ct":
                label = {"old": f"old kernel ({args.old}), states/s", "new": "new kernel, states/s"}[impl]
            if case == "sweep":
                label = {"old": f"old `sweep` ({args.old})", "new": "new `sweep` (executors.map_shares)"}[impl]
            rows.append(f"| {case} | {label} | {rs[0]['devices']} | {tp:,.0f} | {statistics.median(r['compile_s'] for r in rs):.1f} | "
                        f"{'' if not ratios else f'{statistics.median(ratios):.2f}x ({min(ratios):.2f}-{max(ratios):.2f})'} |")
    table = "\n".join(rows)
    print(table)
    if not args.no_write:
        sys.path.insert(0, str(ROOT / "benchmarks"))
        import _bench as bench

        bench.write_section("pure_core", f"Written by `benchmarks/pure_core.py` ({time.strftime('%Y-%m-%d')}, "
                                         f"{os.cpu_count()} cores, shared machine).\n\n" + table)

if __name__ == "__main__":
    main()
