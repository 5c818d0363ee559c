"""Tuning objectives: well-posed costs of a closed loop, differentiable in its gains.

With the horizon ``T = t_final``, saved times ``t_0 = 0 < t_1 < ... < t_m = T`` (spacing
``h = save_every * dt``) and the batch of initial conditions ``b = 1..B``, every objective is::

    J = mean_b [ J_obj,b ]  +  effort_weight * mean_b [ (1/T) int_0^T |tau_b(t)|^2 dt ] / tau0^2

``"storage"``   ``J_obj = (1/T) int_0^T S(t) / S(0) dt``: the decay of the law's tuning storage
                (:meth:`Controller.tuning_storage`: ``S`` itself, Cor. 1's cascade storage) along the
                tuned network's trajectory, **weighed by the law's reference gains**
                (:func:`metric_network`; docs/THEORY.md, "What the paper leaves open": ``int S dt``
                alone is minimised by shrinking the gains, ``S/S(0)`` in the tuned gains' own metric
                by shrinking some agents' ``Pi``, which removes their position error from ``S``).
``"storage_own"`` the same in the tuned gains' own metric, to compare: that metric moves with the
                gains, and with per-agent gains the cost falls as some agents' ``Pi`` and ``Delta``
                shrink towards zero (tests/test_tuning_optimum.py).
``"tracking"``  ``J_obj = (1/T) int_0^T |q~(t)|^2 + |q~'(t)|^2 dt``, ``q~ = q - 1 (x) q_d``,
                ``q~' = v - 1 (x) q_d'`` (sums over agents and dofs).
callable        ``objective(trajectory)`` returns a scalar or one value per sample ``(B,)``;
                the effort term is added as for the built-in objectives (``effort_weight=0``
                turns it off).

``|tau|^2`` sums over agents and dofs. Integrals are the trapezoid rule over the saved points
(``h * (f_0/2 + f_1 + ... + f_{m-1} + f_m/2)``; ``save_every=1``, the default, puts a point at
every RK4 step). A sample that diverges makes the cost NaN (the core NaNs its saved values
after a failure), which :func:`tuning.tune` treats as a rejected step.

**The torque normaliser tau0** is fixed and gain-independent: the RMS torque
``tau0^2 = mean_b (1/T) int |tau_b|^2 dt`` of the *same* network with the law's reference gains
(:attr:`Controller.reference_gains`, the paper's Section 5 gains for the built-in laws: ``Pi = 3.5, K = 12,
K_zeta = 5, Delta = 1, K_z = 5``), from the same initial conditions, horizon and step. Set points,
graph, model and reference are the network's own. So ``tau0`` depends on the problem (model,
graph, initial conditions, horizon) but never on the gains being tuned: the effort term equals
``effort_weight`` at the paper's gains and grows with the torque the tuned gains spend, and
``cost(net_a, ...)`` and ``cost(net_b, ...)`` are comparable numbers. Pass ``tau0=`` to fix it
yourself (it is computed once per problem and cached otherwise).
"""

from __future__ import annotations

import hashlib
import math
import re
import warnings
from functools import partial
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from netpbc._checks import is_concrete
from netpbc.network import Network
from netpbc.simulation import Trajectory, num_steps_for, simulate

OBJECTIVES = ("storage", "tracking", "storage_own")
#: the default ``effort_weight`` of :func:`cost` and :func:`tuning.tune`: the smallest round weight at which
#: tuning the paper's example (``netpbc paper``) does not raise its peak torque more than 1.5x
#: (docs/TUNING.md, "Torque"; benchmarks/tuning_torque.py)
DEFAULT_EFFORT_WEIGHT = 0.02
#: the storage objectives and the gains whose metric each one measures the storage in
STORAGE_METRIC = {"storage": "reference", "storage_own": "own"}


# ---------------------------------------------------------------------- argument checks
def check_objective(objective: Any) -> Any:
    """Return ``objective`` if it is a known name or a callable; else a ValueError naming it."""
    if callable(objective) or objective in OBJECTIVES:
        return objective
    raise ValueError(
        f"objective = {objective!r} is not available; use 'storage', 'tracking', 'storage_own' or a callable "
        "(trajectory) -> scalar."
    )


