"""Steppers: how a rollout advances the closed loop, as objects in the manner of diffrax solvers.

Every rollout (``simulate``, the sweep's metrics chunk, ``tuning``) runs the one driver
:func:`netpbc.rollout.drive`: a ``lax.scan`` over saved blocks in which the stepper advances the
batch-last state ``x: State`` (``q, v: (N, n, B)``, ``zeta: (E, n, B)``) by ``block`` steps of
``dt`` seconds. A stepper is an ``equinox.Module``: its class and static fields are part of the
compiled program (changing them recompiles), its array fields are traced.

* :class:`RK4`: classical Runge-Kutta with step ``dt`` on the model's ODE (the default).
* :class:`Plant`: another plant steps the physics (``Plant("mjx")``: MuJoCo MJX, :mod:`netpbc.plants`).
* :class:`TransitionMatrix`: RK4 of an affine closed loop as one ``S x S`` matmul per step
  (:mod:`netpbc.linear`), the same trajectory as :class:`RK4` to round-off.
* :class:`Exact`: exact discretisation ``expm(block dt A)`` of an affine closed loop with a
  constant reference, one matmul per saved block.
* :class:`netpbc.rosenbrock.RosenbrockW` (``method="rosw"``): an adaptive linearly-implicit
  Rosenbrock-W method (ROS34PW2), W the network's Jacobian once per saved block (stiff arms).
* :class:`Diffrax`: an adaptive diffrax solver (``Diffrax(diffrax.Tsit5(), rtol, atol)``, also
  implicit ones such as ``diffrax.Kvaerno5()`` for stiff arms), one shared step size for the
  batch, or one per sample (``per_sample=True``).

The contract (what :func:`netpbc.rollout.drive` calls):

* ``init(net, x0, t0, dt, block) -> aux``: precomputation (a transition matrix, a solver state);
* ``advance(net, aux, t, x, dt, block, status, tfail) -> (x_new, tau, aux, status, tfail)``:
  ``block`` steps from time ``t``; ``tau`` is the law's torque at ``(t, x)`` ``(N, n, B)`` or
  None when the stepper does not compute it. A sample whose state becomes non-finite or exceeds
  :data:`DIVERGENCE_BOUND` is frozen at its last good state and flagged (:func:`guard`).
* or, for a stepper whose ``whole_horizon`` is True, ``solve(net, x0, t0, dt, num_blocks, block)
  -> (xs, status, tfail)``: every block-start state at once, ``xs`` with a leading axis of
  ``num_blocks + 1`` and ``status (num_blocks + 1, B)`` as :func:`guard` would have left it
  before each block (:func:`freeze_saved` turns raw saved states into these); the driver then only
  observes. :class:`Diffrax` does this for explicit pairs (one solve, saved by dense output).
"""

from __future__ import annotations

from typing import Any, ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp

from .reference import Constant
# the one RK4 tableau (unrolled, or its stages as one loop for large fields), re-exported here
from .rk4 import STAGE_LOOP_EQNS, field_size, loops_stages, rk4_increment, rk4_step, rk4_tableau, zeros_like  # noqa: F401
from .state import State

DIVERGENCE_BOUND = 1e10


# ---------------------------------------------------------------------- shared pieces
def sample_max(x) -> jax.Array:
    """``max |state|`` per sample (last axis), ``(B,)``; NaN if any entry is NaN."""
    maxes = [jnp.max(jnp.abs(leaf.reshape(-1, leaf.shape[-1])), axis=0) for leaf in jax.tree_util.tree_leaves(x)
             if leaf.size]  # an edge state of a graph without edges is empty
    out = maxes[0]
    for m in maxes[1:]:
        out = jnp.maximum(out, m)  # NaN propagates
    return out


def guard(t, dt, x_old, x_new, status, tfail, failed=None):
    """Divergence freezing: returns ``(x_new or x_old per sample, status, tfail)``.

    A sample whose new state is non-finite or exceeds ``DIVERGENCE_BOUND`` (or whose ``failed``
    flag ``(B,)`` is set: a solver that gave up) gets status 1 (diverged) or 2 (non-finite) and
    ``tfail = t + dt`` the first time, and keeps its last good state from then on.
    ``status (B,)`` int, ``tfail (B,)``; ``x`` any pytree, batch axis last.
    """
    m = sample_max(x_new)
    bad = ~(m <= DIVERGENCE_BOUND)
    code = jnp.where(jnp.isfinite(m), 1, 2).astype(status.dtype)
    if failed is not None:
        bad = bad | failed
        code = jnp.where(failed, 1, code).astype(status.dtype)
    fresh = bad & (status == 0)
    status = jnp.where(fresh, code, status)
    tfail = jnp.where(fresh, t + dt, tfail)
    keep = status != 0
    x_new = jax.tree_util.tree_map(lambda a, b: jnp.where(keep, a, b), x_old, x_new)
    return x_new, status, tfail


