"""Gradient tuning (tuning.tune) against CMA-ES and random search, at equal numbers of rollouts.

The problem is ``netpbc paper``'s closing run: the paper's Section 5 network under Prop. 1
(artificial springs), tuning ``Pi, K, K_zeta`` from the paper's gains, either one scalar each
(3 parameters) or one per agent / per edge (18 parameters); cost = normalised storage
decay + 1e-3 x normalised torque effort over a training batch of seeded initial conditions;
every method is scored on the cost of its incumbent (best training point so far) on a held-out
batch drawn with another seed.

Budgets are counted in forward rollouts of the training batch. CMA-ES (``cmaes``) and random
search spend one rollout per evaluated point. One step of the gradient tuner is a
``value_and_grad`` rollout, whose cost is measured here (wall time of value_and_grad / wall
time of a forward rollout, same batch, same compiled functions, median of repeats) and charged
in rollout-equivalents; both counts are reported. All three search the same box: log-gains
within ``[g0/20, min(20 g0, default upper bound)]`` (the tuner's default bounds rule).

Writes the Markdown table between ``<!-- tuning:start -->`` and ``<!-- tuning:end -->`` of
``benchmarks/RESULTS.md`` (other sections are left alone) and ``benchmarks/tuning_vs_cmaes.png``.

    python benchmarks/tuning_vs_cmaes.py                 # default sizes, ~4 min on 2 cores
    python benchmarks/tuning_vs_cmaes.py --budget 200 --batch 32 --heldout 32 --problems shared   # quicker
"""

from __future__ import annotations

import argparse
import re
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))  # run from a source checkout without installing

import numpy as np  # noqa: E402

RESULTS = HERE / "RESULTS.md"
FIGURE = HERE / "tuning_vs_cmaes.png"
START, END = "<!-- tuning:start -->", "<!-- tuning:end -->"


def machine() -> str:
    import _bench

    return f"{_bench.cores()} cores ({_bench.cpu_model()}), load average {_bench.load()}, {time.strftime('%Y-%m-%d %H:%M')}"


def write_section(markdown: str, path: Path = RESULTS) -> None:
    """Replace (or append) the tuning section of RESULTS.md, leaving every other section alone."""
    text = path.read_text() if path.exists() else "# Benchmark results\n"
    block = f"{START}\n{markdown.strip()}\n{END}"
    if START in text and END in text:
        text = re.sub(re.escape(START) + r".*?" + re.escape(END), lambda _: block, text, flags=re.S)
    else:
        text = text.rstrip("\n") + "\n\n" + block + "\n"
    path.write_text(text)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--law", default="artificial_spring")
    ap.add_argument("--problems", default="shared,per-agent",
                    help="comma list: 'shared' (one scalar per gain) and/or 'per-agent' (a gain per agent / per edge)")
    ap.add_argument("--budget", type=int, default=400, help="rollouts per method and problem (default 400)")
    ap.add_argument("--batch", type=int, default=64, help="training initial conditions (default 64)")
    ap.add_argument("--heldout", type=int, default=64, help="held-out initial conditions (default 64)")
    ap.add_argument("--t-final", type=float, default=1.5)
    ap.add_argument("--dt", type=float, default=2.5e-3)
    ap.add_argument("--lr", type=float, default=0.2, help="initial step of the tuner's default optimiser (default 0.2)")
    ap.add_argument("--popsize", type=int, default=None, help="CMA-ES population (default 4 + 3 ln d)")
    ap.add_argument("--sigma", type=float, default=0.5, help="CMA-ES initial step in log-gain (default 0.5)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--no-write", action="store_true", help="print the table only")
    args = ap.parse_args(argv)

    import jax

    jax.config.update("jax_enable_x64", True)
    from netpbc.paper import default_scenario
    from netpbc.scenario import load

    t_start = time.time()
    sc = load(default_scenario())
    base = sc.network(args.law)
    N, E = base.num_agents, base.num_edges
    problems = {}
    for name in [p.strip() for p in args.problems.split(",") if p.strip()]:
        if name == "shared":
            problems[name] = base
        elif name == "per-agent":
            c = base.controller
            per = {k: np.full((N if k in c.node_gains else E,), float(v)) for k, v in c.gains.items()}
            problems[name] = base.replace(**per)
        else:
            raise SystemExit(f"--problems: unknown problem {name!r}; use 'shared' and/or 'per-agent'")
    sections, figs = [], []
    for name, net in problems.items():
        md, curves, target, h_init, ratio = run_problem(name, net, sc, args)
        sections.append(md)
        figs.append((name, curves, target, h_init, ratio))
    head = [
        "## Gain tuning: gradient (`tuning.tune`) vs CMA-ES vs random search",
        "",
        f"`python benchmarks/tuning_vs_cmaes.py --budget {args.budget} --batch {args.batch} --heldout {args.heldout}` "
        f"on {machine()}; float64; the whole script took {time.time() - t_start:.0f} s.",
        "",
        f"Problem: `netpbc paper`'s closing run ({args.law} on the paper's 6-agent ring, from the paper's gains; "
        f"{args.batch} training / {args.heldout} held-out seeded initial conditions, T = {args.t_final:g} s, "
        f"dt = {args.dt:g} s; storage objective + 1e-3 effort), with one scalar per gain (*shared*, 3 parameters) "
        f"or one gain per agent / per edge (*per-agent*, {2 * N + E} parameters). Every method searches log-gains "
        "in [g0/20, min(20 g0, default upper bound)] and is scored on its incumbent's (best training point so "
        "far) cost on the held-out batch, evaluated at every change of incumbent. Budgets are forward rollouts of the training batch; a tuner step "
        "(`value_and_grad`) is charged its measured cost in rollouts. Wall times exclude compilation (every "
        "rollout was compiled before the clock starts). The tuner is `tuning.tune` with its defaults "
        f"(Rprop on the unconstrained log-gains, initial step {args.lr:g}; step halved on non-finite costs); "
        "CMA-ES is `cmaes.CMA` (default population, sigma "
        f"{args.sigma:g} in log-gain); random search samples the box uniformly in log-gain.",
        "",
    ]
    md = "\n".join(head) + "\n" + "\n\n".join(sections) + "\n\n![held-out cost vs rollouts](tuning_vs_cmaes.png)"
    print(md)
    _figure(figs)
    if not args.no_write:
        write_section(md)
        print(f"wrote {RESULTS} and {FIGURE}")
    return 0