def check_effort_weight(effort_weight: Any) -> float:
    try:
        w = float(effort_weight)
    except (TypeError, ValueError):
        raise ValueError(f"effort_weight must be a number >= 0, got {effort_weight!r}.") from None
    if not (math.isfinite(w) and w >= 0):
        raise ValueError(f"effort_weight must be finite and >= 0, got {effort_weight!r}; use e.g. 1e-3 (0 disables the effort term).")
    return w


def check_save_every(save_every: Any, num_steps: int) -> int:
    if isinstance(save_every, bool) or not isinstance(save_every, (int, np.integer)) or save_every < 1:
        raise ValueError(f"save_every must be a positive integer, got {save_every!r}.")
    if num_steps % int(save_every):
        raise ValueError(
            f"save_every = {save_every} does not divide the {num_steps} steps of the horizon; "
            f"pick a divisor (e.g. {math.gcd(num_steps, int(save_every))})."
        )
    return int(save_every)


def horizon_steps(t_final: Any, dt: Any) -> int:
    """``t_final / dt`` (static); names the argument when either is traced or not positive."""
    for name, x in (("t_final", t_final), ("dt", dt)):
        if isinstance(x, jax.core.Tracer):
            raise ValueError(f"{name} must be a concrete number (it fixes the number of RK4 steps), got a traced value.")
        try:
            xf = float(x)
        except (TypeError, ValueError):
            raise ValueError(f"{name} must be a positive number, got {x!r}.") from None
        if not (math.isfinite(xf) and xf > 0):
            raise ValueError(f"{name} must be a positive number, got {x!r}.")
    return num_steps_for(float(t_final), float(dt))


def flatten_batch(net: Network, q0: Any, v0: Any, zeta0: Any = None):
    """``q0, v0`` (and ``zeta0``) as ``(B, N, n)`` float arrays (leading batch axes flattened; none -> B = 1).

    Concrete inputs are reshaped in numpy (no XLA kernels); traced ones with ``jnp``.
    """
    N, n, E = net.num_agents, net.dim, net.num_edges
    traced = not is_concrete((q0, v0, zeta0))
    xp = jnp if traced else np
    dtype = jnp.result_type(float)
    out = []
    for name, x in (("q0", q0), ("v0", v0)):
        try:
            a = xp.asarray(x, dtype=dtype)
        except (TypeError, ValueError):
            raise ValueError(f"{name} must be an array of numbers (B, N, n), got {type(x).__name__}.") from None
        if a.ndim < 2 or tuple(a.shape[-2:]) != (N, n):
            hint = " (for n = 1 add a trailing axis: q0[..., None])" if n == 1 and a.shape[-1:] == (N,) else ""
            raise ValueError(f"{name} has shape {tuple(a.shape)}; expected (B, N, n) = (B, {N}, {n}){hint}.")
        if not traced and not np.all(np.isfinite(a)):
            raise ValueError(f"{name} contains non-finite values; initial states must be finite.")
        out.append(a)
    q0, v0 = out
    try:
        shape = np.broadcast_shapes(q0.shape, v0.shape)
    except ValueError:
        raise ValueError(f"q0 {tuple(q0.shape)} and v0 {tuple(v0.shape)} have incompatible batch axes.") from None
    q0, v0 = xp.broadcast_to(q0, shape).reshape(-1, N, n), xp.broadcast_to(v0, shape).reshape(-1, N, n)
    if zeta0 is not None:
        z = xp.asarray(zeta0, dtype=dtype)
        if z.ndim < 2 or tuple(z.shape[-2:]) != (E, n):
            raise ValueError(f"zeta0 has shape {tuple(z.shape)}; expected (B, E, n) = (B, {E}, {n}) or (E, n).")
        zeta0 = xp.broadcast_to(z.reshape((-1, E, n)) if z.ndim > 2 else z, (q0.shape[0], E, n))
    if not traced:
        q0, v0 = jnp.asarray(q0), jnp.asarray(v0)
        zeta0 = None if zeta0 is None else jnp.asarray(zeta0)
    return q0, v0, zeta0


