"""A default ``netpbc.simulate`` call on every core (issue 25 item 4), side by side in one run.

Problem: the paper's Section 5 network under Prop. 1 (artificial springs; ring of six unit
point masses), 2,000 initial conditions, 10 s of fixed-step RK4 at dt = 1e-3 (10,000 steps),
saved every 0.1 s. Methods, timed in this one process, alternating:

* netpbc, a plain ``simulate(net, q0, v0, ...)`` (the default: split over this machine's cores
  by threads when the inputs are concrete, :mod:`netpbc.parallel`);
* netpbc on one thread (``simulate_with(Execution(threads=1), ...)``, the opt-out);
* numpy RK4 vectorised over the batch (batch last, ``A @ X + c``) at the same dt (timed on
  ``--numpy-samples`` and extrapolated);
* a scipy ``solve_ivp`` RK45 loop (rtol = atol = 1e-8, one trajectory at a time, timed on
  ``--loop`` samples and extrapolated).

First calls (compile included) are listed for both netpbc runs, each in a fresh process so
neither reuses the other's compilation (the persistent compilation cache off).
``--threshold`` times the split against one thread for small batches of a short horizon (what
:data:`netpbc.parallel.MIN_SHARE` is decided from).

    python benchmarks/default_cores.py               # writes the default_cores block of RESULTS.md
    python benchmarks/default_cores.py --no-write
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

os.environ.setdefault("NETPBC_COMPILATION_CACHE", "0")

import _bench as bench  # noqa: E402

FIRST_CALL = r"""
import json, sys, time
t0 = time.perf_counter()
import jax
jax.config.update("jax_enable_x64", True)
import netpbc as npc
from netpbc.parallel import Execution
from netpbc.simulation import simulate_with
sys.path.insert(0, {here!r})
import monte_carlo as mc
case = mc.point_case("artificial_spring", {B}, {T})
ex = Execution(threads=None if {split} else 1)
t1 = time.perf_counter()
tr = simulate_with(ex, case.net, case.q0, case.v0, t_final={T}, dt={dt}, zeta0=case.zeta0, save_every={se})
tr.q.block_until_ready()
t2 = time.perf_counter()
print(json.dumps({{"first_s": t2 - t1, "import_s": t1 - t0}}))
"""


def first_call(split: bool, B: int, T: float, dt: float, se: int) -> float:
    code = FIRST_CALL.format(here=str(bench.HERE), B=B, T=T, dt=dt, se=se, split=split)
    env = dict(os.environ, NETPBC_COMPILATION_CACHE="0", PYTHONPATH=str(bench.ROOT))
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=900)
    if out.returncode:
        raise RuntimeError(out.stderr[-3000:])
    return json.loads(out.stdout.strip().splitlines()[-1])["first_s"]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--samples", type=int, default=2000)
    ap.add_argument("--t-final", type=float, default=10.0)
    ap.add_argument("--dt", type=float, default=1e-3)
    ap.add_argument("--loop", type=int, default=20, help="trajectories the scipy loop is timed on")
    ap.add_argument("--numpy-samples", type=int, default=500, help="samples numpy RK4 is timed on (extrapolated)")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--threshold", action="store_true", help="also time small batches, split against one thread")
    ap.add_argument("--no-write", action="store_true")
    args = ap.parse_args(argv)

    import numpy as np

    bench.enable_x64()
    import monte_carlo as mc
    import netpbc.parallel as par
    from netpbc.parallel import Execution
    from netpbc.simulation import simulate_with

    B, T, dt = args.samples, args.t_final, args.dt
    se = int(round(mc.H / dt))
    load0, when = bench.load(), time.strftime("%Y-%m-%d %H:%M")
    print(f"load {load0} at {when}", flush=True)
    firsts = {"split": first_call(True, B, T, dt, se), "one thread": first_call(False, B, T, dt, se)}
    print("first calls", firsts, flush=True)

    case = mc.point_case("artificial_spring", B, T)
    kw = dict(t_final=T, dt=dt, zeta0=case.zeta0, save_every=se)
    import netpbc as npc

    default = lambda: npc.simulate(case.net, case.q0, case.v0, **kw)  # noqa: E731
    one = lambda: simulate_with(Execution(threads=1), case.net, case.q0, case.v0, **kw)  # noqa: E731
    threads = par.thread_count(Execution(), *_probe(case, kw))
    bench.block(default())
    bench.block(one())
    walls = {"default": [], "one": []}
    for _ in range(args.repeats):
        for name, fn in (("default", default), ("one", one)):
            _, w, _ = bench.timed(fn)
            walls[name].append(w)
    ref = mc.reference_linear(case)
    tr = default()
    ys = np.concatenate([np.asarray(tr.q).reshape(B, case.T, -1), np.asarray(tr.v).reshape(B, case.T, -1),
                         np.asarray(tr.zeta).reshape(B, case.T, -1)], axis=2)
    err_netpbc = mc.max_error(ys, ref)
    diff_one = float(np.abs(np.asarray(tr.q) - np.asarray(one().q)).max())

    nrk = mc.numpy_rk4_method(case)
    nidx = np.arange(min(B, args.numpy_samples))
    ys_np, w_np, _ = bench.timed(nrk.run, dt, nidx)
    err_np = mc.max_error(ys_np, ref[nidx])
    w_np *= B / len(nidx)
    sp = mc.scipy_method(case, "RK45")
    idx = np.arange(args.loop)
    ys_sp, w_sp, _ = bench.timed(sp.run, 1e-8, idx)
    err_sp = mc.max_error(ys_sp, ref[idx])
    w_sp_all = w_sp * B / len(idx)
    load1 = bench.load()

    best = {k: min(v) for k, v in walls.items()}
    rows = [
        ["netpbc, plain `simulate` (default)", threads, f"{B / best['default']:,.0f}", f"{best['default']:.3f}",
         f"{firsts['split']:.1f}", f"{err_netpbc:.1e}", f"{w_sp_all / best['default']:.1f}x", f"{w_np / best['default']:.1f}x"],
        ["netpbc, `Execution(threads=1)`", 1, f"{B / best['one']:,.0f}", f"{best['one']:.3f}",
         f"{firsts['one thread']:.1f}", f"{err_netpbc:.1e}", f"{w_sp_all / best['one']:.1f}x", f"{w_np / best['one']:.1f}x"],
        [f"numpy RK4, vectorised (batch last), same dt ({len(nidx)} timed, extrapolated)", 1, f"{B / w_np:,.0f}", f"{w_np:.3f}", "-", f"{err_np:.1e}",
         f"{w_sp_all / w_np:.1f}x", "1.0x"],
        [f"scipy `solve_ivp` RK45 loop, tol 1e-8 ({len(idx)} timed, extrapolated)", 1, f"{B / w_sp_all:,.1f}",
         f"{w_sp_all:.1f}", "-", f"{err_sp:.1e}", "1.0x", "-"],
    ]
    thr_md = ""
    if args.threshold:
        thr_md = "\n\n" + threshold_table(case, npc, par, Execution, simulate_with)
    md = (
        f"Written by `benchmarks/default_cores.py` ({when}; load average {load0} at the start, {load1} at the end; "
        f"{bench.cores()} cores, {bench.cpu_model()}). Section 5 network, Prop. 1, {B:,} samples, fixed-step RK4 at "
        f"dt = {dt:g} for {int(round(T / dt)):,} steps ({T:g} s), saved every {se} steps, float64. netpbc: best of "
        f"{args.repeats} calls after the first, the two runs alternating; first calls (compile included) each in a "
        f"fresh process, compilation cache off. Default split: {threads} threads of this process, one compiled "
        f"rollout; per-sample difference to the one-thread call {diff_one:.1e}. Errors: max over samples and saved "
        f"points against the exact solution (expm).\n\n"
        + bench.table(["method", "threads", "traj/s", "wall (s)", "first call (s)", "max error", "vs scipy loop",
                       "vs numpy RK4"], rows)
        + thr_md
    )
    print(md)
    if not args.no_write:
        bench.write_section("default_cores", md)
    return 0


def _probe(case, kw):
    """The arguments :func:`netpbc.parallel.thread_count` sees for this call."""
    import jax.numpy as jnp

    from netpbc.simulation import prepare_state
    from netpbc.steppers import RK4

    x0, _ = prepare_state(case.net, case.q0, case.v0, case.zeta0)
    return RK4(), case.net, x0, jnp.asarray(0.0), jnp.asarray(kw["dt"])


def threshold_table(case, npc, par, Execution, simulate_with) -> str:
    """Split (2 threads, whatever the batch) against one thread for small batches, 1 s horizon."""
    rows = []
    sizes = (2, 4, 8, 16, 32, 64, 128, 256)
    for B in sizes:
        q0, v0 = case.q0[:B], case.v0[:B]
        z0 = None if case.zeta0 is None else case.zeta0[:B]
        kw = dict(t_final=1.0, dt=1e-3, zeta0=z0, save_every=100)
        split = lambda: simulate_with(Execution(threads=2), case.net, q0, v0, **kw)  # noqa: E731
        one = lambda: simulate_with(Execution(threads=1), case.net, q0, v0, **kw)  # noqa: E731
        bench.block(split())
        bench.block(one())
        ws, wo = [], []
        for _ in range(5):
            ws.append(bench.timed(split)[1])
            wo.append(bench.timed(one)[1])
        rows.append([B, f"{1e3 * min(wo):.2f}", f"{1e3 * min(ws):.2f}", f"{min(wo) / min(ws):.2f}x"])
        print(rows[-1], flush=True)
    return ("Small batches, 1 s (1,000 steps), best of 5 alternating calls: one thread against the batch split "
            f"over 2 threads (`MIN_SHARE = {par.MIN_SHARE}` samples per thread is the default's threshold).\n\n"
            + bench.table(["samples", "one thread (ms)", "2 threads (ms)", "speed-up"], rows))


if __name__ == "__main__":
    sys.exit(main())
