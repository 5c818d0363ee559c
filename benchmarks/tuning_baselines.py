"""Gradient tuning (``tuning.tune``) against black-box tuners, per law and on a ring of arms.

Baselines, each given the same budget of forward rollouts of the training batch and the same box
(log-gains in ``[g0/20, min(20 g0, 0.999 x default upper bound)]``):

* ``cmaes.CMA`` (one rollout per point, the host loop of ``benchmarks/tuning_vs_cmaes.py``);
* evosax's ``CMA_ES`` with its fitness **in the same vmapped JAX program**: one jitted call per
  generation asks, evaluates the whole population (``jax.vmap`` of the cost over the candidates;
  each candidate clipped into the box) and tells;
* Optuna's ``TPESampler`` and ``CmaEsSampler`` (one trial per rollout, ``suggest_float(log=True)``).

The gradient tuner is ``tuning.tune`` with its defaults; a step (one ``value_and_grad``
rollout) is charged its measured cost in forward rollouts (the larger of the wall and CPU
ratios). Every method is scored on its incumbent's (best training point so far) cost on a
held-out batch. For each baseline ``b`` the table gives its best held-out cost, the rollouts it
needed to reach it, the rollouts the gradient tuner needed to reach it, and their ratio (the
issue's target: at most 1/5). Then the norm of the cost's gradient (w.r.t. the log-gains, at the
file's gains) against the horizon, which stays bounded for the normalised cost.

Problems: the paper's ring of six point masses under the four laws, and the ring of six
two-link arms of ``examples/arms_ring.toml`` under Cor. 1.

    python benchmarks/tuning_baselines.py                    # ~15 min on 2 quiet cores
    python benchmarks/tuning_baselines.py --quick --no-write # smoke run
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(HERE.parent))

import numpy as np  # noqa: E402

import _bench as bench  # noqa: E402

NAME = "tuning_baselines"
LAWS = ("arcak", "artificial_spring", "slotine_li_sync", "backstepping_sync")


def problem(name: str, quick: bool):
    from netpbc.scenario import load

    root = HERE.parent / "examples"
    if name == "arm_ring":
        sc = load(root / "arms_ring.toml")
        net = sc.network("slotine_li_sync")
        shape = dict(t_final=0.3, dt=1e-3)
        batch = 4
    else:
        sc = load(root / "paper_section5.toml")
        net = sc.network(name)
        shape = dict(t_final=1.0, dt=5e-3)
        batch = 8 if quick else 16
    q0, v0 = sc.initial_state(num=batch, seed=0)
    qh, vh = sc.initial_state(num=batch, seed=1000)
    return net, shape, (q0, v0), (qh, vh)


def run_problem(name: str, budget: int, quick: bool, seed: int = 0) -> dict:
    import jax
    import jax.numpy as jnp
    import optuna
    from cmaes import CMA
    from evosax.algorithms import CMA_ES

    import tuning
    from tuning.objectives import _forward, flatten_batch, horizon_steps
    from tuning.tuner import _value_and_grad

    net, shape, (q0, v0), (qh, vh) = problem(name, quick)
    c = net.controller
    params = tuple(c.tunable_gains)
    q0, v0, _ = flatten_batch(net, q0, v0)
    qh, vh, _ = flatten_batch(net, qh, vh)
    steps = horizon_steps(shape["t_final"], shape["dt"])
    tau0 = float(tuning.effort_scale(net, q0, v0, **shape))
    f64 = jnp.float64
    dt_a, tau_a, w_a = jnp.asarray(shape["dt"], f64), jnp.asarray(tau0, f64), jnp.asarray(1e-3, f64)
    upper = tuning.default_upper(net, shape["dt"], np.asarray(q0))
    g0 = np.array([float(c.gains[k]) for k in params])
    lo = np.log(g0 / 20)
    hi = np.log(np.minimum(20 * g0, [0.999 * float(np.min(upper[k])) for k in params]))
    d = len(params)

    def net_of(x):
        return net.replace(**{k: jnp.exp(x[i]) for i, k in enumerate(params)})

    @jax.jit
    def fwd(x, qa, va):
        return _forward(net_of(x), qa, va, None, dt_a, tau_a, w_a, num_steps=steps, save_every=1, objective="storage").cost

    def forward(x, qa=q0, va=v0):
        f = float(fwd(jnp.asarray(x, f64), qa, va))
        return f if math.isfinite(f) else 1e30

    def heldout(x):
        return forward(x, qh, vh)

    gains0 = {k: jnp.asarray(c.gains[k], f64) for k in params}

    def vg_once():
        bench.block(_value_and_grad(gains0, net, q0, v0, None, dt_a, tau_a, w_a, num_steps=steps, save_every=1,
                                    objective="storage"))

    x0 = np.log(g0)
    forward(x0)
    vg_once()
    tf, tg, cf, cg = [], [], [], []
    for _ in range(5 if quick else 10):
        for fn, wall, cpu in ((lambda: forward(x0), tf, cf), (vg_once, tg, cg)):
            _, w, cp = bench.timed(fn)
            wall.append(w)
            cpu.append(cp)
    ratio = max(min(tg) / min(tf), min(cg) / min(cf))
    print(f"[{name}] forward {min(tf) * 1e3:.1f} ms, value_and_grad {min(tg) * 1e3:.1f} ms: a step = {ratio:.2f} rollouts",
          flush=True)
    runs = {}

    # ---- gradient tuner
    n_steps = max(1, int(budget // ratio) - 1)
    t0 = time.time()
    res = tuning.tune(net, q0, v0, params=params, **shape, steps=n_steps, progress=False, refine=False, tau0=tau0,
                      bounds={k: (None, float(np.exp(hi[i]))) for i, k in enumerate(params)})
    h = res.history
    xs = np.log(np.stack([np.array([float(h.gains[k][i]) for k in params]) for i in range(len(h))]))
    runs["gradient (tune)"] = (xs, np.where(h.accepted, h.cost, np.inf), ratio, time.time() - t0)

    # ---- cmaes.CMA
    t0 = time.time()
    opt = CMA(mean=x0.copy(), sigma=0.5, bounds=np.stack([lo, hi], 1), seed=seed)
    xs, fs = [], []
    while len(fs) < budget:
        sols = []
        for _ in range(opt.population_size):
            x = opt.ask()
            f = forward(x)
            sols.append((x, f))
            xs.append(x)
            fs.append(f)
        opt.tell(sols)
    runs["cmaes CMA-ES"] = (np.array(xs[:budget]), np.array(fs[:budget]), 1.0, time.time() - t0)

    # ---- evosax CMA-ES: ask, the vmapped fitness and tell in one jitted program per generation
    pop = 4 + int(3 * math.log(d))
    strategy = CMA_ES(population_size=pop, solution=jnp.zeros(d))
    es_params = strategy.default_params.replace(std_init=0.5)
    lo_j, hi_j = jnp.asarray(lo), jnp.asarray(hi)

    @jax.jit
    def generation(key, state):
        k1, k2 = jax.random.split(key)
        cand, state = strategy.ask(k1, state, es_params)
        xcl = jnp.clip(cand, lo_j, hi_j)
        fit = jax.vmap(lambda x: _forward(net_of(x), q0, v0, None, dt_a, tau_a, w_a, num_steps=steps, save_every=1,
                                          objective="storage").cost)(xcl)
        fit = jnp.where(jnp.isfinite(fit), fit, 1e30)
        state, _ = strategy.tell(k2, cand, fit, state, es_params)
        return state, xcl, fit

    key = jax.random.PRNGKey(seed)
    state = strategy.init(key, jnp.asarray(x0), es_params)
    for _ in range(2):  # compile for the initial state and for a told state (dtypes differ), then restart
        state, _, _ = generation(key, state)
    state = strategy.init(key, jnp.asarray(x0), es_params)
    t0 = time.time()
    xs, fs = [], []
    while len(fs) < budget:
        key, sub = jax.random.split(key)
        state, xcl, fit = generation(sub, state)
        xs.extend(np.asarray(xcl))
        fs.extend(np.asarray(fit))
    runs["evosax CMA-ES (vmapped)"] = (np.array(xs[:budget]), np.array(fs[:budget]), 1.0, time.time() - t0)

    # ---- Optuna TPE and CMA-ES
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    for label, sampler in (("Optuna TPE", optuna.samplers.TPESampler(seed=seed)),
                           ("Optuna CMA-ES", optuna.samplers.CmaEsSampler(x0={k: float(x0[i]) for i, k in enumerate(params)},
                                                                          sigma0=0.5, seed=seed))):
        xs = []

        def objective(trial):
            x = np.array([trial.suggest_float(k, float(lo[i]), float(hi[i])) for i, k in enumerate(params)])
            xs.append(x)
            return forward(x)

        study = optuna.create_study(sampler=sampler)
        study.enqueue_trial({k: float(x0[i]) for i, k in enumerate(params)})  # start at the file's gains, as the others
        t0 = time.time()
        study.optimize(objective, n_trials=budget)
        fs = np.array([t.value for t in study.trials])
        runs[label] = (np.array(xs), fs, 1.0, time.time() - t0)

    curves = {m: _curve(xs, fs, cost, heldout) for m, (xs, fs, cost, _) in runs.items()}
    h_init = heldout(x0)
    gx, gy = curves["gradient (tune)"]
    rows = []
    for m, (x, y) in curves.items():
        best = float(y[-1])
        own = float(x[np.argmax(y <= best * (1 + 1e-12))])
        hit = gy <= best * (1 + 1e-12)
        grad_reach = float(gx[np.argmax(hit)]) if np.any(hit) else float("nan")
        rows.append({"method": m, "best_heldout": best, "ratio_to_file_gains": best / h_init, "rollouts_to_best": own,
                     "gradient_rollouts_to_it": grad_reach, "fraction": grad_reach / own if own > 0 else float("nan"),
                     "wall_s": runs[m][3]})
    return {"problem": name, "params": list(params), "ratio": ratio, "heldout_file_gains": h_init, "rows": rows,
            "budget": budget, "shape": shape, "batch": int(q0.shape[0])}


def _curve(xs, fs, cost_per_eval, heldout):
    """Held-out cost of the incumbent at every change of incumbent: ``(rollouts, cost)``."""
    best, x, y = np.inf, [], []
    for i, f in enumerate(np.asarray(fs, dtype=float)):
        if np.isfinite(f) and f < best:
            best = f
            x.append((i + 1) * cost_per_eval)
            y.append(heldout(xs[i]))
    return np.array(x), np.array(y)


def summary(results) -> str:
    """The verdict on the issue's target (fraction <= 1/5 against every baseline, every problem)."""
    fr = [(r["problem"], row["method"], row["fraction"]) for r in results for row in r["rows"][1:]]
    met = [f for f in fr if np.isfinite(f[2]) and f[2] <= 0.2]
    never = [f for f in fr if not np.isfinite(f[2])]
    finite = [f[2] for f in fr if np.isfinite(f[2])]
    rng = f"{min(finite):.2f} to {max(finite):.2f}" if finite else "-"
    return (f"**Verdict: target (<= 1/5 of each baseline's rollouts) met in {len(met)} of {len(fr)} (problem, "
            f"baseline) pairs** ({', '.join(f'{p} / {m}' for p, m, _ in met) or 'none'}); fractions {rng}; "
            f"{len(never)} baseline bests the tuner never reached within the budget "
            f"({', '.join(f'{p} / {m}' for p, m, _ in never) or 'none'}). With 2 to 3 parameters the black-box "
            "tuners are efficient, and most bests agree to 3 or 4 digits (the column 'x file's gains'), so "
            "'reaching' a baseline's best is decided by the last 0.1%; the exact gradient pays where the parameters are many (benchmarks/tuning_vs_cmaes.py, per-agent gains).")