# ---------------------------------------------------------------------- the terms
def trapezoid_mean(f: jax.Array, h, T) -> jax.Array:
    """``(1/T) int f dt`` by the trapezoid rule over the last axis (spacing ``h``)."""
    return h * (f.sum(-1) - 0.5 * (f[..., 0] + f[..., -1])) / T


def metric_network(net: Network, metric: str = "reference") -> Network:
    """The network whose gains weigh the tuning storage: ``"reference"``, the law's reference gains
    (:func:`reference_network`, the same for every gain set being compared), or ``"own"``, ``net``."""
    if metric == "reference":
        c = net.controller
        missing = [k for k in c.tunable_gains if k not in dict(c.reference_gains)]
        if missing:
            raise ValueError(
                f"{type(c).__name__}.reference_gains gives no value for {missing}, and objective='storage' weighs the "
                "storage with the law's reference gains; set the class attribute, or use objective='storage_own' "
                "(the tuned gains' own metric) or 'tracking'."
            )
        return reference_network(net)
    if metric == "own":
        return net
    raise ValueError(f"metric must be 'reference' or 'own', got {metric!r}.")


def tuning_storage(net: Network, traj: Trajectory, metric: str = "reference", first: bool = False) -> jax.Array:
    """``(B, T)``: the law's :meth:`~netpbc.controllers.base.Controller.tuning_storage` along a batched
    trajectory of ``net``, weighed by the gains of :func:`metric_network` (``metric="own"``: ``net``'s,
    the saved ``traj.storage`` when the law's tuning storage is its storage ``S``); ``first``: at the
    first saved point only, ``(B, 1)``."""
    mnet = metric_network(net, metric)
    c = mnet.controller
    k = 1 if first else traj.t.shape[0]
    if metric == "own" and not c.has_own_tuning_storage():
        return traj.storage[:, :k]
    z = None if traj.zeta is None else jnp.moveaxis(traj.zeta[:, :k], 0, -1)  # (T, E, n, B)
    xi = None if getattr(traj, "xi", None) is None else jnp.moveaxis(traj.xi[:, :k], 0, -1)  # the law's agent state

    def at(t, q, v, zeta, xi):
        return (c if xi is None else c.with_agent_state(xi)).tuning_storage(mnet, t, q, v, zeta)

    V = jax.vmap(at, in_axes=(0, 0, 0, None if z is None else 0, None if xi is None else 0))(
        traj.t[:k], jnp.moveaxis(traj.q[:, :k], 0, -1), jnp.moveaxis(traj.v[:, :k], 0, -1), z, xi)  # (T, B)
    return V.T


def terms_from_trajectory(net: Network, traj: Trajectory, objective: Any):
    """Per-sample ``(J_obj (B,), effort (B,))`` of a batched trajectory ``(B, T, ...)``.

    ``effort`` is ``(1/T) int |tau|^2 dt`` (not yet divided by ``tau0^2``). Works traced or eager.
    """
    t = traj.t
    h = t[1] - t[0]
    T = t[-1] - t[0]
    B = traj.status.shape[0]
    effort = trapezoid_mean((traj.tau**2).sum((-2, -1)), h, T)
    if objective in STORAGE_METRIC:
        S = tuning_storage(net, traj, STORAGE_METRIC[objective])
        obj = trapezoid_mean(S / S[..., :1], h, T)
    elif objective == "tracking":
        qd, dqd, _ = jax.vmap(lambda s: net.reference.derivatives(s, net.dim))(t)  # (T, n)
        e = ((traj.q - qd[:, None, :]) ** 2).sum((-2, -1)) + ((traj.v - dqd[:, None, :]) ** 2).sum((-2, -1))
        obj = trapezoid_mean(e, h, T)
    else:
        obj = jnp.asarray(objective(traj))
        if obj.shape not in ((), (B,)):
            raise ValueError(
                f"the objective callable returned shape {tuple(obj.shape)}; return a scalar or one value per "
                f"sample, shape ({B},)."
            )
        obj = jnp.broadcast_to(obj, (B,))
    return obj, effort


