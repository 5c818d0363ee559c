"""The compiled pieces of :func:`tuning.tune`: the jitted ``value_and_grad`` rollout, the vmapped
design costs, the optimiser's proposal step, and :func:`cost_and_grad` (the gradient ``tune`` steps with).

Gains are traced (one compilation per problem shape, whatever the gain values); sizes, the
objective and the risk level are static. :func:`trace_count` counts the compilations.
"""

from __future__ import annotations

import functools
from functools import partial
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np
import optax

from netpbc._checks import float_dtype
from netpbc.network import Network
from . import robust as _robust
from .objectives import (
    DEFAULT_EFFORT_WEIGHT,
    _effort_scale,
    check_effort_weight,
    check_objective,
    check_save_every,
    horizon_steps,
    flatten_batch,
    reference_network,
    rollout_terms,
    combine,
    torque_penalty,
    torque_stats,
)
from .optim import irprop_minus, lbfgs
from .options import GRAD_MODES, OPTIMIZERS, robust_args

__all__ = ["FORWARD_MAX_PARAMS", "GRAD_MODES", "OPTIMIZERS", "cost_and_grad", "default_optimizer", "trace_count",
           "tuning_threads", "use_forward"]

_TRACES = {"value_and_grad": 0}


def trace_count() -> int:
    """How many times tuning's ``value_and_grad`` rollout has been traced (compiled) in this process."""
    return _TRACES["value_and_grad"]


FORWARD_MAX_PARAMS = 4  # "auto": forward mode up to this many scalar gains (cheaper to compile, and to run)


def use_forward(grad_mode: str, gains: dict) -> bool:
    """Whether ``grad_mode`` (``"auto"``, ``"forward"``, ``"reverse"``) means forward mode for these gains.

    ``"auto"``: forward mode (one JVP per scalar gain, pushed together) for at most
    :data:`FORWARD_MAX_PARAMS` scalar gains, where it compiles about 2x faster than reverse mode
    and runs faster too (no checkpointed backward pass); reverse mode above (its cost does not grow
    with the number of gains: per-agent gains).

    Raises:
        ValueError: an unknown ``grad_mode``.
    """
    if grad_mode not in GRAD_MODES:
        raise ValueError(f"grad_mode must be one of {GRAD_MODES}, got {grad_mode!r}.")
    if grad_mode != "auto":
        return grad_mode == "forward"
    return sum(int(np.size(v)) for v in gains.values()) <= FORWARD_MAX_PARAMS


def _cost_fn(net, q0, v0, zeta0, dt, tau0, effort_weight, num_steps, save_every, objective, draws, apply_draw, k_risk,
             torque=None, total=None, per_draw=False):
    """``J(gains) -> (cost, (effort, S0, status, J_d, (peak, ms)))``: what :func:`_value_and_grad` differentiates.

    ``torque``: None, or ``{"threshold": (N, n), "weight": scalar}``: the cost adds
    ``weight * sum_b`` :func:`~tuning.objectives.torque_penalty` (``TorqueLimit(mode="penalty")``).
    ``(peak, ms)``: :func:`~tuning.objectives.torque_stats` of the rollout (``(N, n)`` each; with draws,
    a leading draw axis).
    ``total``: these samples are a share of a batch of ``total`` (the means divide by it, so the
    shares' costs add up to the batch's: :func:`_value_and_grad`'s threads); ``per_draw``: with
    draws, the cost is the per-draw costs ``J_d (D,)`` (the risk measure is taken after the shares
    are added up).
    """
    def one(g, nw):
        obj, eff, S0, status, traj = rollout_terms(nw.replace(**g), q0, v0, zeta0, dt, num_steps, save_every, objective)
        val = combine(obj, eff, tau0, effort_weight, total)
        if torque is not None:
            val = val + torque["weight"] * jnp.sum(torque_penalty(traj.tau, traj.t, torque["threshold"]))
        return val, (eff, S0, status, torque_stats(traj.tau, traj.t, total))

    def J(g):
        if draws is None:
            val, (eff, S0, status, stats) = one(g, net)
            return val, (eff, S0, status, val[None], stats)
        Jd, (eff, S0, status, stats) = jax.vmap(lambda d: one(g, apply_draw(net, d)))(draws)
        return (Jd if per_draw else _robust.risk_measure(Jd, k_risk)), (eff, S0, status, Jd, stats)

    return J


