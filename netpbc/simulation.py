"""Batched, jitted fixed-step RK4 rollouts of a :class:`~netpbc.Network`.

Data flow: ``simulate`` validates and reshapes the user's ``q0, v0: (*batch, N, n)`` into the
internal layout ``(N, n, B)`` (batch axis last, which XLA vectorises best on CPU), runs
``_rollout`` (one ``jit``: a ``lax.scan`` over saved points of a ``lax.scan`` over
``save_every`` RK4 steps), and returns a :class:`Trajectory` whose fields have the batch axes
first. Static arguments: the number of steps and ``save_every`` (and the network's sizes and
classes); everything else (gains, masses, ``dt``, initial states, edge endpoints) is traced,
so new values reuse the compiled rollout.

A sample whose state becomes non-finite or exceeds ``1e10`` in magnitude is frozen at its last
good state and flagged in ``Trajectory.status``; the other samples are unaffected (every
operation acts per sample), and its saved values after the failure are NaN.
"""

from __future__ import annotations

import enum
import math
import warnings
from functools import partial
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ._checks import as_float, check_finite, float_dtype, is_concrete
from .network import Network, State

DIVERGENCE_BOUND = 1e10


class Status(enum.IntEnum):
    """Per-sample outcome of a rollout."""

    OK = 0
    DIVERGED = 1  #: some |state| exceeded 1e10
    NONFINITE = 2  #: NaN or inf appeared

    @property
    def label(self) -> str:
        return {0: "ok", 1: "diverged", 2: "nonfinite"}[int(self)]


class Trajectory(eqx.Module):
    """A rollout's saved states. Leading axes ``...`` are the batch axes of ``q0``.

    Attributes:
        t: ``(T,)`` saved times (s).
        q: ``(..., T, N, n)`` positions.
        v: ``(..., T, N, n)`` velocities.
        zeta: ``(..., T, E, n)`` edge state, or None for laws without one.
        tau: ``(..., T, N, n)`` applied torques (law output at the saved state).
        storage: ``(..., T)`` the law's storage function ``S``.
        status: ``(...,)`` int :class:`Status` codes (0 ok, 1 diverged, 2 non-finite).
        failure_time: ``(...,)`` time of the step that failed (s), ``inf`` when ok.
        dt: the step (s).
    """

    t: jax.Array
    q: jax.Array
    v: jax.Array
    zeta: jax.Array | None
    tau: jax.Array
    storage: jax.Array
    status: jax.Array
    failure_time: jax.Array
    dt: jax.Array

    @property
    def batch_shape(self) -> tuple[int, ...]:
        """The leading batch axes (``()`` for a single run)."""
        return tuple(self.status.shape)

    @property
    def ok(self) -> np.ndarray:
        """``(...,)`` bool: the sample finished without diverging."""
        return np.asarray(self.status) == Status.OK

    @property
    def status_labels(self) -> np.ndarray:
        """``(...,)`` strings ``"ok" / "diverged" / "nonfinite"``."""
        lab = np.array(["ok", "diverged", "nonfinite"])
        return lab[np.asarray(self.status)]

    def __getitem__(self, idx) -> "Trajectory":
        """Index the batch axes: ``traj[3]`` is the fourth sample's trajectory."""
        if not self.batch_shape:
            raise IndexError("this trajectory has no batch axes to index")
        pick = lambda x: None if x is None else x[idx]  # noqa: E731
        return Trajectory(self.t, pick(self.q), pick(self.v), pick(self.zeta), pick(self.tau),
                          pick(self.storage), pick(self.status), pick(self.failure_time), self.dt)


# ---------------------------------------------------------------------- the compiled rollout
_TRACES = {"rollout": 0}


def trace_count() -> int:
    """How many times the rollout has been traced (compiled) in this process."""
    return _TRACES["rollout"]


def _axpy(a, x: State, y: State) -> State:
    """``y + a x`` over the state pytree."""
    return jax.tree_util.tree_map(lambda xi, yi: yi + a * xi, x, y)