def torque_stats(tau: jax.Array, t: jax.Array, total: int | None = None) -> tuple[jax.Array, jax.Array]:
    """``(peak (N, n), mean square (N, n))`` of torques ``tau (B, T, N, n)`` saved at times ``t (T,)``.

    ``peak_ik = max_{b, t} |tau_bik(t)|`` (N m or N); ``ms_ik = mean_b (1/T) int tau_bik^2 dt``
    (trapezoid rule, (N m)^2 or N^2). The RMS torque of a result is ``sqrt(mean_ik ms_ik)``: over
    samples, time, agents and dofs. Works traced or eager. ``total``: the mean's divisor (a share
    of a batch of ``total`` samples: the shares' ``ms`` add up, their peaks combine by ``max``).
    """
    h = t[1] - t[0]
    T = t[-1] - t[0]
    peak = jnp.max(jnp.abs(tau), axis=(0, 1))
    per_sample = trapezoid_mean(jnp.moveaxis(tau**2, 1, -1), h, T)
    ms = jnp.mean(per_sample, axis=0) if total is None else jnp.sum(per_sample, axis=0) / total
    return peak, ms


def torque_penalty(tau: jax.Array, t: jax.Array, threshold: jax.Array) -> jax.Array:
    """``(B,)``: ``int_0^T sum_ik relu(|tau_bik(t)| / threshold_ik - 1)^2 dt`` (s; trapezoid rule; C^1 in ``tau``).

    ``tau (B, T, N, n)``, ``t (T,)``, ``threshold (N, n)`` (N m or N): zero while every torque stays
    within its threshold. An integral, not a time average, and the cost sums it over the samples
    (:class:`~tuning.TorqueLimit`): a limit is broken by a short transient of one sample, which a
    mean over time and samples would weigh by ``duration / (T B)``.
    """
    h = t[1] - t[0]
    over = jax.nn.relu(jnp.abs(tau) / threshold - 1.0)
    return trapezoid_mean((over**2).sum((-2, -1)), h, 1.0)


def rollout_terms(net: Network, q0, v0, zeta0, dt, num_steps: int, save_every: int, objective: Any):
    """Simulate ``(B, N, n)`` initial conditions and return ``(J_obj, effort, S(0), status, trajectory)``
    (the first four per sample).

    ``dt`` and every array may be traced (no dt check: the caller decides).
    """
    traj = simulate(net, q0, v0, dt=dt, zeta0=zeta0, num_steps=num_steps, save_every=save_every, check_dt="off")
    obj, effort = terms_from_trajectory(net, traj, objective)
    S0 = tuning_storage(net, traj, STORAGE_METRIC.get(objective, "own"), first=True)[:, 0]
    return obj, effort, S0, traj.status, traj


def combine(obj, effort, tau0, effort_weight, total: int | None = None):
    """``mean(J_obj) + effort_weight * mean(effort) / tau0^2``; ``total``: the means' divisor
    (a share of a batch of ``total`` samples, whose shares' costs then add up to the batch's)."""
    if total is None:
        return jnp.mean(obj) + effort_weight * jnp.mean(effort) / (tau0 * tau0)
    return jnp.sum(obj) / total + effort_weight * (jnp.sum(effort) / total) / (tau0 * tau0)


# ---------------------------------------------------------------------- reference gains, tau0
def reference_gains(controller) -> dict[str, float]:
    """The law's reference gains (:attr:`Controller.reference_gains`: the paper's Section 5 gains
    for the built-in laws), one value per tunable gain."""
    ref = dict(controller.reference_gains)
    missing = [k for k in controller.tunable_gains if k not in ref]
    if missing:
        raise ValueError(
            f"{type(controller).__name__}.reference_gains gives no value for {missing}, so the effort normaliser "
            "tau0 cannot be taken from reference gains; set the class attribute or pass tau0=<torque scale>."
        )
    return {k: float(ref[k]) for k in controller.tunable_gains}


def reference_network(net: Network) -> Network:
    """``net`` with every gain replaced by its reference value, in the gain's own shape (a matrix
    gain ``(N, n, n)`` by the value times the identity; set points and everything else kept), so
    it shares compiled rollouts with ``net``."""
    c = net.controller

    def like(x, v):
        x = jnp.asarray(x)
        if x.ndim == 3:
            return jnp.broadcast_to(v * jnp.eye(x.shape[-1], dtype=x.dtype), x.shape)
        return jnp.full(x.shape, v, dtype=x.dtype)

    return net.replace(**{k: like(getattr(c, k), v) for k, v in reference_gains(c).items()})


