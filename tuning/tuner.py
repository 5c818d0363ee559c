"""Gradient-based gain tuning through the jitted rollout: :func:`tune`, :class:`TuneResult`, :func:`load`.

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
well) and their costs compared: above ``refine_rtol`` (1%) the result says so and a
:class:`IntegrationAccuracyWarning` is issued.
"""

from __future__ import annotations

import json
import math
import sys
import warnings
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from netpbc._checks import float_dtype
from netpbc.network import Network
from . import bounds as _bounds
from . import checkpoint as _ckpt
from . import robust as _robust
from .optim import irprop_minus, lbfgs
from .objectives import (
    _effort_scale,
    _forward,
    check_effort_weight,
    check_objective,
    check_initial_storage,
    check_save_every,
    combine,
    digest,
    flatten_batch,
    horizon_steps,
    reference_network,
    rollout_terms,
)

_TRACES = {"value_and_grad": 0}


class IntegrationAccuracyWarning(UserWarning):
    """The cost changed by more than ``refine_rtol`` when re-simulated with ``dt/4``."""


class BoundWarning(UserWarning):
    """The cost has no minimiser inside the box (``effort_weight=0``): the tuned gains are the box's corner."""


OPTIMIZERS = ("irprop", "lbfgs")  #: the optimisers ``tune(optimizer=...)`` takes by name (``None``: "irprop")
BOUND_RTOL = 1e-3  #: a gain within this relative distance of a bound counts as on it (``TuneResult.at_bound``)
#: a gain without a lower bound that ends below this fraction of its start counts as on its lower bound, 0
VANISH_RATIO = 1e-3


def bound_flags(gains: dict, box: dict, rtol: float = BOUND_RTOL, initial: dict | None = None) -> dict[str, np.ndarray]:
    """``{gain: array of "lower" / "upper" / ""}`` (the gain's shape): which entries lie on their bound.

    An entry is on a bound when ``|log g - log bound| <= rtol`` (the parametrisation of
    :mod:`tuning.bounds` reaches a bound only asymptotically, so "on" means within ``rtol``).
    With ``initial`` (the starting gains), an entry without a lower bound (``low = 0``: positivity
    only) that ended below :data:`VANISH_RATIO` times its start is on its lower bound, 0: the cost
    fell as the gain vanished.
    """
    out = {}
    for k, g in gains.items():
        g = np.asarray(g, dtype=float)
        lo, hi = (np.broadcast_to(np.asarray(b, dtype=float), g.shape) for b in box[k])
        with np.errstate(divide="ignore", invalid="ignore"):
            at_lo = (lo > 0) & np.isfinite(lo) & (np.abs(np.log(g) - np.log(lo)) <= rtol)
            if initial is not None:
                g0 = np.broadcast_to(np.asarray(initial[k], dtype=float), g.shape)
                at_lo = at_lo | ((lo <= 0) & (g < VANISH_RATIO * g0))
            at_hi = np.isfinite(hi) & (np.abs(np.log(g) - np.log(hi)) <= rtol)
        flags = np.full(g.shape, "", dtype="<U5")
        flags[at_lo] = "lower"
        flags[at_hi] = "upper"
        out[k] = flags
    return out


def describe_bounds(flags: dict[str, np.ndarray]) -> str:
    """``"K (upper), K_zeta (upper)"``, or ``""`` when no gain is on a bound (per-agent gains: how many entries)."""
    parts = []
    for k, f in flags.items():
        for side in ("lower", "upper"):
            m = int(np.sum(f == side))
            if m:
                parts.append(f"{k} ({side}{'' if f.size == 1 else f', {m} of {f.size} entries'})")
    return ", ".join(parts)


def check_minimiser(objective, effort_weight: float, box: dict, params) -> None:
    """Refuse (ValueError) or warn (:class:`BoundWarning`) where the cost has no minimiser.

    With ``effort_weight = 0`` a built-in objective (``"storage"``, ``"tracking"``) only rewards
    faster decay, which larger gains give: the cost decreases towards the gains' upper bounds.
    With an infinite upper bound there is no minimiser at all (refused); with finite ones the
    result is the box's corner, set by the step-size rule, not by the cost (warned).
    """
    if effort_weight > 0 or callable(objective):
        return
    open_ = [k for k in params if not np.all(np.isfinite(np.asarray(box[k][1], dtype=float)))]
    if open_:
        raise ValueError(
            f"effort_weight = 0 with objective = {objective!r} and no upper bound on {open_}: the cost only rewards "
            "faster decay, which larger gains always give, so it has no minimiser (the gains would grow without "
            "limit). Use effort_weight > 0 (e.g. 1e-3) or give every tuned gain a finite upper bound (bounds=...)."
        )
    warnings.warn(
        f"effort_weight = 0 with objective = {objective!r}: the cost only rewards faster decay, so its minimum over the "
        "box is at the gains' upper bounds (the step-size rule), not at a minimiser of the cost. Use effort_weight > 0 "
        "(e.g. 1e-3) for an optimum that trades decay against torque.", BoundWarning, stacklevel=3)


def trace_count() -> int:
    """How many times tuning's ``value_and_grad`` rollout has been traced (compiled) in this process."""
    return _TRACES["value_and_grad"]


# ---------------------------------------------------------------------- compiled pieces
GRAD_MODES = ("auto", "forward", "reverse")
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


def _cost_fn(net, q0, v0, zeta0, dt, tau0, effort_weight, num_steps, save_every, objective, draws, apply_draw, k_risk):
    """``J(gains) -> (cost, (effort, S0, status, J_d))``: what :func:`_value_and_grad` differentiates."""
    def one(g, nw):
        obj, eff, S0, status = rollout_terms(nw.replace(**g), q0, v0, zeta0, dt, num_steps, save_every, objective)
        return combine(obj, eff, tau0, effort_weight), (eff, S0, status)

    def J(g):
        if draws is None:
            val, (eff, S0, status) = one(g, net)
            return val, (eff, S0, status, val[None])
        Jd, (eff, S0, status) = jax.vmap(lambda d: one(g, apply_draw(net, d)))(draws)
        return _robust.risk_measure(Jd, k_risk), (eff, S0, status, Jd)

    return J


@partial(jax.jit, static_argnames=("num_steps", "save_every", "objective", "apply_draw", "k_risk"))
def _design_costs(gains, net, q0, v0, zeta0, dt, tau0, effort_weight, num_steps, save_every, objective,
                  draws=None, apply_draw=None, k_risk=None):
    """``(S,)`` costs of ``S`` gain sets ``{name: (S, *shape)}``: one program, vmapped over the sets (no gradient)."""
    J = _cost_fn(net, q0, v0, zeta0, dt, tau0, effort_weight, num_steps, save_every, objective, draws, apply_draw, k_risk)
    return jax.vmap(lambda g: J(g)[0])(gains)