def rk4_increment(net: Network, t, x: State, dt) -> tuple[State, jax.Array]:
    """The classical Runge-Kutta increment ``dt/6 (k1 + 2 k2 + 2 k3 + k4)`` and ``tau(t, x)``."""
    f = net.vector_field
    k1, tau = f(t, x)
    k2, _ = f(t + 0.5 * dt, _axpy(0.5 * dt, k1, x))
    k3, _ = f(t + 0.5 * dt, _axpy(0.5 * dt, k2, x))
    k4, _ = f(t + dt, _axpy(dt, k3, x))
    incr = jax.tree_util.tree_map(lambda a, b, c, d: (dt / 6.0) * (a + 2 * b + 2 * c + d), k1, k2, k3, k4)
    return incr, tau


def rk4_step(net: Network, t, x: State, dt) -> tuple[State, jax.Array]:
    """One classical Runge-Kutta step of the closed loop; returns ``(x(t+dt), tau(t, x))``."""
    incr, tau = rk4_increment(net, t, x, dt)
    return jax.tree_util.tree_map(jnp.add, x, incr), tau


def _sample_max(x) -> jax.Array:
    """``max |state|`` per sample (last axis), ``(B,)``; NaN if any entry is NaN."""
    maxes = [jnp.max(jnp.abs(leaf.reshape(-1, leaf.shape[-1])), axis=0) for leaf in jax.tree_util.tree_leaves(x)
             if leaf.size]  # an edge state of a graph without edges is empty
    out = maxes[0]
    for m in maxes[1:]:
        out = jnp.maximum(out, m)  # NaN propagates
    return out


def guard(t, dt, x_old, x_new, status, tfail):
    """Divergence freezing: returns ``(x_new or x_old per sample, status, tfail)``.

    A sample whose new state is non-finite or exceeds ``DIVERGENCE_BOUND`` gets status 1
    (diverged) or 2 (non-finite) and ``tfail = t + dt`` the first time, and keeps its last good
    state from then on. ``status (B,)`` int, ``tfail (B,)``; ``x`` any pytree, batch axis last.
    """
    m = _sample_max(x_new)
    bad = ~(m <= DIVERGENCE_BOUND)
    fresh = bad & (status == 0)
    code = jnp.where(jnp.isfinite(m), 1, 2).astype(status.dtype)
    status = jnp.where(fresh, code, status)
    tfail = jnp.where(fresh, t + dt, tfail)
    keep = status != 0
    x_new = jax.tree_util.tree_map(lambda a, b: jnp.where(keep, a, b), x_old, x_new)
    return x_new, status, tfail


def guarded_step(net: Network, t, x: State, dt, status, tfail, plant: str = "model"):
    """One :func:`rk4_step` (or plant step) with :func:`guard`; returns ``(x_next, tau(t, x), status, tfail)``.

    Shared by ``_rollout`` and :mod:`netpbc.montecarlo`.
    """
    if plant == "model":
        x_new, tau = rk4_step(net, t, x, dt)
    else:  # another plant steps the physics (netpbc.plants), e.g. "mjx"
        from .plants import step_for

        x_new, tau = step_for(plant)(net, t, x, dt)
    x_new, status, tfail = guard(t, dt, x, x_new, status, tfail)
    return x_new, tau, status, tfail


def _finish(net: Network, xs, taus, Ss, sts, xT: State, tT, status, tfail):
    """Append the final point to the saved ``(T-1, ...)`` outputs and NaN every point after a failure."""
    tauT, _ = net.controller.closed_loop(net, tT, xT.q, xT.v, xT.zeta)
    ST = net.storage(tT, xT)
    cat = lambda a, b: jnp.concatenate([a, b[None]], axis=0)  # noqa: E731
    xs = jax.tree_util.tree_map(cat, xs, xT)
    taus, Ss, sts = cat(taus, tauT), cat(Ss, ST), cat(sts, status)
    # NaN after a failure: the frozen state is not a solution
    failed = sts != 0  # (T, B): status as it was when the point was saved
    nanify = lambda a: jnp.where(failed.reshape(failed.shape[:1] + (1,) * (a.ndim - 2) + failed.shape[1:]), jnp.nan, a)  # noqa: E731
    xs = jax.tree_util.tree_map(nanify, xs)
    return xs, nanify(taus), jnp.where(failed, jnp.nan, Ss), status, tfail


