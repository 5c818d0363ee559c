"""Gradient-based gain tuning through the jitted rollout: :func:`tune`, the loop.

The loop (Python, one jitted ``value_and_grad`` rollout per step; gains are traced, so one
compilation serves every step, every restart and every new set of gain values)::

    theta_0 = l^-1(log g_0)                       (tuning.bounds: positive and inside bounds)
    J_0, grad_0 = value_and_grad(cost)(theta_0)     must be finite
    for k = 1..steps:
        u, opt_state' = optimizer.update(grad, opt_state, theta)
        theta' = theta + scale * u
        J', grad' = value_and_grad(cost)(theta')
        finite  -> accept (theta, opt_state, grad = theta', opt_state', grad')
        else    -> reject: nothing applied, scale /= 2, recorded; after max_failures
                   consecutive rejections stop with a message and the best gains so far

The returned gains are the accepted iterate with the lowest training cost (the last accepted
one with ``minibatch``, whose costs are noisy). Before returning, the initial and the tuned
networks are re-simulated with ``dt/4`` (same ``save_every``, so the quadrature is refined as
well) and their costs compared (:mod:`tuning.report`). The options come as small objects
(:mod:`tuning.options`); the compiled pieces are in :mod:`tuning.compiled`, the start design in
:mod:`tuning.multistart`, the warm-up in :mod:`tuning.warmup`, checkpoints in :mod:`tuning.resume`.
"""

from __future__ import annotations

import json
import sys
from dataclasses import replace
from pathlib import Path
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

from netpbc.network import Network
from . import bounds as _bounds
from . import robust as _robust
from .compiled import _check_problem, _design_costs, _proposer, _value_and_grad, default_optimizer, reference_tau0, \
    tuning_threads, use_forward
from .multistart import choose_start
from .objectives import check_initial_storage, digest, flatten_batch
from .objectives import DEFAULT_EFFORT_WEIGHT
from .options import (Bounds, Checkpoint, Multistart, Optimizer, Robust, Rollout, TorqueLimit, Warmup, as_bounds,
                      as_checkpoint, as_optimizer, as_torque_limit, check_kind)
from .report import finish
from .result import TuneResult, check_minimiser
from .resume import State, raw_key, resume, write_checkpoint
from .warmup import check_warmup, run_warmup


def _norm(tree) -> float:
    return float(np.sqrt(sum(float(np.sum(np.asarray(v, dtype=float) ** 2)) for v in tree.values())))


def _finite(J, grad) -> bool:
    return bool(np.isfinite(float(J))) and all(bool(np.all(np.isfinite(v))) for v in grad.values())


def objective_id(objective) -> str:
    """A callable's (or a name's) identity in the problem hash."""
    if isinstance(objective, str):
        return objective
    return f"callable:{getattr(objective, '__module__', '?')}.{getattr(objective, '__qualname__', type(objective).__name__)}"


def _progress_bar(total: int, initial: int, enabled: bool):
    if not enabled:
        return None
    try:
        from IPython import get_ipython

        in_kernel = get_ipython() is not None and "IPKernelApp" in get_ipython().config
        if in_kernel:
            import ipywidgets  # noqa: F401
            from tqdm.notebook import tqdm
        else:
            raise ImportError
    except Exception:  # noqa: BLE001
        from tqdm.std import tqdm
    return tqdm(total=total, initial=initial, desc="tune", unit="step", dynamic_ncols=True, leave=True)


