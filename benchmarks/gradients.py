"""Reverse-mode gradients of the tuning cost through 10 000 steps: time and memory (issue 6, item 5).

Problem: the paper's Section 5 network under Prop. 1 (artificial springs), 1 000 initial
conditions (the scenario's sampler), t_final = 10 s at dt = 1e-3 (10 000 RK4 steps), float64;
the storage objective with effort weight 1e-3 (``tuning.cost``), its gradient with respect to
the three gains Pi, K, K_zeta (``tuning.cost_and_grad``, the compiled ``jax.value_and_grad``
rollout the tuner steps with). ``tau0`` is computed once (``tuning.effort_scale``) and passed
to both, so neither call spends a rollout on it.

netpbc already checkpoints the scan: ``jax.checkpoint`` on each saved block and on each step
(docs/ARCHITECTURE.md), so reverse mode stores one state per saved point and per step of the
block being differentiated, and recomputes each step's stages. The quadrature of the cost uses
the saved points, so ``save_every`` sets both the memory and the cost's resolution; two values
are tried (``--save-every``).

* **time**: forward (``tuning.cost``, ``check_dt="off"``) and gradient (``tuning.cost_and_grad``)
  alternate in this process, best of ``--repeats`` each, compilation excluded.
* **memory**, two ways: (1) fresh subprocesses, ``ru_maxrss`` of forward-only and of
  gradient-only runs minus that of a process which only imports, builds the network and the
  initial conditions (the baseline); (2) XLA's ``memory_analysis()`` of the two compiled
  programs (``tuning``'s jitted forward and value-and-grad functions: arguments, outputs and
  temporaries).

Targets: gradient time <= 8x the forward pass; extra memory <= 8x the forward pass's. Writes its
table between ``<!-- gradients:start -->`` and ``<!-- gradients:end -->`` of benchmarks/RESULTS.md.

    python benchmarks/gradients.py                 # 1000 samples, 10 000 steps, save_every 10 and 100
    python benchmarks/gradients.py --quick
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

import _bench as bench

TARGET_TIME, TARGET_MEM = 8.0, 8.0
PARAMS = ("Pi", "K", "K_zeta")


def problem(B: int):
    sc = bench.section5()
    net = sc.network("artificial_spring")
    q0, v0 = sc.initial_state(num=B, seed=0)
    return net, q0, v0


def child(mode: str, B: int, t_final: float, dt: float, se: int, tau0: float, repeats: int) -> dict:
    bench.enable_x64()
    import tuning

    net, q0, v0 = problem(B)
    out = {"mode": mode, "save_every": se, "rss_base_mb": bench.rss_mb()}
    if mode == "base":
        out["rss_peak_mb"] = bench.rss_mb()
        return out
    if mode == "forward":
        fn = lambda: float(tuning.cost(net, q0, v0, t_final, dt, "storage", 1e-3, tau0=tau0, save_every=se, check_dt="off"))  # noqa: E731
    else:
        fn = lambda: tuning.cost_and_grad(net, q0, v0, PARAMS, t_final, dt, "storage", 1e-3, tau0=tau0, save_every=se)[0]  # noqa: E731
    _, first, _ = bench.timed(fn)
    _, wall, cpu, reps = bench.best_of(fn, k=repeats, budget_s=30)
    out.update(first_s=first, wall_s=wall, cpu_ratio=cpu / wall, rss_peak_mb=bench.rss_mb())
    return out


def run_child(*argv) -> dict:
    cmd = [sys.executable, os.path.abspath(__file__), "--child", ",".join(str(a) for a in argv)]
    p = subprocess.run(cmd, capture_output=True, text=True)
    if p.returncode != 0:
        raise RuntimeError(f"child {argv} failed: {p.stderr.strip().splitlines()[-1] if p.stderr.strip() else '?'}")
    return json.loads(p.stdout.strip().splitlines()[-1])


def compiled_memory(net, q0, v0, t_final, dt, se, tau0):
    """``memory_analysis()`` of tuning's compiled forward and value-and-grad programs (bytes)."""
    import jax.numpy as jnp

    from tuning.objectives import _forward, flatten_batch, horizon_steps
    from tuning.compiled import _value_and_grad

    num_steps = horizon_steps(t_final, dt)
    q, v, z = flatten_batch(net, q0, v0, None)
    dtype = q.dtype
    a = (jnp.asarray(dt, dtype), jnp.asarray(tau0, dtype), jnp.asarray(1e-3, dtype))
    kw = dict(num_steps=num_steps, save_every=se, objective="storage")
    gains = {k: jnp.asarray(net.controller.gains[k], dtype) for k in PARAMS}
    out = {}
    for name, lowered in (("forward", _forward.lower(net, q, v, z, *a, **kw)),
                          ("grad", _value_and_grad.lower(gains, net, q, v, z, *a, **kw))):
        m = lowered.compile().memory_analysis()
        out[name] = {"temp": m.temp_size_in_bytes, "output": m.output_size_in_bytes, "argument": m.argument_size_in_bytes}
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--samples", type=int, default=1000)
    ap.add_argument("--t-final", type=float, default=10.0)
    ap.add_argument("--dt", type=float, default=1e-3)
    ap.add_argument("--save-every", default="10,100", help="comma list of save_every values")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--no-subprocess", action="store_true", help="skip the ru_maxrss subprocesses")
    bench.add_output_args(ap, child=True)
    args = ap.parse_args(argv)
    if args.child:
        mode, B, tf, dt, se, tau0, reps = args.child.split(",")
        print(json.dumps(child(mode, int(B), float(tf), float(dt), int(se), float(tau0), int(reps))))
        return 0
    if args.quick:
        args.samples, args.t_final, args.save_every, args.repeats = 64, 0.5, "10", 1
    bench.enable_x64()
    import numpy as np

    import tuning

    t_start = time.perf_counter()
    log = lambda s: print(s, flush=True)  # noqa: E731
    log(bench.machine())
    net, q0, v0 = problem(args.samples)
    steps = int(round(args.t_final / args.dt))
    rows = []
    for se in [int(s) for s in args.save_every.split(",")]:
        tau0 = float(tuning.effort_scale(net, q0, v0, args.t_final, args.dt, save_every=se))
        fwd = lambda: float(tuning.cost(net, q0, v0, args.t_final, args.dt, "storage", 1e-3, tau0=tau0,  # noqa: E731
                                        save_every=se, check_dt="off"))
        grd = lambda: tuning.cost_and_grad(net, q0, v0, PARAMS, args.t_final, args.dt, "storage", 1e-3,  # noqa: E731
                                           tau0=tau0, save_every=se)
        J, f_first, _ = bench.timed(fwd)
        (Jg, g), g_first, _ = bench.timed(grd)
        fw, gw = [], []
        for _ in range(args.repeats):  # alternate: both see the same machine load
            fw.append(bench.timed(fwd)[1:])
            gw.append(bench.timed(grd)[1:])
        f_wall, f_cpu = min(fw)
        g_wall, g_cpu = min(gw)
        # a finite-difference check of the gradient (one gain), so the timed gradient is the real one
        eps = 1e-5
        Pi = float(np.asarray(net.controller.Pi))
        Jp = float(tuning.cost(net.replace(Pi=Pi * np.exp(eps)), q0, v0, args.t_final, args.dt, "storage", 1e-3,
                               tau0=tau0, save_every=se, check_dt="off"))
        Jm = float(tuning.cost(net.replace(Pi=Pi * np.exp(-eps)), q0, v0, args.t_final, args.dt, "storage", 1e-3,
                               tau0=tau0, save_every=se, check_dt="off"))
        fd = (Jp - Jm) / (2 * eps)
        mem = compiled_memory(net, q0, v0, args.t_final, args.dt, se, tau0)
        row = {"save_every": se, "saved_points": steps // se + 1, "J": J, "J_grad_call": Jg,
               "grad": {k: float(np.ravel(v)[0]) for k, v in g.items()}, "fd_dlogPi": fd,
               "fwd_s": f_wall, "grad_s": g_wall, "fwd_cpu": f_cpu / f_wall, "grad_cpu": g_cpu / g_wall,
               "time_ratio": g_wall / f_wall, "fwd_first_s": f_first, "grad_first_s": g_first, "xla": mem}
        log(f"  save_every {se}: forward {f_wall:.3f} s, gradient {g_wall:.3f} s ({g_wall / f_wall:.2f}x); "
            f"dJ/dlogPi {row['grad']['Pi']:.6g} vs finite difference {fd:.6g}")
        if not args.no_subprocess:
            base = run_child("base", args.samples, args.t_final, args.dt, se, tau0, 1)
            f = run_child("forward", args.samples, args.t_final, args.dt, se, tau0, 1)
            gch = run_child("grad", args.samples, args.t_final, args.dt, se, tau0, 1)
            row["rss"] = {"base": base["rss_peak_mb"], "forward": f["rss_peak_mb"], "grad": gch["rss_peak_mb"]}
            ef, eg = f["rss_peak_mb"] - base["rss_peak_mb"], gch["rss_peak_mb"] - base["rss_peak_mb"]
            # below a few MiB the forward pass's extra RSS is allocator noise: no ratio
            row["rss_extra"] = {"forward": ef, "grad": eg, "ratio": eg / ef if ef >= 8 else None}
            log(f"    ru_maxrss: base {base['rss_peak_mb']:.0f} MiB, forward +{ef:.0f}, gradient +{eg:.0f} MiB")
        rows.append(row)
    md = markdown(args, steps, rows, time.perf_counter() - t_start)
    print(md)
    best = min(rows, key=lambda r: r["time_ratio"])
    head = {"time_ratio": best["time_ratio"], "save_every": best["save_every"],
            "mem_ratio": best.get("rss_extra", {}).get("ratio"),
            "xla_temp_ratio": best["xla"]["grad"]["temp"] / max(1, best["xla"]["forward"]["temp"]),
            "xla_total_ratio": xla_total(best["xla"]["grad"]) / max(1, xla_total(best["xla"]["forward"])),
            "rows": {r["save_every"]: {"time_ratio": r["time_ratio"], "mem_ratio": r.get("rss_extra", {}).get("ratio")} for r in rows}}
    bench.save_json("gradients" + (".quick" if args.quick else ""), {"machine": bench.machine_dict(), "rows": rows, "headline": head, "quick": args.quick})
    if not args.no_write and (args.write or not args.quick):
        bench.write_section("gradients", md)
        print(f"wrote {bench.RESULTS}")
    return 0