def freeze_saved(ts, xs, ok):
    """:func:`guard`'s outcome from states saved by one solve: ``(xs, status, tfail)``.

    ``ts (T,)`` the saved times, ``xs`` the saved states (leading axis ``T``, batch axis last),
    ``ok (B,)`` the solver's success per sample (an unsuccessful solve leaves ``inf`` after the
    point where it stopped). A sample's first saved point that is non-finite or beyond
    :data:`DIVERGENCE_BOUND` gets status 1 (2 when non-finite and the solver succeeded) from there
    on, ``tfail`` its time, and the state before it in its place (frozen, as :func:`guard` does).
    A failed solve with no bad point is flagged at the last point. ``status (T, B)``, ``tfail (B,)``.
    """
    m = jax.vmap(sample_max)(xs)  # (T, B)
    bad = ~(m <= DIVERGENCE_BOUND)
    bad = bad.at[-1].set(bad[-1] | ~ok)
    after = jnp.cumsum(bad, axis=0) > 0  # (T, B)
    first = jnp.argmax(bad, axis=0)
    cols = jnp.arange(m.shape[1])
    code = jnp.where(jnp.isfinite(m[first, cols]) | ~ok, 1, 2).astype(jnp.int32)
    status = jnp.where(after, code[None], 0).astype(jnp.int32)
    tfail = jnp.where(after[-1], ts[first], jnp.inf).astype(ts.dtype)
    last_good = jnp.maximum(first - 1, 0)  # the first point is the initial state: finite

    idx = jnp.where(after, last_good[None], jnp.arange(m.shape[0])[:, None])  # (T, B): the point kept

    def take(a):
        # a: (T, ..., B); gather along T per sample
        flat = a.reshape(a.shape[0], -1, a.shape[-1])
        out = jnp.take_along_axis(flat, idx[:, None, :], axis=0)
        return out.reshape(a.shape)

    return jax.tree_util.tree_map(take, xs), status, tfail


# ---------------------------------------------------------------------- the stepper interface
class Stepper(eqx.Module):
    """Base class of the steppers (see the module docstring for the contract).

    A stepper declares what it can run; callers (``simulate``, :func:`netpbc.effects.configure`,
    the sweep) ask it, they never test its class:

    * ``remat_block``: the driver wraps each block in ``jax.checkpoint`` (reverse mode stores
      block-start states only); False for steppers that checkpoint themselves (diffrax's adjoint).
    * ``rk4_region``: a fixed step whose stability is RK4's region (``simulate``'s ``check_dt``).
    * ``field_effects``: runs the effects that act in the vector field (Saturation, Switching read
      at every evaluation); False: refuses every effect (:meth:`effects_refusal` says why).
    * ``hosts_carried_effects``: the effects that keep a state between fixed steps (sampled data,
      noise, delay, packet loss, a schedule held over each step) may run on
      :class:`netpbc.effects.EffectRK4`, RK4 with that state in its carry, in its place.
    * ``carries_effects``: it keeps that state itself (:class:`netpbc.effects.EffectRK4`).
    * :attr:`plant`: who steps the physics (``"model"``: the model's ODE).
    * :attr:`shared_step`: one step size for the whole batch (samples are not independent).
    * :attr:`independent_samples`: every sample's rollout depends on that sample alone, so the
      batch may be split (devices, sub-batches, executors) with the same numbers.
    """

    remat_block: ClassVar[bool] = True
    rk4_region: ClassVar[bool] = False
    field_effects: ClassVar[bool] = True
    hosts_carried_effects: ClassVar[bool] = False
    carries_effects: ClassVar[bool] = False

    @property
    def whole_horizon(self) -> bool:
        """True when :meth:`solve` computes every block-start state at once (module docstring)."""
        return False

    @property
    def plant(self) -> str:
        """Who steps the physics: ``"model"`` (the model's ODE) or another plant (``"mjx"``)."""
        return "model"

    @property
    def shared_step(self) -> bool:
        """One step size for the whole batch (an adaptive solve of the batch as one system)."""
        return False

    @property
    def independent_samples(self) -> bool:
        """Each sample's rollout depends on that sample alone (the batch may be split)."""
        return not self.shared_step and not self.carries_effects

    def for_samples(self, ids):
        """This stepper for the samples ``ids`` (an integer array) of its batch, to run a share of
        the batch apart (:mod:`netpbc.parallel`'s threads); None when its samples cannot run
        apart (a shared step size). Steppers with per-sample fields of their own slice them."""
        return self if self.independent_samples else None

    def effects_refusal(self, names: str) -> str:
        """Why this stepper does not run the effects ``names`` (when :attr:`field_effects` is False)."""
        return f"{self.name} does not step networks with effects ({names}); use method='rk4' for them."

    def solve(self, net, x0: State, t0, dt, num_blocks: int, block: int):
        """Every block-start state at once: ``(xs, status, tfail)`` (module docstring)."""
        raise NotImplementedError

    def init(self, net, x0: State, t0, dt, block: int) -> Any:
        """Precomputation before the first block (default: nothing)."""
        return None

    def advance(self, net, aux, t, x: State, dt, block: int, status, tfail):
        raise NotImplementedError

    def check(self, net) -> None:
        """Refuse a network this stepper cannot integrate (a ValueError naming the fix)."""

    def final_torque(self, net, aux, t, x: State, dt) -> jax.Array:
        """The torque applied at the last saved point ``(t, x)`` (default: the law's, saturated)."""
        return net.applied_torque(t, x)

    def monitors(self, aux) -> dict | None:
        """What the stepper recorded at every step for the certificate, from its final ``aux``
        (``{name: (B,)}``; :class:`netpbc.effects.EffectRK4`'s), or None."""
        return None

    @property
    def name(self) -> str:
        return type(self).__name__