def start_design(gains0: dict, box: dict, starts: int, start_range: float, seed: int) -> dict[str, np.ndarray]:
    """``{gain: (S, *shape)}``: the starting gains, then ``S - 1`` points of a scrambled Sobol design.

    Every scalar entry ``g0`` of every tuned gain is one coordinate of the design, drawn uniformly
    (Sobol, ``scipy.stats.qmc``, scrambled with ``seed``) in log-gain over
    ``[max(low, g0 / start_range), min(high, g0 * start_range)]`` (the bounds in force, ``box``),
    kept a relative ``1e-6`` (of the log-width) off each end so every point is strictly inside the
    box. Point 0 is ``gains0`` itself.
    """
    from scipy.stats import qmc

    keys = list(gains0)
    flat0 = [np.ravel(np.asarray(gains0[k], dtype=float)) for k in keys]
    l0 = np.log(np.concatenate(flat0))
    lo = np.concatenate([np.broadcast_to(np.asarray(box[k][0], dtype=float), np.shape(gains0[k])).ravel() for k in keys])
    hi = np.concatenate([np.broadcast_to(np.asarray(box[k][1], dtype=float), np.shape(gains0[k])).ravel() for k in keys])
    with np.errstate(divide="ignore"):
        a = np.maximum(np.where(lo > 0, np.log(np.where(lo > 0, lo, 1.0)), -np.inf), l0 - math.log(start_range))
        b = np.minimum(np.where(np.isfinite(hi), np.log(np.where(np.isfinite(hi), hi, 1.0)), np.inf), l0 + math.log(start_range))
    X = np.empty((starts, l0.size))
    X[0] = l0
    if starts > 1:
        with warnings.catch_warnings():  # "balance properties" of a Sobol sample size that is not a power of 2
            warnings.simplefilter("ignore", UserWarning)
            u = qmc.Sobol(l0.size, scramble=True, seed=seed).random(starts - 1)
        X[1:] = a + np.clip(u, 1e-6, 1 - 1e-6) * (b - a)
    cuts = np.cumsum([0] + [f.size for f in flat0])
    return {k: np.exp(X[:, cuts[i]:cuts[i + 1]]).reshape((starts,) + np.shape(gains0[k])) for i, k in enumerate(keys)}


@partial(jax.jit, static_argnames=("num_steps", "save_every", "objective", "apply_draw", "k_risk", "forward"))
def _value_and_grad(gains, net, q0, v0, zeta0, dt, tau0, effort_weight, num_steps, save_every, objective,
                    draws=None, apply_draw=None, k_risk=None, forward=False):
    """``(J, dJ/dgains, (effort, S0, status, J_d))`` for gains ``{name: array}``; everything but sizes traced.

    ``forward``: the gradient by forward mode (``jax.jacfwd``: every scalar gain's tangent in one
    batched JVP of the rollout) instead of reverse mode; the same numbers to round-off.

    With ``draws`` (a PyTree with a leading draw axis D) the cost is the risk measure
    (:func:`tuning.robust.risk_measure`, the mean of the ``k_risk`` largest) of the per-draw costs
    ``J_d``, all draws vmapped in this one program; the aux values then carry the draw axis first.
    """
    _TRACES["value_and_grad"] += 1
    J = _cost_fn(net, q0, v0, zeta0, dt, tau0, effort_weight, num_steps, save_every, objective, draws, apply_draw, k_risk)
    if forward:
        def J_and_aux(g):  # jacfwd's aux must also carry the value, which jacfwd does not return
            val, aux = J(g)
            return val, (val, aux)

        grad, (val, aux) = jax.jacfwd(J_and_aux, has_aux=True)(gains)
        return val, grad, aux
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
                  dt: float = 1e-3, objective: str | Callable = "storage", effort_weight: float = 1e-3, *,
                  tau0: Any = None, zeta0: Any = None, save_every: int = 1, draws: Any = None, risk: str = "mean",
                  alpha: float = 0.2, apply_draw: Callable | None = None,
                  grad_mode: str = "auto") -> tuple[float, dict[str, np.ndarray]]:
    """``(J, {gain: dJ/d log gain})``: :func:`tuning.cost` and its gradient w.r.t. the log-gains.

    The compiled ``jax.value_and_grad`` rollout that :func:`tune` steps with (gains traced: one
    compilation per problem shape, whatever the gain values). Same arguments as :func:`tuning.cost`;
    ``params`` (default all gains) selects the gradient's entries. With ``draws`` (model draws,
    :func:`tuning.sample_models`): the robust cost, ``risk`` of the per-draw costs
    (:mod:`tuning.robust`), as :func:`tune` minimises it. ``grad_mode``: ``"auto"``, ``"forward"``
    or ``"reverse"`` (:func:`use_forward`).
    """
    params, objective, w, num_steps, save_every = _check_problem(net, params, objective, effort_weight, t_final, dt,
                                                                 save_every)
    rob = _robust_args(draws, risk, alpha, apply_draw)
    q0, v0, zeta0 = flatten_batch(net, q0, v0, zeta0)
    dtype = q0.dtype
    gains = {k: jnp.asarray(net.controller.gains[k], dtype) for k in params}
    rob["forward"] = use_forward(grad_mode, gains)
    dt_arr = jnp.asarray(dt, dtype)
    if tau0 is None:
        ref = reference_network(net)
        ref_gains = {k: jnp.asarray(ref.controller.gains[k], dtype) for k in params}
        tau0 = _effort_scale(ref, q0, v0, zeta0, dt, num_steps, save_every, evaluate=lambda: _value_and_grad(
            ref_gains, ref, q0, v0, zeta0, dt_arr, jnp.asarray(1.0, dtype), jnp.asarray(0.0, dtype),
            num_steps=num_steps, save_every=save_every, objective=objective, forward=rob["forward"])[2][0])
    J, g, _ = _value_and_grad(gains, net, q0, v0, zeta0, dt_arr, jnp.asarray(tau0, dtype), jnp.asarray(w, dtype),
                              num_steps=num_steps, save_every=save_every, objective=objective, **rob)
    return float(J), {k: np.asarray(g[k]) * np.asarray(gains[k]) for k in params}


