"""``simulate``: batched, jitted rollouts of a :class:`~netpbc.Network`, and their :class:`Trajectory`.

Data flow: ``simulate`` validates and reshapes the user's ``q0, v0: (*batch, N, n)`` into the
internal layout ``(N, n, B)`` (batch axis last, which XLA vectorises best on CPU), picks a
stepper (:mod:`netpbc.steppers`; ``method=`` names map onto them), runs the one driver
(:func:`netpbc.rollout.trajectory`: one ``jit``, a ``lax.scan`` over saved points of the
stepper's block of ``save_every`` steps), and returns a :class:`Trajectory` whose fields have
the batch axes first. Static: the number of steps, ``save_every``, the stepper's class and
static fields, the network's sizes and classes; everything else (gains, masses, ``dt``,
initial states, edge endpoints, tolerances) is traced, so new values reuse the compiled rollout.

A sample whose state becomes non-finite or exceeds ``1e10`` in magnitude is frozen at its last
good state and flagged in ``Trajectory.status``; the other samples are unaffected (every
operation acts per sample), and its saved values after the failure are NaN.
"""

from __future__ import annotations

import dataclasses
import enum
import math
import warnings
from functools import partial
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from . import actuators, effects, memory
from ._checks import as_float, check_finite, is_concrete, warn_float32_once
from .methods import from_method
from .network import Network
from .parallel import Execution, run_trajectory
from .rollout import trace_count
from .stability import max_stable_dt
from .state import State

__all__ = ["Status", "Trajectory", "prepare_state", "simulate", "simulate_with", "trace_count"]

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
        zeta: ``(..., T, E, n)`` edge state, or None for laws without one; ``(..., T, 2E, n)``
            under :class:`~netpbc.effects.Delay` or :class:`~netpbc.effects.PacketLoss` (each
            endpoint's copy: rows ``0..E-1`` the tails', ``E..2E-1`` the heads').
        tau: ``(..., T, N, n)`` applied torques (law output at the saved state; with effects, what
            the plant receives: saturated, held).
        storage: ``(..., T)`` the law's storage function ``S``.
        status: ``(...,)`` int :class:`Status` codes (0 ok, 1 diverged, 2 non-finite).
        failure_time: ``(...,)`` time of the step that failed (s), ``inf`` when ok.
        dt: the step (s).
        monitors: what happened between saved points, recorded at every step by the stepper
            (:class:`~netpbc.effects.EffectRK4`), ``{name: (...,)}``, or None:
            ``saturated_steps`` (steps on which the law asked more than a
            :class:`~netpbc.effects.Saturation` limit), ``max_torque_ratio`` (the largest
            ``tau / limit`` the law asked), ``messages``, ``messages_lost``
            (:class:`~netpbc.effects.PacketLoss`).
        xi: ``(..., T, N, p)`` the law's agent state (the adaptive laws' estimate ``theta_hat``),
            or None for laws without one (:attr:`Controller.has_agent_state`).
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
    monitors: dict | None = None
    xi: jax.Array | None = None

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
                          pick(self.storage), pick(self.status), pick(self.failure_time), self.dt,
                          None if self.monitors is None else {k: pick(v) for k, v in self.monitors.items()},
                          pick(self.xi))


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


def prepare_state(net: Network, q0, v0, zeta0, init_edge_state: bool = True):
    """Validate ``q0, v0 (..., N, n)`` (and ``zeta0 (..., E, n)``) and return the batch-last
    :class:`State` and the batch shape; ``init_edge_state=False`` leaves ``zeta`` None when no
    ``zeta0`` is given (the sweep's chunk starts the law's edge state inside its program)."""
    N, n, E = net.num_agents, net.dim, net.num_edges
    if q0 is None:
        raise ValueError(f"q0 is None; pass the initial positions, an array of shape (N, n) = ({N}, {n}) or (B, N, n).")
    q0 = as_float(q0, "q0")
    v0 = jnp.zeros_like(q0) if v0 is None else as_float(v0, "v0")  # None: start at rest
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
    xi = net.controller.init_agent_state(net, q) if net.controller.has_agent_state else None
    if not net.controller.has_edge_state or (zeta0 is None and not init_edge_state):
        if zeta0 is not None:
            raise ValueError(f"zeta0 was given but {type(net.controller).__name__} has no edge state; drop zeta0.")
        return State(q, v, None, xi), batch
    if zeta0 is not None:
        zeta0 = as_float(zeta0, "zeta0")
        if zeta0.ndim < 2 or tuple(zeta0.shape[-2:]) != (E, n):
            raise ValueError(f"zeta0 has shape {tuple(zeta0.shape)}; expected (..., E, n) = (..., {E}, {n}).")
        check_finite(zeta0, "zeta0")
        zeta0 = jnp.broadcast_to(zeta0, batch + (E, n))
        zeta0, _ = _batch_last(zeta0, (E, n))
    zeta = effects.field.edge_state_copies(net, net.controller.init_edge_state(net, q, zeta0))
    return State(q, v, zeta, xi), batch