class FixedStep(Stepper):
    """A stepper with a one-step map ``step(net, aux, t, x, dt) -> (x_new, tau)``, guarded at
    every step (so a failure time is exact to the step). A stepper whose ``aux`` changes from step
    to step (held values, buffers: :class:`netpbc.effects.EffectRK4`) overrides
    :meth:`step_aux` instead."""

    def step(self, net, aux, t, x: State, dt) -> tuple[State, jax.Array]:
        raise NotImplementedError

    def step_aux(self, net, aux, t, x: State, dt) -> tuple[State, jax.Array, Any]:
        """One step that may update ``aux``: ``(x_new, tau(t, x), aux_new)``."""
        x_new, tau = self.step(net, aux, t, x, dt)
        return x_new, tau, aux

    def advance(self, net, aux, t, x, dt, block, status, tfail):
        # remat: under reverse-mode AD a block stores one state per step and each step's stages
        # are recomputed (memory O(T + block), about 3 forward passes plus one backward)
        # The step index rides in the carry, not as the scan's xs: a slice of an index array
        # would be fused into (and recomputed by) every elementwise kernel that uses t_j.
        # tau(t, x) at the block's start is the first step's, kept in the carry: the step (the
        # field, MJX's mjx.step) is traced and compiled once, in the loop
        @jax.checkpoint
        def one(carry, _):
            x, aux, status, tfail, j, tau0 = carry
            tj = t + j.astype(dt.dtype) * dt
            x_new, tau, aux = self.step_aux(net, aux, tj, x, dt)
            x_new, status, tfail = guard(tj, dt, x, x_new, status, tfail)
            tau0 = None if tau is None else jnp.where(j == 0, tau, tau0)
            return (x_new, aux, status, tfail, j + 1, tau0), None

        if block == 1:  # the sweep's per-step blocks: no inner loop
            x1, tau, aux = self.step_aux(net, aux, t, x, dt)
            x1, status, tfail = guard(t, dt, x, x1, status, tfail)
            return x1, tau, aux, status, tfail
        tau0 = zeros_like(jax.eval_shape(lambda: self.step_aux(net, aux, t, x, dt)[1]))
        carry = (x, aux, status, tfail, jnp.zeros((), jnp.int32), tau0)
        (x, aux, status, tfail, _, tau), _ = jax.lax.scan(one, carry, None, length=block)
        return x, tau, aux, status, tfail