def _n(x) -> str:
    return "-" if not np.isfinite(x) else f"{x:.0f}"


def gradient_vs_horizon(name: str, horizons) -> list[dict]:
    import tuning

    net, shape, (q0, v0), _ = problem(name, True)
    out = []
    for T in horizons:
        J, g = tuning.cost_and_grad(net, q0, v0, t_final=T, dt=shape["dt"])
        out.append({"T": T, "J": J, "grad_norm": float(np.sqrt(sum(float(np.sum(v**2)) for v in g.values())))})
        print(f"[{name}] T = {T:g} s: J = {J:.4g}, |grad| = {out[-1]['grad_norm']:.3g}", flush=True)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--budget", type=int, default=200, help="rollouts per method and problem (default 200)")
    ap.add_argument("--problems", default=",".join(LAWS + ("arm_ring",)))
    bench.add_output_args(ap, "smoke run: budget 40, batch 8, two problems")
    args = ap.parse_args(argv)
    bench.enable_x64()
    quick = args.quick
    budget = 40 if quick else args.budget
    names = [p for p in args.problems.split(",") if p]
    if quick:
        names = names[:1] + ["arm_ring"]
    t_start = time.time()
    results = [run_problem(n, budget, quick) for n in names]
    horizons = {n: gradient_vs_horizon(n, (0.5, 1.0, 2.0, 4.0) if n != "arm_ring" else (0.1, 0.3, 1.0))
                for n in (["artificial_spring", "arm_ring"] if not quick else ["arm_ring"])}
    lines = ["## Gain tuning: gradient vs evosax, Optuna and cmaes (issue 14)", "",
             f"`python benchmarks/tuning_baselines.py --budget {budget}` on {bench.machine()}; the script took "
             f"{time.time() - t_start:.0f} s. Cost: the storage objective + 1e-3 effort; box: log-gains in "
             "[g0/20, min(20 g0, default upper bound)]; every method starts at the file's gains and is scored on its "
             "incumbent's held-out cost. A tuner step is charged its measured cost in forward rollouts. "
             "*fraction* = the gradient tuner's rollouts to reach the baseline's best held-out cost / the "
             "baseline's own rollouts to reach it (target <= 0.2; '-': the tuner never reached it).", ""]
    for r in results:
        lines += [f"### {r['problem']} ({', '.join(r['params'])}; batch {r['batch']}, T = {r['shape']['t_final']} s, "
                  f"dt = {r['shape']['dt']} s; a step = {r['ratio']:.2f} rollouts; held-out cost at the file's gains "
                  f"{r['heldout_file_gains']:.5g})", "",
                  "| method | best held-out cost | x file's gains | its rollouts to it | gradient's rollouts to it | fraction | wall (s) |",
                  "|---|---|---|---|---|---|---|"]
        for row in r["rows"]:
            frac = row["fraction"]
            lines.append(f"| {row['method']} | {row['best_heldout']:.6g} | {row['ratio_to_file_gains']:.4f} | "
                         f"{row['rollouts_to_best']:.0f} | {_n(row['gradient_rollouts_to_it'])} | "
                         f"{'-' if not np.isfinite(frac) else f'{frac:.2f}'} | {row['wall_s']:.1f} |")
        lines.append("")
    lines += [summary(results), ""]
    lines += ["### Gradient norm against the horizon", "",
              "| problem | T (s) | cost J | norm of dJ/dlog g |", "|---|---|---|---|"]
    for n, hs in horizons.items():
        for e in hs:
            lines.append(f"| {n} | {e['T']:g} | {e['J']:.5g} | {e['grad_norm']:.4g} |")
    md = "\n".join(lines)
    print(md)
    if not args.no_write:
        bench.write_section(NAME, md)
        bench.save_json(NAME, {"results": results, "horizons": horizons, "machine": bench.machine_dict()})
        print(f"wrote {bench.RESULTS}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