def _check_reference(net: Network, t0) -> None:
    """Refuse a reference that is not finite at ``t0`` (a NaN set point), before anything is traced."""
    if not is_concrete((net.reference, t0)):
        return
    with jax.ensure_compile_time_eval():  # under an outer jit: evaluated now, not staged out
        qd = net.reference(jnp.asarray(t0, dtype=jnp.result_type(float)))
    if not is_concrete(qd):  # a reference function closing over traced values
        return
    qd = np.asarray(qd)
    if not np.all(np.isfinite(qd)):
        raise ValueError(
            f"the reference is not finite at t0 = {float(t0):g} s (q_d = {qd}); give a finite reference "
            "(e.g. netpbc.reference.Constant(0.36))."
        )


def num_steps_for(t_final: float, dt: float) -> int:
    """``t_final / dt`` as an integer; refuses a horizon that is not a whole number of steps."""
    if not float(t_final) > 0 or not math.isfinite(float(t_final)):
        raise ValueError(f"t_final must be a finite horizon > 0 (s), got t_final = {t_final}; pass e.g. t_final = 10.0.")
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
    t_final: float | None = None,
    dt: Any = 1e-3,
    zeta0: Any = None,
    save_every: int = 1,
    *,
    t0: float = 0.0,
    num_steps: int | None = None,
    method: Any = "rk4",
    plant: str = "model",
    key: Any = None,
    check_dt: str = "raise",
    check_memory: str = "raise",
) -> Trajectory:
    """Simulate the closed loop from a batch of initial conditions in one jitted call.

    A pure JAX function of its array arguments: ``jax.jit``, ``jax.grad`` and ``jax.vmap`` (over
    gains, model parameters, initial states) apply at every batch size and for every stepper and
    give the numbers of a plain call. A concrete batch uses every core: split over threads of
    this process on one CPU device (at least :data:`netpbc.parallel.MIN_SHARE` samples per
    thread), sharded over the process's CPU devices when it has several (:mod:`netpbc.parallel`),
    with the numbers of a one-thread call; inside a trace nothing is split. Execution options
    (``Execution(threads=1)`` to opt out, sharding, sub-batches) are :func:`simulate_with`'s,
    worker processes and clusters :mod:`netpbc.executors`'. On an MJCF model with force ranges,
    a law whose torque at the initial states exceeds them is warned about once
    (:func:`check_torque_limits`).

    Args:
        net: the :class:`~netpbc.Network`.
        q0, v0: initial positions (rad or m) and velocities (rad/s or m/s) ``(..., N, n)``;
            leading axes are a batch, simulated together. They broadcast against each other.
            ``v0=None``: at rest.
        t_final: horizon (s), a whole number of steps of ``dt``; default 10 s. Give it or
            ``num_steps``, not both.
        dt: step (s); may be a traced scalar when ``num_steps`` is given.
        zeta0: initial edge state ``(..., E, n)`` for laws with one (default: ``zeta_d`` for
            :class:`ArtificialSpring`, ``B^T q0`` for :class:`ArcakDiffusive`).
        save_every: keep every ``save_every``-th step (memory ``T = steps/save_every + 1``).
        t0: initial time (s).
        num_steps: number of steps instead of ``t_final`` (lets ``dt`` be traced).
        method: a stepper object (:mod:`netpbc.steppers`: ``RK4()``, ``Tsit5(rtol=1e-8)``,
            ``Diffrax(...)``, ``TransitionMatrix()``, ``Exact()``, :class:`~netpbc.rosenbrock.RosenbrockW`),
            or a name that maps to one (:func:`netpbc.methods.from_method`):

            * ``"rk4"`` (default): classical RK4 with step ``dt``; on a small affine closed loop
              (linear agents such as point masses, state size ``<= netpbc.linear.LINEAR_MAX_STATE``)
              RK4's exact transition matrix applied to the whole batch as one matmul, the same
              trajectory to round-off (``method=netpbc.steppers.RK4()`` forces plain RK4);
            * ``"exact"``: exact discretisation of an affine closed loop with a constant
              reference (``expm``); ``dt * save_every`` is then only the output spacing;
            * ``"tsit5"``, ``"dopri5"``, ``"dopri8"``: adaptive diffrax pairs at ``rtol = atol =
              1e-10``, one shared step size for the batch (a batch in which a sample failed is
              solved again sample by sample); ``"kvaerno5"``: diffrax's implicit solver, per
              sample; ``"rosw"``: an adaptive Rosenbrock-W method for stiff arms.
        plant: ``"model"``: the agents follow the model's ``M``, ``C``, ``g``; ``"mjx"``: MuJoCo
            MJX steps the physics of an MJCF model (:mod:`netpbc.plants`).
        key: a PRNG key (``jax.random.key(0)``) for the network's random effects
            (:class:`~netpbc.effects.MeasurementNoise`, :class:`~netpbc.effects.PacketLoss`):
            one stream per sample, so the same key gives the same rollout and samples are
            independent. Required when the network has one; traced.
        check_dt: ``"raise"`` (default), ``"warn"`` or ``"off"``: what to do when ``dt`` is
            outside RK4's stability region for the closed loop's fastest linearized rate
            (:func:`netpbc.stability.max_stable_dt`; steppers whose ``rk4_region`` is True).
        check_memory: ``"raise"`` (default), ``"warn"`` or ``"off"``: what to do when the run's
            memory estimate (:mod:`netpbc.memory`) exceeds the memory available now.

    Returns:
        A :class:`Trajectory`; batch axes first in every field.

    Raises:
        ValueError: bad shapes, NaN initial states or reference, both or neither of ``t_final``
            and ``num_steps`` meaningful, a horizon that is not a whole number of steps or not
            > 0, a run whose memory estimate exceeds the available memory, a ``save_every`` that
            does not divide the steps, a stepper that cannot integrate this network, or
            (``check_dt="raise"``) an unstable ``dt``.
    """
    return simulate_with(Execution(), net, q0, v0, t_final, dt, zeta0, save_every, t0=t0, num_steps=num_steps,
                         method=method, plant=plant, key=key, check_dt=check_dt, check_memory=check_memory)


