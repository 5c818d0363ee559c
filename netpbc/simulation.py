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

from ._checks import as_float, check_finite, is_concrete, warn_float32_once
from .network import Network, State

SUB_BATCH = 256  #: samples per sub-batch when every core is busy (``simulate(sub_batch=None)``)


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
# the driver and the steppers live in netpbc.rollout / netpbc.steppers; these names stay here
from .rollout import trace_count  # noqa: E402,F401
from .steppers import (  # noqa: E402,F401
    DIVERGENCE_BOUND, Diffrax, Stepper, guard, rk4_increment, rk4_step, sample_max as _sample_max,
)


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
    if not net.controller.has_edge_state or (zeta0 is None and not init_edge_state):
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
    if net.effects:  # Delay / PacketLoss: each endpoint keeps its own copy (netpbc.effects)
        from .effects.field import edge_state_copies

        zeta = edge_state_copies(net, zeta)
    return State(q, v, zeta), batch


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
    t_final: float = 10.0,
    dt: Any = 1e-3,
    zeta0: Any = None,
    save_every: int = 1,
    *,
    t0: float = 0.0,
    num_steps: int | None = None,
    check_dt: str = "raise",
    method: str | Stepper = "rk4",
    plant: str = "model",
    rtol: float = 1e-10,
    atol: float = 1e-10,
    max_steps: int = 100_000,
    linear: bool | None = None,
    stepper: Stepper | None = None,
    shard: bool | str | None = None,
    check_memory: str = "raise",
    key: Any = None,
    sub_batch: int | None = None,
    _cores_busy: bool = False,
) -> Trajectory:
    """Simulate the closed loop from a batch of initial conditions in one jitted call.

    A pure JAX function of its array arguments: ``jax.jit``, ``jax.grad`` and ``jax.vmap`` (over
    gains, model parameters, initial states) apply at every batch size and for every stepper and
    give the numbers of a plain call. Multi-core throughput comes from outside it: shard the
    batch over CPU devices (give the process several, :func:`netpbc.parallel.use_cpu_devices`
    or ``XLA_FLAGS``, and ``simulate`` shards a concrete batch over them) or run batches on
    an executor (the sweep's).

    Args:
        net: the :class:`~netpbc.Network`.
        q0, v0: initial positions (rad or m) and velocities ``(..., N, n)``; leading axes are a
            batch, simulated together. They broadcast against each other. ``v0=None``: at rest.
        t_final: horizon (s); must be a whole number of steps of ``dt``.
        dt: step (s); may be a traced scalar when ``num_steps`` is given.
        zeta0: initial edge state ``(..., E, n)`` for laws with one (default: ``zeta_d`` for
            :class:`ArtificialSpring`, ``B^T q0`` for :class:`ArcakDiffusive`).
        save_every: keep every ``save_every``-th step (memory ``T = steps/save_every + 1``).
        t0: initial time (s).
        num_steps: number of steps; when given, ``t_final`` is ignored (lets ``dt`` be traced).
        check_dt: ``"raise"`` (default), ``"warn"`` or ``"off"``: what to do when ``dt`` is
            outside RK4's stability region for the closed loop's fastest linearized rate
            (:func:`netpbc.stability.max_stable_dt`; fixed-step RK4 steppers only).
        method: a stepper object (:mod:`netpbc.steppers`), or a name that maps to one:

            * ``"rk4"`` (default): :class:`~netpbc.steppers.RK4`, classical RK4 with step ``dt``.
              For a small affine closed loop (linear agents such as point masses; state size
              ``<= netpbc.linear.LINEAR_MAX_STATE``) :class:`~netpbc.steppers.TransitionMatrix`,
              RK4's exact transition matrix applied to the whole batch as one matmul: the same
              trajectory to round-off (``linear=False`` forces :class:`RK4`).
            * ``"exact"``: :class:`~netpbc.steppers.Exact`, exact discretisation of an affine
              closed loop with a constant reference (``expm``): the solution at the saved times
              to round-off; ``dt * save_every`` is then only the output spacing.
            * ``"tsit5"``, ``"dopri5"``, ``"dopri8"``: :class:`~netpbc.steppers.Diffrax` with
              that adaptive Runge-Kutta pair, tolerances ``rtol``, ``atol``, one shared step
              size for the batch, saving every ``save_every * dt``. When a sample fails in the
              shared solve, the batch is solved again sample by sample.
            * ``"kvaerno5"``: the implicit (L-stable ESDIRK) diffrax solver, per sample: stiff
              arms (light, stiffly-gained wrists) at a step set by accuracy, not stability.
            * ``"rosw"``: :class:`~netpbc.rosenbrock.RosenbrockW`, an adaptive linearly-implicit
              Rosenbrock-W method (ROS34PW2, order 3, L-stable) with the network's Jacobian
              refreshed once per saved block, per-sample step control: stiff arms for less than
              RK4 costs at its step limit (benchmarks/RESULTS.md, stiff_xarm7).
        plant: ``"model"``: the agents follow the model's ``M``, ``C``, ``g``;
            ``"mjx"``: MuJoCo MJX steps the physics of an MJCF model (:mod:`netpbc.plants`;
            the stepper :class:`~netpbc.steppers.Plant`).
        rtol, atol, max_steps: tolerances and step budget of the adaptive methods.
        linear: None (auto), True or False: use the transition-matrix rollout of ``"rk4"``.
        stepper: a stepper object (same as passing it as ``method``).
        shard: None (default): shard a concrete batch of at least two samples per device over
            the process's CPU devices when it has several (:mod:`netpbc.parallel`; the same
            numbers as unsharded), except a shared-step adaptive solve, whose step-size
            control would need the devices to agree at every step; True: that one too (XLA
            partitions the one solve: an all-reduce per step, the unsharded numbers); ``"per_device"``:
            that one as one shared-step solve per device on its share (no communication, every core
            busy; a sample's steps are then set by the samples of its device, as they are by the
            batch's in a one-device call: the numbers agree with the unsharded ones to the
            tolerance, not to round-off); False: never.
        check_memory: ``"raise"`` (default), ``"warn"`` or ``"off"``: what to do when the run's
            memory estimate (:mod:`netpbc.memory`: state, RK4 stages, edge arrays, the saved
            trajectory, for the whole batch) exceeds the memory available now.
        key: a PRNG key (``jax.random.key(0)``) for the network's random effects
            (:class:`~netpbc.effects.MeasurementNoise`, :class:`~netpbc.effects.PacketLoss`):
            split into one stream per sample, so the same key gives the same rollout and samples
            are independent. Required when the network has one; traced.
        sub_batch: run the batch in sub-batches of this many samples, one after the other inside
            the one program (:func:`netpbc.rollout.sub_batched`, ``lax.map``): the same numbers
            (to round-off in the implicit methods' linear solves),
            the working set of ``sub_batch`` samples. None (default): :data:`SUB_BATCH` samples
            when every core is busy (the batch sharded over several CPU devices, a share of
            :func:`netpbc.parallel.simulate_threaded`, or of a :class:`netpbc.parallel.ProcessPool`
            worker), where a smaller working set keeps a
            light model's rollout in cache (point masses: about 1.2x, ``benchmarks/pure_core.py``),
            else the whole batch (one device may then spread a large step over its threads);
            0: the whole batch. Only for steppers that act on each sample alone (not a
            shared-step adaptive solve, not stepper-level effects). Static.

    Returns:
        A :class:`Trajectory`; batch axes first in every field.

    Raises:
        ValueError: bad shapes, NaN initial states or reference, a horizon that is not a whole
            number of steps or not > 0, a run whose memory estimate exceeds the available memory, a ``save_every`` that does not divide the steps, a stepper that cannot
            integrate this network, or (``check_dt="raise"``) an unstable ``dt``.
    """
    from .rollout import trajectory, trajectory_with_fallback
    from .steppers import RK4, Plant, TransitionMatrix, from_method

    if not isinstance(net, Network):
        raise ValueError(f"net must be a netpbc.Network, got {type(net).__name__}.")
    if stepper is None and isinstance(method, Stepper):
        stepper = method
    if stepper is not None:
        if not isinstance(stepper, Stepper):
            raise ValueError(f"stepper must be a netpbc.steppers.Stepper (e.g. netpbc.steppers.RK4()), got {type(stepper).__name__}.")
        if plant != "model" and not isinstance(stepper, Plant):
            raise ValueError(f"plant = {plant!r} steps the physics itself: drop plant= or pass netpbc.steppers.Plant({plant!r}).")
    else:
        if plant != "model":
            from .plants import check_plant

            check_plant(net, plant)
        stepper = from_method(net, method, plant, linear, rtol, atol, max_steps)
    stepper.check(net)
    if check_dt not in ("raise", "warn", "off"):
        raise ValueError(f"check_dt must be 'raise', 'warn' or 'off', got {check_dt!r}.")
    if sub_batch is not None and (isinstance(sub_batch, bool) or not isinstance(sub_batch, (int, np.integer))
                                  or sub_batch < 0):
        raise ValueError(f"sub_batch must be None or an integer >= 0 (samples per sub-batch; 0: all at once), "
                         f"got {sub_batch!r}.")
    if not (shard is None or isinstance(shard, bool) or shard == "per_device"):
        raise ValueError(f"shard must be None, True, False or 'per_device', got {shard!r}.")
    if check_memory not in ("raise", "warn", "off"):
        raise ValueError(f"check_memory must be 'raise', 'warn' or 'off', got {check_memory!r}.")
    if num_steps is None:
        if not is_concrete(dt):
            raise ValueError("dt is traced: pass num_steps as well (t_final / dt must be static).")
        if not float(dt) > 0:
            raise ValueError(f"dt must be positive, got {dt}.")
        num_steps = num_steps_for(t_final, dt)
    elif not isinstance(num_steps, (int, np.integer)) or num_steps < 1:
        raise ValueError(f"num_steps must be a positive integer, got {num_steps!r}.")
    if not isinstance(save_every, (int, np.integer)) or save_every < 1:
        raise ValueError(f"save_every must be a positive integer, got {save_every!r}.")
    if num_steps % save_every:
        raise ValueError(
            f"save_every = {save_every} does not divide the {num_steps} steps; pick a divisor "
            f"(e.g. {math.gcd(num_steps, save_every) or 1})."
        )
    x0, batch = prepare_state(net, q0, v0, zeta0)
    if net.effects:
        from .effects import EffectRK4, configure

        stepper = configure(net, stepper, dt, key, int(x0.q.shape[-1]))
        if isinstance(stepper, EffectRK4):
            shard = False  # the per-sample keys and buffers follow the batch on one device
    dtype = x0.q.dtype
    warn_float32_once(dtype, "simulate")
    _check_reference(net, t0)
    from . import memory

    memory.check(net.num_agents, net.dim, net.num_edges, int(x0.q.shape[-1]), num_steps // save_every + 1,
                 jnp.dtype(dtype).itemsize, x0.zeta is not None, check_memory)
    dt_arr = jnp.asarray(dt, dtype=dtype)
    from .effects.stepper import EffectRK4

    fixed = (RK4, Plant, TransitionMatrix, EffectRK4)
    if check_dt != "off" and isinstance(stepper, fixed) and is_concrete((net, dt)):
        from .stability import max_stable_dt

        if net.effects:  # RK4's region of the nominal closed loop (effects off, one edge state per edge)
            from .effects.field import nominal_state

            limit, rate = max_stable_dt(net.replace(effects=()), nominal_state(net, x0))
        else:
            limit, rate = max_stable_dt(net, x0)
        if float(dt) > limit:
            msg = (
                f"dt = {float(dt):g} s is outside RK4's stability region for this closed loop (fastest "
                f"linearized rate {rate:.4g} 1/s); the largest stable dt is about {limit:.4g} s. "
                "Use a smaller dt, lower the gains, a stiff method (method='rosw'), or pass check_dt='off'."
            )
            if check_dt == "raise":
                raise ValueError(msg)
            warnings.warn(msg, stacklevel=2)
    from .parallel import shard_state

    shared_step = isinstance(stepper, Diffrax) and not stepper.per_sample
    x0, B, mesh = shard_state(x0, (shard in (True, "per_device")) if shared_step else shard is not False)
    # a shared-step adaptive solve in which a sample failed is solved again sample by sample:
    # decided on the host for a concrete call (compiles the per-sample solve only when needed),
    # by lax.cond inside the program when traced (jit, grad, vmap): the same numbers either way
    concrete = is_concrete((net, x0, dt_arr))
    per_device = mesh is not None and (not shared_step or shard == "per_device")
    independent = not shared_step and not isinstance(stepper, EffectRK4)  # each sample's rollout alone
    if sub_batch is None:
        sub_batch = SUB_BATCH if independent and (_cores_busy or per_device) else 0
    elif sub_batch and not independent:
        raise ValueError(f"sub_batch = {sub_batch}: {stepper.name} does not act on each sample alone (a shared step "
                         "size, or the effects' per-sample buffers); drop sub_batch (or use per_sample=True).")
    sub_batch = int(sub_batch)
    run = trajectory_with_fallback if shared_step and not concrete else partial(trajectory, sub_batch=sub_batch)
    go = lambda x, s=stepper: run(s, net, x, jnp.asarray(t0, dtype), dt_arr, int(num_steps), int(save_every))  # noqa: E731
    if per_device:  # every device runs its share (netpbc.parallel)
        from .parallel import per_device_trajectory

        go = lambda x, s=stepper: per_device_trajectory(s, net, x, jnp.asarray(t0, dtype), dt_arr,  # noqa: E731
                                                        int(num_steps), int(save_every), mesh, sub_batch)
    out = go(x0)  # a shared-step solve on sharded input: XLA partitions it (all-reduce per step)
    if shared_step and concrete and not bool(np.all(np.asarray(out[3]) == 0)):
        out = go(x0, dataclasses.replace(stepper, per_sample=True))
    if x0.q.shape[-1] != B:  # drop the padding of a sharded batch
        out = jax.tree_util.tree_map(lambda a: a[..., :B], out)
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