@partial(jax.jit, static_argnames=("num_steps", "save_every", "plant"))
def _rollout(net: Network, x0: State, t0, dt, num_steps: int, save_every: int, plant: str = "model"):
    _TRACES["rollout"] += 1
    n_saves = num_steps // save_every
    B = x0.q.shape[-1]

    # Nested remat: under reverse-mode AD a block stores one state per step and each step's
    # stages are recomputed, so the gradient needs O(T + save_every) states of memory and
    # about 3 forward passes plus one backward pass of time.
    @jax.checkpoint
    def step(carry, j):
        x, status, tfail, k, tau_keep = carry
        x_new, tau, status, tfail = guarded_step(net, t0 + k * dt, x, dt, status, tfail, plant)
        tau_keep = jnp.where(j == 0, tau, tau_keep)
        return (x_new, status, tfail, k + 1, tau_keep), None

    @jax.checkpoint
    def save_block(carry, _):
        x, status, tfail, k, _ = carry
        S = net.storage(t0 + k * dt, x)
        tau0 = jnp.zeros_like(x.q)
        carry, _ = jax.lax.scan(step, (x, status, tfail, k, tau0), jnp.arange(save_every))
        return carry, (x, carry[4], S, status)

    status0 = jnp.zeros((B,), jnp.int32)
    tfail0 = jnp.full((B,), jnp.inf, x0.q.dtype)
    carry = (x0, status0, tfail0, jnp.zeros((), jnp.int32), jnp.zeros_like(x0.q))
    carry, (xs, taus, Ss, sts) = jax.lax.scan(save_block, carry, None, length=n_saves)
    xT, status, tfail, k, _ = carry
    return _finish(net, xs, taus, Ss, sts, xT, t0 + k * dt, status, tfail)


@partial(jax.jit, static_argnames=("num_steps", "save_every", "kind", "time_varying"))
def _rollout_linear(net: Network, x0: State, t0, dt, num_steps: int, save_every: int, kind: str = "rk4",
                    time_varying: bool = False):
    """The rollout of an affine closed loop as a matmul per step (:mod:`netpbc.linear`).

    ``kind="rk4"``: ``Phi = R(dt A)``, the network's own RK4 step (same trajectory as
    :func:`_rollout` to round-off); ``kind="exact"``: ``E = expm(dt A)``, exact at every step.
    Same outputs as :func:`_rollout`; divergence is detected at the saved points (the failure
    time is the end of the saved block in which the sample failed).
    """
    from . import linear

    _TRACES["rollout"] += 1
    n_saves = num_steps // save_every
    B = x0.q.shape[-1]
    if kind == "rk4":
        D, c0 = linear.rk4_transition(net, t0, dt, x0, rk4_increment)
    else:
        D, c0 = linear.exact_transition(net, t0, dt, x0)

    @jax.checkpoint
    def step(carry, _):
        z, k = carry
        c = linear.rk4_offset(net, t0 + k * dt, dt, x0, rk4_increment) if time_varying else c0
        return (z + (D @ z + c[:, None]), k + 1), None

    # Samples are the columns of z and D @ z never mixes columns, so a divergent sample cannot
    # touch the others: the guard runs once per saved block (failures resolve to saved points).
    @jax.checkpoint
    def save_block(carry, _):
        z, status, tfail, k = carry
        t = t0 + k * dt
        x = linear.unflatten(z, x0)
        S = net.storage(t, x)
        tau, _ = net.controller.closed_loop(net, t, x.q, x.v, x.zeta)
        (z_new, _), _ = jax.lax.scan(step, (z, k), None, length=save_every)
        z_new, status_new, tfail = guard(t, save_every * dt, z, z_new, status, tfail)
        return (z_new, status_new, tfail, k + save_every), (x, tau, S, status)

    status0 = jnp.zeros((B,), jnp.int32)
    tfail0 = jnp.full((B,), jnp.inf, x0.q.dtype)
    carry = (linear.flatten(x0), status0, tfail0, jnp.zeros((), jnp.int32))
    carry, (xs, taus, Ss, sts) = jax.lax.scan(save_block, carry, None, length=n_saves)
    zT, status, tfail, k = carry
    return _finish(net, xs, taus, Ss, sts, linear.unflatten(zT, x0), t0 + k * dt, status, tfail)