_TAU0_CACHE: dict[str, float] = {}


def digest(tree: Any) -> str:
    """A stable hex digest of a PyTree: its structure (addresses stripped) and every leaf's bytes."""
    leaves, treedef = jax.tree_util.tree_flatten(tree)
    h = hashlib.sha256(re.sub(r" at 0x[0-9a-fA-F]+", "", str(treedef)).encode())
    for leaf in leaves:
        if isinstance(leaf, (jax.Array, np.ndarray, np.generic, float, int, bool, complex)):
            a = np.asarray(leaf)
            h.update(str((a.dtype.str, a.shape)).encode())
            h.update(np.ascontiguousarray(a).tobytes())
        else:
            h.update(re.sub(r" at 0x[0-9a-fA-F]+", "", repr(leaf)).encode())
    return h.hexdigest()


def effort_scale(net: Network, q0: Any, v0: Any, t_final: float = 5.0, dt: float = 1e-3, *, zeta0: Any = None,
                 save_every: int = 1, objective: Any = "storage") -> jax.Array:
    """``tau0``: the RMS torque ``sqrt(mean_b (1/T) int |tau|^2 dt)`` under the law's reference gains.

    Gain-independent (the network's gains are replaced by :func:`reference_gains`); computed once
    per problem and cached. Traced problem data (not gains) are allowed and give a traced result.
    """
    num_steps = horizon_steps(t_final, dt)
    save_every = check_save_every(save_every, num_steps)
    q0, v0, zeta0 = flatten_batch(net, q0, v0, zeta0)
    ref = reference_network(net)
    return _effort_scale(ref, q0, v0, zeta0, dt, num_steps, save_every, objective=check_objective(objective))


def _effort_scale(ref: Network, q0, v0, zeta0, dt, num_steps, save_every, evaluate=None, objective="storage"):
    """tau0 of an already-built reference network; ``evaluate() -> effort (B,)`` may supply the rollout
    (``objective`` only selects which compiled rollout computes the effort; tau0 does not depend on it)."""
    problem = (ref, q0, v0, zeta0, float(dt), num_steps, save_every)
    concrete = is_concrete(problem)
    key = digest(problem) if concrete else None
    if key is not None and key in _TAU0_CACHE:
        return jnp.asarray(_TAU0_CACHE[key], q0.dtype)
    if evaluate is not None:
        effort = evaluate()
    else:
        one = jnp.asarray(1.0, q0.dtype)
        effort = _forward(ref, q0, v0, zeta0, jnp.asarray(dt, q0.dtype), one, one, num_steps=num_steps,
                          save_every=save_every, objective=objective).effort
    tau0 = jnp.sqrt(jnp.mean(effort))
    if concrete:
        val = float(tau0)
        if not (math.isfinite(val) and val > 0):
            raise ValueError(
                f"the effort normaliser tau0 (RMS torque under the reference gains {reference_gains(ref.controller)}) "
                f"came out {val}: the reference closed loop diverges or applies no torque at dt = {float(dt):g}. "
                "Pass tau0=<torque scale> explicitly, or use a smaller dt."
            )
        if len(_TAU0_CACHE) > 256:
            _TAU0_CACHE.clear()
        _TAU0_CACHE[key] = val
    return tau0


# ---------------------------------------------------------------------- the public cost
class Evaluation(NamedTuple):
    """One evaluation of the cost: the total, its two terms and the trajectory behind them.

    Attributes:
        cost: ``J = objective + effort`` (scalar).
        objective: ``mean_b J_obj,b`` (scalar).
        effort: ``effort_weight * mean_b (1/T) int |tau|^2 dt / tau0^2`` (scalar).
        per_sample: ``(B,)`` ``J_obj,b + effort_weight * effort_b / tau0^2``.
        tau0: the torque normaliser used.
        trajectory: the batched :class:`~netpbc.Trajectory` ``(B, T, ...)``.
    """

    cost: jax.Array
    objective: jax.Array
    effort: jax.Array
    per_sample: jax.Array
    tau0: jax.Array
    trajectory: Trajectory


