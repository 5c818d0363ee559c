"""Gradient tuning (``tuning.tune``) against black-box tuners, per law and on a ring of arms.

Baselines, each given the same budget of forward rollouts of the training batch and the same box
(log-gains in ``[g0/20, min(20 g0, 0.999 x default upper bound)]``):

* ``cmaes.CMA`` (one rollout per point, the host loop of ``benchmarks/tuning_vs_cmaes.py``);
* evosax's ``CMA_ES`` with its fitness **in the same vmapped JAX program**: one jitted call per
  generation asks, evaluates the whole population (``jax.vmap`` of the cost over the candidates;
  each candidate clipped into the box) and tells;
* Optuna's ``TPESampler`` and ``CmaEsSampler`` (one trial per rollout, ``suggest_float(log=True)``).

The gradient tuner is ``tuning.tune`` three times: with its default optimiser (iRprop-), with
``optimizer="lbfgs"``, and with ``optimizer="lbfgs"`` after a warm-up (``Warmup(steps=20)`` on
``Warmup(horizon=...)`` = a quarter of the horizon's steps, ``--warmup``: the horizon continuation, one setting
for every problem), all from the file's gains, upper bounds as above and no lower bound (the
parametrisation keeps gains positive). A step (one ``value_and_grad`` rollout) is charged its
measured cost in forward rollouts (the larger of the wall and CPU ratios), a warm-up step its own
(``value_and_grad`` on the short horizon against the full forward rollout, timed interleaved);
during the warm-up no incumbent exists on the full horizon (its costs are on the short one), so
the curve starts at the main run's row 0, after every warm-up step was charged. Every method is
scored on its incumbent's (best training point so far) cost on a held-out batch. For each
baseline ``b`` the table gives its best held-out cost, the rollouts it needed to reach it, the
rollouts each gradient tuner needed to reach it, and their ratio (the issue's target: at most
1/5, strict: "reach" means <=, no tolerance); the verdict also says it against each baseline's
rollouts spent (its budget), since the strict reading is hardest against a baseline that stalls
early. Then the norm of the cost's gradient (w.r.t. the
log-gains, at the file's gains) against the horizon, which stays bounded for the normalised cost.

Problems, in two sections:

* per-agent gains (the main one): every gain one entry per agent / per edge (18 parameters;
  Arcak 12) on heterogeneous agents: six point masses of unequal mass (``UNEQUAL_MASSES``) on the
  paper's ring under the four laws, and the six unequal two-link arms of
  ``examples/arms_ring.toml`` under Cor. 1 (``--batch`` = 64 training and 64 held-out initial
  conditions, ``netpbc tune``'s default; with 16 the incumbents of every method overfit);
* shared scalar gains (2-3 parameters): the paper's unit point masses (``--batch``) and the arm
  ring (4 initial conditions), with an extra, looser column (reach = within 0.1%) said as such.

    python benchmarks/tuning_baselines.py                    # about 8 min on 2 cores
    python benchmarks/tuning_baselines.py --draw 1 --sections per-agent  # a fresh instance, its own block
    python benchmarks/tuning_baselines.py --quick            # smoke run (writes nothing without --write)
    python benchmarks/tuning_baselines.py --sections per-agent --reuse-baselines --warmup 8,12
        # another warm-up setting scored against the stored baselines of draw 0 (prints only)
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
WARMUP = (4, 20, 0)  # tune(warmup=Warmup(horizon, steps, batch)): (1/4 of the horizon, 20 steps, 0: the whole batch), one setting for every problem
GRADIENT = {"gradient (tune, iRprop-)": {}, "gradient (tune, L-BFGS)": {"optimizer": "lbfgs"},
            "gradient (tune, L-BFGS, warm-up)": {"optimizer": "lbfgs", "warmup_steps": WARMUP[1]}}  # label -> tune(...)
TOL = 1e-3  # the shared-gain tables' extra column only: "reached" = within 0.1% of the baseline's best
LAWS = ("arcak", "artificial_spring", "slotine_li_sync", "backstepping_sync")


UNEQUAL_MASSES = (0.5, 0.8, 1.0, 1.3, 1.7, 2.2)  # kg, the per-agent point-mass problems (heterogeneous agents)


BATCH = 64  # training (and held-out) initial conditions: netpbc tune's default [tuning].batch


def problem(name: str, quick: bool, per_agent: bool = False, draw: int = 0, batch: int = BATCH):
    """``(net, shape, (q0, v0), (qh, vh))``. ``per_agent``: every gain one entry per agent / per edge
    (``(N,)`` or ``(E,)``, all starting at the file's value; :func:`run_problem` caps a start at 0.9 of
    its step-size bound where a draw's lighter arms bring that below it) and, for point masses,
    unequal masses.
    ``draw > 0``: a fresh instance (a check that a setting chosen on draw 0 is not fitted to it):
    masses drawn uniformly in [0.5, 2.2] kg (point masses) or each arm's masses and inertias scaled
    by a factor in [0.7, 1.4] (the arm ring), and other training and held-out initial states."""
    import jax.numpy as jnp

    from netpbc.models import PointMass
    from netpbc.scenario import load

    root = HERE.parent / "examples"
    if name == "arm_ring":
        sc = load(root / "arms_ring.toml")
        net = sc.network("slotine_li_sync")
        shape = dict(t_final=0.3, dt=1e-3)
        batch = 4 if quick or not per_agent else batch  # 18 parameters overfit 4 samples (held-out 2x training)
    else:
        sc = load(root / "paper_section5.toml")
        net = sc.network(name)
        shape = dict(t_final=1.0, dt=5e-3)
        batch = 8 if quick else batch
        if per_agent:
            masses = UNEQUAL_MASSES if not draw else np.random.default_rng(draw).uniform(0.5, 2.2, 6)
            net = net.replace(model=PointMass(mass=jnp.asarray(masses), dim=1))
    if draw and name == "arm_ring":
        import equinox as eqx

        m, keys = net.model, ("m1", "m2", "I1", "I2")
        f = jnp.asarray(np.random.default_rng(draw).uniform(0.7, 1.4, net.graph.num_agents))
        scaled = eqx.tree_at(lambda mm: [getattr(mm, k) for k in keys], m, [jnp.asarray(getattr(m, k)) * f for k in keys])
        net = net.replace(model=scaled)
    if per_agent:
        c, N, E = net.controller, net.graph.num_agents, net.graph.num_edges
        net = net.replace(**{k: jnp.full((N if k in c.node_gains else E,), float(c.gains[k])) for k in c.tunable_gains})
    q0, v0 = sc.initial_state(num=batch, seed=100 * draw)
    qh, vh = sc.initial_state(num=batch, seed=1000 + 100 * draw)
    return net, shape, (q0, v0), (qh, vh)


def run_problem(name: str, budget: int, quick: bool, per_agent: bool = False, seed: int = 0, batch: int = BATCH,
                stored: dict | None = None) -> dict:
    """One problem: every method's run and the rows of its table. ``stored``: this problem's result
    from an earlier run of the same draw, batch and budget (``--reuse-baselines``): the baselines are
    not run again, their stored bests are what the gradient tuners must reach."""
    import jax
    import jax.numpy as jnp
    import optuna
    from evosax.algorithms import CMA_ES

    import tuning
    from tuning.objectives import _forward, flatten_batch, horizon_steps
    from tuning.compiled import _value_and_grad, use_forward

    net, shape, (q0, v0), (qh, vh) = problem(name, quick, per_agent, draw=seed, batch=batch)
    c = net.controller
    params = tuple(c.tunable_gains)
    shapes = {k: np.shape(c.gains[k]) for k in params}
    sizes = [int(np.prod(shapes[k], dtype=int)) for k in params]
    cuts = np.cumsum([0] + sizes)

    def flat(gains):  # {gain: array} -> (d,) in the order of params
        return np.concatenate([np.ravel(np.asarray(gains[k], dtype=float)) for k in params])
    q0, v0, _ = flatten_batch(net, q0, v0)
    qh, vh, _ = flatten_batch(net, qh, vh)
    steps = horizon_steps(shape["t_final"], shape["dt"])
    tau0 = float(tuning.effort_scale(net, q0, v0, **shape))
    f64 = jnp.float64
    dt_a, tau_a, w_a = jnp.asarray(shape["dt"], f64), jnp.asarray(tau0, f64), jnp.asarray(1e-3, f64)
    upper = tuning.default_upper(net, shape["dt"], np.asarray(q0))
    cap = np.concatenate([np.full(n, float(np.min(upper[k]))) for k, n in zip(params, sizes)])
    if np.any(flat(c.gains) >= 0.999 * cap):  # a draw whose step-size bound is below a file's gain (lighter
        g_in = np.minimum(flat(c.gains), 0.9 * cap)  # arms: a smaller K cap): every method starts at 0.9 of it
        net = net.replace(**{k: jnp.asarray(g_in[cuts[i]:cuts[i + 1]].reshape(shapes[k])) for i, k in enumerate(params)})
        c = net.controller
    g0 = flat(c.gains)
    lo = np.log(g0 / 20)
    hi = np.log(np.minimum(20 * g0, np.concatenate([np.full(n, 0.999 * float(np.min(upper[k]))) for k, n in zip(params, sizes)])))
    d = int(g0.size)

    def net_of(x):
        return net.replace(**{k: jnp.exp(x[cuts[i]:cuts[i + 1]]).reshape(shapes[k]) for i, k in enumerate(params)})

    @jax.jit
    def fwd(x, qa, va):
        return _forward(net_of(x), qa, va, None, dt_a, tau_a, w_a, num_steps=steps, save_every=1, objective="storage").cost

    def forward(x, qa=q0, va=v0):
        f = float(fwd(jnp.asarray(x, f64), qa, va))
        return f if math.isfinite(f) else 1e30

    def heldout(x):
        return forward(x, qh, vh)

    gains0 = {k: jnp.asarray(c.gains[k], f64) for k in params}

    warm_steps = steps // WARMUP[0]  # the warm-up horizon: 1/WARMUP[0] of the steps
    warm_T = round(warm_steps * shape["dt"], 12)

    wb = WARMUP[2] or int(q0.shape[0])  # the warm-up's batch (tune draws a subset of this size; any costs the same)

    def vg_once(n=steps, b=int(q0.shape[0])):
        bench.block(_value_and_grad(gains0, net, q0[:b], v0[:b], None, dt_a, tau_a, w_a, num_steps=n, save_every=1,
                                    objective="storage", forward=use_forward("auto", gains0)))  # what tune runs

    x0 = np.log(g0)
    forward(x0)
    vg_once()
    vg_once(warm_steps, wb)
    tf, tg, tw, cf, cg, cw = [], [], [], [], [], []
    for _ in range(5 if quick else 10):  # interleaved: forward, value_and_grad, value_and_grad on the warm-up horizon
        for fn, wall, cpu in ((lambda: forward(x0), tf, cf), (vg_once, tg, cg), (lambda: vg_once(warm_steps, wb), tw, cw)):
            _, w, cp = bench.timed(fn)
            wall.append(w)
            cpu.append(cp)
    ratio = max(min(tg) / min(tf), min(cg) / min(cf))
    ratio_w = max(min(tw) / min(tf), min(cw) / min(cf))
    print(f"[{name}] forward {min(tf) * 1e3:.1f} ms, value_and_grad {min(tg) * 1e3:.1f} ms: a step = {ratio:.2f} rollouts; "
          f"on {warm_T:g} s (warm-up) {min(tw) * 1e3:.1f} ms = {ratio_w:.2f} rollouts", flush=True)
    runs = {}

    # ---- gradient tuner: the default (iRprop-), L-BFGS with its backtracking line search, and L-BFGS after a
    # warm-up on 1/WARMUP[0] of the horizon (tune(warmup=Warmup(steps=WARMUP[1])): each warm-up step charged its own measured cost)
    def hist_xs(h):
        return np.log(np.stack([flat({k: h.gains[k][i] for k in params}) for i in range(len(h))]))

    for label, kw in GRADIENT.items():
        nw = kw.get("warmup_steps", 0)
        spent_w = (nw + 1) * ratio_w if nw else 0.0  # the warm-up's row 0 and its steps
        n_steps = max(1, int((budget - spent_w) // ratio) - 1)
        t0 = time.time()
        res = tuning.tune(net, q0, v0, params=params, **shape, steps=n_steps, progress=False,
                          rollout=tuning.Rollout(tau0=tau0, refine=False), optimizer=kw.get("optimizer"),
                          bounds={k: (None, np.exp(hi[cuts[i]:cuts[i + 1]]).reshape(shapes[k])) for i, k in enumerate(params)},
                          warmup=tuning.Warmup(warm_T, nw, batch=WARMUP[2] or None) if nw else None)
        h = res.history
        fs = np.where(h.accepted, h.cost, np.inf)
        if nw:  # the warm-up's costs are on another horizon: its rows are charged but hold no incumbent here
            runs[label] = ((hist_xs(res.warmup.history), hist_xs(h)), (np.full(len(res.warmup.history), np.inf), fs),
                           (ratio_w, ratio), time.time() - t0)
        else:
            runs[label] = (hist_xs(h), fs, ratio, time.time() - t0)

    if stored is not None:
        return _rows(name, per_agent, params, d, ratio, ratio_w, warm_T, heldout(x0), budget, shape, int(q0.shape[0]),
                     {m: _curve(xs, fs, cost, heldout) for m, (xs, fs, cost, _) in runs.items()}, runs,
                     [r for r in stored["rows"] if r["method"] not in GRADIENT])

    # ---- cmaes.CMA
    t0 = time.time()
    xs, fs = bench.cmaes_search(forward, x0, lo, hi, budget, sigma=0.5, seed=seed)
    runs["cmaes CMA-ES"] = (xs, fs, 1.0, time.time() - t0)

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
                           ("Optuna CMA-ES", optuna.samplers.CmaEsSampler(x0={f"x{i}": float(x0[i]) for i in range(d)},
                                                                          sigma0=0.5, seed=seed))):
        xs = []

        def objective(trial):
            x = np.array([trial.suggest_float(f"x{i}", float(lo[i]), float(hi[i])) for i in range(d)])
            xs.append(x)
            return forward(x)

        study = optuna.create_study(sampler=sampler)
        study.enqueue_trial({f"x{i}": float(x0[i]) for i in range(d)})  # start at the file's gains, as the others
        t0 = time.time()
        study.optimize(objective, n_trials=budget)
        fs = np.array([t.value for t in study.trials])
        runs[label] = (np.array(xs), fs, 1.0, time.time() - t0)

    curves = {m: _curve(xs, fs, cost, heldout) for m, (xs, fs, cost, _) in runs.items()}
    return _rows(name, per_agent, params, d, ratio, ratio_w, warm_T, heldout(x0), budget, shape, int(q0.shape[0]),
                 curves, runs)


def _rows(name, per_agent, params, d, ratio, ratio_w, warm_T, h_init, budget, shape, batch, curves, runs, reused=()):
    """The problem's result: a row per method (its best held-out cost, its rollouts to it, and each
    gradient tuner's rollouts to reach it); ``reused`` rows (stored baselines) keep their bests."""
    rows = []
    summaries = []
    for m, (x, y) in curves.items():
        best = float(y.min())  # the incumbent's held-out cost is not monotone: its best over the run
        summaries.append((m, best, float(x[np.argmax(y <= best)]), float(x[np.argmax(y <= best * (1 + TOL))]), runs[m][3]))
    for r in reused:
        summaries.append((r["method"], r["best_heldout"], r["rollouts_to_best"], r.get("rollouts_to_best_tol", float("nan")),
                          r["wall_s"]))
    for m, best, own, own_tol, wall in summaries:
        row = {"method": m, "best_heldout": best, "ratio_to_file_gains": best / h_init, "rollouts_to_best": own,
               "rollouts_to_best_tol": own_tol, "wall_s": wall, "reused": m not in curves}
        for g in GRADIENT:
            gx, gy = curves[g]

            def reach(rtol):
                hit = gy <= best * (1 + rtol)
                return float(gx[np.argmax(hit)]) if np.any(hit) else float("nan")

            row[g] = {"rollouts": reach(0.0), "fraction": reach(0.0) / own, "fraction_tol": reach(TOL) / own_tol,
                      "fraction_budget": reach(0.0) / budget}
        rows.append(row)
    return {"problem": name, "per_agent": per_agent, "params": list(params), "num_params": d, "ratio": ratio,
            "ratio_warmup": ratio_w, "warmup_T": warm_T, "warmup": list(WARMUP),
            "heldout_file_gains": h_init, "rows": rows, "budget": budget, "shape": shape, "batch": batch,
            "first_incumbent": {g: float(curves[g][0][0]) for g in GRADIENT}}


def _curve(xs, fs, cost_per_eval, heldout):
    """Held-out cost of the incumbent at every change of incumbent: ``(rollouts, cost)``. A tuple of
    phases (``xs``, ``fs``, ``cost_per_eval`` tuples: a start design, then the steps) is charged in turn."""
    if not isinstance(xs, tuple):
        xs, fs, cost_per_eval = (xs,), (fs,), (cost_per_eval,)
    best, spent, x, y = np.inf, 0.0, [], []
    for xs_p, fs_p, c in zip(xs, fs, cost_per_eval):
        for i, f in enumerate(np.asarray(fs_p, dtype=float)):
            if np.isfinite(f) and f < best:
                best = f
                x.append(spent + (i + 1) * c)
                y.append(heldout(xs_p[i]))
        spent += len(fs_p) * c
    return np.array(x), np.array(y)


WARM = "gradient (tune, L-BFGS, warm-up)"


def per_agent_note(results) -> str:
    """'The cost, and why the gradient tuners lead' for the per-agent section: a fixed text (from the runs of 2026-12-18) with
    this run's numbers filled in."""
    parts = ["The cost, and why the gradient tuners lead (a fixed text in the script, from the runs of 2026-12-18, with this run's numbers):"]
    best = []
    for r in results:
        g = min(row["best_heldout"] for row in r["rows"] if row["method"] in GRADIENT)
        b = min(row["best_heldout"] for row in r["rows"] if row["method"] not in GRADIENT)
        best.append(f"{r['problem']} {g / b:.3f}")
    parts.append(
        "the cost is well posed: `objective=\"storage\"` weighs the storage with the law's reference gains "
        "(docs/TUNING.md, \"Whose metric\"), so its per-agent optimum is interior or on the step-size bound of `K`. "
        "In the tuned gains' own metric (`\"storage_own\"`, the cost of the runs before 2026-12-18 03:00) the cost fell as "
        "some agents' `Pi` and `Delta` shrank towards zero: the baselines reached that corner of their box by "
        "clipping, the gradient tuners in log steps of about 0.7 per step, and the target was missed in 1-2 pairs "
        "per draw. Here the gradient tuners' best held-out cost over the baselines' best is "
        + ", ".join(best) + ".")
    if any(r["first_incumbent"].get(WARM) for r in results):
        first = [r["first_incumbent"][WARM] for r in results]
        parts.append(
            f"The warm-up (`tune(warmup=Warmup(horizon=T/{WARMUP[0]}, steps={WARMUP[1]}))`), which was there to reach "
            f"that corner sooner, is kept as the third configuration; its first incumbent on the full horizon comes at "
            f"{min(first):.0f}-{max(first):.0f} rollouts (compare the plain tuners' fractions above).")
    parts.append(
        "Not used: without the rollout's `jax.checkpoint` per step reverse mode is slower on this CPU (measured "
        "2026-12-17: value_and_grad 4.9 instead of 4.2 forward rollouts on the arm ring, 3.8 instead of 3.0 on "
        "Arcak), and a 16-point start design (`tune(multistart=Multistart(16))`) is a lottery in 12-18 dimensions (docs/TUNING.md).")
    return " ".join(parts)


def summary(results, grad: str, key: str = "fraction") -> str:
    """The verdict on the issue's target (``key`` <= 1/5 against every baseline, every problem) for one gradient tuner."""
    fr = [(r["problem"], row["method"], row[grad][key]) for r in results for row in r["rows"] if row["method"] not in GRADIENT]
    met = [f for f in fr if np.isfinite(f[2]) and f[2] <= 0.2]
    never = [f for f in fr if not np.isfinite(f[2])]
    finite = [f[2] for f in fr if np.isfinite(f[2])]
    rng = f"{min(finite):.2f} to {max(finite):.2f}" if finite else "-"
    missed = [f for f in fr if np.isfinite(f[2]) and f[2] > 0.2]
    what = {"fraction": "<= 1/5 of each baseline's rollouts to its best", "fraction_tol": "within 0.1%, <= 1/5 of its rollouts",
            "fraction_budget": "<= 1/5 of each baseline's rollouts spent, its budget"}[key]
    stuck = {(r["problem"], row["method"]) for r in results for row in r["rows"]
             if row["method"] not in GRADIENT and row["rollouts_to_best"] <= 1}  # never improved on the common start
    stuck_missed = [f"{p} / {m}" for p, m, _ in missed if (p, m) in stuck]
    note = (f" ({', '.join(stuck_missed)}: a baseline that never improved on the common start, whose best is its "
            "first rollout, the file's gains)" if stuck_missed and key == "fraction" else "")
    return (f"{grad}: target ({what}) met in **{len(met)} of {len(fr)}** (problem, baseline) "
            f"pairs; fractions {rng}; missed: {', '.join(f'{p} / {m} ({x:.2f})' for p, m, x in missed) or 'none'}{note}; "
            f"never reached within the budget: {', '.join(f'{p} / {m}' for p, m, _ in never) or 'none'}.")


def table(r, tol_column: bool) -> list[str]:
    """One problem's Markdown table: per method its best held-out cost and rollouts to it, and per
    gradient tuner its rollouts to that cost and the fraction."""
    head = (f"#### {r['problem']} ({', '.join(r['params'])}: {r['num_params']} parameters; batch {r['batch']}, "
            f"T = {r['shape']['t_final']} s, dt = {r['shape']['dt']} s; a step = {r['ratio']:.2f} rollouts, a warm-up step "
            f"(T = {r['warmup_T']:g} s) {r['ratio_warmup']:.2f}; held-out "
            f"cost at the file's gains {r['heldout_file_gains']:.5g})")
    cols = "| method | best held-out cost | x file's gains | its rollouts to it |"
    for g in GRADIENT:
        short = g[len("gradient (tune, "):-1]
        cols += f" {short}: rollouts to it | {short}: fraction |" + (f" {short}: within 0.1% |" if tol_column else "")
    ncol = 4 + len(GRADIENT) * (3 if tol_column else 2) + 1
    lines = [head, "", cols + " wall (s) |", "|---" * ncol + "|"]
    for row in r["rows"]:
        cells = [row["method"], f"{row['best_heldout']:.6g}", f"{row['ratio_to_file_gains']:.4f}", f"{row['rollouts_to_best']:.0f}"]
        for g in GRADIENT:
            cells += [_n(row[g]["rollouts"]), _f(row[g]["fraction"])] + ([_f(row[g]["fraction_tol"])] if tol_column else [])
        lines.append("| " + " | ".join(cells + [f"{row['wall_s']:.1f}"]) + " |")
    return lines + [""]


def _f(x) -> str:
    return "-" if not np.isfinite(x) else f"{x:.2f}"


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
    global WARMUP
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--budget", type=int, default=300, help="rollouts per method, per-agent problems (default 300)")
    ap.add_argument("--shared-budget", type=int, default=150, help="rollouts per method, shared-gain problems (default 150)")
    ap.add_argument("--problems", default=",".join(LAWS + ("arm_ring",)))
    ap.add_argument("--sections", default="per-agent,shared", help="comma list of 'per-agent' and 'shared'")
    ap.add_argument("--batch", type=int, default=BATCH, help=f"training and held-out initial conditions (default {BATCH})")
    ap.add_argument("--draw", type=int, default=0, help="> 0: a fresh problem instance (masses, initial states, "
                    "baseline seeds; see problem()), written to its own RESULTS.md block")
    ap.add_argument("--warmup", default=",".join(map(str, WARMUP)), metavar="D,S[,B]",
                    help=f"the warm-up tuner's setting: S steps on 1/D of the horizon, on B of the training initial "
                         f"conditions (0 or absent: all; default {','.join(map(str, WARMUP))})")
    ap.add_argument("--reuse-baselines", action="store_true",
                    help="do not run the baselines again: score the gradient tuners against the bests stored by the "
                         "last full run of the same draw, batch and budget (benchmarks/_results/<block>.json); "
                         "prints, writes nothing (a study of tuner settings)")
    bench.add_output_args(ap, "smoke run: budget 40, batch 8, two problems")
    args = ap.parse_args(argv)
    try:
        WARMUP = tuple(int(v) for v in args.warmup.split(","))
        WARMUP += (0,) * (3 - len(WARMUP))
        assert len(WARMUP) == 3 and WARMUP[0] >= 2 and WARMUP[1] >= 1 and WARMUP[2] >= 0
    except (ValueError, AssertionError):
        ap.error(f"--warmup must be D,S[,B] with integers D >= 2, S >= 1, B >= 0 (0: the whole batch), got {args.warmup!r}")
    GRADIENT[WARM]["warmup_steps"] = WARMUP[1]
    block = NAME if not args.draw else f"{NAME}_draw{args.draw}"
    stored = {}
    if args.reuse_baselines:
        old = bench.load_json(block)
        if old is None:
            ap.error(f"--reuse-baselines: no stored run of draw {args.draw} (benchmarks/_results/{block}.json); run once without it")
        for sec, rs in old["results"].items():
            for r in rs:
                stored[(sec, r["problem"])] = r
        args.no_write = True
    bench.enable_x64()
    quick = args.quick
    budgets = {"per-agent": 40 if quick else args.budget, "shared": 40 if quick else args.shared_budget}
    names = [p for p in args.problems.split(",") if p]
    sections = [s for s in args.sections.split(",") if s]
    if quick:
        names = names[:1] + ["arm_ring"]
    t_start = time.time()
    def stored_for(sec, n):
        if not args.reuse_baselines:
            return None
        r = stored.get((sec, n))
        if r is None or r["budget"] != budgets[sec] or r["batch"] != (args.batch if n != "arm_ring" or sec == "per-agent" else 4):
            raise SystemExit(f"--reuse-baselines: the stored run of draw {args.draw} has no {sec} {n} at budget "
                             f"{budgets[sec]} and batch {args.batch}; run once without it")
        return r

    results = {sec: [run_problem(n, budgets[sec], quick, per_agent=sec == "per-agent", seed=args.draw, batch=args.batch,
                                 stored=stored_for(sec, n)) for n in names]
               for sec in sections}
    horizons = {} if args.reuse_baselines else {
        n: gradient_vs_horizon(n, (0.5, 1.0, 2.0, 4.0) if n != "arm_ring" else (0.1, 0.3, 1.0))
        for n in (["artificial_spring", "arm_ring"] if not quick else ["arm_ring"])}
    lines = ["## Gain tuning: gradient vs evosax, Optuna and cmaes (issue 14)", "",
             f"`python benchmarks/tuning_baselines.py` on {bench.machine()}; the script took "
             f"{time.time() - t_start:.0f} s. Cost: the storage objective (`objective=\"storage\"`: the storage weighed by the law's reference gains) + 1e-3 effort; box: log-gains in "
             "[g0/20, min(20 g0, default upper bound)]; every method starts at the file's gains, gets the same budget "
             "of forward rollouts of the training batch, and is scored on its incumbent's (best training point so "
             "far) held-out cost. A tuner step (one `value_and_grad`) is charged its measured cost in forward "
             "rollouts. **Criterion**: *fraction* = (the gradient tuner's rollouts until its incumbent's held-out "
             "cost is <= the baseline's best held-out cost) / (the baseline's rollouts until it reached that best "
             "itself); target <= 0.2; '-': the tuner never reached it within the budget.", ""]
    if "per-agent" in results:
        lines += [f"### Per-agent gains on heterogeneous agents (budget {budgets['per-agent']} rollouts per method)", "",
                  "Every gain one entry per agent (node gains, `(N,)`) or per edge (edge gains, `(E,)`), all starting "
                  f"at the file's value: 3 x 6 = 18 parameters (Arcak: 12). The point masses are unequal "
                  f"({', '.join(f'{m:g}' for m in UNEQUAL_MASSES)} kg), so the per-agent optima differ; the arms "
                  "are the six unequal arms of `examples/arms_ring.toml`. No tolerance: 'reached' means <= the "
                  f"baseline's best. *L-BFGS, warm-up* is `tune(optimizer=\"lbfgs\", warmup=Warmup(horizon=T/{WARMUP[0]}, "
                  f"steps={WARMUP[1]}))`: {WARMUP[1]} steps on 1/{WARMUP[0]} of the horizon's steps first, each "
                  "charged its measured cost ('a warm-up step' in each heading), then L-BFGS on T from their best "
                  "gains; the same setting on every problem.", ""]
        for r in results["per-agent"]:
            lines += table(r, tol_column=False)
        lines += ["**Verdict, per-agent gains** (strict: against the rollouts each baseline took to reach its best):", ""]
        lines += [f"* {summary(results['per-agent'], g)}" for g in GRADIENT] + [""]
        lines += ["Against the rollouts each baseline spent (its budget): the tuner must reach the baseline's best "
                  f"within {budgets['per-agent'] // 5} rollouts. The strict reading above makes a baseline that stalls "
                  "early the hardest to beat (its best at its 5th rollout would have to be reached in 1).", ""]
        lines += [f"* {summary(results['per-agent'], g, 'fraction_budget')}" for g in GRADIENT] + [""]
        lines += [per_agent_note(results["per-agent"]), ""]
    if "shared" in results:
        lines += [f"### Shared scalar gains (2-3 parameters; budget {budgets['shared']} rollouts per method)", "",
                  "The same problems with one scalar per gain and equal point masses (1 kg). With 2-3 parameters "
                  "the black-box tuners are efficient and the bests agree to within a few percent ('x file's gains'), so "
                  "'reaching' a best is decided by the last percent, where the held-out noise of the incumbents lies. The extra column *fraction within 0.1%* is a "
                  "**looser, tolerance-based** criterion (reached = within 0.1% of the baseline's best, for both "
                  "counts), given for these shared problems only.", ""]
        for r in results["shared"]:
            lines += table(r, tol_column=True)
        lines += ["**Verdict, shared gains (strict criterion)**:", ""] + [f"* {summary(results['shared'], g)}" for g in GRADIENT]
        lines += ["", "Shared gains, the looser criterion (within 0.1%):", ""]
        lines += [f"* {summary(results['shared'], g, 'fraction_tol')}" for g in GRADIENT] + [""]
    lines += ["### Gradient norm against the horizon", "",
              "| problem | T (s) | cost J | norm of dJ/dlog g |", "|---|---|---|---|"]
    for n, hs in horizons.items():
        for e in hs:
            lines.append(f"| {n} | {e['T']:g} | {e['J']:.5g} | {e['grad_norm']:.4g} |")
    md = "\n".join(lines)
    print(md)
    if not args.no_write and (not quick or args.write):
        bench.write_section(block, md)
        bench.save_json(block, {"results": results, "horizons": horizons, "machine": bench.machine_dict()})
        print(f"wrote {bench.RESULTS}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