def _adaptive(net: Network, x0: State, t0, dt, num_steps: int, save_every: int, method: str, rtol, atol, max_steps: int,
              per_sample: bool = False):
    """Adaptive rollout (:mod:`netpbc.adaptive`): the outputs of :func:`_rollout` plus ``ok (B,)``.

    Asynchronous (nothing here waits for the solve), so :func:`_split_batch` runs the parts of
    a batch concurrently; the per-sample re-solve of a failed shared solve is decided after the
    parts are joined (:func:`simulate`).
    """
    from .adaptive import rollout_adaptive

    n_saves = num_steps // save_every
    h = dt * save_every
    ys, ok, _ = rollout_adaptive(net, x0, t0, h, n_saves, method, rtol, atol, max_steps, per_sample=per_sample)
    return _saved_outputs(net, ys, ok, t0, h) + (ok,)


@jax.jit
def _saved_outputs(net: Network, ys: State, ok, t0, h):
    """Torques, storage and status of states saved at ``t0 + j h`` by an adaptive solve."""
    T = ys.q.shape[0]
    ts = t0 + jnp.arange(T, dtype=ys.q.dtype) * h
    taus = jax.vmap(lambda t, x: net.controller.closed_loop(net, t, x.q, x.v, x.zeta)[0])(ts, ys)
    Ss = jax.vmap(net.storage)(ts, ys)
    m = jax.vmap(_sample_max)(ys)  # (T, B)
    bad = ~(m <= DIVERGENCE_BOUND) | ~ok[None]
    first = jnp.argmax(bad, axis=0)
    anybad = bad.any(0)
    code = jnp.where(jnp.isfinite(m[first, jnp.arange(m.shape[1])]) & ok, 1, 2)
    status = jnp.where(anybad, jnp.where(ok, code, 1), 0).astype(jnp.int32)
    tfail = jnp.where(anybad, ts[first], jnp.inf)
    after = jnp.cumsum(bad, axis=0) > 0  # (T, B)
    nanify = lambda a: jnp.where(after.reshape(after.shape[:1] + (1,) * (a.ndim - 2) + after.shape[1:]), jnp.nan, a)  # noqa: E731
    return jax.tree_util.tree_map(nanify, ys), nanify(taus), jnp.where(after, jnp.nan, Ss), status, tfail


# ---------------------------------------------------------------------- public entry point
def _batch_last(x: jax.Array, tail: tuple[int, ...]) -> tuple[jax.Array, tuple[int, ...]]:
    batch = x.shape[: x.ndim - len(tail)]
    B = int(np.prod(batch)) if batch else 1
    flat = x.reshape((B,) + tail)
    return jnp.moveaxis(flat, 0, -1), batch


def _batch_first(x: jax.Array, batch: tuple[int, ...]) -> jax.Array:
    """``(T, *tail, B)`` to ``(*batch, T, *tail)``."""
    x = jnp.moveaxis(x, -1, 0)
    return x.reshape(batch + x.shape[1:])