class RK4(FixedStep):
    """Classical fourth-order Runge-Kutta on the model's ODE, step ``dt``; ``tau`` from stage 1.

    ``stage_loop`` (static): the four stages as one loop (the field compiled once a step, not
    four times: :func:`rk4_tableau`), True or False; None (the default) chooses it for a field of
    more than :data:`STAGE_LOOP_EQNS` equations (MJCF arms) in a batch of at most
    :data:`netpbc.rk4.STAGE_LOOP_MAX_BATCH` samples (:func:`netpbc.rk4.loops_stages`), where
    compile time dominates; light models and large batches keep the unrolled stages XLA fuses
    across. The same numbers either way.
    """

    rk4_region: ClassVar[bool] = True
    hosts_carried_effects: ClassVar[bool] = True
    stage_loop: bool | None = eqx.field(static=True, default=None)

    def step(self, net, aux, t, x, dt):
        return rk4_step(net, t, x, dt, self.stage_loop)


class Plant(FixedStep):
    """Another plant steps the physics: ``Plant("mjx")`` (:func:`netpbc.plants.mjx_step`)."""

    rk4_region: ClassVar[bool] = True
    field_effects: ClassVar[bool] = False
    physics: str = eqx.field(static=True, default="mjx")

    def __init__(self, physics: str = "mjx"):
        self.physics = physics

    @property
    def plant(self) -> str:
        return self.physics

    def effects_refusal(self, names: str) -> str:
        return f"effects ({names}) are not applied by plant={self.plant!r}; use plant='model'."

    def check(self, net):
        from .plants import check_plant

        check_plant(net, self.plant)

    def step(self, net, aux, t, x, dt):
        from .plants import step_for

        return step_for(self.plant)(net, t, x, dt)

    @property
    def name(self) -> str:
        return f"Plant({self.plant!r})"


class TransitionMatrix(Stepper):
    """RK4 of an affine closed loop (:func:`netpbc.linear.is_affine`) as ``z + D z + c(t)`` per
    step on the flattened batch ``z: (S, B)`` (``D = R(dt A) - I``): the :class:`RK4`
    trajectory to round-off. Samples are columns, so the guard runs once per block (a failure
    time is the end of the block in which the sample failed). Returns no ``tau``."""

    rk4_region: ClassVar[bool] = True
    field_effects: ClassVar[bool] = False
    time_varying: bool | None = eqx.field(static=True, default=None)

    def _varying(self, net) -> bool:
        """``c(t)`` is recomputed every step unless the reference is constant (None: decided by it)."""
        return (not isinstance(net.reference, Constant)) if self.time_varying is None else bool(self.time_varying)

    def effects_refusal(self, names: str) -> str:
        return (f"effects ({names}) make the closed loop non-affine or time-varying, so {self.name} (transition "
                "matrix) does not apply; use method='rk4' or method=netpbc.steppers.RK4().")

    def check(self, net):
        from . import linear

        if not linear.is_affine(net):
            raise ValueError(
                f"TransitionMatrix needs an affine closed loop on plant='model'; {type(net.model).__name__} under "
                f"{type(net.controller).__name__} is not. Use method='rk4' (netpbc.steppers.RK4())."
            )

    def init(self, net, x0, t0, dt, block):
        from . import linear

        return linear.rk4_transition(net, t0, dt, x0, rk4_increment)

    def advance(self, net, aux, t, x, dt, block, status, tfail):
        from . import linear

        D, c0 = aux

        @jax.checkpoint
        def one(carry, _):
            z, j = carry
            c = linear.rk4_offset(net, t + j.astype(dt.dtype) * dt, dt, x, rk4_increment) if self._varying(net) else c0
            return (z + (D @ z + c[:, None]), j + 1), None

        z0 = linear.flatten(x)
        (z, _), _ = jax.lax.scan(one, (z0, jnp.zeros((), jnp.int32)), None, length=block)
        z, status, tfail = guard(t, block * dt, z0, z, status, tfail)
        return linear.unflatten(z, x), None, aux, status, tfail


class Exact(Stepper):
    """Exact discretisation of an affine closed loop with a constant reference: one block is
    ``x + (E - I) x + F`` with ``E = expm(block dt A)`` (:func:`netpbc.linear.exact_transition`),
    the solution at the saved times to round-off whatever ``dt``. Returns no ``tau``."""

    field_effects: ClassVar[bool] = False

    def effects_refusal(self, names: str) -> str:
        return (f"effects ({names}) make the closed loop non-affine or time-varying, so {self.name} (expm) does "
                "not apply; use method='rk4'.")

    def check(self, net):
        from .linear import check_exact

        check_exact(net)

    def init(self, net, x0, t0, dt, block):
        from . import linear

        return linear.exact_transition(net, t0, block * dt, x0)

    def advance(self, net, aux, t, x, dt, block, status, tfail):
        from . import linear

        D, c = aux
        z0 = linear.flatten(x)
        z = z0 + (D @ z0 + c[:, None])
        z, status, tfail = guard(t, block * dt, z0, z, status, tfail)
        return linear.unflatten(z, x), None, aux, status, tfail