def run_problem(name, net, sc, args):
    import jax
    import jax.numpy as jnp
    import _bench as bench

    import tuning
    from tuning.objectives import _forward, flatten_batch, horizon_steps
    from tuning.compiled import _value_and_grad

    c = net.controller
    params = tuple(c.gains)
    shapes = {k: np.shape(c.gains[k]) for k in params}
    sizes = [int(np.prod(shapes[k])) for k in params]
    q0, v0 = sc.initial_state(num=args.batch, seed=args.seed)
    qh, vh = sc.initial_state(num=args.heldout, seed=args.seed + 1000)
    q0, v0, _ = flatten_batch(net, q0, v0)
    qh, vh, _ = flatten_batch(net, qh, vh)
    steps = horizon_steps(args.t_final, args.dt)
    tau0 = float(tuning.effort_scale(net, q0, v0, args.t_final, args.dt))
    f64 = jnp.float64
    dt_a, tau_a, w_a = jnp.asarray(args.dt, f64), jnp.asarray(tau0, f64), jnp.asarray(1e-3, f64)
    upper = tuning.default_upper(net, args.dt, np.asarray(q0))
    g0 = np.concatenate([np.ravel(np.asarray(c.gains[k], dtype=float)) for k in params])
    up = np.concatenate([np.full(sizes[i], 0.999 * upper[k]) for i, k in enumerate(params)])
    lo, hi = np.log(g0 / 20), np.log(np.minimum(20 * g0, up))

    def unflat(x):
        out, i = {}, 0
        for k, n in zip(params, sizes):
            out[k] = np.exp(x[i:i + n]).reshape(shapes[k])
            i += n
        return out

    def forward(logg, qa=q0, va=v0):
        nw = net.replace(**unflat(np.asarray(logg, dtype=float)))
        return float(_forward(nw, qa, va, None, dt_a, tau_a, w_a, num_steps=steps, save_every=1, objective="storage").cost)

    def heldout(logg):
        return forward(logg, qh, vh)

    gains0 = {k: jnp.asarray(c.gains[k], f64) for k in params}

    def vg_once():
        jax.block_until_ready(_value_and_grad(gains0, net, q0, v0, None, dt_a, tau_a, w_a, num_steps=steps,
                                              save_every=1, objective="storage"))

    forward(np.log(g0))
    vg_once()
    tf, tg, cf, cg = [], [], [], []
    for _ in range(12):  # interleaved; the minimum is the least disturbed by other processes
        for fn, wall, cpu in ((lambda: forward(np.log(g0)), tf, cf), (vg_once, tg, cg)):
            c0 = time.process_time()
            wall.append(_timed(fn))
            cpu.append(time.process_time() - c0)
    t_fwd, t_vg = min(tf), min(tg)
    # charge the larger of the wall-time and the CPU-time ratios (CPU time is not disturbed by
    # other processes; wall time sees the parallelism XLA gets): the honest, conservative cost
    ratio = max(t_vg / t_fwd, min(cg) / min(cf))
    print(f"[{name}] forward {t_fwd * 1e3:.1f} ms, value_and_grad {t_vg * 1e3:.1f} ms (wall ratio {t_vg / t_fwd:.2f}, "
          f"CPU ratio {min(cg) / min(cf):.2f}): a gradient step = {ratio:.2f} rollouts")
    budget = args.budget
    curves, walls, finals = {}, {}, {}

    # gradient tuner: its default bounds (upper rule) capped at the same box's upper edge
    n_steps = max(1, int(budget // ratio) - 1)  # + the initial evaluation
    bounds = {k: (None, unflat(hi)[k]) for k in params}
    t0 = time.time()
    res = tuning.tune(net, q0, v0, params=params, t_final=args.t_final, dt=args.dt, steps=n_steps,
                      optimizer=tuning.Optimizer(learning_rate=args.lr), bounds=bounds, progress=False,
                      rollout=tuning.Rollout(tau0=tau0, refine=False))
    walls["gradient (tune)"] = time.time() - t0
    h = res.history
    hx = np.stack([np.concatenate([np.log(np.ravel(h.gains[k][i])) for k in params]) for i in range(len(h))])
    curves["gradient (tune)"] = _curve(hx, np.where(h.accepted, h.cost, np.inf), ratio, len(h) * ratio, heldout)
    inc = _incumbents(np.where(h.accepted, h.cost, np.inf))
    finals["gradient (tune)"] = (np.exp(hx[inc[-1]]), len(h), len(h) * ratio)

    # CMA-ES
    t0 = time.time()
    xs, fs = bench.cmaes_search(forward, np.log(g0), lo, hi, budget, sigma=args.sigma, seed=args.seed,
                                population_size=args.popsize)
    walls["CMA-ES"] = time.time() - t0
    curves["CMA-ES"] = _curve(xs, fs, 1.0, budget, heldout)
    finals["CMA-ES"] = (np.exp(xs[np.nanargmin(fs)]), budget, budget)

    # random search
    rng = np.random.default_rng(args.seed)
    t0 = time.time()
    xs = rng.uniform(lo, hi, (budget, len(lo)))
    fs = np.array([forward(x) for x in xs])
    walls["random search"] = time.time() - t0
    curves["random search"] = _curve(xs, fs, 1.0, budget, heldout)
    finals["random search"] = (np.exp(xs[np.nanargmin(fs)]), budget, budget)

    h_init = heldout(np.log(g0))
    target = float(curves["CMA-ES"][1][-1])
    rows = []
    for method, (x, y) in curves.items():
        hit = y <= target * (1 + 1e-12)
        reach = float(x[np.argmax(hit)]) if np.any(hit) else np.nan
        near = y <= target * 1.01
        reach1 = float(x[np.argmax(near)]) if np.any(near) else np.nan
        gains, evals, roll = finals[method]
        rows.append((method, evals, roll, float(y[-1]), float(y[-1]) / h_init, reach, reach1, walls[method], gains))
    grad_reach, cma_reach = rows[0][5], rows[1][5]
    grad1, cma1 = rows[0][6], rows[1][6]
    if np.isfinite(grad_reach):
        frac = grad_reach / cma_reach
        verdict = (f"the gradient tuner reaches CMA-ES's best held-out cost ({target:.6g}, reached by CMA-ES after "
                   f"{cma_reach:.0f} rollouts) after {grad_reach:.0f} rollout-equivalents "
                   f"({grad_reach / ratio:.0f} steps), {frac:.2f} of CMA-ES's: target <= 1/5 "
                   f"{'**met**' if frac <= 0.2 else '**missed**'}")
    else:
        verdict = (f"the gradient tuner does **not** reach CMA-ES's best held-out cost ({target:.6g}) within "
                   f"{budget} rollouts (best {rows[0][3]:.6g}, {rows[0][3] / target - 1:+.2%}): target **missed**")
    lines = [
        f"### {name}: {len(g0)} parameters",
        "",
        f"Forward rollout {t_fwd * 1e3:.1f} ms, `value_and_grad` {t_vg * 1e3:.1f} ms (best of 12, wall ratio "
        f"{t_vg / t_fwd:.2f}; CPU-time ratio {min(cg) / min(cf):.2f}): one tuner step is charged "
        f"**{ratio:.2f} rollouts** (the larger). Held-out cost at the paper's gains: {h_init:.6g}.",
        "",
        "| method | evaluations | rollout-equivalents | best held-out cost | ratio to paper's gains | "
        "rollouts to reach CMA-ES's best | ... to within 1% of it | wall time (s) | gains (" + ", ".join(params) + ") |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    fmt = lambda r: "-" if not np.isfinite(r) else f"{r:.0f}"  # noqa: E731
    for method, evals, roll, best, rel, reach, reach1, wall, gains in rows:
        gtxt = ", ".join(f"{x:.4g}" for x in gains) if len(gains) <= 4 else \
            "; ".join(f"{k} {np.min(v):.3g}..{np.max(v):.3g}" for k, v in unflat(np.log(gains)).items())
        lines.append(f"| {method} | {evals} | {roll:.0f} | {best:.6g} | {rel:.4f} | {fmt(reach)} | {fmt(reach1)} | "
                     f"{wall:.1f} | {gtxt} |")
    near_txt = (f"Within 1% of that cost: the tuner after {grad1:.0f} rollout-equivalents, CMA-ES after {cma1:.0f} "
                f"({grad1 / cma1:.2f})" if np.isfinite(grad1) and np.isfinite(cma1) else "")
    lines += ["", f"Result ({name}): {verdict}. {near_txt}."]
    return "\n".join(lines), curves, target, h_init, ratio


def _timed(fn) -> float:
    t = time.perf_counter()
    fn()
    return time.perf_counter() - t


def _incumbents(costs: np.ndarray) -> np.ndarray:
    """Index of the best-so-far point at every position."""
    best, out, cur = np.inf, [], 0
    for i, c in enumerate(costs):
        if c < best:
            best, cur = c, i
        out.append(cur)
    return np.array(out)


def _curve(xs, fs, cost_per_eval, budget, heldout):
    """Held-out cost of the incumbent at every change of incumbent (exact 'rollouts to reach')."""
    inc = _incumbents(np.where(np.isfinite(fs), fs, np.inf))
    x, y = [], []
    for i, j in enumerate(inc):
        if i == 0 or j != inc[i - 1]:
            x.append((i + 1) * cost_per_eval)
            y.append(heldout(xs[j]))
    x.append(budget)
    y.append(y[-1])
    return np.array(x, dtype=float), np.array(y)


def _figure(figs):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(figs), figsize=(5.6 * len(figs), 4.0), squeeze=False, constrained_layout=True)
    styles = {"gradient (tune)": "C0o-", "CMA-ES": "C3s-", "random search": "C7^-"}
    for ax, (name, curves, target, h_init, ratio) in zip(axes[0], figs):
        for method, (x, y) in curves.items():
            ax.semilogy(x, y, styles.get(method, "-"), ms=2.5, lw=1.3, label=method, drawstyle="steps-post")
        ax.axhline(target, color="C3", ls=":", lw=1, label="CMA-ES's best held-out cost")
        ax.axhline(h_init, color="k", ls="--", lw=0.8, label="paper's gains")
        ax.set_xlabel(f"rollouts of the training batch (a gradient step = {ratio:.2f})")
        ax.set_ylabel("held-out cost of the incumbent")
        ax.set_title(f"{name} gains")
        ax.grid(alpha=0.3, which="both")
        lo = min(float(np.nanmin(y)) for _, y in curves.values())
        ax.set_ylim(lo * 0.97, h_init * 1.15)
        ax.legend(fontsize=8)
    fig.suptitle("Tuning Prop. 1's gains on the paper's example: held-out cost vs rollouts")
    fig.savefig(FIGURE, dpi=150)
    plt.close(fig)


if __name__ == "__main__":
    sys.exit(main())
