"""The classical Runge-Kutta step every fixed-step stepper shares (:mod:`netpbc.steppers`).

:func:`rk4_tableau` is the one tableau: unrolled (four copies of the field, which XLA fuses
across; light models) or its four stages as one ``lax.scan`` (one copy of the field in the
compiled step; :data:`STAGE_LOOP_EQNS`). :func:`rk4_step` is one step of a network's closed loop
``x: State`` (``q, v: (N, n, B)``) from ``t`` by ``dt`` seconds.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from .state import State


def _axpy(a, x: State, y: State) -> State:
    """``y + a x`` over the state pytree."""
    return jax.tree_util.tree_map(lambda xi, yi: yi + a * xi, x, y)


#: A field whose jaxpr has more equations than this (a MJCF arm's: about 1,800; point masses:
#: 50-80) is traced and compiled once per RK4 step, its four stages a loop (:func:`rk4_tableau`),
#: when the program's batch has at most :data:`STAGE_LOOP_MAX_BATCH` samples.
STAGE_LOOP_EQNS = 400
#: The largest batch (samples in one program, a thread's share or a sub-batch) whose RK4 stages
#: loop by default. Ring of six iiwa14-like arms, 1 s, one thread, warm, loop against unrolled
#: stages: 0.90x the time at B = 1, 1.05x at B = 16, 1.21x at B = 64 (the loop's stages do not
#: fuse across), for 3.3-4.7 s less compile each: compile dominates small batches, the run large ones.
STAGE_LOOP_MAX_BATCH = 16


def rk4_tableau(f, x: State, dt, loop: bool = False) -> tuple[State, jax.Array]:
    """The classical Runge-Kutta increment ``dt/6 (k1 + 2 k2 + 2 k3 + k4)`` and the torque of stage 1.

    ``f(c, y) -> (dy/dt, tau)`` is the field at the stage time ``t + c dt`` (``c`` a Python float:
    0, 1/2, 1/2, 1); every fixed-step stepper (:class:`netpbc.steppers.RK4`, :class:`netpbc.effects.EffectRK4`,
    the transition matrix of :mod:`netpbc.linear`) uses this one tableau.

    ``loop``: the four stages as one ``lax.scan`` over ``(c_i, b_i)`` (then ``c`` is a traced
    scalar), so the compiled step holds one copy of the field instead of four: a step of a ring of
    six 7-joint arms compiles in about 2.7 s instead of 6.7; it runs 10 % faster for one sample and
    5-21 % slower for 16-64 (:data:`STAGE_LOOP_MAX_BATCH`). The same arithmetic in the same order
    (``k_1 + 2 k_2 + 2 k_3 + k_4``, stage inputs ``y + (c dt) k``), so the same numbers
    (tests/test_stage_loop.py).
    """
    if loop:
        return _rk4_loop(f, x, dt)
    k1, tau = f(0.0, x)
    k2, _ = f(0.5, _axpy(0.5 * dt, k1, x))
    k3, _ = f(0.5, _axpy(0.5 * dt, k2, x))
    k4, _ = f(1.0, _axpy(dt, k3, x))
    incr = jax.tree_util.tree_map(lambda a, b, c, d: (dt / 6.0) * (a + 2 * b + 2 * c + d), k1, k2, k3, k4)
    return incr, tau


def zeros_like(tree):
    """Zeros of the shapes and dtypes of a pytree of arrays or ``ShapeDtypeStruct``."""
    return jax.tree_util.tree_map(lambda s: jnp.zeros(s.shape, s.dtype), tree)


def _rk4_loop(f, x: State, dt):
    """:func:`rk4_tableau` with the stages in a ``lax.scan``: stage ``i`` evaluates ``f`` at
    ``y + (c_i dt) k_{i-1}`` (``k_0 = 0``, ``c = 0, 1/2, 1/2, 1``) and adds ``b_i k_i``
    (``b = 1, 2, 2, 1``) to the sum; ``tau`` is stage 1's."""
    c = jnp.asarray([0.0, 0.5, 0.5, 1.0], dt.dtype)
    b = jnp.asarray([1.0, 2.0, 2.0, 1.0], dt.dtype)
    k0, tau0 = zeros_like(jax.eval_shape(lambda: f(0.0, x)))

    def stage(carry, cb):
        k, acc, tau1, i = carry
        ci, bi = cb
        k, tau = f(ci, _axpy(ci * dt, k, x))
        acc = jax.tree_util.tree_map(lambda s, kk: s + bi * kk, acc, k)
        return (k, acc, jnp.where(i == 0, tau, tau1), i + 1), None

    (_, acc, tau, _), _ = jax.lax.scan(stage, (k0, k0, tau0, jnp.zeros((), jnp.int32)), (c, b))
    return jax.tree_util.tree_map(lambda a: (dt / 6.0) * a, acc), tau


def _eqn_count(jaxpr) -> int:
    """Equations of a jaxpr, those of its sub-jaxprs (jit, scan, cond bodies) included."""
    n = 0
    for e in jaxpr.eqns:
        n += 1
        for p in e.params.values():
            for sub in (p if isinstance(p, (tuple, list)) else (p,)):
                inner = getattr(sub, "jaxpr", sub)
                if hasattr(inner, "eqns"):
                    n += _eqn_count(inner)
    return n


def field_size(net, t, x: State) -> int:
    """How many equations the closed loop's field at ``(t, x)`` traces to (its jaxpr's, the
    network's shapes; cheap: the field's trace is cached, :func:`netpbc.effects.field.vector_field`)."""
    return _eqn_count(jax.make_jaxpr(lambda y: net.vector_field(t, y))(x).jaxpr)


def loops_stages(net, t, x: State) -> bool:
    """The default of ``RK4(stage_loop=None)``: a batch of at most :data:`STAGE_LOOP_MAX_BATCH`
    samples (``x.q: (N, n, B)``) whose field has more than :data:`STAGE_LOOP_EQNS` equations."""
    return x.q.shape[-1] <= STAGE_LOOP_MAX_BATCH and field_size(net, t, x) > STAGE_LOOP_EQNS


def rk4_increment(net, t, x: State, dt, loop: bool | None = None) -> tuple[State, jax.Array]:
    """:func:`rk4_tableau` of the network's closed loop from ``(t, x)``: ``(increment, tau(t, x))``;
    ``loop`` None: :func:`loops_stages` decides."""
    if loop is None:
        loop = loops_stages(net, t, x)
    return rk4_tableau(lambda c, y: net.vector_field(t if isinstance(c, float) and c == 0.0 else t + c * dt, y), x, dt, loop)


def rk4_step(net, t, x: State, dt, loop: bool | None = None) -> tuple[State, jax.Array]:
    """One classical Runge-Kutta step of the closed loop; returns ``(x(t+dt), tau(t, x))``."""
    incr, tau = rk4_increment(net, t, x, dt, loop)
    return jax.tree_util.tree_map(jnp.add, x, incr), tau