@partial(jax.jit, static_argnames=("num_steps", "save_every", "objective", "apply_draw", "k_risk"))
def _design_costs(gains, net, q0, v0, zeta0, dt, tau0, effort_weight, num_steps, save_every, objective,
                  draws=None, apply_draw=None, k_risk=None, torque=None):
    """``(S,)`` costs of ``S`` gain sets ``{name: (S, *shape)}``: one program, vmapped over the sets (no gradient)."""
    J = _cost_fn(net, q0, v0, zeta0, dt, tau0, effort_weight, num_steps, save_every, objective, draws, apply_draw, k_risk,
                 torque)
    return jax.vmap(lambda g: J(g)[0])(gains)


def _value_and_grad(gains, net, q0, v0, zeta0, dt, tau0, effort_weight, num_steps, save_every, objective,
                    draws=None, apply_draw=None, k_risk=None, forward=False, torque=None, threads=1):
    """``(J, dJ/dgains, (effort, S0, status, J_d, (peak, ms)))`` (:func:`_value_and_grad_jit`),
    the batch ``q0 (B, N, n)`` split into ``threads`` equal shares (:func:`tuning_threads`), each
    share one thread running the one compiled program, the shares' costs and gradients added up.

    Every argument reaches :func:`_value_and_grad_jit` by keyword, so that callers who omit a
    default (``torque=None``, ``draws=None``) share its one compiled program (jit keys its cache on
    the keywords given: an omitted one used to compile the whole gradient rollout a second time).
    """
    kw = dict(gains=gains, net=net, dt=dt, tau0=tau0, effort_weight=effort_weight, num_steps=num_steps,
              save_every=save_every, objective=objective, draws=draws, apply_draw=apply_draw, k_risk=k_risk,
              forward=bool(forward), torque=torque)
    B = int(np.shape(q0)[0])
    if threads <= 1 or B % threads:
        return _value_and_grad_jit(q0=q0, v0=v0, zeta0=zeta0, total=None, per_draw=False, **kw)
    import concurrent.futures as cf

    size = B // threads
    per_draw = draws is not None
    part = lambda a, i: None if a is None else a[i * size:(i + 1) * size]  # noqa: E731

    def one(i):
        return jax.block_until_ready(_value_and_grad_jit(q0=part(q0, i), v0=part(v0, i), zeta0=part(zeta0, i),
                                                         total=B, per_draw=per_draw, **kw))

    with cf.ThreadPoolExecutor(max_workers=threads, thread_name_prefix="tuning-share") as pool:
        outs = list(pool.map(one, range(threads)))
    return _join_shares(outs, per_draw, k_risk)


def _join_shares(outs, per_draw: bool, k_risk):
    """The batch's ``(J, grad, aux)`` from its shares' (each computed with the batch's divisor):
    costs, gradients and mean-square torques add up, peaks take the max, per-sample values join
    along the sample axis. With draws the shares give per-draw costs ``J_d`` and their Jacobians
    (forward mode); the risk measure and its gradient (the chain rule through
    :func:`tuning.robust.risk_measure`) are taken on their sums."""
    vals, grads, auxs = zip(*outs)
    add = lambda *xs: functools.reduce(jnp.add, xs)  # noqa: E731
    val = add(*vals)
    grad = jax.tree_util.tree_map(add, *grads)
    eff, S0, status = (jnp.concatenate([a[i] for a in auxs], axis=-1) for i in range(3))
    peak = functools.reduce(jnp.maximum, [a[4][0] for a in auxs])
    ms = add(*[a[4][1] for a in auxs])
    if not per_draw:
        return val, grad, (eff, S0, status, val[None], (peak, ms))
    Jd = val
    J, w = jax.value_and_grad(lambda j: _robust.risk_measure(j, k_risk))(Jd)  # w: dJ/dJ_d, (D,)
    grad = jax.tree_util.tree_map(lambda g: jnp.tensordot(w, g, axes=1), grad)
    return J, grad, (eff, S0, status, Jd, (peak, ms))