def _prepare_state(net: Network, q0, v0, zeta0):
    N, n, E = net.num_agents, net.dim, net.num_edges
    q0 = as_float(q0, "q0")
    v0 = as_float(v0, "v0")
    for name, x in (("q0", q0), ("v0", v0)):
        if x.ndim < 2 or tuple(x.shape[-2:]) != (N, n):
            hint = " (for n = 1 add a trailing axis: q0[..., None])" if n == 1 and x.shape[-1:] == (N,) else ""
            raise ValueError(f"{name} has shape {tuple(x.shape)}; expected (..., N, n) = (..., {N}, {n}){hint}.")
        check_finite(x, name)
    if q0.shape != v0.shape:
        try:
            shape = jnp.broadcast_shapes(q0.shape, v0.shape)
        except ValueError as err:
            raise ValueError(f"q0 {tuple(q0.shape)} and v0 {tuple(v0.shape)} have incompatible batch axes.") from err
        q0, v0 = jnp.broadcast_to(q0, shape), jnp.broadcast_to(v0, shape)
    q, batch = _batch_last(q0, (N, n))
    v, _ = _batch_last(v0, (N, n))
    if not net.controller.has_edge_state:
        if zeta0 is not None:
            raise ValueError(f"zeta0 was given but {type(net.controller).__name__} has no edge state; drop zeta0.")
        return State(q, v, None), batch
    if zeta0 is not None:
        zeta0 = as_float(zeta0, "zeta0")
        if zeta0.ndim < 2 or tuple(zeta0.shape[-2:]) != (E, n):
            raise ValueError(f"zeta0 has shape {tuple(zeta0.shape)}; expected (..., E, n) = (..., {E}, {n}).")
        check_finite(zeta0, "zeta0")
        zeta0 = jnp.broadcast_to(zeta0, batch + (E, n))
        zeta0, _ = _batch_last(zeta0, (E, n))
    zeta = net.controller.init_edge_state(net, q, zeta0)
    return State(q, v, zeta), batch


def num_steps_for(t_final: float, dt: float) -> int:
    """``t_final / dt`` as an integer; refuses a horizon that is not a whole number of steps."""
    steps = int(round(float(t_final) / float(dt)))
    if steps < 1 or abs(steps * float(dt) - float(t_final)) > 1e-9 * max(1.0, abs(float(t_final))):
        raise ValueError(
            f"t_final = {t_final} is not a whole number of steps of dt = {dt}; choose dt so that "
            f"t_final / dt is an integer (e.g. dt = {float(t_final) / max(1, steps):.6g})."
        )
    return steps