def _choice(value, name: str) -> None:
    if value not in ("raise", "warn", "off"):
        raise ValueError(f"{name} must be 'raise', 'warn' or 'off', got {value!r}.")


def _horizon(t_final, dt, num_steps, save_every) -> int:
    """The number of steps, checked (module-level errors of :func:`simulate`)."""
    if num_steps is None:
        if not is_concrete(dt):
            raise ValueError("dt is traced: pass num_steps as well (t_final / dt must be static).")
        if not float(dt) > 0:
            raise ValueError(f"dt must be positive, got {dt}.")
        num_steps = num_steps_for(10.0 if t_final is None else t_final, dt)
    elif t_final is not None:
        raise ValueError(f"pass t_final (s) or num_steps, not both (got t_final = {t_final}, num_steps = "
                         f"{num_steps}); drop one.")
    elif isinstance(num_steps, bool) or not isinstance(num_steps, (int, np.integer)) or num_steps < 1:
        raise ValueError(f"num_steps must be a positive integer, got {num_steps!r}.")
    if isinstance(save_every, bool) or not isinstance(save_every, (int, np.integer)) or save_every < 1:
        raise ValueError(f"save_every must be a positive integer, got {save_every!r}.")
    if num_steps % save_every:
        raise ValueError(
            f"save_every = {save_every} does not divide the {num_steps} steps; pick a divisor "
            f"(e.g. {math.gcd(num_steps, save_every) or 1})."
        )
    return int(num_steps)


def _check_step(net, stepper, x0, dt, check_dt) -> None:
    """``check_dt``: refuse (or warn about) a fixed step outside RK4's stability region of the
    nominal closed loop (effects off, one edge state per edge)."""
    if check_dt == "off" or not stepper.rk4_region or not is_concrete((net, dt)):
        return
    limit, rate = max_stable_dt(*effects.nominal(net, x0))
    if float(dt) > limit:
        msg = (
            f"dt = {float(dt):g} s is outside RK4's stability region for this closed loop (fastest "
            f"linearized rate {rate:.4g} 1/s); the largest stable dt is about {limit:.4g} s. "
            "Use a smaller dt, lower the gains, a stiff method (method='rosw'), or pass check_dt='off'."
        )
        if check_dt == "raise":
            raise ValueError(msg)
        warnings.warn(msg, stacklevel=3)


CHECKED_SAMPLES = 256  #: initial states whose nominal torque is checked against the model's force ranges
_CHUNK = 16
_WARNED: set = set()


@jax.jit
def _nominal_torque(net, t0, x0):
    bare, x = effects.nominal(net, x0)
    return bare.applied_torque(t0, x)