def _robust_args(draws, risk, alpha, apply_draw) -> dict:
    """Validated ``{draws, apply_draw, k_risk}`` for :func:`_value_and_grad` (empty without draws)."""
    if draws is None:
        if risk != "mean":
            raise ValueError(f"risk = {risk!r} needs draws= (model draws, e.g. tuning.sample_models(...)); "
                             "without them the cost is the mean over the initial conditions.")
        return {}
    D = _robust.num_draws(draws)
    k = _robust.check_risk(risk, alpha, D)
    if apply_draw is not None and not callable(apply_draw):
        raise ValueError(f"apply_draw must be a callable (net, draw) -> Network, got {apply_draw!r}.")
    return {"draws": draws, "apply_draw": apply_draw or _robust.replace_model, "k_risk": k}


# ---------------------------------------------------------------------- results
@dataclass
class History:
    """Per-step record of a run (row 0: the initial gains).

    Attributes:
        step: ``(S,)`` step index (0 = initial evaluation).
        cost: ``(S,)`` training cost of the evaluated gains (NaN/inf for a rejected step).
        grad_norm: ``(S,)`` norm of the gradient w.r.t. the unconstrained parameters.
        accepted: ``(S,)`` the step was applied (False: non-finite cost or gradient, rejected).
        scale: ``(S,)`` step-size factor in force after the step (halved at each rejection).
        gains: ``{name: (S, *shape)}`` the evaluated gains (for a rejected step: the proposal).
    """

    step: np.ndarray
    cost: np.ndarray
    grad_norm: np.ndarray
    accepted: np.ndarray
    scale: np.ndarray
    gains: dict[str, np.ndarray]

    def __len__(self) -> int:
        return int(self.step.shape[0])

    def __getitem__(self, i: int) -> dict[str, Any]:
        """One step as a dict: ``{"step", "cost", "grad_norm", "accepted", "scale", "gains"}``."""
        return {"step": int(self.step[i]), "cost": float(self.cost[i]), "grad_norm": float(self.grad_norm[i]),
                "accepted": bool(self.accepted[i]), "scale": float(self.scale[i]),
                "gains": {k: v[i] for k, v in self.gains.items()}}

    @property
    def rejected(self) -> int:
        """Number of rejected steps."""
        return int(np.sum(~self.accepted))

    def as_dict(self) -> dict[str, np.ndarray]:
        """Flat ``{column: array}`` (gains as ``gain:<name>``), e.g. for ``pandas.DataFrame``."""
        out = {"step": self.step, "cost": self.cost, "grad_norm": self.grad_norm, "accepted": self.accepted, "scale": self.scale}
        for k, v in self.gains.items():
            out[f"gain:{k}"] = v if v.ndim == 1 else list(v)
        return out

    def __repr__(self) -> str:
        return f"History({len(self)} rows, {self.rejected} rejected, cost {self.cost[0]:.6g} -> {np.nanmin(np.where(self.accepted, self.cost, np.nan)):.6g})"


@dataclass
class TuneResult:
    """What :func:`tune` returns.

    Attributes:
        network: the network with the tuned gains (the best accepted iterate).
        gains: ``{name: array}`` tuned gains.
        initial_gains: ``{name: array}`` the starting gains.
        history: the per-step :class:`History`.
        initial_cost, final_cost: training cost (the mean over ``q0, v0``) at the initial / tuned gains.
        heldout_initial_cost, heldout_final_cost: the same on ``heldout`` (None without it).
        refinement: ``{"initial": {...}, "final": {...}}`` with ``cost_dt``, ``cost_dt4`` and
            ``rel_diff = |J(dt) - J(dt/4)| / |J(dt/4)|``, or None when skipped.
        refinement_ok: every ``rel_diff < refine_rtol`` (None when skipped).
        tau0: the torque normaliser used.
        bounds: ``{name: (low, high)}`` arrays in force.
        at_bound: ``{name: array of "lower" / "upper" / ""}`` (the gain's shape): which tuned
            entries ended on their bound (within ``BOUND_RTOL`` relative), a property.
        stop_reason: ``"completed"``, ``"non-finite"`` (too many rejections), ``"callback"``.
        message: a one-paragraph summary (also ``str(result)``).
        options: the problem's options (horizon, dt, objective, weight, ...).
        robust: with ``draws``: ``{"risk", "alpha", "draws", "k", "train": {"initial", "final"}
            (per-draw costs), "heldout": {"draws", "initial", "final", "initial_risk", "final_risk",
            "initial_conditions"} or None}``; None without draws.
        starts: with ``tune(starts=S > 1)``: ``{"cost": (S,), "gains": {name: (S, *shape)},
            "best": int}``, the design's costs and gains (point 0: the starting gains) and the
            point the optimiser started from (``history`` row 0); None otherwise.
        warmup: with ``tune(warmup_steps > 0)``: the warm-up run's own :class:`TuneResult` (on
            ``warmup_horizon``; its ``starts`` hold the design); ``history`` row 0 is its best
            gains on ``t_final``. None otherwise.
    """

    network: Network
    gains: dict[str, np.ndarray]
    initial_gains: dict[str, np.ndarray]
    history: History
    initial_cost: float
    final_cost: float
    heldout_initial_cost: float | None
    heldout_final_cost: float | None
    refinement: dict | None
    refinement_ok: bool | None
    tau0: float
    bounds: dict[str, tuple[np.ndarray, np.ndarray]]
    stop_reason: str
    message: str
    options: dict = field(default_factory=dict)
    robust: dict | None = None
    starts: dict | None = None
    warmup: "TuneResult | None" = None

    @property
    def at_bound(self) -> dict[str, np.ndarray]:
        """``{gain: array of "lower" / "upper" / ""}``: which tuned gains (entries) ended on a bound of the box.

        A gain on its upper bound sits where the step-size rule (or ``bounds=``) put the wall, not
        at a minimum of the cost: the cost still decreases there (docs/TUNING.md, "On a bound")."""
        return bound_flags(self.gains, self.bounds, initial=self.initial_gains)

    @property
    def ratio(self) -> float:
        """``final_cost / initial_cost`` on the training batch."""
        return self.final_cost / self.initial_cost

    @property
    def heldout_ratio(self) -> float | None:
        """``heldout_final_cost / heldout_initial_cost`` (None without a held-out batch)."""
        if self.heldout_initial_cost is None:
            return None
        return self.heldout_final_cost / self.heldout_initial_cost

    @property
    def num_steps(self) -> int:
        """Steps attempted (accepted + rejected)."""
        return len(self.history) - 1

    def __str__(self) -> str:
        return self.message

    def __repr__(self) -> str:
        g = ", ".join(f"{k}={_fmt_gain(v)}" for k, v in self.gains.items())
        return f"TuneResult({g}; cost {self.initial_cost:.6g} -> {self.final_cost:.6g}, {self.stop_reason})"

    def save(self, path: str | Path, scenario=None, law: str | None = None) -> Path:
        """Write the result to ``path`` (``.npz`` of plain arrays with a JSON header,
        :func:`netpbc.io.save_tuning`; never a pickle): gains, history, costs, options, and, with
        ``scenario`` (a :class:`~netpbc.scenario.Scenario` or its file), the scenario text, so that
        :func:`load` rebuilds the tuned network from it (``law``: its name in the file)."""
        from netpbc.io import save_tuning

        return save_tuning(path, self, scenario=scenario, law=law)