def simulate(
    net: Network,
    q0: Any,
    v0: Any,
    t_final: float = 10.0,
    dt: Any = 1e-3,
    zeta0: Any = None,
    save_every: int = 1,
    *,
    t0: float = 0.0,
    num_steps: int | None = None,
    check_dt: str = "raise",
    method: str = "rk4",
    plant: str = "model",
    rtol: float = 1e-10,
    atol: float = 1e-10,
    max_steps: int = 100_000,
    linear: bool | None = None,
    workers: int | None = None,
) -> Trajectory:
    """Simulate the closed loop from a batch of initial conditions in one jitted call.

    Args:
        net: the :class:`~netpbc.Network`.
        q0, v0: initial positions and velocities ``(..., N, n)``; leading axes are a batch,
            simulated together. They broadcast against each other.
        t_final: horizon (s); must be a whole number of steps of ``dt``.
        dt: RK4 step (s); may be a traced scalar when ``num_steps`` is given.
        zeta0: initial edge state ``(..., E, n)`` for laws with one (default: ``zeta_d`` for
            :class:`ArtificialSpring`, ``B^T q0`` for :class:`ArcakDiffusive`).
        save_every: keep every ``save_every``-th step (memory ``T = steps/save_every + 1``).
        t0: initial time (s).
        num_steps: number of steps; when given, ``t_final`` is ignored (lets ``dt`` be traced).
        check_dt: ``"raise"`` (default), ``"warn"`` or ``"off"``: what to do when ``dt`` is
            outside RK4's stability region for the closed loop's fastest linearized rate.
        method: the integrator.

            * ``"rk4"`` (default): classical RK4 with step ``dt``. For a small affine closed loop
              (linear agents such as point masses; state size ``<= netpbc.linear.LINEAR_MAX_STATE``)
              each step is RK4's exact transition matrix applied to the whole batch as one
              matmul: the same trajectory to round-off, several times faster (``linear=False``
              forces the sparse rollout).
            * ``"exact"``: exact discretisation of an affine closed loop with a constant
              reference (``expm``, :mod:`netpbc.linear`): the solution at the saved times to
              round-off; ``dt * save_every`` is then only the output spacing.
            * ``"tsit5"``, ``"dopri5"``, ``"dopri8"``: adaptive Runge-Kutta pairs (diffrax) with
              tolerances ``rtol``, ``atol``, one shared step size for the batch, saving every
              ``save_every * dt`` (:mod:`netpbc.adaptive`).
        plant: ``"model"``: the agents follow the model's ``M``, ``C``, ``g`` (RK4);
            ``"mjx"``: MuJoCo MJX steps the physics of an MJCF model (:mod:`netpbc.plants`).
        rtol, atol, max_steps: tolerances and step budget of the adaptive methods.
        linear: None (auto), True or False: use the transition-matrix rollout of ``"rk4"``.
        workers: threads the batch is split over (default: one per core for batches of at
            least 128 samples; JAX runs the compiled rollout of each part on its own core).
            Every sample's result is independent of the split (adaptive methods: to their
            tolerance, as the shared step size depends on the part's samples). They run the
            parts concurrently only with ``EQX_ON_ERROR=nan`` in the environment
            (:mod:`netpbc.adaptive`).

    Returns:
        A :class:`Trajectory`; batch axes first in every field.

    Raises:
        ValueError: bad shapes, NaN initial states, a horizon that is not a whole number of
            steps, a ``save_every`` that does not divide the steps, or (``check_dt="raise"``)
            an unstable ``dt``.
    """
    if not isinstance(net, Network):
        raise ValueError(f"net must be a netpbc.Network, got {type(net).__name__}.")
    from .adaptive import SOLVERS

    if method not in ("rk4", "exact") + SOLVERS:
        raise ValueError(f"method = {method!r} is not available; use one of {('rk4', 'exact') + SOLVERS}.")
    if plant != "model" and method != "rk4":
        raise ValueError(f"plant = {plant!r} steps the physics itself: use method='rk4' (got {method!r}).")
    if method == "exact":
        from .linear import check_exact

        check_exact(net)
    if plant != "model":
        from .plants import check_plant

        check_plant(net, plant)
    if check_dt not in ("raise", "warn", "off"):
        raise ValueError(f"check_dt must be 'raise', 'warn' or 'off', got {check_dt!r}.")
    if num_steps is None:
        if not is_concrete(dt):
            raise ValueError("dt is traced: pass num_steps as well (t_final / dt must be static).")
        if not float(dt) > 0:
            raise ValueError(f"dt must be positive, got {dt}.")
        num_steps = num_steps_for(t_final, dt)
    if not isinstance(save_every, (int, np.integer)) or save_every < 1:
        raise ValueError(f"save_every must be a positive integer, got {save_every!r}.")
    if num_steps % save_every:
        raise ValueError(
            f"save_every = {save_every} does not divide the {num_steps} steps; pick a divisor "
            f"(e.g. {math.gcd(num_steps, save_every) or 1})."
        )
    x0, batch = _prepare_state(net, q0, v0, zeta0)
    dtype = x0.q.dtype
    dt_arr = jnp.asarray(dt, dtype=dtype)
    if check_dt != "off" and method == "rk4" and is_concrete((net, dt)):
        from .stability import max_stable_dt

        limit, rate = max_stable_dt(net, x0)
        if float(dt) > limit:
            msg = (
                f"dt = {float(dt):g} s is outside RK4's stability region for this closed loop (fastest "
                f"linearized rate {rate:.4g} 1/s); the largest stable dt is about {limit:.4g} s. "
                "Use a smaller dt, lower the gains, or pass check_dt='off'."
            )
            if check_dt == "raise":
                raise ValueError(msg)
            warnings.warn(msg, stacklevel=2)
    run = _runner(net, method, plant, linear, int(num_steps), int(save_every), rtol, atol, int(max_steps))
    out = _split_batch(run, x0, jnp.asarray(t0, dtype), dt_arr, workers)
    if method in SOLVERS:
        *out, ok = out
        if is_concrete(ok) and not bool(np.all(np.asarray(ok))):
            # a shared solve failed (a divergent sample, or max_steps): solve sample by sample,
            # so the failure stays with the samples that caused it
            run = _runner(net, method, plant, linear, int(num_steps), int(save_every), rtol, atol, int(max_steps),
                          per_sample=True)
            *out, _ = _split_batch(run, x0, jnp.asarray(t0, dtype), dt_arr, workers)
    xs, taus, Ss, status, tfail = out
    T = num_steps // save_every + 1
    t = jnp.asarray(t0, dtype) + jnp.arange(T, dtype=dtype) * save_every * dt_arr
    return Trajectory(
        t=t,
        q=_batch_first(xs.q, batch),
        v=_batch_first(xs.v, batch),
        zeta=None if xs.zeta is None else _batch_first(xs.zeta, batch),
        tau=_batch_first(taus, batch),
        storage=_batch_first(Ss, batch),
        status=status.reshape(batch),
        failure_time=tfail.reshape(batch),
        dt=dt_arr,
    )


