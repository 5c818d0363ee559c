"""Fixed-step kernel: RK4 throughput as a fraction of the machine's compute bound (issue 6, item 3).

Problem: the paper's Section 5 network under Proposition 1 (artificial springs; ring of six unit
point masses, q_d = 0.36, Pi = 3.5, K = 12, K_zeta = 5), 10 000 initial conditions, RK4 at
dt = 1e-3 for 10 s (10 000 steps), states saved every 100 steps, float64.

**Compute bound.** The script measures the machine's float64 peak itself: the best GFLOP/s of
square matmuls (2000, 3000, 4000; ``jnp`` under ``jit`` and numpy/OpenBLAS, best of several
calls, all cores), and takes the larger. The bound in trajectories/s is
``peak / (flop per trajectory-step x steps)``.

**Flop per trajectory-step** of the sparse formulation is counted from the operations of one
RK4 step of the law's vector field as the baseline below writes it (per sample: the jaxpr's
add / sub / mul / div, and one add per scatter-add update), and printed with its breakdown.
By hand, with ``N = E = 6`` agents and edges and ``S = 2N + E = 18`` states, one evaluation is
``q~ = q - q_d`` (N), ``s = v + Pi q~`` (2N), ``grad P = K_zeta (zeta - zeta_d)`` (2E),
``B grad P`` (two segment sums, 2E, and a subtraction, N), ``v' = (-(m Pi) v - K s - Pi q~ - B grad P) / m``
(6N; ``m Pi`` is loop-invariant), ``zeta' = s[head] - s[tail] - grad P`` (2E): ``10N + 6E = 96``;
RK4 adds ``3 x 2S`` for the stage states and ``7S`` for ``x + dt/6 (k1 + 2k2 + 2k3 + k4)``:
``4 x 96 + 13 x 18 = 618`` flop per trajectory-step (the issue estimated "about 522").
XLA's ``cost_analysis()`` of the compiled step reports more (fusion duplicates producers into
several consumer kernels); that figure is listed as *executed* flop, not used for the bound.

**Rows.** netpbc's default path (``simulate(..., method="rk4")``: for this affine network one
dense transition-matrix matmul per step for the whole batch), netpbc's general sparse path
(gathers and segment sums, forced with ``linear=False``), each with the default ``workers``
(all cores) and ``workers=1``; and, as baseline, a plain JAX RK4 written here: ``jit`` of a
``lax.scan`` over steps of a ``vmap`` over samples of the per-sample step (the natural JAX
program), and the same step on batch-last arrays ``(N, B)``.

Writes its table between ``<!-- kernel:start -->`` and ``<!-- kernel:end -->`` of
benchmarks/RESULTS.md.

    python benchmarks/kernel.py               # defaults (about 2 min on 2 cores)
    python benchmarks/kernel.py --quick       # smoke run
    python benchmarks/kernel.py --samples 20000 --t-final 5
"""

from __future__ import annotations

import argparse
import math
import re
import time

import _bench as bench

TARGET = 0.25