def load(path: str | Path, net: Network | None = None) -> TuneResult:
    """Read a :class:`TuneResult` written by :meth:`TuneResult.save` (never unpickles).

    Args:
        path: the file.
        net: a network of the same structure; the tuned gains are put into it. Needed when the
            file embeds no scenario (a result saved without ``scenario=``).

    Raises:
        ValueError: the file is not a tuning result (:class:`netpbc.io.ResultFormatError`; an
            older file with a pickled network is refused, with the fix), or it embeds no
            scenario and ``net`` is missing.
    """
    from netpbc import io

    saved = io.load(path)
    if saved.kind != "tuning":
        raise io.ResultFormatError(f"{path} is a {saved.kind} result, not a tuning result; checkpoints are resumed by "
                                   "tune(checkpoint=...).")
    if net is None and not saved.header.get("scenario"):
        raise ValueError(f"{path} embeds no scenario to rebuild the network from; pass load(path, net=<network>) "
                         "(or save with TuneResult.save(path, scenario=...)).")
    return saved.tuning(net)


def _fmt_gain(v) -> str:
    a = np.asarray(v)
    return f"{float(a):.4g}" if a.size == 1 else f"<{a.shape} {a.min():.3g}..{a.max():.3g}>"


# ---------------------------------------------------------------------- helpers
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


def _raw_key(seed: int) -> np.ndarray:
    """``jax.random.PRNGKey(seed)`` (threefry raw key data) built in numpy."""
    return np.array([(seed >> 32) & 0xFFFFFFFF, seed & 0xFFFFFFFF], dtype=np.uint32)


def _norm(tree) -> float:
    return float(np.sqrt(sum(float(np.sum(np.asarray(v, dtype=float) ** 2)) for v in tree.values())))


def _finite(J, grad) -> bool:
    return bool(np.isfinite(float(J))) and all(bool(np.all(np.isfinite(v))) for v in grad.values())


def _objective_id(objective) -> str:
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


class _State(NamedTuple):
    """Everything a step needs; replaced in one assignment per step, so a Ctrl-C never splits it."""

    theta: dict
    opt_state: Any
    grad: dict
    cost: float
    best_theta: dict
    best_cost: float
    best_step: int
    scale: float
    fails: int
    key: Any
    step: int
    rows: tuple
    stop_reason: str | None
    starts: dict | None = None  # the start design: {"cost": (S,), "gains": {k: (S, ...)}, "best": int}


def _write_checkpoint(path: Path, st: _State, params, problem, problem_hash, options) -> None:
    arrays = {f"theta/{k}": np.asarray(v) for k, v in st.theta.items()}
    arrays.update({f"grad/{k}": np.asarray(v) for k, v in st.grad.items()})
    arrays.update({f"best_theta/{k}": np.asarray(v) for k, v in st.best_theta.items()})
    leaves = jax.tree_util.tree_leaves(st.opt_state)
    arrays.update({f"opt/{i}": np.asarray(v) for i, v in enumerate(leaves)})
    arrays["key"] = np.asarray(st.key)
    arrays["scalars"] = np.array([st.scale, st.fails, st.cost, st.best_cost, st.best_step], dtype=np.float64)
    rows = st.rows
    arrays["hist/step"] = np.array([r["step"] for r in rows], dtype=np.int64)
    arrays["hist/cost"] = np.array([r["cost"] for r in rows], dtype=np.float64)
    arrays["hist/grad_norm"] = np.array([r["grad_norm"] for r in rows], dtype=np.float64)
    arrays["hist/accepted"] = np.array([r["accepted"] for r in rows], dtype=bool)
    arrays["hist/scale"] = np.array([r["scale"] for r in rows], dtype=np.float64)
    for k in params:
        arrays[f"hist/gains/{k}"] = np.stack([np.asarray(r["gains"][k]) for r in rows])
    if st.starts is not None:
        arrays["starts/cost"] = np.asarray(st.starts["cost"], dtype=np.float64)
        arrays["starts/best"] = np.asarray(st.starts["best"], dtype=np.int64)
        arrays.update({f"starts/gains/{k}": np.asarray(st.starts["gains"][k]) for k in params})
    meta = {"problem_hash": problem_hash, "problem": problem, "step": int(st.step), "stop_reason": st.stop_reason,
            "params": list(params), "opt_leaves": len(leaves), "options": options}
    _ckpt.save(path, meta, arrays)


def _resume(path: Path, problem: dict, problem_hash: str, opt_def, params) -> _State:
    meta, arrays = _ckpt.load(path)
    if meta.get("problem_hash") != problem_hash:
        raise ValueError(
            f"checkpoint {path} belongs to a different problem: {_ckpt.describe_mismatch(meta.get('problem', {}), problem)} "
            "changed. It was not loaded; delete it, or pass another checkpoint path to start afresh."
        )
    n_opt = int(meta["opt_leaves"])
    if n_opt != opt_def.num_leaves:
        raise ValueError(f"checkpoint {path}: its optimiser state has {n_opt} leaves, the optimiser's has {opt_def.num_leaves}.")
    scale, fails, cur, best, best_step = (float(x) for x in arrays["scalars"])
    hg = _ckpt.group(arrays, "hist/gains")
    rows = tuple(
        {"step": int(arrays["hist/step"][i]), "cost": float(arrays["hist/cost"][i]),
         "grad_norm": float(arrays["hist/grad_norm"][i]), "accepted": bool(arrays["hist/accepted"][i]),
         "scale": float(arrays["hist/scale"][i]), "gains": {k: hg[k][i] for k in params}}
        for i in range(arrays["hist/step"].shape[0])
    )
    reason = meta.get("stop_reason")
    return _State(
        theta=_ckpt.group(arrays, "theta"),
        opt_state=jax.tree_util.tree_unflatten(opt_def, [jnp.asarray(arrays[f"opt/{i}"]) for i in range(n_opt)]),
        grad=_ckpt.group(arrays, "grad"),
        cost=cur, best_theta=_ckpt.group(arrays, "best_theta"),
        best_cost=best, best_step=int(best_step), scale=scale, fails=int(fails), key=arrays["key"],
        step=int(meta["step"]), rows=rows,
        stop_reason=reason if reason == "non-finite" else None,  # "completed"/"callback" may continue with more steps
        starts=None if "starts/cost" not in arrays else {
            "cost": arrays["starts/cost"], "best": int(arrays["starts/best"]), "gains": _ckpt.group(arrays, "starts/gains")},
    )