def _runner(net: Network, method: str, plant: str, linear: bool | None, num_steps: int, save_every: int,
            rtol, atol, max_steps: int, per_sample: bool = False):
    """The rollout function ``(x0, t0, dt) -> outputs`` for the chosen method (adaptive methods
    append ``ok (B,)``, the success of each sample's solve)."""
    from . import linear as lin
    from .reference import Constant

    if method in ("tsit5", "dopri5", "dopri8"):
        return lambda x0, t0, dt: _adaptive(net, x0, t0, dt, num_steps, save_every, method, rtol, atol, max_steps,
                                            per_sample)
    if method == "exact":
        return lambda x0, t0, dt: _rollout_linear(net, x0, t0, dt * save_every, num_steps // save_every, 1, "exact")
    if linear is None:
        linear = plant == "model" and lin.is_affine(net) and net.state_size <= lin.LINEAR_MAX_STATE
    elif linear and not (plant == "model" and lin.is_affine(net)):
        raise ValueError(
            f"linear=True needs an affine closed loop on plant='model'; {type(net.model).__name__} under "
            f"{type(net.controller).__name__} is not. Drop linear=True."
        )
    if linear:
        varying = not isinstance(net.reference, Constant)
        return lambda x0, t0, dt: _rollout_linear(net, x0, t0, dt, num_steps, save_every, "rk4", varying)
    return lambda x0, t0, dt: _rollout(net, x0, t0, dt, num_steps, save_every, plant)


MIN_PER_WORKER = 64


def _split_batch(run, x0: State, t0, dt, workers: int | None):
    """Run ``run`` on equal parts of the batch on ``workers`` threads and join the outputs.

    XLA releases the GIL while a compiled computation runs and executes concurrent calls on
    separate threads, so the parts run on separate cores. Parts have equal size (the last one
    padded with copies of the first sample, dropped after) so one compilation serves all.
    """
    import os
    from concurrent.futures import ThreadPoolExecutor

    B = x0.q.shape[-1]
    if workers is None:
        cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
        workers = max(1, min(cores, B // MIN_PER_WORKER))
    if not isinstance(workers, (int, np.integer)) or workers < 1:
        raise ValueError(f"workers must be a positive integer, got {workers!r}.")
    if workers == 1 or B < 2 or not is_concrete((x0, dt)):
        return run(x0, t0, dt)
    workers = min(int(workers), B)
    width = -(-B // workers)
    pad = width * workers - B
    if pad:
        x0 = jax.tree_util.tree_map(lambda a: jnp.concatenate([a, jnp.repeat(a[..., :1], pad, axis=-1)], axis=-1), x0)
    parts = [jax.tree_util.tree_map(lambda a, j=j: a[..., j * width:(j + 1) * width], x0) for j in range(workers)]
    first = run(parts[0], t0, dt)  # compiles on this thread (once), then runs asynchronously
    with ThreadPoolExecutor(max_workers=workers - 1, thread_name_prefix="netpbc-simulate") as pool:
        outs = [first] + list(pool.map(lambda p: jax.block_until_ready(run(p, t0, dt)), parts[1:]))
    join = lambda *a: jnp.concatenate(a, axis=-1)[..., :B]  # noqa: E731
    return jax.tree_util.tree_map(join, *outs)