@partial(jax.jit, static_argnames=("num_steps", "save_every", "objective"))
def _forward(net, q0, v0, zeta0, dt, tau0, effort_weight, num_steps, save_every, objective) -> Evaluation:
    """The forward rollout and the cost's terms (one compilation per problem shape)."""
    traj = simulate(net, q0, v0, dt=dt, zeta0=zeta0, num_steps=num_steps, save_every=save_every, check_dt="off")
    obj, eff = terms_from_trajectory(net, traj, objective)
    e = effort_weight * eff / (tau0 * tau0)
    return Evaluation(combine(obj, eff, tau0, effort_weight), jnp.mean(obj), effort_weight * jnp.mean(eff) / (tau0 * tau0),
                      obj + e, tau0, traj)


def _check_dt(net: Network, q0, v0, zeta0, dt, check_dt: str) -> None:
    """The core's RK4 stability check (as in :func:`netpbc.simulate`), for concrete gains."""
    if check_dt not in ("raise", "warn", "off"):
        raise ValueError(f"check_dt must be 'raise', 'warn' or 'off', got {check_dt!r}.")
    if check_dt == "off" or not is_concrete(net):
        return
    from netpbc.simulation import prepare_state
    from netpbc.stability import max_stable_dt

    x0, _ = prepare_state(net, q0[:1], v0[:1], None if zeta0 is None else zeta0[:1])
    limit, rate = max_stable_dt(net, x0)
    if float(dt) > limit:
        msg = (f"dt = {float(dt):g} s is outside RK4's stability region for this closed loop (fastest linearized "
               f"rate {rate:.4g} 1/s); the largest stable dt is about {limit:.4g} s. Use a smaller dt, lower the "
               "gains, or pass check_dt='off'.")
        if check_dt == "raise":
            raise ValueError(msg)
        warnings.warn(msg, stacklevel=3)


def evaluate(net: Network, q0: Any, v0: Any, t_final: float = 5.0, dt: float = 1e-3, objective: str | Callable = "storage",
             effort_weight: float = DEFAULT_EFFORT_WEIGHT, *, tau0: Any = None, zeta0: Any = None, save_every: int = 1,
             check_dt: str = "raise") -> Evaluation:
    """:func:`cost` with its terms and trajectory (an :class:`Evaluation`); same arguments."""
    if not isinstance(net, Network):
        raise ValueError(f"net must be a netpbc.Network, got {type(net).__name__}.")
    objective = check_objective(objective)
    w = check_effort_weight(effort_weight)
    num_steps = horizon_steps(t_final, dt)
    save_every = check_save_every(save_every, num_steps)
    q0, v0, zeta0 = flatten_batch(net, q0, v0, zeta0)
    dtype = q0.dtype
    if tau0 is None:
        tau0 = _effort_scale(reference_network(net), q0, v0, zeta0, dt, num_steps, save_every, objective=objective)
    elif is_concrete(tau0) and not (np.ndim(tau0) == 0 and math.isfinite(float(tau0)) and float(tau0) > 0):
        raise ValueError(f"tau0 must be a positive finite scalar (a torque scale), got {tau0!r}.")
    check_initial_storage(net, objective, q0, v0, zeta0)
    _check_dt(net, q0, v0, zeta0, dt, check_dt)
    ev = _forward(net, q0, v0, zeta0, jnp.asarray(dt, dtype), jnp.asarray(tau0, dtype), jnp.asarray(w, dtype),
                  num_steps=num_steps, save_every=save_every, objective=objective)
    if is_concrete(ev.cost):
        status = np.asarray(ev.trajectory.status)
        bad = int(np.sum(status != 0))
        if bad:
            kinds = ", ".join(sorted(set(ev.trajectory.status_labels[status != 0])))
            warnings.warn(f"cost: {bad} of {status.shape[0]} samples diverged ({kinds}); the cost is NaN. "
                          "Lower the gains or dt.", RuntimeWarning, stacklevel=3)
    return ev