def tuning_threads(net, q0, draws=None, forward: bool = True, threads: int | None = None) -> int:
    """How many threads share a tuning batch ``q0 (B, N, n)`` (:func:`_value_and_grad`).

    ``threads`` 1: one; ``n``: ``n`` when it divides ``B`` (equal shares: one compiled program
    serves them all), else one. None (the default, :class:`tuning.Rollout`'s ``threads``): on a
    single-device CPU backend, the most of :func:`netpbc.parallel.default_workers` that divides
    ``B``, when each share pays for its thread: the agents' field is large
    (:func:`netpbc.parallel.heavy_samples`: arms, whose every sample is milliseconds a step)
    or the share holds :data:`netpbc.parallel.MIN_SHARE` samples. With draws only in forward mode
    (the per-draw Jacobians are then free). The numbers are the one-thread call's to round-off.
    """
    B = int(np.shape(q0)[0])
    if draws is not None and not forward:
        return 1
    if threads is not None:
        return int(threads) if 1 <= int(threads) <= B and B % int(threads) == 0 else 1
    if jax.default_backend() != "cpu" or jax.local_device_count() > 1:
        return 1
    from netpbc.parallel import MIN_SHARE, default_workers, heavy_samples
    from netpbc.simulation import prepare_state

    k = max((d for d in range(1, min(default_workers(), B) + 1) if B % d == 0), default=1)
    if k < 2:
        return 1
    if B // k >= MIN_SHARE:
        return k
    x, _ = prepare_state(net, np.asarray(q0)[:1], np.zeros_like(np.asarray(q0)[:1]), None)
    return k if heavy_samples(net, x, 0.0) else 1


@partial(jax.jit, static_argnames=("num_steps", "save_every", "objective", "apply_draw", "k_risk", "forward", "total",
                                   "per_draw"))
def _value_and_grad_jit(gains, net, q0, v0, zeta0, dt, tau0, effort_weight, num_steps, save_every, objective,
                        draws=None, apply_draw=None, k_risk=None, forward=False, torque=None, total=None,
                        per_draw=False):
    """``(J, dJ/dgains, (effort, S0, status, J_d, (peak, ms)))`` for gains ``{name: array}``; everything but sizes traced.

    ``forward``: the gradient by forward mode (``jax.jacfwd``: every scalar gain's tangent in one
    batched JVP of the rollout) instead of reverse mode; the same numbers to round-off.

    With ``draws`` (a PyTree with a leading draw axis D) the cost is the risk measure
    (:func:`tuning.robust.risk_measure`, the mean of the ``k_risk`` largest) of the per-draw costs
    ``J_d``, all draws vmapped in this one program; the aux values then carry the draw axis first.
    ``torque``: the torque-limit penalty's ``{"threshold", "weight"}`` (:func:`_cost_fn`) or None.
    ``total``, ``per_draw`` (static): a share of a batch of ``total`` samples (:func:`_cost_fn`);
    ``per_draw`` (forward mode only) returns ``J_d (D,)`` and its Jacobian ``(D, *gain shape)``.
    """
    _TRACES["value_and_grad"] += 1
    J = _cost_fn(net, q0, v0, zeta0, dt, tau0, effort_weight, num_steps, save_every, objective, draws, apply_draw, k_risk,
                 torque, total, per_draw)
    if forward:
        def J_and_aux(g):  # jacfwd's aux must also carry the value, which jacfwd does not return
            val, aux = J(g)
            return val, (val, aux)

        grad, (val, aux) = jax.jacfwd(J_and_aux, has_aux=True)(gains)
        return val, grad, aux
    if per_draw:
        raise ValueError("per_draw needs forward mode (the per-draw Jacobians); tuning_threads gives 1 thread otherwise.")
    (val, aux), grad = jax.value_and_grad(J, has_aux=True)(gains)
    return val, grad, aux