def check_torque_limits(net: Network, x0: State, t0) -> str | None:
    """Warn once (per model, law, agent and joint) when the nominal law's torque at the initial
    states ``x0`` (the first :data:`CHECKED_SAMPLES`) exceeds the force ranges of the agents'
    MJCF model (:func:`netpbc.actuators.model_force_limits`); nothing when an effect already
    acts on the torque (:class:`~netpbc.effects.Saturation`), the inputs are traced, or the model
    has no force ranges. Returns the warning's text (None when nothing was said)."""
    limits = actuators.model_force_limits(net.model)
    if limits is None or any(e.acts_on_torque for e in net.effects) or not is_concrete((net, x0, t0)):
        return None
    B = int(x0.q.shape[-1])
    n = min(B, CHECKED_SAMPLES)
    ids = np.concatenate([np.arange(n), np.zeros((-n) % _CHUNK, int)])  # chunks of one size: one compilation
    t = jnp.asarray(t0, x0.q.dtype)
    taus = [np.asarray(_nominal_torque(net, t, jax.tree_util.tree_map(lambda a: jnp.take(a, ids[k:k + _CHUNK], axis=-1),
                                                                      x0)))
            for k in range(0, len(ids), _CHUNK)]
    where = actuators.torque_excess(limits, np.concatenate(taus, axis=-1)[..., :n], net.model.joint_names)
    if where is None:
        return None
    head = where.split(":", 1)[0]
    key = (net.model.name, type(net.controller).__name__, head)
    if key in _WARNED:
        return None
    _WARNED.add(key)
    msg = (f"MJCF model {net.model.name!r}: {where}; netpbc applies no actuator limit unless asked: add "
           "effects=(netpbc.effects.Saturation(),) to clip to the model's ranges, or lower the gains.")
    warnings.warn(msg, stacklevel=4)
    return msg


def simulate_with(execution: Execution, net: Network, q0: Any, v0: Any, t_final: float | None = None, dt: Any = 1e-3,
                  zeta0: Any = None, save_every: int = 1, **options) -> Trajectory:
    """:func:`simulate` under explicit execution options (:class:`netpbc.parallel.Execution`:
    sharding over CPU devices, sub-batches); ``options`` are :func:`simulate`'s keywords. The
    numbers are those of :func:`simulate` (to round-off in the implicit methods' solves, and to
    the tolerance for a shared-step solve split per device)."""
    t0, num_steps = options.pop("t0", 0.0), options.pop("num_steps", None)
    method, plant, key = options.pop("method", "rk4"), options.pop("plant", "model"), options.pop("key", None)
    check_dt, check_memory = options.pop("check_dt", "raise"), options.pop("check_memory", "raise")
    if options:
        raise ValueError(f"unknown option(s) {sorted(options)} of simulate; its keywords are t0, num_steps, method, "
                         "plant, key, check_dt, check_memory (tolerances go into the stepper: method="
                         "netpbc.steppers.Tsit5(rtol=1e-8); sharding and sub-batches into netpbc.parallel.Execution).")
    if not isinstance(net, Network):
        raise ValueError(f"net must be a netpbc.Network, got {type(net).__name__}.")
    if plant != "model" and isinstance(method, str):
        from .plants import check_plant

        check_plant(net, plant)
    stepper = from_method(net, method, plant)
    stepper.check(net)
    _choice(check_dt, "check_dt")
    _choice(check_memory, "check_memory")
    num_steps = _horizon(t_final, dt, num_steps, save_every)
    x0, batch = prepare_state(net, q0, v0, zeta0)
    stepper = effects.configure(net, stepper, dt, key, int(x0.q.shape[-1]), num_steps)
    dtype = x0.q.dtype
    warn_float32_once(dtype, "simulate")
    _check_reference(net, t0)
    memory.check(net.num_agents, net.dim, net.num_edges, int(x0.q.shape[-1]), num_steps // save_every + 1,
                 jnp.dtype(dtype).itemsize, x0.zeta is not None, check_memory)
    dt_arr = jnp.asarray(dt, dtype=dtype)
    _check_step(net, stepper, x0, dt, check_dt)
    check_torque_limits(net, x0, t0)
    xs, taus, Ss, status, tfail, mon = run_trajectory(execution, stepper, net, x0, jnp.asarray(t0, dtype), dt_arr,
                                                      num_steps, int(save_every))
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
        monitors=None if mon is None else {k: a.reshape(batch) for k, a in mon.items()},
        xi=None if xs.xi is None else _batch_first(xs.xi, batch),
    )