def cost(net: Network, q0: Any, v0: Any, t_final: float = 5.0, dt: float = 1e-3, objective: str | Callable = "storage",
         effort_weight: float = DEFAULT_EFFORT_WEIGHT, *, tau0: Any = None, zeta0: Any = None, save_every: int = 1,
         check_dt: str = "raise") -> jax.Array:
    """The cost :func:`tuning.tune` minimises, for one network and a batch of initial conditions.

    ``J = mean_b J_obj,b + effort_weight * mean_b (1/T) int |tau_b|^2 dt / tau0^2`` with
    ``J_obj = (1/T) int S/S(0) dt`` (``"storage"``: ``S`` weighed by the reference gains;
    ``"storage_own"``: by ``net``'s own), ``(1/T) int |q~|^2 + |q~'|^2 dt``
    (``"tracking"``) or ``objective(trajectory)`` (a callable); trapezoid rule over the saved
    points; see :mod:`tuning.objectives` for every term and for ``tau0``.

    Differentiable in the gains: ``jax.grad(lambda g: cost(net.replace(Pi=g), q0, v0))(3.5)`` works
    (the core skips value checks for tracers, and the dt check is skipped when gains are traced).
    One compilation per problem shape: new gain values reuse it.

    Args:
        net: the network; its gains may be traced.
        q0, v0: initial conditions ``(B, N, n)`` (any leading batch axes; the cost is the batch mean).
        t_final: horizon ``T`` (s), a whole number of steps of ``dt``.
        dt: RK4 step (s).
        objective: ``"storage"`` (default), ``"tracking"``, ``"storage_own"`` or a JAX-traceable callable
            ``(Trajectory) -> scalar or (B,)`` (fields batch-first, ``(B, T, ...)``; a static argument:
            pass the same function object to reuse the compilation).
        effort_weight: weight of the normalised torque effort (``>= 0``).
        tau0: torque normaliser; default the RMS torque under the reference (paper) gains.
        zeta0: initial edge state for laws with one (default: the law's).
        save_every: quadrature points every ``save_every`` steps (default 1: every step).
        check_dt: ``"raise"`` / ``"warn"`` / ``"off"``: the core's RK4 stability check for concrete gains.

    Returns:
        A scalar (NaN when a sample diverged: a warning says how many, for concrete gains).

    Raises:
        ValueError: bad shapes, objective, weight, horizon; a sample starting at the equilibrium
            (``S(0) = 0``, the storage objective is undefined there); an unstable ``dt``.
    """
    return evaluate(net, q0, v0, t_final, dt, objective, effort_weight, tau0=tau0, zeta0=zeta0,
                    save_every=save_every, check_dt=check_dt).cost


@partial(jax.jit, static_argnames=("metric",))
def _initial_storage(net: Network, q0, v0, zeta0, metric: str = "reference"):
    """The tuning storage at ``t = 0`` per sample ``(B,)`` (the rollout's initial edge state included),
    weighed by :func:`metric_network`'s gains."""
    from netpbc.simulation import prepare_state

    x0, _ = prepare_state(net, q0, v0, zeta0)
    mnet = metric_network(net, metric)
    return mnet.controller.tuning_storage(mnet, jnp.zeros((), q0.dtype), x0.q, x0.v, x0.zeta)


def check_initial_storage(net: Network, objective: Any, q0, v0, zeta0) -> None:
    """Before any rollout: refuse a storage objective when a sample starts at ``S(0) = 0`` (concrete data)."""
    if objective in STORAGE_METRIC and is_concrete((net, q0, v0, zeta0)):
        check_start(objective, _initial_storage(net, q0, v0, zeta0, STORAGE_METRIC[objective]))


def check_start(objective: Any, S0) -> None:
    """Refuse a storage objective with a sample that starts at the equilibrium (``S(0) = 0``)."""
    if objective not in STORAGE_METRIC:
        return
    S0 = np.asarray(S0)
    zero = np.flatnonzero(np.isfinite(S0) & (S0 <= 0))
    if zero.size:
        raise ValueError(
            f"sample {int(zero[0])} of q0/v0 starts at the equilibrium (S(0) = {S0[zero[0]]:g}), where the "
            "storage objective (1/T) int S/S(0) dt is undefined; drop that sample or use objective='tracking'."
        )
