"""Tuning a scenario file's law: the ``[tuning]`` table, and the run behind ``netpbc tune`` and ``netpbc paper``.

A scenario may carry defaults for ``netpbc tune`` (every key optional; command-line flags win)::

    [tuning]
    law = "artificial_spring"       # which [laws.<name>] to tune (default: artificial_spring, else the first)
    params = ["Pi", "K", "K_zeta"]  # default: all of the law's gains
    steps = 100
    t_final = 2.0                   # horizon of the tuning rollouts (s)
    dt = 2e-3                       # their RK4 step (s)
    objective = "storage"           # or "tracking", "storage_own"
    effort_weight = 0.02
    torque_limit = 60.0             # N m or N: a number, one per dof, or [[...]] per agent and dof (default: none)
    # torque_ratio = 1.5            # or: the limit is 1.5x the starting gains' peak torque (not with torque_limit)
    learning_rate = 0.2
    batch = 64                      # training initial conditions, sampled like [initial]
    heldout = 64                    # held-out initial conditions (another seed)
    seed = 0                        # training seed (default: [initial].seed)
    heldout_seed = 1000             # default: seed + 1000
    save_every = 1
    checkpoint = "tuning.ckpt.npz"  # relative to the output directory
    optimizer = "irprop"            # or "lbfgs" (tuning.options.OPTIMIZERS)
    starts = 1                      # > 1: a start design first (tune(multistart=Multistart(starts)))
    warmup_horizon = 0.5            # with warmup_steps > 0: tune on this shorter horizon first (s)
    warmup_steps = 0
    warmup_batch = 16               # optional: the warm-up on this many of the training initial conditions

The keys map onto :func:`tuning.tune`'s option objects: ``optimizer``, ``learning_rate`` and ``seed``
to :class:`~tuning.Optimizer`, ``save_every`` to :class:`~tuning.Rollout`, ``starts`` (and
``seed``) to :class:`~tuning.Multistart`, ``warmup_*`` (and ``seed``) to :class:`~tuning.Warmup`,
``torque_limit`` to ``tune(torque_limit=...)`` (:class:`~tuning.TorqueLimit`'s default penalty),
``torque_ratio`` to ``tune(torque_limit=TorqueLimit(ratio=...))``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from netpbc.scenario import NUM, NUMS, Scenario, ScenarioError, register_section

TUNING_KEYS = {
    "law": str, "params": list, "steps": int, "t_final": NUM, "dt": NUM, "objective": str,
    "effort_weight": NUM, "learning_rate": NUM, "batch": int, "heldout": int, "seed": int,
    "heldout_seed": int, "save_every": int, "checkpoint": str, "optimizer": str, "starts": int,
    "warmup_horizon": NUM, "warmup_steps": int, "warmup_batch": int, "torque_limit": NUMS, "torque_ratio": NUM,
}
register_section("tuning", TUNING_KEYS)

#: ``effort_weight`` is :data:`tuning.objectives.DEFAULT_EFFORT_WEIGHT` (written out: this module imports no JAX)
DEFAULTS = {"steps": 100, "t_final": 2.0, "dt": 2e-3, "objective": "storage", "effort_weight": 0.02,
            "learning_rate": 0.2, "batch": 64, "heldout": 64, "save_every": 1, "optimizer": "irprop", "starts": 1,
            "warmup_horizon": None, "warmup_steps": 0, "warmup_batch": None, "torque_limit": None,
            "torque_ratio": None}


def options(sc: Scenario, **overrides: Any) -> dict[str, Any]:
    """The run's options: built-in defaults < the scenario's ``[tuning]`` table < ``overrides`` (None ignored)."""
    table = dict(sc.raw.get("tuning", {}))
    opts = dict(DEFAULTS)
    opts.update(table)
    opts.update({k: v for k, v in overrides.items() if v is not None})
    if "law" not in opts:
        opts["law"] = "artificial_spring" if "artificial_spring" in sc.laws else next(iter(sc.laws))
    if opts["law"] not in sc.laws:
        src = "[tuning].law" if "law" in table and "law" not in overrides else "--law"
        raise ScenarioError(f"{sc.path}: {src} = {opts['law']!r}: the file has no such law; it has {list(sc.laws)}")
    if "seed" not in opts:
        opts["seed"] = int(sc.initial.get("seed", 0))
    opts.setdefault("heldout_seed", int(opts["seed"]) + 1000)
    from .options import OPTIMIZERS

    if opts["optimizer"] not in OPTIMIZERS:
        src = "--optimizer" if "optimizer" in overrides and overrides["optimizer"] is not None else "[tuning].optimizer"
        raise ScenarioError(f"{sc.path}: {src} = {opts['optimizer']!r}: use one of {OPTIMIZERS}")
    if int(opts["warmup_steps"]) > 0 and opts["warmup_horizon"] is None:
        raise ScenarioError(f"{sc.path}: warmup_steps = {opts['warmup_steps']} needs warmup_horizon (s), e.g. "
                            f"a quarter of t_final = {float(opts['t_final']) / 4:g}")
    if opts["warmup_batch"] is not None and int(opts["warmup_steps"]) <= 0:
        raise ScenarioError(f"{sc.path}: warmup_batch = {opts['warmup_batch']} needs warmup_steps > 0 (it sizes the "
                            "warm-up's batch); drop it or set warmup_steps and warmup_horizon")
    for key in ("batch", "heldout", "steps"):
        if int(opts[key]) < 1:
            src = f"--{key}" if key in overrides else f"[tuning].{key}"
            raise ScenarioError(f"{sc.path}: {src} = {opts[key]!r} must be a positive integer (steps = 0 would "
                                f"report the untuned gains as tuned)")
    lim, ratio = opts["torque_limit"], opts["torque_ratio"]
    if lim is not None and ratio is not None:
        if overrides.get("torque_limit") is not None:  # the command line's limit wins over the file's ratio
            opts["torque_ratio"] = ratio = None
        elif overrides.get("torque_ratio") is not None:
            opts["torque_limit"] = lim = None
        else:
            raise ScenarioError(f"{sc.path}: [tuning] gives torque_limit = {lim!r} and torque_ratio = {ratio!r}; "
                                "keep one")
    if ratio is not None and not (isinstance(ratio, (int, float)) and not isinstance(ratio, bool)
                                  and 0 < ratio < float("inf")):
        src = "--torque-ratio" if overrides.get("torque_ratio") is not None else "[tuning].torque_ratio"
        raise ScenarioError(f"{sc.path}: {src} = {ratio!r}: must be a positive number (times the starting peak "
                            "torque, e.g. 1.5)")
    if lim is not None:
        src = "--torque-limit" if overrides.get("torque_limit") is not None else "[tuning].torque_limit"
        try:
            a = np.asarray(lim, dtype=float)
            ok = a.size > 0 and bool(np.all(np.isfinite(a) & (a > 0)))
        except (TypeError, ValueError):
            ok = False
        if not ok:
            raise ScenarioError(f"{sc.path}: {src} = {lim!r}: a torque limit must be a positive number (N m or N), or "
                                "a list of them per dof ([[...]] per agent and dof)")
    if "q0" in sc.initial:
        raise ScenarioError(
            f"{sc.path}: [initial] gives explicit q0; tuning samples its training and held-out batches from "
            "q_range / v_range: replace q0 by q_range and v_range"
        )
    return opts


def run(sc: Scenario, out: str | Path = ".", quiet: bool = False, pdf: bool = False, progress: bool | None = None,
        **overrides: Any) -> dict[str, Any]:
    """Tune one law of a scenario, certify it on held-out initial conditions and write the outputs.

    Writes ``<out>/tuning.png`` (:func:`tuning.plotting.plot_tuning`: cost per step, gains against
    their bounds, ``S/S(0)``, positions and torques before and after on held-out samples),
    ``<out>/<stem>_tuned.toml`` (the scenario with the tuned gains) and ``<out>/tuning.npz``
    (:meth:`TuneResult.save`: plain arrays and a JSON header with the scenario, :mod:`netpbc.io`).

    Returns:
        ``{"result", "certificate", "files", "line", "options"}`` (the certificate of the tuned
        network on the held-out batch, simulated with dt/4).
    """
    from netpbc.certify import certify
    from netpbc.plotting import dof_units, law_title, save, torque_unit
    from netpbc.scenario import replace_law_gains
    from .objectives import evaluate
    from .plotting import plot_tuning
    from .loop import tune
    from .options import Multistart, Optimizer, Rollout, TorqueLimit, Warmup
    from .result import describe_bounds

    opts = options(sc, **overrides)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    law = opts["law"]
    net = sc.network(law)
    params = tuple(opts["params"]) if opts.get("params") else None
    q0, v0 = sc.initial_state(num=int(opts["batch"]), seed=int(opts["seed"]))
    qh, vh = sc.initial_state(num=int(opts["heldout"]), seed=int(opts["heldout_seed"]))
    ckpt = opts.get("checkpoint")
    if ckpt is not None:
        ckpt = Path(ckpt)
        ckpt = ckpt if ckpt.is_absolute() else out / ckpt
    seed = int(opts["seed"])
    warmup = None
    if int(opts["warmup_steps"]) > 0:
        warmup = Warmup(horizon=float(opts["warmup_horizon"]), steps=int(opts["warmup_steps"]),
                        batch=None if opts["warmup_batch"] is None else int(opts["warmup_batch"]), seed=seed)
    result = tune(
        net, q0, v0, params=params, t_final=float(opts["t_final"]), dt=float(opts["dt"]), objective=opts["objective"],
        effort_weight=float(opts["effort_weight"]), steps=int(opts["steps"]),
        optimizer=Optimizer(opts["optimizer"], learning_rate=float(opts["learning_rate"]), seed=seed),
        checkpoint=ckpt, progress=(not quiet) if progress is None else progress, heldout=(qh, vh),
        rollout=Rollout(save_every=int(opts["save_every"])),
        multistart=Multistart(int(opts["starts"]), seed=seed) if int(opts["starts"]) > 1 else None, warmup=warmup,
        torque_limit=opts["torque_limit"] if opts["torque_ratio"] is None else TorqueLimit(ratio=float(opts["torque_ratio"])),
    )
    # held-out trajectories at dt/4: the rollout of tune's dt/4 check (same shapes, no new compilation)
    sim = dict(t_final=float(opts["t_final"]), dt=float(opts["dt"]) / 4, objective=opts["objective"],
               effort_weight=float(opts["effort_weight"]), tau0=result.tau0, save_every=int(opts["save_every"]),
               check_dt="off")
    before = evaluate(net, qh, vh, **sim).trajectory
    after = evaluate(result.network, qh, vh, **sim).trajectory
    cert = certify(result.network, after)
    units = dof_units(sc.model)[0]  # plot_tuning draws dof 0
    files = save(plot_tuning(result, before, after, units=units, torque_units=torque_unit(units), initial_network=net),
                 out / "tuning.png", pdf=pdf)
    note = (f"tuned by `netpbc tune` ({law}, {', '.join(result.gains)}; {result.num_steps} steps): "
            f"held-out cost {result.heldout_initial_cost:.6g} -> {result.heldout_final_cost:.6g}")
    gains_out = {k: np.asarray(v) for k, v in result.gains.items()}
    files.append(replace_law_gains(sc.path, out / f"{Path(sc.path).stem}_tuned.toml", law, gains_out, note=note))
    files.append(result.save(out / "tuning.npz", scenario=sc, law=law))
    gains = ", ".join(f"{k}={float(np.mean(v)):.4g}" for k, v in result.gains.items())
    on_bound = describe_bounds(result.at_bound)
    line = (
        f"tuning {law_title(net)} ({', '.join(result.gains)}; {result.num_steps} steps, {q0.shape[0]} training + "
        f"{qh.shape[0]} held-out initial conditions): held-out cost {result.heldout_initial_cost:.4g} -> "
        f"{result.heldout_final_cost:.4g} (x{result.heldout_ratio:.3f}); tuned {gains}; certificate "
        f"{'holds' if cert.all_hold else 'FAILS'} ({int(np.sum(cert.holds))}/{np.size(cert.holds)}); dt/4 check "
        f"{'passed' if result.refinement_ok else ('FAILED' if result.refinement_ok is False else 'skipped')}"
        + (f"; on a bound: {on_bound}" if on_bound else "")
        + _torque_clause(result, units)
    )
    return {"result": result, "certificate": cert, "files": files, "line": line,
            "options": opts}


def _torque_clause(result, units: str) -> str:
    """``"; peak torque 66.9 -> 98.1 N (x1.47), limit 100 N holds"`` of the held-out set (else the training one)."""
    from netpbc.plotting import torque_unit

    tq = result.torque
    if tq is None:
        return ""
    e = tq["heldout"] or tq["train"]
    p0, p1 = e["initial"]["peak"], e["final"]["peak"]
    text = f"; peak torque {p0:.3g} -> {p1:.3g} {torque_unit(units)} (x{p1 / p0:.2f})"
    if tq["holds"] is not None:
        ok = result.torque_limit_holds
        text += f", limit {np.min(tq['limit']['limit']):.3g} {torque_unit(units)} {'holds' if ok else 'EXCEEDED'}"
    return text