# ---------------------------------------------------------------------- the machine's peak
def matmul_peak(sizes=(2000, 3000, 4000), reps: int = 4) -> dict:
    """Best float64 GFLOP/s of square matmuls, jnp (jit) and numpy; ``{"jnp": .., "numpy": .., "peak": ..}``."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    rng = np.random.default_rng(0)
    out = {"jnp": 0.0, "numpy": 0.0, "detail": []}
    mm = jax.jit(lambda a, b: a @ b)
    for n in sizes:
        a, b = rng.standard_normal((n, n)), rng.standard_normal((n, n))
        ja, jb = jnp.asarray(a), jnp.asarray(b)
        mm(ja, jb).block_until_ready()
        _, wj, cj, _ = bench.best_of(lambda: mm(ja, jb), k=reps, budget_s=30)
        a @ b
        _, wn, cn, _ = bench.best_of(lambda: a @ b, k=reps, budget_s=30)
        fl = 2.0 * n**3
        out["detail"].append({"n": n, "jnp": fl / wj / 1e9, "jnp_cpu": cj / wj, "numpy": fl / wn / 1e9, "numpy_cpu": cn / wn})
        out["jnp"] = max(out["jnp"], fl / wj / 1e9)
        out["numpy"] = max(out["numpy"], fl / wn / 1e9)
    out["peak"] = max(out["jnp"], out["numpy"])
    return out


def stream_bandwidth(n: int = 1 << 24, reps: int = 4) -> float:
    """GB/s of a jnp ``a + b`` over three float64 arrays of ``n`` entries (STREAM's add; all cores)."""
    import jax
    import jax.numpy as jnp

    a, b = jnp.ones(n), jnp.full(n, 2.0)
    add = jax.jit(lambda a, b: a + b)
    add(a, b).block_until_ready()
    _, w, c, _ = bench.best_of(lambda: add(a, b), k=reps, budget_s=10)
    return 3 * 8 * n / w / 1e9, c / w


def gemm_loop(S: int, Bw: int, steps: int) -> dict:
    """The transition-matrix step alone: a ``lax.fori_loop`` of ``x + D @ x + c`` on ``(S, Bw)``, one call
    (one core). Returns ns per trajectory-step and the executed GFLOP/s."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    D = jnp.asarray(np.random.default_rng(0).standard_normal((S, S)) * 1e-3)
    c = jnp.asarray(np.zeros((S, 1)))
    x0 = jnp.asarray(np.random.default_rng(1).standard_normal((S, Bw)))
    f = jax.jit(lambda x: jax.lax.fori_loop(0, steps, lambda i, x: x + D @ x + c, x)).lower(x0).compile()
    f(x0).block_until_ready()
    _, w, c_, _ = bench.best_of(lambda: f(x0), k=3, budget_s=10)
    return {"ns_per_traj_step": w / (steps * Bw) * 1e9, "gflops": (2 * S * S + 2 * S) * Bw * steps / w / 1e9,
            "cpu_ratio": c_ / w, "S": S, "Bw": Bw}


def netpbc_step_costs(net, B: int, dt: float) -> dict:
    """XLA's cost analysis of one step of netpbc's sparse RK4 (``netpbc.simulation.rk4_step``) on
    ``B`` samples: flop and bytes accessed per trajectory-step, and the kernels it compiles to."""
    import jax
    import jax.numpy as jnp

    from netpbc.network import State
    from netpbc.simulation import rk4_step

    N, E, n = net.num_agents, net.num_edges, net.dim
    x = State(jnp.zeros((N, n, B)), jnp.zeros((N, n, B)), jnp.zeros((E, n, B)))
    f = jax.jit(lambda x: rk4_step(net, jnp.zeros(()), x, dt)[0])
    comp = f.lower(x).compile()
    ca = comp.cost_analysis()
    ca = ca[0] if isinstance(ca, list) else ca
    txt = comp.as_text()
    entry = txt[txt.index("ENTRY"):]
    return {"flop": ca["flops"] / B, "bytes": ca["bytes accessed"] / B,
            "kernels": entry.count(" fusion("), "scatters": len(re.findall(r"fusion\([^\n]*calls=%wrapped_scatter", entry))}


# ---------------------------------------------------------------------- the plain JAX baseline
def baseline_parts(net):
    """Gains and graph of the Section 5 network as plain arrays (the baseline knows nothing of netpbc)."""
    import numpy as np

    c = net.controller
    p = {k: float(np.asarray(getattr(c, k))) for k in ("Pi", "K", "K_zeta", "zeta_d")}
    p["m"] = float(np.asarray(net.model.m))
    p["qd"] = float(np.asarray(net.reference.value))
    return p, np.asarray(net.graph.tail), np.asarray(net.graph.head), net.num_agents


def make_field(p, tail, head, N, batch_last: bool):
    """Prop. 1 for point masses, one sample ``(q, v, zeta)`` of shapes ``(N,)``, ``(N,)``, ``(E,)``
    (or ``(N, B)``, ``(E, B)`` when ``batch_last``): the law written out, sparse B and B^T."""
    import jax
    import jax.numpy as jnp

    tail, head = jnp.asarray(tail), jnp.asarray(head)

    def f(x, g):
        q, v, z = x
        Pi, K, Kz, zd, qd, mPi, neg_m = g
        qt = q - qd
        Piqt = Pi * qt
        s = v + Piqt  # s = v - v_r, v_r = q_d' - Pi q~ (q_d' = 0)
        gP = Kz * (z - zd)
        BgP = jax.ops.segment_sum(gP, head, num_segments=N) - jax.ops.segment_sum(gP, tail, num_segments=N)
        # tau = m v_r' - K s - Pi q~ - B grad P with v_r' = -Pi v (q_d'' = 0); v' = tau / m
        a = (mPi * v + K * s + Piqt + BgP) / neg_m
        dz = s[head] - s[tail] - gP  # zeta' = B^T s - grad P
        return v, a, dz

    g = tuple(jnp.asarray(p[k]) for k in ("Pi", "K", "K_zeta", "zeta_d", "qd")) + (
        jnp.asarray(p["m"] * p["Pi"]), jnp.asarray(-p["m"]))
    return f, g


def rk4(f, x, g, dt):
    import jax

    tm = jax.tree_util.tree_map
    k1 = f(x, g)
    k2 = f(tm(lambda a, k: a + (0.5 * dt) * k, x, k1), g)
    k3 = f(tm(lambda a, k: a + (0.5 * dt) * k, x, k2), g)
    k4 = f(tm(lambda a, k: a + dt * k, x, k3), g)
    return tm(lambda a, b, c, d, e: a + (dt / 6.0) * (b + 2.0 * c + 2.0 * d + e), x, k1, k2, k3, k4)


def make_baseline(p, tail, head, N, steps: int, save_every: int, batch_last: bool):
    """``run(q0, v0, z0) -> (q, v, z)`` saved every ``save_every`` steps; jit + scan (+ vmap)."""
    import jax

    f, g = make_field(p, tail, head, N, batch_last)
    dt = p["dt"]

    def rollout(x):
        def inner(x, _):
            return rk4(f, x, g, dt), None

        def outer(x, _):
            x, _ = jax.lax.scan(inner, x, None, length=save_every)
            return x, x

        _, xs = jax.lax.scan(outer, x, None, length=steps // save_every)
        return xs

    if batch_last:
        return jax.jit(lambda q, v, z: rollout((q, v, z)))
    return jax.jit(jax.vmap(lambda q, v, z: rollout((q, v, z))))


# ---------------------------------------------------------------------- flop counting
ARITH = {"add", "sub", "mul", "div", "neg", "max", "min", "add_any", "sin", "cos", "exp", "sqrt"}


def jaxpr_flops(jaxpr, tally=None) -> dict:
    """Floating-point arithmetic of a jaxpr: one flop per output element (one per update of a scatter-add)."""
    import jax.numpy as jnp

    tally = {} if tally is None else tally
    for e in jaxpr.eqns:
        name = e.primitive.name
        floating = all(jnp.issubdtype(v.aval.dtype, jnp.floating) for v in e.outvars)
        if name in ARITH and floating:  # index arithmetic (gather's wrap-around of negative indices) is not flop
            n = sum(math.prod(v.aval.shape) for v in e.outvars)
        elif name.startswith("scatter") and floating:
            n = math.prod(e.invars[2].aval.shape)
        elif name in ARITH or name.startswith("scatter"):
            continue
        else:
            for sub in e.params.values():
                inner = getattr(sub, "jaxpr", None)
                if inner is not None and hasattr(inner, "eqns"):
                    jaxpr_flops(inner, tally)
                elif hasattr(sub, "eqns"):
                    jaxpr_flops(sub, tally)
            continue
        tally[name] = tally.get(name, 0) + n
    return tally


def step_flops(p, tail, head, N):
    """``(minimal flop per step from the jaxpr, breakdown, XLA-executed flop per sample-step)``."""
    import jax
    import jax.numpy as jnp

    f, g = make_field(p, tail, head, N, False)
    E = len(tail)
    x1 = (jnp.zeros(N), jnp.zeros(N), jnp.zeros(E))
    tally = jaxpr_flops(jax.make_jaxpr(lambda x: rk4(f, x, g, p["dt"]))(x1).jaxpr)
    B = 1000
    xb = (jnp.zeros((B, N)), jnp.zeros((B, N)), jnp.zeros((B, E)))
    ca = jax.jit(jax.vmap(lambda q, v, z: rk4(f, (q, v, z), g, p["dt"]))).lower(*xb).compile().cost_analysis()
    ca = ca[0] if isinstance(ca, list) else ca
    return sum(tally.values()), tally, float(ca["flops"]) / B


# ---------------------------------------------------------------------- profiling
def loop_profile(fn, *args) -> dict:
    """Kernels in the innermost while-loop body of a compiled function (HLO text)."""
    txt = fn.lower(*args).compile().as_text()
    comps, cur = {}, None
    for line in txt.splitlines():
        m = re.match(r"^(?:ENTRY )?%?([\w.\-]+) .*\{$", line)
        if m and not line.startswith(" "):
            cur = m.group(1)
            comps[cur] = []
        elif cur is not None:
            comps[cur].append(line)
    bodies = set(re.findall(r"body=%?([\w.\-]+)", txt))
    best = None
    for b in bodies:
        lines = comps.get(b, [])
        if any("while(" in ln for ln in lines):
            continue  # an outer loop
        k = {"fusions": sum(" fusion(" in ln for ln in lines), "dots": sum(" dot(" in ln or "custom-call(" in ln or "kind=kCustom" in ln for ln in lines),
             "scatters": sum("scatter" in ln and "fusion(" in ln for ln in lines), "copies": sum(" copy(" in ln for ln in lines),
             "instructions": sum(" = " in ln for ln in lines)}
        if best is None or k["instructions"] > best["instructions"]:
            best = k
    return best or {}


# ---------------------------------------------------------------------- main
def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--samples", type=int, default=10000)
    ap.add_argument("--t-final", type=float, default=10.0)
    ap.add_argument("--dt", type=float, default=1e-3)
    ap.add_argument("--save-every", type=int, default=100)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--budget", type=float, default=10.0, help="seconds of repeats per row")
    ap.add_argument("--long", type=float, default=8.0, help="a first call longer than this is followed by one timed call only")
    ap.add_argument("--baseline-steps", type=int, default=2000,
                    help="steps the plain JAX baselines run (the per-step rate is constant along a scan; default 2000)")
    ap.add_argument("--one-core-sparse", action="store_true", help="also time the sparse path with workers=1 (~1 min)")
    ap.add_argument("--no-one-core", action="store_true")
    bench.add_output_args(ap)
    args = ap.parse_args(argv)
    if args.quick:
        args.samples, args.t_final, args.repeats, args.budget, args.no_one_core = 512, 0.5, 1, 1.0, True
        args.baseline_steps = 500
    bench.enable_x64()
    import jax.numpy as jnp
    import numpy as np

    import netpbc as npc

    t_start = time.perf_counter()
    feats = bench.netpbc_features(probe=False)
    log = lambda s: print(s, flush=True)  # noqa: E731
    sc = bench.section5()
    net = sc.network("artificial_spring")
    B, dt = args.samples, args.dt
    steps = int(round(args.t_final / dt))
    se = args.save_every if steps % args.save_every == 0 else steps
    q0, v0 = sc.initial_state(num=B, seed=0)
    p, tail, head, N = baseline_parts(net)
    p["dt"] = dt
    E = len(tail)

    log(f"{bench.machine()}; netpbc simulate options: {feats['params']}")
    peak = matmul_peak(sizes=(1000, 2000) if args.quick else (2000, 3000, 4000), reps=2 if args.quick else 4)
    log(f"matmul peak: jnp {peak['jnp']:.1f}, numpy {peak['numpy']:.1f} GFLOP/s")
    flop, tally, executed = step_flops(p, tail, head, N)
    log(f"flop per trajectory-step (jaxpr of the baseline's RK4 step): {flop} {tally}; XLA executes {executed:.0f}")
    bound = peak["peak"] * 1e9 / (flop * steps)  # trajectories/s
    bw, bw_cpu = stream_bandwidth(1 << 20 if args.quick else 1 << 24)
    try:
        sparse_cost = netpbc_step_costs(net, B // max(1, bench.cores()), dt)
    except Exception as exc:  # noqa: BLE001 -- internal API; profiling only
        sparse_cost = {"error": f"{type(exc).__name__}: {exc}"[:100]}
    log(f"memory bandwidth (jnp add): {bw:.1f} GB/s; netpbc sparse step: {sparse_cost}")
    S = 2 * N + E
    gemm = gemm_loop(S, max(1, B // max(1, bench.cores())), min(steps, 2000))
    log(f"bare GEMM step loop: {gemm}")
    rows, res = [], {}

    def add(label, fn, cores, run_steps=None, first=None):
        """Time ``fn``; ``run_steps`` (default: all) steps per call; ``first``: compile time if compiled ahead."""
        run_steps = run_steps or steps
        out, t_first, _ = bench.timed(fn)
        k = args.repeats if t_first < args.long else 1  # a long call: one more, timed, call after the first
        _, wall, cpu, reps = bench.best_of(fn, k=k, budget_s=args.budget)
        ns = wall / (B * run_steps) * 1e9
        tps = 1e9 / (ns * steps)  # trajectories of the full horizon per second
        r = {"label": label, "wall_s": wall, "first_s": t_first if first is None else first, "cpu_ratio": cpu / wall,
             "traj_per_s": tps, "ns_per_traj_step": ns, "useful_gflops": flop / ns, "fraction": tps / bound,
             "cores": cores, "reps": reps, "run_steps": run_steps}
        res[label] = r
        log(f"  {label}: {wall:.3f} s for {run_steps} steps, {tps:,.0f} traj/s, {100 * r['fraction']:.1f} % of bound "
            f"(first call {r['first_s']:.1f} s)")
        return out

    kw_all = bench.simulate_kwargs(feats, check_dt="off")
    sim = lambda **kw: (lambda: npc.simulate(net, q0, v0, args.t_final, dt, save_every=se, **kw_all, **kw).q)  # noqa: E731
    sparse_kw = feats.get("sparse")
    ref_q = None
    variants = [("netpbc default (`method=\"rk4\"`)", {}, "all")]
    if sparse_kw:
        variants.append((f"netpbc sparse path (`{', '.join(f'{k}={v!r}' for k, v in sparse_kw.items())}`)", sparse_kw, "all"))
    if feats.get("workers") and not args.no_one_core:
        variants += [(lbl + ", `workers=1`", dict(kw, workers=1), "1") for lbl, kw, _ in list(variants)
                     if args.one_core_sparse or not kw]
    for label, kw, cores in variants:
        q = add(label, sim(**kw), cores)
        if ref_q is None:
            ref_q = np.asarray(q)
        else:
            res[label]["diff_vs_default"] = float(np.abs(np.asarray(q) - ref_q).max())

    # the plain JAX baselines (same arithmetic; --baseline-steps steps, compiled ahead of time)
    bsteps = min(steps, args.baseline_steps)
    bse = se if bsteps % se == 0 else bsteps
    zeta0 = np.zeros((B, E))
    ref_b = None
    if bsteps == steps:
        ref_b = ref_q[:, -1, :, 0]
    for label, batch_last in (("plain JAX: jit + scan + vmap (sample-major)", False),
                              ("plain JAX: jit + scan, batch-last arrays (N, B)", True)):
        run = make_baseline(p, tail, head, N, bsteps, bse, batch_last=batch_last)
        arrs = (q0[..., 0], v0[..., 0], zeta0)
        x = tuple(jnp.asarray(np.ascontiguousarray(a.T) if batch_last else a) for a in arrs)
        t0 = time.perf_counter()
        compiled = run.lower(*x).compile()
        t_comp = time.perf_counter() - t0
        out = add(label, lambda c=compiled, x=x: c(*x)[0], "1 (one XLA call)", run_steps=bsteps, first=t_comp)
        res[label]["profile"] = loop_profile(run, *x)
        if ref_b is not None:
            last = np.asarray(out)[-1].T if batch_last else np.asarray(out)[:, -1]
            res[label]["diff_vs_default"] = float(np.abs(last - ref_b).max())

    # netpbc's own loop bodies (jit of the public simulate traces one rollout; workers do not apply)
    for label, kw, cores in variants:
        if cores != "all":
            continue
        try:
            fn = __import__("jax").jit(lambda q, v, kw=kw: npc.simulate(net, q, v, args.t_final, dt, save_every=se, **kw_all, **kw).q)
            res[label]["profile"] = loop_profile(fn, jnp.asarray(q0[:1024]), jnp.asarray(v0[:1024]))
        except Exception as exc:  # noqa: BLE001
            res[label]["profile"] = {"error": f"{type(exc).__name__}: {exc}"[:100]}

    best_label = max((k for k in res if k.startswith("netpbc")), key=lambda k: res[k]["traj_per_s"])
    best = res[best_label]
    md = markdown(args, B, steps, se, dt, peak, flop, tally, executed, bound, res, best_label, time.perf_counter() - t_start,
                  bw, bw_cpu, sparse_cost, gemm)
    print(md)
    bench.save_json("kernel" + (".quick" if args.quick else ""), {"machine": bench.machine_dict(), "peak": peak, "flop_per_step": flop, "tally": tally,
                               "executed_flop": executed, "bound_traj_per_s": bound, "rows": res, "quick": args.quick,
                               "bandwidth_gbs": bw, "sparse_step_cost": sparse_cost, "gemm_loop": gemm,
                               "headline": {"fraction": best["fraction"], "label": best_label, "target": TARGET,
                                            "traj_per_s": best["traj_per_s"],
                                            "sparse_fraction": max((r["fraction"] for k, r in res.items() if "sparse" in k), default=None)}})
    if not args.no_write and (args.write or not args.quick):
        bench.write_section("kernel", md)
        print(f"wrote {bench.RESULTS}")
    return 0


def markdown(args, B, steps, se, dt, peak, flop, tally, executed, bound, res, best_label, seconds, bw, bw_cpu, sc, gemm):
    det = "; ".join(f"{d['n']}: jnp {d['jnp']:.1f} (CPU/wall {d['jnp_cpu']:.1f}), numpy {d['numpy']:.1f} ({d['numpy_cpu']:.1f})" for d in peak["detail"])
    rows = []
    for k, r in res.items():
        prof = r.get("profile") or {}
        pstr = "-" if not prof or "error" in prof else f"{prof['fusions']} fusions, {prof['scatters']} scatter, {prof['dots']} dot/BLAS"
        rs = "" if r["run_steps"] == steps else f" ({r['run_steps']:,} steps)"
        rows.append([k, r["cores"], bench.fmt(r["wall_s"]) + rs, f"{r['traj_per_s']:,.0f}", f"{r['ns_per_traj_step']:.2f}",
                     f"{r['useful_gflops']:.2f}", f"**{100 * r['fraction']:.1f} %**", f"{r['cpu_ratio']:.2f}",
                     bench.fmt(r.get("diff_vs_default")), f"{r['first_s']:.1f}", pstr])
    best = res[best_label]
    sparse = [(k, r) for k, r in res.items() if "sparse" in k and "workers=1" not in k]
    base = res.get("plain JAX: jit + scan + vmap (sample-major)")
    lines = [
        "## Fixed-step kernel: RK4 throughput against the compute bound (`benchmarks/kernel.py`)",
        "",
        f"`python benchmarks/kernel.py{' --quick' if args.quick else ''}` on {bench.machine()}; the script took {seconds:.0f} s.",
        "",
        f"Section 5 network, Prop. 1, {B:,} samples, RK4 at dt = {dt:g} for {steps:,} steps, saved every {se} steps.",
        f"Machine peak (float64 matmul, best of several calls, all cores; GFLOP/s by size: {det}): **{peak['peak']:.1f} GFLOP/s**.",
        f"Flop per trajectory-step of the sparse formulation: **{flop}** (counted from the jaxpr of one RK4 step of the "
        f"baseline's vector field: {', '.join(f'{v} {k}' for k, v in sorted(tally.items()))}; by hand 4 x 96 + 13 x 18 = 618, "
        f"the issue's estimate was about 522; XLA's `cost_analysis()` of the compiled step counts {executed:.0f}, because loop "
        f"fusion recomputes shared producers inside each consumer kernel). Compute bound: **{bound:,.0f} trajectories/s**.",
        "",
        bench.table(["variant", "cores", "wall (s)", "trajectories/s", "ns per trajectory-step", "useful GFLOP/s",
                     "fraction of bound", "CPU/wall", "max diff vs default", "first call (s)", "innermost loop body"],
                    rows, "llrrrrrrrrl"),
        "",
        f"Best netpbc variant: {best_label}, {100 * best['fraction']:.1f} % of the bound (target >= 25 %: "
        f"{bench.verdict(best['fraction'] >= TARGET)}).",
    ]
    if sparse:
        k, r = sparse[0]
        lines.append(f"The general sparse path reaches {100 * r['fraction']:.1f} % ({bench.verdict(r['fraction'] >= TARGET)} "
                     "for that path on its own)" + (f"; the plain JAX baseline {100 * base['fraction']:.1f} %." if base else "."))
    if "error" not in sc:
        sp = next((r for k, r in res.items() if "sparse" in k and "workers=1" not in k), None)
        roof = bw * 1e9 / (sc["bytes"] * steps)
        verdict = (f"it runs at {sp['traj_per_s']:,.0f}, {100 * sp['traj_per_s'] / roof:.0f} % of that traffic bound: memory "
                   "traffic between the step's many small kernels (each stage re-reads and re-writes the (N, n, B) arrays), "
                   "not arithmetic, limits it" if sp and sp["traj_per_s"] <= roof else
                   f"it runs at {sp['traj_per_s']:,.0f}, above that figure, so part of the traffic stays in cache; still, "
                   "the step is a chain of small memory-bound kernels, not arithmetic" if sp else "")
        lines += ["", f"Profile of the sparse path (XLA `cost_analysis()` of one `netpbc.simulation.rk4_step` on "
                  f"{B // max(1, bench.cores()):,} samples, one worker's share): {sc['kernels']} fused kernels per step, "
                  f"{sc['scatters']} of them scatters (the two segment sums of `B grad P`, per stage); XLA counts "
                  f"{sc['flop']:.0f} flop (the useful {flop} plus recomputation inside fusions and index arithmetic) and "
                  f"{sc['bytes']:,.0f} bytes of kernel operands per trajectory-step: {flop / sc['bytes']:.3f} useful flop "
                  f"per byte. Were that traffic all to memory, at the measured bandwidth ({bw:.1f} GB/s, jnp add of "
                  f"two large arrays, CPU/wall {bw_cpu:.1f}) it alone would bound the path at {roof:,.0f} "
                  f"trajectories/s ({100 * roof / bound:.1f} % of the compute bound); " + verdict + ". The "
                  "transition-matrix path replaces those kernels by one 18 x 18 GEMM plus one add per step (its loop body "
                  "above)."]
    d = res.get("netpbc default (`method=\"rk4\"`), `workers=1`") or res.get("netpbc default (`method=\"rk4\"`)")
    lines += ["", f"Profile of the default path: the same step written bare (a `lax.fori_loop` of `x + D @ x + c`, "
              f"D {gemm['S']} x {gemm['S']}, x {gemm['S']} x {gemm['Bw']:,}, one call on one core) runs at "
              f"{gemm['ns_per_traj_step']:.2f} ns per trajectory-step, {gemm['gflops']:.1f} GFLOP/s executed "
              f"({100 * gemm['gflops'] / (peak['peak'] / max(1, bench.cores())):.0f} % of one core's share of the peak)"
              + (f"; netpbc's default path with `workers=1` runs at {d['ns_per_traj_step']:.2f} ns per "
                 "trajectory-step on its one core" if d and "workers=1" in d["label"] else "") +
              ". A GEMM with an inner dimension of 18 cannot reach the large-matmul peak (little reuse per loaded "
              "element, and a call and loop overhead per step)"
              + ("" if not (d and "workers=1" in d["label"]) else
                 (", so this formulation's ceiling, not netpbc's overhead, limits the default path."
                  if d["ns_per_traj_step"] <= 1.3 * gemm["ns_per_traj_step"] else
                  f"; netpbc's loop costs {d['ns_per_traj_step'] / gemm['ns_per_traj_step']:.1f}x the "
                  "bare one (saved outputs, divergence guards, carry copies between the saved blocks)."))]
    lines += ["", "Trajectories/s are for the full horizon (rows run on fewer steps are scaled by the per-step rate, which is "
              "constant along a scan). \"useful GFLOP/s\" counts the sparse formulation's flop, whatever a variant executes: the transition-matrix "
              "path executes a dense 18 x 18 matmul-add per step (2 x 18 x 18 + 18 = 666 flop per trajectory-step) to do the "
              "same work. \"innermost loop body\": kernels XLA emits per step (HLO of the compiled rollout, 1024 samples)."]
    return "\n".join(lines)


if __name__ == "__main__":
    raise SystemExit(main())