_PROPOSERS: dict[int, tuple[Any, Callable]] = {}


def _proposer(optimizer):
    """A jitted ``(grad, opt_state, theta, scale) -> (theta', opt_state')`` per optimizer object."""
    hit = _PROPOSERS.get(id(optimizer))
    if hit is not None and hit[0] is optimizer:
        return hit[1]

    tx = optax.with_extra_args_support(optimizer)

    @jax.jit
    def propose(grad, opt_state, theta, scale, value):
        updates, new_state = tx.update(grad, opt_state, theta, value=value)  # value: the cost at theta (line searches)
        new = jax.tree_util.tree_map(lambda t, u: t + scale * u.astype(t.dtype), theta, updates)
        return new, new_state

    if len(_PROPOSERS) > 32:
        _PROPOSERS.clear()
    _PROPOSERS[id(optimizer)] = (optimizer, propose)
    return propose


_DEFAULT_OPTIMIZERS: dict[tuple, Any] = {}


def default_optimizer(learning_rate: float = 0.2, stochastic: bool = False, kind: str = "irprop"):
    """The default optimiser on the unconstrained log-gains (cached per settings and precision).

    Full batch (exact, deterministic gradients): :func:`tuning.optim.irprop_minus` (resilient
    propagation: a step size per parameter, starting at ``learning_rate``, x1.2 while the
    gradient's sign holds, x0.5 when it flips, clipped to [1e-6, 1]), which converges fast and to
    full precision on these smooth few-parameter costs. With ``minibatch`` (noisy gradients): ``optax.adam(learning_rate / 4)``.
    Both wrapped in ``optax.inject_hyperparams`` so the learning rate lives in the optimiser state
    (and in the checkpoint's problem hash). ``kind="lbfgs"`` (``tune(optimizer="lbfgs")``, full
    batch only): :func:`tuning.optim.lbfgs`, L-BFGS with a backtracking line search whose every
    trial point is one step of the loop; its first step moves the largest log-gain by ``learning_rate``.
    """
    dtype = np.dtype(float_dtype())
    key = (float(learning_rate), bool(stochastic), dtype.str, kind)
    if key not in _DEFAULT_OPTIMIZERS:
        if kind == "lbfgs":
            opt = lbfgs(learning_rate=float(learning_rate))
        elif stochastic:
            opt = optax.inject_hyperparams(optax.adam, hyperparam_dtype=dtype)(learning_rate=0.25 * float(learning_rate))
        else:
            opt = optax.inject_hyperparams(irprop_minus, hyperparam_dtype=dtype)(
                learning_rate=float(learning_rate), eta_minus=0.5, eta_plus=1.2, min_step_size=1e-6, max_step_size=1.0)
        _DEFAULT_OPTIMIZERS[key] = opt
    return _DEFAULT_OPTIMIZERS[key]


def reference_tau0(net, params, q0, v0, zeta0, dt, num_steps: int, save_every: int, objective, forward: bool,
                   threads: int = 1) -> float:
    """The default effort normaliser (:func:`tuning.effort_scale`) through the compiled rollout
    (the reference gains' effort, one ``value_and_grad`` program of the problem's shape, in the
    tuning's ``threads`` shares: the program its steps run)."""
    dtype = q0.dtype
    ref = reference_network(net)
    ref_gains = {k: jnp.asarray(ref.controller.gains[k], dtype) for k in params}

    def ref_effort():
        return _value_and_grad(ref_gains, ref, q0, v0, zeta0, jnp.asarray(dt, dtype), jnp.asarray(1.0, dtype),
                               jnp.asarray(0.0, dtype), num_steps=num_steps, save_every=save_every,
                               objective=objective, forward=forward, threads=threads)[2][0]

    return float(_effort_scale(ref, q0, v0, zeta0, dt, num_steps, save_every, evaluate=ref_effort))