class Diffrax(Stepper):
    """An adaptive diffrax solver with a PID step-size controller, ``rtol``, ``atol``.

    ``one_solve=True``: one ``diffrax.diffeqsolve`` over the whole horizon, the block-start
    states saved by the solver's dense output (``SaveAt(ts=...)``), so the steps are set by the
    tolerance alone and never cut to land on a saved point (5% fewer steps on the arms of
    ``benchmarks/pure_core.py``: 201 against 212); ``max_steps`` bounds the steps of the rollout. The default
    (None) is True for explicit Runge-Kutta pairs (``Tsit5``, ``Dopri5``, ``Dopri8``: each has an
    interpolant of its own order) and False for implicit solvers, whose third-order Hermite
    interpolant would not meet the tolerance between steps as large as a stiff solve takes.
    ``one_solve=False``: one ``diffeqsolve`` per saved block, the last step
    size and the solver's own state (FSAL stage) carried over to the next block (``max_steps``
    checked after each block; a block itself may take up to ``max_steps``). Either runs in the
    rescaled time ``s = (t' - t0) / (block dt)`` (errors are measured in state units, so the
    rescaling changes nothing, and the bounds are Python constants diffrax checks while tracing).

    ``per_sample=False``: the batch is one system with one shared step size (wide vector
    operations; the stiffest sample sets the step of all). ``True``: every sample is solved on
    its own (``vmap``), so a failure stays with the sample that caused it.

    Implicit solvers (``diffrax.Kvaerno5()``, ``diffrax.KenCarp5()``) solve a stiff arm at a
    step set by accuracy instead of RK4's stability limit; their Newton iteration uses a dense
    Jacobian of the solved system, so pair them with ``per_sample=True`` (``S x S`` per sample
    instead of ``SB x SB``).
    """

    remat_block: ClassVar[bool] = False  # diffrax's RecursiveCheckpointAdjoint checkpoints the solve
    solver: Any = eqx.field(static=True)
    rtol: Any = 1e-10
    atol: Any = 1e-10
    max_steps: int = eqx.field(static=True, default=100_000)
    per_sample: bool = eqx.field(static=True, default=False)
    one_solve: bool | None = eqx.field(static=True, default=None)

    @property
    def name(self) -> str:
        return f"Diffrax({type(self.solver).__name__})"

    @property
    def shared_step(self) -> bool:
        return not self.per_sample

    @property
    def whole_horizon(self) -> bool:
        if self.one_solve is not None:
            return bool(self.one_solve)
        import diffrax

        return isinstance(self.solver, diffrax.AbstractERK)

    def _solve_whole(self, net, x, t0, h, num_blocks: int):
        import diffrax
        import numpy as np

        ts = np.arange(num_blocks + 1, dtype=np.dtype(x.q.dtype))
        sol = diffrax.diffeqsolve(
            self._term(net, t0, h), self.solver, 0.0, float(num_blocks), None, x,
            saveat=diffrax.SaveAt(ts=ts), stepsize_controller=self._controller(),
            max_steps=self.max_steps, throw=False,
        )
        return sol.ys, sol.result == diffrax.RESULTS.successful

    def solve(self, net, x0, t0, dt, num_blocks, block):
        h = block * dt
        B = x0.q.shape[-1]
        if not self.per_sample:
            ys, ok = self._solve_whole(net, x0, t0, h, num_blocks)
            ok = jnp.broadcast_to(ok, (B,))
        else:
            ys, ok = self._per_sample(lambda x: self._solve_whole(net, x, t0, h, num_blocks), x0)
            ys = jax.tree_util.tree_map(lambda a: jnp.moveaxis(a, 0, -1)[..., 0, :], ys)  # (T, ..., B)
        ts = t0 + jnp.arange(num_blocks + 1, dtype=x0.q.dtype) * h
        return freeze_saved(ts, ys, ok)

    def _controller(self):
        import diffrax

        return diffrax.PIDController(rtol=self.rtol, atol=self.atol)

    def _term(self, net, t, h):
        import diffrax

        def field(s, y, args):
            dy = net.vector_field(t + h * s, y)[0]
            return jax.tree_util.tree_map(lambda a: h * a, dy)

        return diffrax.ODETerm(field)

    def _init_one(self, net, x, t0, h):
        term = self._term(net, t0, h)
        ctrl = self._controller()
        err_order = self.solver.error_order(term) if hasattr(self.solver, "error_order") else None
        tnext, cstate = ctrl.init(term, 0.0, 1.0, x, None, None, self.solver.func, err_order)
        ds = jnp.asarray(tnext, x.q.dtype)
        sstate = self.solver.init(term, 0.0, ds, x, None)
        return ds, sstate, cstate, jnp.zeros((), jnp.int32)

    def _solve_one(self, net, carry, t, x, h):
        import diffrax

        ds, sstate, cstate, used = carry
        term = self._term(net, t, h)
        sol = diffrax.diffeqsolve(
            term, self.solver, 0.0, 1.0, ds, x,
            saveat=diffrax.SaveAt(t1=True, solver_state=True, controller_state=True),
            stepsize_controller=self._controller(), max_steps=self.max_steps, throw=False,
            solver_state=sstate, controller_state=cstate,
        )
        steps = sol.stats["num_steps"]
        used = used + steps
        ok = (sol.result == diffrax.RESULTS.successful) & (used <= self.max_steps)
        y1 = jax.tree_util.tree_map(lambda a: a[0], sol.ys)
        # next block's first step: the mean accepted step of this one (in units of the block)
        ds = jnp.asarray(1.0, x.q.dtype) / jnp.maximum(steps, 1).astype(x.q.dtype)
        return (ds, sol.solver_state, sol.controller_state, used), y1, ok

    def _per_sample(self, fn, *args):
        """Run ``fn(x1, ...)`` on every sample: batch axis last in, per-sample leaves out."""
        def one(x, *rest):
            x = jax.tree_util.tree_map(lambda a: a[..., None], x)
            return fn(x, *rest)

        return jax.vmap(one, in_axes=(-1,) + (0,) * (len(args) - 1), out_axes=0)(*args)

    def init(self, net, x0, t0, dt, block):
        h = block * dt
        if not self.per_sample:
            return self._init_one(net, x0, t0, h)
        return self._per_sample(lambda x: self._init_one(net, x, t0, h), x0)

    def advance(self, net, aux, t, x, dt, block, status, tfail):
        h = block * dt
        if not self.per_sample:
            aux, y1, ok = self._solve_one(net, aux, t, x, h)
            failed = jnp.broadcast_to(~ok, status.shape)
        else:
            aux, y1, ok = self._per_sample(lambda xx, c: self._solve_one(net, c, t, xx, h), x, aux)
            y1 = jax.tree_util.tree_map(lambda a: jnp.moveaxis(a, 0, -1)[..., 0, :], y1)
            failed = ~ok
        x_new, status, tfail = guard(t, h, x, y1, status, tfail, failed)
        return x_new, None, aux, status, tfail


