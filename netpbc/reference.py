"""The common reference trajectory ``q_d(t)`` and its derivatives.

Every reference is an :class:`equinox.Module` (its numbers are traced, so changing them
reuses a compiled rollout) with :meth:`Reference.derivatives` returning
``(q_d, dq_d/dt, d2q_d/dt2)``, each broadcast to ``(n,)``. ``t`` in seconds, ``q_d`` in the
agent's position units.
"""

from __future__ import annotations

from typing import Callable

import equinox as eqx
import jax
import jax.numpy as jnp

import numpy as np

from ._checks import as_float, is_concrete


def _finite(x: jax.Array, name: str) -> jax.Array:
    """Refuse a NaN or infinite reference parameter (skipped for tracers)."""
    if is_concrete(x) and not np.all(np.isfinite(np.asarray(x))):
        raise ValueError(f"reference {name} must be finite, got {np.asarray(x)}; pass finite numbers.")
    return x


class Reference(eqx.Module):
    """Base class: subclasses implement :meth:`__call__` and may give closed-form derivatives."""

    def __call__(self, t: jax.Array) -> jax.Array:
        """``q_d(t)``: scalar ``t`` (s) to a scalar or ``(n,)``."""
        raise NotImplementedError

    def derivatives(self, t: jax.Array, n: int) -> tuple[jax.Array, jax.Array, jax.Array]:
        """``(q_d, q_d', q_d'')`` at ``t``, each ``(n,)``; derivatives by forward-mode autodiff."""
        f = lambda s: jnp.broadcast_to(self(s), (n,))  # noqa: E731
        t = jnp.asarray(t, dtype=jnp.result_type(float))

        def first(s):
            return jax.jvp(f, (s,), (jnp.ones_like(s),))

        (qd, dqd), (_, ddqd) = jax.jvp(first, (t,), (jnp.ones_like(t),))
        return qd, dqd, ddqd

    def check_dim(self, n: int) -> None:
        """Refuse a reference whose output cannot broadcast to ``(n,)``."""
        shape = jax.eval_shape(self, jnp.zeros((), jnp.result_type(float))).shape
        if shape not in ((), (1,), (n,)):
            raise ValueError(
                f"reference returns shape {shape}, which does not match the agents' n = {n} dofs; "
                f"return a scalar or an array of shape ({n},)."
            )


class Constant(Reference):
    """``q_d(t) = value`` (scalar or ``(n,)``)."""

    value: jax.Array

    def __init__(self, value=0.0):
        self.value = _finite(as_float(value, "value"), "value")

    def __call__(self, t):
        return self.value

    def derivatives(self, t, n):
        qd = jnp.broadcast_to(self.value, (n,))
        z = jnp.zeros_like(qd)
        return qd, z, z


class Sinusoid(Reference):
    """``q_d(t) = offset + amplitude * sin(omega t + phase)``; each parameter broadcasts per dof.

    Args:
        amplitude: position units; omega: rad/s; phase: rad; offset: position units.
    """

    amplitude: jax.Array
    omega: jax.Array
    phase: jax.Array
    offset: jax.Array

    def __init__(self, amplitude=1.0, omega=1.0, phase=0.0, offset=0.0):
        self.amplitude = _finite(as_float(amplitude, "amplitude"), "amplitude")
        self.omega = _finite(as_float(omega, "omega"), "omega")
        self.phase = _finite(as_float(phase, "phase"), "phase")
        self.offset = _finite(as_float(offset, "offset"), "offset")
        try:
            jnp.broadcast_shapes(self.amplitude.shape, self.omega.shape, self.phase.shape, self.offset.shape)
        except ValueError as err:
            raise ValueError(
                "Sinusoid parameters must broadcast together (scalars or (n,) arrays), got shapes "
                f"amplitude {self.amplitude.shape}, omega {self.omega.shape}, phase {self.phase.shape}, "
                f"offset {self.offset.shape}."
            ) from err

    def __call__(self, t):
        return self.offset + self.amplitude * jnp.sin(self.omega * t + self.phase)

    def derivatives(self, t, n):
        arg = self.omega * t + self.phase
        s, c = jnp.sin(arg), jnp.cos(arg)
        b = lambda x: jnp.broadcast_to(x, (n,))  # noqa: E731
        return b(self.offset + self.amplitude * s), b(self.amplitude * self.omega * c), b(-self.amplitude * self.omega**2 * s)


class Function(Reference):
    """Any smooth ``t -> q_d(t)`` (scalar or ``(n,)``); derivatives by autodiff.

    Args:
        fn: a JAX-traceable function of a scalar time.
    """

    fn: Callable = eqx.field(static=True)

    def __call__(self, t):
        return self.fn(t)


def as_reference(ref) -> Reference:
    """Coerce a number, array or callable into a :class:`Reference`."""
    if isinstance(ref, Reference):
        return ref
    if callable(ref):
        return Function(ref)
    return Constant(ref)