def _check_problem(net, params, objective, effort_weight, t_final, dt, save_every):
    """Validate what :func:`cost_and_grad` and :func:`tune` share (before tracing);
    returns ``(params, objective, effort weight, num_steps, save_every)``."""
    if not isinstance(net, Network):
        raise ValueError(f"net must be a netpbc.Network, got {type(net).__name__}.")
    params = _check_params(net, params)
    objective = check_objective(objective)
    w = check_effort_weight(effort_weight)
    num_steps = horizon_steps(t_final, dt)
    return params, objective, w, num_steps, check_save_every(save_every, num_steps)


def cost_and_grad(net: Network, q0: Any, v0: Any, params: tuple[str, ...] | None = None, t_final: float = 5.0,
                  dt: float = 1e-3, objective: str | Callable = "storage", effort_weight: float = DEFAULT_EFFORT_WEIGHT, *,
                  tau0: Any = None, zeta0: Any = None, save_every: int = 1, draws: Any = None, risk: str = "mean",
                  alpha: float = 0.2, apply_draw: Callable | None = None,
                  grad_mode: str = "auto", threads: int | None = None) -> tuple[float, dict[str, np.ndarray]]:
    """``(J, {gain: dJ/d log gain})``: :func:`tuning.cost` and its gradient w.r.t. the log-gains.

    The compiled ``jax.value_and_grad`` rollout that :func:`tune` steps with (gains traced: one
    compilation per problem shape, whatever the gain values). Same arguments as :func:`tuning.cost`;
    ``params`` (default all gains) selects the gradient's entries. With ``draws`` (model draws,
    :func:`tuning.sample_models`): the robust cost, ``risk`` of the per-draw costs
    (:mod:`tuning.robust`), as :func:`tune` minimises it. ``grad_mode``: ``"auto"``, ``"forward"``
    or ``"reverse"`` (:func:`use_forward`). ``threads``: the batch in that many equal shares, one
    thread each (None: every core when it pays, :func:`tuning_threads`; 1: one thread).
    """
    params, objective, w, num_steps, save_every = _check_problem(net, params, objective, effort_weight, t_final, dt,
                                                                 save_every)
    rob = robust_args(draws, risk, alpha, apply_draw)
    q0, v0, zeta0 = flatten_batch(net, q0, v0, zeta0)
    dtype = q0.dtype
    gains = {k: jnp.asarray(net.controller.gains[k], dtype) for k in params}
    rob["forward"] = use_forward(grad_mode, gains)
    rob["threads"] = tuning_threads(net, q0, rob.get("draws"), rob["forward"], threads)
    dt_arr = jnp.asarray(dt, dtype)
    if tau0 is None:
        tau0 = reference_tau0(net, params, q0, v0, zeta0, dt, num_steps, save_every, objective, rob["forward"],
                              rob["threads"])
    J, g, _ = _value_and_grad(gains, net, q0, v0, zeta0, dt_arr, jnp.asarray(tau0, dtype), jnp.asarray(w, dtype),
                              num_steps=num_steps, save_every=save_every, objective=objective, **rob)
    return float(J), {k: np.asarray(g[k]) * np.asarray(gains[k]) for k in params}


def _check_params(net: Network, params) -> tuple[str, ...]:
    c = net.controller
    tunable = c.tunable_gains
    if params is None:
        return tuple(tunable)
    if isinstance(params, str):
        params = (params,)
    params = tuple(params)
    if not params:
        raise ValueError(f"params is empty; name at least one gain of {type(c).__name__}: {list(tunable)}.")
    for p in params:
        if p in c.setpoints:
            raise ValueError(f"params names {p!r}, a set point of {type(c).__name__}, not a gain; tunable gains are {list(tunable)}.")
        if p not in tunable:
            raise ValueError(f"params names {p!r}, but {type(c).__name__} has no such gain; tunable gains are {list(tunable)}.")
    if len(set(params)) != len(params):
        raise ValueError(f"params {list(params)} names a gain twice.")
    for p in params:
        if np.ndim(getattr(c, p)) == 3:
            raise ValueError(
                f"params names {p!r}, a matrix gain {tuple(np.shape(getattr(c, p)))}: tuning keeps every entry positive, "
                "which does not keep a matrix positive definite; tune a diagonal gain (N, n) instead."
            )
    return params