# ---------------------------------------------------------------------- diffrax solvers by name
def _diffrax(solver_name: str, doc: str):
    def make(rtol=1e-10, atol=1e-10, max_steps: int = 100_000, per_sample: bool | None = None,
             one_solve: bool | None = None) -> Diffrax:
        import diffrax

        solver = getattr(diffrax, solver_name)()
        if per_sample is None:
            per_sample = not isinstance(solver, diffrax.AbstractERK)  # implicit: a dense Jacobian per sample
        return Diffrax(solver, rtol, atol, int(max_steps), per_sample=per_sample, one_solve=one_solve)

    make.__name__ = make.__qualname__ = solver_name
    make.__doc__ = (f"{doc}: a :class:`Diffrax` stepper with tolerances ``rtol``, ``atol`` (state units), at most "
                    "``max_steps`` steps, one shared step size for the batch (``per_sample=False``; default for "
                    "explicit pairs) or one per sample (default for implicit solvers).")
    return make


Tsit5 = _diffrax("Tsit5", "Tsitouras' 5(4) explicit Runge-Kutta pair (``method='tsit5'``)")
Dopri5 = _diffrax("Dopri5", "Dormand-Prince 5(4) explicit Runge-Kutta pair (``method='dopri5'``)")
Dopri8 = _diffrax("Dopri8", "Dormand-Prince 8(7) explicit Runge-Kutta pair (``method='dopri8'``)")
Kvaerno5 = _diffrax("Kvaerno5", "Kvaerno's 5(4) implicit ESDIRK, L-stable (``method='kvaerno5'``)")