def tune(
    net: Network,
    q0: Any,
    v0: Any,
    params: tuple[str, ...] | None = None,
    t_final: float = 5.0,
    dt: float = 1e-3,
    objective: str | Callable = "storage",
    effort_weight: float = DEFAULT_EFFORT_WEIGHT,
    steps: int = 200,
    optimizer: Optimizer | Any = None,
    bounds: Bounds | Any = None,
    checkpoint: Checkpoint | str | Path | None = None,
    progress: bool = True,
    *,
    heldout: tuple[Any, Any] | None = None,
    rollout: Rollout | None = None,
    robust: Robust | None = None,
    multistart: Multistart | None = None,
    warmup: Warmup | None = None,
    torque_limit: TorqueLimit | Any = None,
) -> TuneResult:
    """Tune the law's gains by gradient descent on :func:`tuning.cost`, positive and bounded at every step.

    Args:
        net: the network to start from (its gains are the initial gains).
        q0, v0: training initial conditions ``(B, N, n)``: the cost is the batch mean.
        params: names of the gains to tune (default: all of the law's gains, e.g. ``("Pi", "K",
            "K_zeta")``); each keeps its shape (scalar, per agent, per edge, per dof).
        t_final, dt: horizon and RK4 step (s).
        objective, effort_weight: see :func:`tuning.cost` (``"storage"``, ``"tracking"`` or a callable).
        steps: optimiser steps (each one ``value_and_grad`` rollout; rejected steps count).
        optimizer: a :class:`~tuning.Optimizer` (method, learning rate, minibatch, max failures,
            gradient mode, seed, callback), or its ``method`` alone: None (the default, iRprop-),
            ``"irprop"``, ``"lbfgs"`` or an ``optax`` gradient transformation.
        bounds: a :class:`~tuning.Bounds` (limits and the default rule's margin), or its limits
            alone: None (the default rule ``dt * fastest rate <= margin``), ``(low, high)`` for
            every tuned gain, or ``{gain: (low, high)}`` (:mod:`tuning.bounds`).
        checkpoint: a :class:`~tuning.Checkpoint` or its path: written every ``every`` steps, at
            the end and on Ctrl-C; an existing one of the same problem is resumed
            (bit-identically), one of another problem is refused.
        progress: show a tqdm bar with the current cost.
        heldout: ``(q0, v0)`` of a held-out batch: its cost before and after is reported.
        rollout: a :class:`~tuning.Rollout`: initial edge state ``zeta0``, ``save_every``, the
            effort normaliser ``tau0`` and the dt/4 check (``refine``, ``refine_rtol``); None: the defaults.
        robust: a :class:`~tuning.Robust`: the cost is a risk over model draws (all in one
            vmapped program; held-out draws reported in ``result.robust``). None: the nominal model.
        multistart: a :class:`~tuning.Multistart`: a start design evaluated first, the optimiser
            starts from its cheapest point (``result.starts``). None: start at the network's gains.
        warmup: a :class:`~tuning.Warmup`: first tune on a shorter horizon (and batch), then from
            its best gains on ``t_final`` (``result.warmup``; a ``multistart`` runs in the warm-up).
        torque_limit: a :class:`~tuning.TorqueLimit` or its limit alone (N m or N: a scalar, ``(n,)``
            per dof or ``(N, n)`` per agent and dof): by default a smooth penalty on the torque above
            ``(1 - margin) * limit`` in the cost (``TorqueLimit(mode="saturate")``: a
            :class:`~netpbc.effects.Saturation` in the loop instead). ``result.torque`` says whether
            the tuned peak holds the limit on the training and held-out sets. None: no limit.

    Returns:
        A :class:`TuneResult`.

    Raises:
        ValueError: before any rollout, for bad arguments (each message names the argument, its
            value and the fix), starting gains outside their bounds, a non-finite initial cost,
            or a checkpoint of a different problem.
    """
    # ------------------------------------------------------------ validate (before tracing)
    opt, bnd, ckpt = as_optimizer(optimizer), as_bounds(bounds), as_checkpoint(checkpoint)
    tlim = as_torque_limit(torque_limit)
    ro = check_kind("rollout", rollout, Rollout) or Rollout()
    check_kind("robust", robust, Robust)
    ms = check_kind("multistart", multistart, Multistart)
    check_kind("warmup", warmup, Warmup)
    starts = 1 if ms is None else int(ms.starts)
    params, objective, w, num_steps, save_every = _check_problem(net, params, objective, effort_weight, t_final, dt,
                                                                 ro.save_every)
    limit = None if tlim is None else tlim.resolve(net.num_agents, net.dim)  # (N, n), before any rollout
    if tlim is not None and tlim.saturated:  # the limit in the loop: every rollout (and the result) is clipped
        from netpbc.effects import Saturation

        net = net.replace(effects=tuple(net.effects) + (Saturation(limit=limit),))
    if isinstance(steps, bool) or not isinstance(steps, (int, np.integer)) or steps < 0:
        raise ValueError(f"steps must be an integer >= 0, got {steps!r}.")
    q0, v0, zeta0 = flatten_batch(net, q0, v0, ro.zeta0)
    B = int(q0.shape[0])
    warmup_batch = None if warmup is None else check_warmup(warmup, t_final, dt, save_every, B)
    minibatch = opt.minibatch
    if minibatch is not None:
        if not minibatch <= B:
            raise ValueError(f"Optimizer(minibatch=...): minibatch must be an integer in 1..{B} (the batch size) or "
                             f"None, got {minibatch!r}.")
        minibatch = None if minibatch == B else int(minibatch)
    if opt.name == "lbfgs" and minibatch is not None:
        raise ValueError(f"optimizer='lbfgs' needs exact full-batch costs (its line search compares them), but "
                         f"minibatch = {minibatch}; use minibatch=None or the default optimiser.")
    tx = default_optimizer(opt.learning_rate, stochastic=minibatch is not None, kind=opt.name) if opt.default \
        else opt.method
    if heldout is not None:
        if not (isinstance(heldout, (tuple, list)) and len(heldout) == 2):
            raise ValueError("heldout must be a pair (q0, v0) of held-out initial conditions (B', N, n).")
        hq0, hv0, _ = flatten_batch(net, heldout[0], heldout[1])
    else:
        hq0 = hv0 = None
    rob = {} if robust is None else robust.args()
    rob_h = None if robust is None else robust.heldout_args()
    box = _bounds.resolve_bounds(net, params, bnd.limits, dt, q0, bnd.margin)
    check_minimiser(objective, w, box, params)
    check_initial_storage(net, objective, q0, v0, zeta0)
    dtype = q0.dtype
    npdt = np.dtype(dtype)
    dt_arr = jnp.asarray(dt, dtype)
    w_arr = jnp.asarray(w, dtype)

    initial_gains = {k: np.asarray(net.controller.gains[k]) for k in params}
    theta0 = {k: _bounds.gain_to_theta(initial_gains[k], *box[k]).astype(npdt) for k in params}

    def to_gains(theta):
        """numpy: gains (in the working dtype) and d gain / d theta, elementwise."""
        pairs = {k: _bounds.theta_to_gain_np(np.asarray(theta[k]), *box[k], dtype=npdt) for k in params}
        return {k: p[0] for k, p in pairs.items()}, {k: p[1] for k, p in pairs.items()}

    fwd_mode = use_forward(opt.grad_mode, initial_gains)
    threads = tuning_threads(net, q0, rob.get("draws"), fwd_mode, ro.threads)  # the executor: once per run

    # ------------------------------------------------------------ tau0 (fixed, gain-independent)
    tau0_val = float(ro.tau0) if ro.tau0 is not None else reference_tau0(
        net, params, q0, v0, zeta0, dt, num_steps, save_every, objective, fwd_mode, threads)
    tau0_arr = jnp.asarray(tau0_val, dtype)
    torque = None if tlim is None or not tlim.penalised else {
        "threshold": jnp.full((net.num_agents, net.dim), jnp.inf, dtype), "weight": jnp.asarray(tlim.weight, dtype)}

    def vg(gains, qa=q0, va=v0, za=zeta0, robust=rob):
        return _value_and_grad({k: jnp.asarray(v, dtype) for k, v in gains.items()}, net, qa, va, za, dt_arr,
                               tau0_arr, w_arr, num_steps=num_steps, save_every=save_every, objective=objective,
                               forward=fwd_mode, torque=torque, threads=threads, **robust)

    if tlim is not None and limit is None:  # TorqueLimit(ratio=...): measured at the starting gains (no penalty: inf)
        peak0 = float(np.max(np.asarray(vg(initial_gains)[2][4][0])))
        tlim = replace(tlim, limit=tlim.ratio * peak0)
        limit = tlim.resolve(net.num_agents, net.dim)
    if torque is not None:
        torque = dict(torque, threshold=jnp.asarray((1.0 - float(tlim.margin)) * limit, dtype))

    # ------------------------------------------------------------ horizon continuation: the warm-up run
    warm = None
    if warmup is not None:
        warm = run_warmup(tune, net, q0, v0, zeta0, warmup=warmup, batch=warmup_batch, params=params, dt=dt,
                          objective=objective, effort_weight=w, optimizer=tx, opt=opt, minibatch=minibatch, box=box,
                          margin=bnd.margin, checkpoint=ckpt, progress=progress, tau0=tau0_val, save_every=save_every,
                          robust=robust, multistart=ms,
                          torque_limit=None if tlim is None or not tlim.penalised else replace(tlim, mode="penalty"))
        theta0 = {k: _bounds.gain_to_theta(np.asarray(warm.gains[k]), *box[k]).astype(npdt) for k in params}

    # ------------------------------------------------------------ problem hash (steps, progress, heldout excluded)
    opt_state0 = tx.init({k: jnp.asarray(v) for k, v in theta0.items()})
    opt_leaves0, opt_def = jax.tree_util.tree_flatten(opt_state0)
    options = {
        "params": list(params), "t_final": float(t_final), "dt": float(dt), "objective": objective_id(objective),
        "effort_weight": w, "tau0": "auto" if ro.tau0 is None else tau0_val, "save_every": save_every,
        "minibatch": minibatch, "seed": int(opt.seed), "max_failures": int(opt.max_failures),
        "margin": float(bnd.margin), "dtype": npdt.str, "grad": "forward" if fwd_mode else "reverse",
        "optimizer": (f"default({opt.method or ('adam' if minibatch is not None else 'irprop-')}, "
                      f"learning_rate={float(opt.learning_rate):g})" if opt.default else type(tx).__name__),
    }
    if starts > 1:  # (absent for one start: the hashes of earlier checkpoints stay valid)
        options.update(starts=starts, start_range=float(ms.start_range))
        if ms.seed != opt.seed:
            options.update(start_seed=int(ms.seed))
    if warm is not None:
        options.update(warmup_horizon=float(warmup.horizon), warmup_steps=int(warmup.steps))
        if warmup_batch is not None:  # (absent for the whole batch: earlier checkpoints' hashes stay valid)
            options.update(warmup_batch=int(warmup_batch))
            if warmup.seed != opt.seed:
                options.update(warmup_seed=int(warmup.seed))
    if tlim is not None:  # (absent without a limit: the hashes of earlier checkpoints stay valid)
        options.update(torque_limit=tlim.header(net.num_agents, net.dim))
    if robust is not None:
        options.update(risk=robust.risk, alpha=float(robust.alpha) if robust.risk == "cvar" else None,
                       draws=int(_robust.num_draws(robust.draws)), apply_draw=objective_id(rob["apply_draw"]))
    problem = {
        "network": digest(net) if robust is None else digest((net, robust.draws)),
        "initial_state": digest((q0, v0, zeta0)),
        "options": digest((json.dumps(options, sort_keys=True), {k: box[k] for k in params}, str(opt_def), opt_leaves0)),
    }
    problem_hash = digest(json.dumps(problem, sort_keys=True))

    # ------------------------------------------------------------ state: fresh or resumed
    ckpt_path = None if ckpt is None else Path(ckpt.path)
    resumed_from = None
    if ckpt_path is not None and ckpt_path.exists():
        st = resume(ckpt_path, problem, problem_hash, opt_def, params)
        resumed_from = st.step
    else:
        design, theta_s, opt_state_s = None, theta0, opt_state0
        start_gains = initial_gains if warm is None else {k: np.asarray(warm.gains[k]) for k in params}
        if starts > 1 and warm is None:  # the global phase: S forward rollouts of the batch in one vmapped program
            design, start_gains = choose_start(initial_gains, box, ms, lambda cand: _design_costs(
                {k: jnp.asarray(v, dtype) for k, v in cand.items()}, net, q0, v0, zeta0, dt_arr, tau0_arr, w_arr,
                num_steps=num_steps, save_every=save_every, objective=objective, torque=torque, **rob), npdt)
            if design["best"]:
                theta_s = {k: _bounds.gain_to_theta(start_gains[k], *box[k]).astype(npdt) for k in params}
                opt_state_s = tx.init({k: jnp.asarray(v) for k, v in theta_s.items()})
        J0, gg0, (_, _, st0, _, _) = vg(start_gains)
        _, dg0 = to_gains(theta_s)
        grad0 = {k: (np.asarray(gg0[k]) * dg0[k]).astype(npdt) for k in params}
        if not _finite(J0, grad0):
            bad = int(np.sum(np.asarray(st0) != 0))
            raise ValueError(
                f"the cost at the initial gains is not finite ({float(J0)}; {bad} of {B} samples diverged): "
                f"the starting network is unstable at dt = {float(dt):g} or the horizon is too long for it. "
                "Start from stabler gains or use a smaller dt."
            )
        row0 = {"step": 0, "cost": float(J0), "grad_norm": _norm(grad0), "accepted": True, "scale": 1.0,
                "gains": {k: np.asarray(v, npdt) for k, v in start_gains.items()}}
        st = State(theta=theta_s, opt_state=opt_state_s, grad=grad0, cost=float(J0), best_theta=theta_s,
                   best_cost=float(J0), best_step=0, scale=1.0, fails=0, key=raw_key(int(opt.seed)),
                   step=0, rows=(row0,), stop_reason=None, starts=design)

    propose = _proposer(tx)

    def snapshot(s: State) -> None:
        if ckpt_path is not None:
            write_checkpoint(ckpt_path, s, params, problem, problem_hash, options)

    # ------------------------------------------------------------ the loop
    callback, max_failures = opt.callback, opt.max_failures
    bar = _progress_bar(steps, min(st.step, steps), progress and st.stop_reason is None and st.step < steps)
    try:
        while st.stop_reason is None and st.step < steps:
            step = st.step + 1
            prop, prop_state = propose(st.grad, st.opt_state, st.theta, np.asarray(st.scale, npdt), np.asarray(st.cost, npdt))
            prop = {k: np.asarray(v) for k, v in prop.items()}
            gains, dg = to_gains(prop)
            key = st.key
            if minibatch is not None:
                key, sub = (np.asarray(x) for x in jax.random.split(jnp.asarray(key)))
                idx = np.sort(np.asarray(jax.random.choice(jnp.asarray(sub), B, (minibatch,), replace=False)))
                J, gg, _ = vg(gains, q0[idx], v0[idx], None if zeta0 is None else zeta0[idx])
            else:
                J, gg, _ = vg(gains)
            grad_new = {k: (np.asarray(gg[k]) * dg[k]).astype(npdt) for k in params}
            ok = _finite(J, grad_new)
            row = {"step": step, "cost": float(J), "grad_norm": _norm(grad_new) if ok else float("nan"),
                   "accepted": ok, "scale": st.scale if ok else st.scale * 0.5, "gains": gains}
            if ok:
                better = minibatch is not None or float(J) < st.best_cost
                new = st._replace(theta=prop, opt_state=prop_state, grad=grad_new, cost=float(J), fails=0,
                                  best_theta=prop if better else st.best_theta,
                                  best_cost=float(J) if better else st.best_cost,
                                  best_step=step if better else st.best_step)
            else:  # rejected: nothing applied, the step size halves
                new = st._replace(scale=st.scale * 0.5, fails=st.fails + 1)
            reason = "non-finite" if new.fails >= max_failures else None
            st = new._replace(key=key, step=step, rows=st.rows + (row,), stop_reason=reason)  # one assignment
            if bar is not None:
                bar.update(1)
                post = {"cost": f"{st.cost:.5g}", "best": f"{st.best_cost:.5g}"}
                if st.scale < 1:
                    post["scale"] = f"{st.scale:g}"
                bar.set_postfix(post, refresh=False)
            if callback is not None and st.stop_reason is None and callback(dict(row)) is True:
                st = st._replace(stop_reason="callback")
            if ckpt_path is not None and (step % ckpt.every == 0 or st.stop_reason is not None):
                snapshot(st)
    except BaseException:
        if ckpt_path is not None:
            snapshot(st)  # the last consistent state (a step in flight is redone on resume)
            print(f"tune: stopped at step {st.step}; state saved to {ckpt_path}. Call tune(...) again with "
                  "checkpoint= this path to resume.", file=sys.stderr)
        raise
    finally:
        if bar is not None:
            bar.close()
    st = st._replace(stop_reason=st.stop_reason or "completed")
    snapshot(st)

    # ------------------------------------------------------------ the result
    return finish(st, net=net, params=params, initial_gains=initial_gains, box=box, vg=vg, q0=q0, v0=v0, zeta0=zeta0,
                  heldout=None if heldout is None else (hq0, hv0), dt=dt, num_steps=num_steps, save_every=save_every,
                  objective=objective, tau0_arr=tau0_arr, w_arr=w_arr, minibatch=minibatch, robust=robust, rob=rob,
                  rob_h=rob_h, rollout=ro, warm=warm, warmup=warmup, resumed_from=resumed_from,
                  max_failures=max_failures, torque_limit=tlim, limit=limit, options=dict(options, steps=int(steps), best_step=int(st.best_step),
                                                          resumed_from=resumed_from), tau0=tau0_val)