def xla_total(m):
    """Temporaries + outputs of a compiled program (bytes): what running it allocates."""
    return m["temp"] + m["output"]


def mib(b):
    return b / 2**20


def markdown(args, steps, rows, seconds):
    t_rows, m_rows = [], []
    for r in rows:
        t_rows.append([r["save_every"], r["saved_points"], bench.fmt(r["fwd_s"]), bench.fmt(r["grad_s"]),
                       f"**{r['time_ratio']:.2f}x**", f"{r['fwd_cpu']:.2f} / {r['grad_cpu']:.2f}",
                       f"{r['fwd_first_s']:.1f} / {r['grad_first_s']:.1f}", f"{r['J']:.6g}",
                       f"{r['grad']['Pi']:.6g} ({r['fd_dlogPi']:.6g})"])
        x = r["xla"]
        rss = r.get("rss")
        ex = r.get("rss_extra")
        m_rows.append([r["save_every"],
                       "-" if not rss else f"{rss['base']:.0f}", "-" if not ex else f"+{ex['forward']:.0f}",
                       "-" if not ex else f"+{ex['grad']:.0f}", "-" if not ex else ("n/a (forward < 8 MiB)" if ex["ratio"] is None else f"**{ex['ratio']:.2f}x**"),
                       f"{mib(x['forward']['temp']):.1f} + {mib(x['forward']['output']):.1f}",
                       f"{mib(x['grad']['temp']):.1f} + {mib(x['grad']['output']):.1f}",
                       f"{x['grad']['temp'] / max(1, x['forward']['temp']):.2f}x",
                       f"**{xla_total(x['grad']) / max(1, xla_total(x['forward'])):.2f}x**"])
    lines = [
        "## Gradients through 10 000 steps (`benchmarks/gradients.py`)",
        "",
        f"`python benchmarks/gradients.py{' --quick' if args.quick else ''}` on {bench.machine()}; the script took {seconds:.0f} s.",
        "",
        f"Section 5 network, Prop. 1, {args.samples:,} initial conditions, {steps:,} RK4 steps of dt = {args.dt:g}; "
        "`tuning.cost` (storage objective, effort weight 1e-3) against `tuning.cost_and_grad` (its gradient with respect "
        "to Pi, K, K_zeta; the tuner's compiled `value_and_grad` rollout), `tau0` passed to both. netpbc checkpoints the "
        "scan (`jax.checkpoint` per saved block and per step). Times: best of "
        f"{args.repeats}, forward and gradient alternating in one process, compilation excluded (first calls listed).",
        "",
        bench.table(["save_every", "saved points", "forward (s)", "gradient (s)", "gradient / forward", "CPU/wall fwd / grad",
                     "first call fwd / grad (s)", "J", "dJ/dlog Pi (finite difference)"], t_rows, "rrrrrrrrr"),
        "",
        "Memory: peak RSS (`ru_maxrss`) of fresh processes, minus the baseline process that only imports and builds; "
        "and XLA's `memory_analysis()` of the compiled programs (temporaries + outputs; the forward program returns the "
        "saved trajectory, the gradient program does not).",
        "",
        bench.table(["save_every", "baseline RSS (MiB)", "forward extra (MiB)", "gradient extra (MiB)", "extra ratio",
                     "XLA forward temp + out (MiB)", "XLA gradient temp + out (MiB)", "XLA temp ratio",
                     "XLA (temp + out) ratio"], m_rows, "rrrrrrrrr"),
        "",
        "The RSS differences resolve nothing here: the baseline process (imports, scenario, network, initial conditions) "
        "peaks at or above the peak of the processes that go on to run a forward or a gradient pass, so they read +0 "
        "(ru_maxrss is a high-water mark). "
        "The extra-memory target is therefore judged on XLA's own accounting of the two compiled programs: "
        "temporaries + outputs, the memory a call allocates beyond its arguments.",
        "",
    ]
    for r in rows:
        ex = r.get("rss_extra")
        lines.append(f"save_every = {r['save_every']}: gradient {r['time_ratio']:.2f}x the forward pass's time (target <= "
                     f"{TARGET_TIME:g}x: {bench.verdict(r['time_ratio'] <= TARGET_TIME)})" +
                     ("" if not ex or ex["ratio"] is None else f"; {ex['ratio']:.2f}x its extra RSS (target <= {TARGET_MEM:g}x: "
                      f"{bench.verdict(ex['ratio'] <= TARGET_MEM)})")
                     + (lambda m: f"; {m:.2f}x its compiled temporaries + outputs (target <= {TARGET_MEM:g}x: "
                        f"{bench.verdict(m <= TARGET_MEM)})")(xla_total(r["xla"]["grad"]) / max(1, xla_total(r["xla"]["forward"])))
                     + ".")
    return "\n".join(lines)


if __name__ == "__main__":
    raise SystemExit(main())