# ---------------------------------------------------------------------- tune
def tune(
    net: Network,
    q0: Any,
    v0: Any,
    params: tuple[str, ...] | None = None,
    t_final: float = 5.0,
    dt: float = 1e-3,
    objective: str | Callable = "storage",
    effort_weight: float = 1e-3,
    steps: int = 200,
    optimizer: Any = None,
    bounds: Any = None,
    checkpoint: str | Path | None = None,
    progress: bool = True,
    seed: int = 0,
    *,
    heldout: tuple[Any, Any] | None = None,
    tau0: float | None = None,
    zeta0: Any = None,
    save_every: int = 1,
    learning_rate: float = 0.2,
    minibatch: int | None = None,
    max_failures: int = 8,
    checkpoint_every: int = 10,
    callback: Callable[[dict], Any] | None = None,
    refine: bool = True,
    refine_rtol: float = 0.01,
    margin: float = _bounds.RATE_MARGIN,
    draws: Any = None,
    risk: str = "mean",
    alpha: float = 0.2,
    apply_draw: Callable | None = None,
    heldout_draws: Any = None,
    grad_mode: str = "auto",
    starts: int = 1,
    start_range: float = 20.0,
    warmup_horizon: float | None = None,
    warmup_steps: int = 0,
    warmup_batch: int | None = None,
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
        optimizer: an ``optax`` gradient transformation acting on the unconstrained parameters
            (``~ log gains``; its ``update`` also gets ``value=`` the cost, for line searches), or a
            name: ``"irprop"`` (= None, the default :func:`default_optimizer`: iRprop- on the full
            batch, ``optax.adam(learning_rate / 4)`` with ``minibatch``) or ``"lbfgs"``
            (:func:`tuning.optim.lbfgs`: L-BFGS with a backtracking line search, each trial point one
            step; full batch only; fewer rollouts on many-parameter problems, e.g. per-agent gains).
        bounds: None (default rule: ``dt * fastest rate <= margin``), ``(low, high)`` for every
            tuned gain, or ``{gain: (low, high)}``; ``None`` entries take the default, see
            :mod:`tuning.bounds`.
        checkpoint: path of a checkpoint file: written every ``checkpoint_every`` steps, at the end
            and on Ctrl-C; an existing one of the same problem is resumed (bit-identically),
            one of another problem is refused.
        progress: show a tqdm bar with the current cost.
        seed: PRNG seed (used for ``minibatch`` sampling).
        heldout: ``(q0, v0)`` of a held-out batch: its cost before and after is reported.
        tau0: effort normaliser (default: RMS torque under the reference gains, see :mod:`tuning.objectives`).
        zeta0: initial edge state for laws with one.
        save_every: quadrature points every ``save_every`` steps (default every step).
        learning_rate: initial step of the default optimiser, in log-gain (0.2: about 22% per step).
        minibatch: sample this many initial conditions per step (None: the full batch).
        max_failures: consecutive rejected steps before stopping.
        checkpoint_every: steps between checkpoint writes.
        callback: called after every step with ``{"step", "cost", "grad_norm", "gains", "accepted",
            "scale"}``; return True to stop.
        refine: run the dt/4 check at the end.
        refine_rtol: tolerance of the dt/4 check (relative cost difference).
        margin: ``dt * fastest rate`` the default bounds allow.
        draws: robust tuning: model draws with a leading axis ``D`` (:func:`tuning.sample_models`;
            any PyTree with ``apply_draw``); the cost is ``risk`` over the per-draw costs, all draws
            in one vmapped program (:mod:`tuning.robust`). The bounds, ``tau0`` and the dt/4 check
            use the nominal network.
        risk: ``"mean"``, ``"cvar"`` (the mean of the worst ``ceil(alpha D)`` draws) or ``"worst"``.
        alpha: CVaR's level in (0, 1].
        apply_draw: ``(net, draw) -> Network`` (default: replace the model); the hook for other
            perturbations (effects).
        heldout_draws: draws never trained on: the risk (and per-draw costs) before and after on them
            (on the ``heldout`` initial conditions when given, else the training ones) is reported
            in ``result.robust``.
        grad_mode: ``"auto"`` (default: forward mode for at most :data:`FORWARD_MAX_PARAMS`
            scalar gains, reverse mode above), ``"forward"`` or ``"reverse"`` (:func:`use_forward`);
            the same gradient to round-off.
        starts: a global phase for multimodal costs: with ``S > 1`` the cost is first evaluated
            (forward only, on the full batch) at ``S`` points, the starting gains and ``S - 1``
            points of a scrambled Sobol design in the log-box (:func:`start_design`, seeded by
            ``seed``), all in one program vmapped over the gain sets (``S`` rollouts of the
            batch); the optimiser then starts from the cheapest. ``1`` (default): no design.
            The design is in ``result.starts``, checkpointed and part of the problem hash.
        start_range: the design's box: each entry ``g0`` of the starting gains in
            ``[g0 / start_range, g0 * start_range]``, intersected with its bounds (default 20).
        warmup_horizon, warmup_steps: a horizon continuation: first ``warmup_steps`` steps of the
            same tuner on the shorter horizon ``warmup_horizon`` (s, a whole number of ``dt``
            steps below ``t_final``; rollouts cost about ``warmup_horizon / t_final`` of the
            full ones), with the same bounds and ``tau0``, then ``steps`` steps on ``t_final``
            from its best gains. ``starts`` applies to the warm-up. Its result is
            ``result.warmup``; with ``checkpoint`` it has its own file (``<checkpoint>.warmup``).
        warmup_batch: with ``warmup_steps``: the warm-up runs on this many of the training initial
            conditions (a subset drawn without replacement, seeded by ``seed``; ``None``, the
            default: all ``B``); its rollouts then cost about ``warmup_batch / B`` of the full
            batch's too. The main run always uses the whole batch.

    Returns:
        A :class:`TuneResult`.

    Raises:
        ValueError: before any rollout, for bad arguments (each message names the argument, its
            value and the fix), starting gains outside their bounds, a non-finite initial cost,
            or a checkpoint of a different problem.
    """
    # ------------------------------------------------------------ validate (before tracing)
    params, objective, w, num_steps, save_every = _check_problem(net, params, objective, effort_weight, t_final, dt,
                                                                 save_every)
    for name, val, lo in (("steps", steps, 0), ("max_failures", max_failures, 1), ("checkpoint_every", checkpoint_every, 1), ("seed", seed, None)):
        if isinstance(val, bool) or not isinstance(val, (int, np.integer)) or (lo is not None and val < lo):
            raise ValueError(f"{name} must be an integer{'' if lo is None else f' >= {lo}'}, got {val!r}.")
    if not (isinstance(refine_rtol, (int, float)) and refine_rtol > 0):
        raise ValueError(f"refine_rtol must be a positive number, got {refine_rtol!r}.")
    if not (isinstance(margin, (int, float)) and 0 < margin < _bounds.RK4_REAL_LIMIT):
        raise ValueError(f"margin must be in (0, {_bounds.RK4_REAL_LIMIT:.3f}) (RK4's real-axis limit), got {margin!r}.")
    named_opt = optimizer if isinstance(optimizer, str) else None
    if named_opt is not None and named_opt not in OPTIMIZERS:
        raise ValueError(f"optimizer must be an optax GradientTransformation (e.g. optax.adam(0.05)), None (the default, "
                         f"iRprop-) or one of the names {list(OPTIMIZERS)}; got {optimizer!r}.")
    default_opt = optimizer is None or named_opt is not None
    if default_opt:
        if not (isinstance(learning_rate, (int, float)) and learning_rate > 0 and math.isfinite(learning_rate)):
            raise ValueError(f"learning_rate must be a positive number, got {learning_rate!r}.")
    elif not (hasattr(optimizer, "init") and hasattr(optimizer, "update")):
        raise ValueError(f"optimizer must be an optax GradientTransformation (e.g. optax.adam(0.05)), got {type(optimizer).__name__}.")
    if callback is not None and not callable(callback):
        raise ValueError(f"callback must be callable, got {callback!r}.")
    if isinstance(starts, bool) or not isinstance(starts, (int, np.integer)) or starts < 1:
        raise ValueError(f"starts must be an integer >= 1 (1: start at the network's gains only), got {starts!r}.")
    if isinstance(start_range, bool) or not isinstance(start_range, (int, float)) or not 1 < start_range < math.inf:
        raise ValueError(f"start_range must be a finite number > 1 (the design spans g0 / start_range .. g0 * "
                         f"start_range), got {start_range!r}.")
    if isinstance(warmup_steps, bool) or not isinstance(warmup_steps, (int, np.integer)) or warmup_steps < 0:
        raise ValueError(f"warmup_steps must be an integer >= 0 (0: no warm-up), got {warmup_steps!r}.")
    if warmup_steps:
        if warmup_horizon is None or not (isinstance(warmup_horizon, (int, float)) and 0 < warmup_horizon < t_final):
            raise ValueError(f"warmup_horizon must be a horizon in (0, t_final = {t_final:g}) s with warmup_steps = "
                             f"{warmup_steps}, got {warmup_horizon!r}; e.g. warmup_horizon = t_final / 3.")
        check_save_every(save_every, horizon_steps(warmup_horizon, dt))  # whole steps of dt, divisible by save_every
    q0, v0, zeta0 = flatten_batch(net, q0, v0, zeta0)
    B = int(q0.shape[0])
    if warmup_batch is not None:
        if not warmup_steps:
            raise ValueError(f"warmup_batch = {warmup_batch!r} needs warmup_steps > 0 (it sizes the warm-up's batch); "
                             f"drop it or set warmup_steps and warmup_horizon.")
        if isinstance(warmup_batch, bool) or not isinstance(warmup_batch, (int, np.integer)) or not 1 <= warmup_batch <= B:
            raise ValueError(f"warmup_batch must be an integer in 1..{B} (the batch size) or None (all), got {warmup_batch!r}.")
        warmup_batch = None if warmup_batch == B else int(warmup_batch)
    if minibatch is not None:
        if isinstance(minibatch, bool) or not isinstance(minibatch, (int, np.integer)) or not 1 <= minibatch <= B:
            raise ValueError(f"minibatch must be an integer in 1..{B} (the batch size) or None, got {minibatch!r}.")
        minibatch = None if minibatch == B else int(minibatch)
    if named_opt == "lbfgs" and minibatch is not None:
        raise ValueError(f"optimizer='lbfgs' needs exact full-batch costs (its line search compares them), but "
                         f"minibatch = {minibatch}; use minibatch=None or the default optimiser.")
    if default_opt:
        optimizer = default_optimizer(learning_rate, stochastic=minibatch is not None, kind=named_opt or "irprop")
    if heldout is not None:
        if not (isinstance(heldout, (tuple, list)) and len(heldout) == 2):
            raise ValueError("heldout must be a pair (q0, v0) of held-out initial conditions (B', N, n).")
        hq0, hv0, _ = flatten_batch(net, heldout[0], heldout[1])
    if tau0 is not None and not (np.ndim(tau0) == 0 and math.isfinite(float(tau0)) and float(tau0) > 0):
        raise ValueError(f"tau0 must be a positive finite number (a torque scale), got {tau0!r}.")
    rob = _robust_args(draws, risk, alpha, apply_draw)
    rob_h = None
    if heldout_draws is not None:
        if draws is None:
            raise ValueError("heldout_draws needs draws= (the training draws); pass both, e.g. from tuning.sample_models.")
        rob_h = _robust_args(heldout_draws, risk, alpha, apply_draw)
    box = _bounds.resolve_bounds(net, params, bounds, dt, q0, margin)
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

    fwd_mode = use_forward(grad_mode, initial_gains)

    def vg(gains, qa=q0, va=v0, za=zeta0, robust=rob):
        return _value_and_grad({k: jnp.asarray(v, dtype) for k, v in gains.items()}, net, qa, va, za, dt_arr,
                               tau0_arr, w_arr, num_steps=num_steps, save_every=save_every, objective=objective,
                               forward=fwd_mode, **robust)

    # ------------------------------------------------------------ tau0 (fixed, gain-independent)
    if tau0 is None:
        ref = reference_network(net)
        ref_gains = {k: jnp.asarray(ref.controller.gains[k], dtype) for k in params}

        def ref_effort():
            return _value_and_grad(ref_gains, ref, q0, v0, zeta0, dt_arr, jnp.asarray(1.0, dtype), jnp.asarray(0.0, dtype),
                                   num_steps=num_steps, save_every=save_every, objective=objective, forward=fwd_mode)[2][0]

        tau0_val = float(_effort_scale(ref, q0, v0, zeta0, dt, num_steps, save_every, evaluate=ref_effort))
    else:
        tau0_val = float(tau0)
    tau0_arr = jnp.asarray(tau0_val, dtype)

    # ------------------------------------------------------------ horizon continuation: the warm-up run
    warm = None
    if warmup_steps:
        wq0, wv0, wz0 = q0, v0, zeta0
        if warmup_batch is not None:  # a seeded subset of the training batch, in its order
            pick = np.sort(np.random.default_rng(seed).choice(B, warmup_batch, replace=False))
            wq0, wv0 = q0[pick], v0[pick]
            wz0 = None if zeta0 is None else jax.tree_util.tree_map(lambda z: z[pick], zeta0)
        warm = tune(net, wq0, wv0, params, warmup_horizon, dt, objective, w, warmup_steps, optimizer, box,
                    None if checkpoint is None else Path(str(checkpoint) + ".warmup"), progress, seed, tau0=tau0_val,
                    zeta0=wz0, save_every=save_every, minibatch=None if minibatch is None else min(minibatch, len(wq0)),
                    max_failures=max_failures,
                    checkpoint_every=checkpoint_every, refine=False, margin=margin, draws=draws, risk=risk, alpha=alpha,
                    apply_draw=apply_draw, grad_mode=grad_mode, starts=starts, start_range=start_range)
        theta0 = {k: _bounds.gain_to_theta(np.asarray(warm.gains[k]), *box[k]).astype(npdt) for k in params}

    # ------------------------------------------------------------ problem hash (steps, progress, heldout excluded)
    opt_state0 = optimizer.init({k: jnp.asarray(v) for k, v in theta0.items()})
    opt_leaves0, opt_def = jax.tree_util.tree_flatten(opt_state0)
    options = {
        "params": list(params), "t_final": float(t_final), "dt": float(dt), "objective": _objective_id(objective),
        "effort_weight": w, "tau0": "auto" if tau0 is None else tau0_val, "save_every": save_every, "minibatch": minibatch, "seed": int(seed),
        "max_failures": int(max_failures), "margin": float(margin), "dtype": npdt.str,
        "grad": "forward" if fwd_mode else "reverse",
        "optimizer": (f"default({named_opt or ('adam' if minibatch is not None else 'irprop-')}, learning_rate={float(learning_rate):g})"
                      if default_opt else type(optimizer).__name__),
    }
    if starts > 1:  # (absent for one start: the hashes of earlier checkpoints stay valid)
        options.update(starts=int(starts), start_range=float(start_range))
    if warm is not None:
        options.update(warmup_horizon=float(warmup_horizon), warmup_steps=int(warmup_steps))
        if warmup_batch is not None:  # (absent for the whole batch: earlier checkpoints' hashes stay valid)
            options.update(warmup_batch=int(warmup_batch))
    if draws is not None:
        options.update(risk=risk, alpha=float(alpha) if risk == "cvar" else None, draws=int(_robust.num_draws(draws)),
                       apply_draw=_objective_id(rob["apply_draw"]))
    problem = {
        "network": digest(net) if draws is None else digest((net, draws)),
        "initial_state": digest((q0, v0, zeta0)),
        "options": digest((json.dumps(options, sort_keys=True), {k: box[k] for k in params}, str(opt_def), opt_leaves0)),
    }
    problem_hash = digest(json.dumps(problem, sort_keys=True))

    # ------------------------------------------------------------ state: fresh or resumed
    ckpt_path = Path(checkpoint) if checkpoint is not None else None
    resumed_from = None
    if ckpt_path is not None and ckpt_path.exists():
        st = _resume(ckpt_path, problem, problem_hash, opt_def, params)
        resumed_from = st.step
    else:
        design, theta_s, opt_state_s = None, theta0, opt_state0
        start_gains = initial_gains if warm is None else {k: np.asarray(warm.gains[k]) for k in params}
        if starts > 1 and warm is None:  # the global phase: S forward rollouts of the batch in one vmapped program
            cand = start_design(initial_gains, box, int(starts), float(start_range), int(seed))
            Jd = np.asarray(_design_costs({k: jnp.asarray(v, dtype) for k, v in cand.items()}, net, q0, v0, zeta0, dt_arr,
                                          tau0_arr, w_arr, num_steps=num_steps, save_every=save_every, objective=objective,
                                          **rob), dtype=np.float64)
            b = int(np.argmin(np.where(np.isfinite(Jd), Jd, np.inf)))
            design = {"cost": Jd, "gains": {k: cand[k].astype(npdt) for k in params}, "best": b}
            if b:
                start_gains = {k: design["gains"][k][b] for k in params}
                theta_s = {k: _bounds.gain_to_theta(start_gains[k], *box[k]).astype(npdt) for k in params}
                opt_state_s = optimizer.init({k: jnp.asarray(v) for k, v in theta_s.items()})
        J0, gg0, (_, _, st0, _) = vg(start_gains)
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
        st = _State(theta=theta_s, opt_state=opt_state_s, grad=grad0, cost=float(J0), best_theta=theta_s,
                    best_cost=float(J0), best_step=0, scale=1.0, fails=0, key=_raw_key(int(seed)),
                    step=0, rows=(row0,), stop_reason=None, starts=design)

    propose = _proposer(optimizer)

    def snapshot(s: _State) -> None:
        if ckpt_path is not None:
            _write_checkpoint(ckpt_path, s, params, problem, problem_hash, options)

    # ------------------------------------------------------------ the loop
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
            if ckpt_path is not None and (step % checkpoint_every == 0 or st.stop_reason is not None):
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
    rows = st.rows
    hist = History(
        step=np.array([r["step"] for r in rows], dtype=np.int64),
        cost=np.array([r["cost"] for r in rows], dtype=np.float64),
        grad_norm=np.array([r["grad_norm"] for r in rows], dtype=np.float64),
        accepted=np.array([r["accepted"] for r in rows], dtype=bool),
        scale=np.array([r["scale"] for r in rows], dtype=np.float64),
        gains={k: np.stack([np.asarray(r["gains"][k]) for r in rows]) for k in params},
    )
    best_row = int(np.flatnonzero(hist.step == st.best_step)[0])
    gains_best = {k: hist.gains[k][best_row] for k in params}
    initial_cost, final_cost = float(hist.cost[0]), float(hist.cost[best_row])
    if st.starts is not None:  # row 0 is the design's best point; the initial cost is the starting gains' (point 0)
        initial_cost = float(st.starts["cost"][0])
    if warm is not None and minibatch is None:  # row 0 is the warm-up's result: the network's own cost on t_final
        initial_cost = float(vg(initial_gains)[0])
    if minibatch is not None:  # the history holds minibatch costs: evaluate both on the full batch
        initial_cost, final_cost = float(vg(initial_gains)[0]), float(vg(gains_best)[0])
    tuned = net.replace(**{k: jnp.asarray(v) for k, v in gains_best.items()})

    def forward(nw, qa, va, za, dt_, steps_):
        return _forward(nw, qa, va, za, jnp.asarray(dt_, dtype), tau0_arr, w_arr, num_steps=steps_,
                        save_every=save_every, objective=objective)

    h_init = h_final = None
    robust = None
    if draws is not None:
        def per_draw(gains_, qa, va, za, r):
            _, _, aux = vg(gains_, qa, va, za, robust=r)
            return np.asarray(aux[3], dtype=float)

        k = rob["k_risk"]
        robust = {"risk": risk, "alpha": float(alpha) if risk == "cvar" else None, "draws": _robust.num_draws(draws),
                  "k": k, "train": {"initial": per_draw(initial_gains, q0, v0, zeta0, rob).tolist(),
                                    "final": per_draw(gains_best, q0, v0, zeta0, rob).tolist()}, "heldout": None}
        if rob_h is not None:
            qa, va, za = (hq0, hv0, None) if heldout is not None else (q0, v0, zeta0)
            Ji, Jf = per_draw(initial_gains, qa, va, za, rob_h), per_draw(gains_best, qa, va, za, rob_h)
            kh = rob_h["k_risk"]
            robust["heldout"] = {"draws": int(Ji.shape[0]), "k": kh, "initial": Ji.tolist(), "final": Jf.tolist(),
                                 "initial_risk": _robust.risk_of(Ji, kh), "final_risk": _robust.risk_of(Jf, kh),
                                 "initial_conditions": "heldout" if heldout is not None else "training"}
    if heldout is not None and draws is not None:  # the held-out initial conditions, over the training draws
        h_init, h_final = float(vg(initial_gains, hq0, hv0, None)[0]), float(vg(gains_best, hq0, hv0, None)[0])
    elif heldout is not None:
        if hq0.shape[0] == (B if minibatch is None else minibatch) and minibatch is None:
            h_init, h_final = float(vg(initial_gains, hq0, hv0, None)[0]), float(vg(gains_best, hq0, hv0, None)[0])
        else:
            h_init = float(forward(net, hq0, hv0, None, dt, num_steps).cost)
            h_final = float(forward(tuned, hq0, hv0, None, dt, num_steps).cost)

    refinement = refinement_ok = None
    if refine:
        refinement = {}
        for label, nw, Jdt in (("initial", net, initial_cost), ("final", tuned, final_cost)):
            J4 = float(forward(nw, q0, v0, zeta0, float(dt) / 4, 4 * num_steps).cost)
            rel = abs(Jdt - J4) / abs(J4) if J4 != 0 else abs(Jdt - J4)
            refinement[label] = {"cost_dt": Jdt, "cost_dt4": J4, "rel_diff": rel}
        refinement_ok = all(math.isfinite(r["rel_diff"]) and r["rel_diff"] < refine_rtol for r in refinement.values())

    stop_reason = st.stop_reason
    parts = [f"{stop_reason} after {len(hist) - 1} steps ({hist.rejected} rejected)"]
    if resumed_from is not None:
        parts[0] += f", resumed from step {resumed_from}"
    parts.append(f"training cost {initial_cost:.6g} -> {final_cost:.6g} (x{final_cost / initial_cost:.3f}, best at step {st.best_step})")
    if robust is not None:
        parts[-1] += f" ({_robust.describe(risk, alpha, robust['draws'], robust['k'])})"
    if warm is not None:
        parts.append(f"after a warm-up of {warm.num_steps} steps on t_final = {float(warmup_horizon):g} s (cost there "
                     f"{warm.initial_cost:.6g} -> {warm.final_cost:.6g})")
    if st.starts is not None:
        sc = np.asarray(st.starts["cost"])
        parts.append(f"started from design point {st.starts['best']} of {sc.size} (cost {sc[st.starts['best']]:.6g}; "
                     f"{int(np.sum(~np.isfinite(sc)))} non-finite)")
    if h_init is not None:
        parts.append(f"held-out cost {h_init:.6g} -> {h_final:.6g} (x{h_final / h_init:.3f})")
    if robust is not None and robust["heldout"] is not None:
        hd = robust["heldout"]
        parts.append(f"on {hd['draws']} held-out model draws ({hd['initial_conditions']} initial conditions): "
                     f"{risk} {hd['initial_risk']:.6g} -> {hd['final_risk']:.6g} (x{hd['final_risk'] / hd['initial_risk']:.3f})")
    if stop_reason == "non-finite":
        parts.append(f"stopped: {max_failures} consecutive steps gave a non-finite cost or gradient (step size now "
                     f"x{st.scale:g}); the best gains so far are returned. Tighten bounds or lower the learning rate")
    flags_best = bound_flags(gains_best, box, initial=initial_gains)
    on_bound = describe_bounds(flags_best)
    if on_bound:
        parts.append(f"on a bound: {on_bound} (the cost still decreases there: the box, not the cost, set "
                     "these gains; see result.at_bound)")
    vanished = [k for k in params if np.any((flags_best[k] == "lower") & (np.broadcast_to(box[k][0], np.shape(flags_best[k])) <= 0))]
    if vanished:
        parts.append(f"{vanished} fell below {VANISH_RATIO:g} of the start with no lower bound: the cost decreases as they "
                     "vanish, so it has no minimiser along them (a degenerate objective, e.g. one whose metric the gains "
                     "weigh: objective='storage_own'); give them a lower bound (bounds=) or change the objective")
    if refinement is not None:
        worst = max(r["rel_diff"] for r in refinement.values())
        if refinement_ok:
            parts.append(f"dt/4 check passed (max relative cost difference {worst:.2g} < {refine_rtol:g})")
        else:
            parts.append(f"dt/4 check FAILED: re-simulated with dt/4 the cost moves by {worst:.2g} (>= {refine_rtol:g}); "
                         "the tuned cost is not resolved by this dt: use a smaller dt or tighter bounds")
    message = "tune: " + "; ".join(parts) + "."
    if refinement_ok is False:
        warnings.warn(message, IntegrationAccuracyWarning, stacklevel=2)
    if stop_reason == "non-finite":
        warnings.warn(message, RuntimeWarning, stacklevel=2)
    if vanished:
        warnings.warn(message, BoundWarning, stacklevel=2)
    return TuneResult(
        network=tuned, gains=gains_best, initial_gains=initial_gains, history=hist, initial_cost=initial_cost,
        final_cost=final_cost, heldout_initial_cost=h_init, heldout_final_cost=h_final, refinement=refinement,
        refinement_ok=refinement_ok, tau0=tau0_val, bounds=box, stop_reason=stop_reason, message=message,
        options=dict(options, steps=int(steps), best_step=int(st.best_step), resumed_from=resumed_from),
        robust=robust, warmup=warm, starts=None if st.starts is None else {
            "cost": np.asarray(st.starts["cost"]), "best": int(st.starts["best"]),
            "gains": {k: np.asarray(v) for k, v in st.starts["gains"].items()}},
    )
