"""Built-in agent models with closed-form ``M``, ``C`` (Christoffel form) and ``g``.

Every parameter is a scalar (all agents alike) or an ``(N,)`` array (one value per agent).
SI units: kg, m, kg m^2, m/s^2; angles in rad.

Each model gives its inverse dynamics' linear parametrization in closed form
(:meth:`~netpbc.models.base.Model.regressor`): ``PointMass`` ``theta = (m,)``, ``Pendulum``
``theta = (m l, m l^2)``, ``TwoLinkArm`` ``theta = (m_i, m_i lc_i, I_i + m_i lc_i^2)`` per link
(the planar rigid-body parameters; lengths ``l1`` and gravity are geometry, not parameters).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp

import numpy as np

from .._checks import as_float, check_positive, is_concrete
from .base import Model


def _param(x, name):
    a = as_float(x, name)
    if a.ndim > 1:
        raise ValueError(f"{name} has shape {tuple(a.shape)}; expected a scalar or (N,) (one per agent).")
    check_positive(a, name, why="a physical parameter")
    return a


def _nonneg(x, name):
    a = as_float(x, name)
    if a.ndim > 1:
        raise ValueError(f"{name} has shape {tuple(a.shape)}; expected a scalar or (N,) (one per agent).")
    if is_concrete(a) and (np.any(np.asarray(a) < 0) or not np.all(np.isfinite(np.asarray(a)))):
        raise ValueError(f"{name} must be finite and >= 0, got {np.asarray(a)}.")
    return a


def _stack(*xs):
    """Parameters as the last axis: ``(p,)`` for shared values, ``(N, p)`` when some are per agent."""
    return jnp.stack(jnp.broadcast_arrays(*xs), axis=-1)


class PointMass(Model):
    """A point mass in ``dim`` dimensions: ``M = m I``, ``C = 0``, ``g = 0``.

    Args:
        mass: ``m`` (kg), scalar or ``(N,)``.
        dim: ``n`` (static).
    """

    m: jax.Array
    dim: int = eqx.field(static=True)
    arg_names = {"m": "mass"}
    is_linear = True

    def __init__(self, mass=1.0, dim: int = 1):
        if not isinstance(dim, int) or dim < 1:
            raise ValueError(f"dim must be a positive integer, got {dim!r}.")
        self.m = _param(mass, "mass")
        self.dim = dim

    def mass(self, q):
        return self.m * jnp.eye(self.dim, dtype=q.dtype)

    def coriolis(self, q, v):
        return jnp.zeros((self.dim, self.dim), dtype=q.dtype)

    def coriolis_times(self, q, v, w):
        return jnp.zeros_like(w)

    def gravity(self, q):
        return jnp.zeros_like(q)

    def inverse_dynamics(self, q, v, a, w):
        return self.m * a

    def forward_dynamics(self, q, v, tau):
        return (tau + self.passive(q, v)) / self.m

    def computed_torque_dynamics(self, q, v, a_r, w, f):
        """``tau = m a_r + f``, ``a = (tau + f_passive) / m`` (``C = 0``, ``g = 0``): the base
        class's form without the ``m I`` matrix and its solve. ``a`` is computed from ``tau``
        (one divide, no second pass over ``a_r`` and ``f``): the fewest operations per RK4 stage."""
        tau = self.m * a_r + f
        return tau, (tau + self.passive(q, v)) / self.m

    def mass_upper_bound(self):
        """``m`` (exact: ``M`` is constant)."""
        return self.m

    # inertial parameters: theta = (m,), Y = a as one column
    def inertial_parameters(self):
        """``theta = (m,)`` (kg): ``(1,)``, or ``(N, 1)`` per agent."""
        return _stack(self.m)

    def inertial_parameter_names(self):
        return ("m",)

    def regressor(self, q, v, a, w):
        """``Y = a`` as one column, ``(n, 1)``: ``Y theta = m a`` (no passive term)."""
        return a[:, None]

    def with_inertial_parameters(self, theta):
        """A :class:`PointMass` with ``m = theta[..., 0]`` (may be traced)."""
        theta = self._check_theta(theta)
        return eqx.tree_at(lambda s: s.m, self, theta[..., 0])


class Pendulum(Model):
    """A point mass on a massless rod, one hinge; ``q = 0`` hangs straight down.

    ``M = m l^2``, ``C = 0``, ``g(q) = m g l sin q`` (potential ``-m g l cos q``).

    Args:
        mass: ``m`` (kg), scalar or ``(N,)``.
        length: ``l`` (m).
        gravity: ``g`` (m/s^2, >= 0).
    """

    m: jax.Array
    length: jax.Array
    g0: jax.Array
    dim: int = eqx.field(static=True, default=1)
    arg_names = {"m": "mass", "g0": "gravity"}

    def __init__(self, mass=1.0, length=1.0, gravity=9.81):
        self.m = _param(mass, "mass")
        self.length = _param(length, "length")
        self.g0 = _nonneg(gravity, "gravity")
        self.dim = 1

    def mass(self, q):
        return jnp.reshape(self.m * self.length**2, (1, 1)).astype(q.dtype)

    def coriolis(self, q, v):
        return jnp.zeros((1, 1), dtype=q.dtype)

    def coriolis_times(self, q, v, w):
        return jnp.zeros_like(w)

    def gravity(self, q):
        return self.m * self.g0 * self.length * jnp.sin(q)

    def mass_upper_bound(self):
        """``m l^2`` (exact: ``M`` is constant)."""
        return self.m * self.length**2

    def potential_energy(self, q):
        """``-m g l cos q`` (J)."""
        return -self.m * self.g0 * self.length * jnp.cos(q[0])

    # inertial parameters: theta = (m l, m l^2), the point mass's first moment and inertia about the hinge
    def inertial_parameters(self):
        """``theta = (m l, m l^2)`` (kg m, kg m^2): ``(2,)``, or ``(N, 2)`` per agent."""
        return _stack(self.m * self.length, self.m * self.length**2)

    def inertial_parameter_names(self):
        return ("m*l", "m*l^2")

    def regressor(self, q, v, a, w):
        """``Y = [g sin q, a]``, ``(1, 2)``: ``Y theta = m l^2 a + m g l sin q`` (no passive term)."""
        return jnp.stack([self.g0 * jnp.sin(q), a], axis=-1).astype(q.dtype)

    def with_inertial_parameters(self, theta):
        """A :class:`Pendulum` with ``l = theta_1 / theta_0``, ``m = theta_0^2 / theta_1`` (gravity kept;
        ``theta`` may be traced): every pair of positive ``(m l, m l^2)`` is a point-mass pendulum."""
        theta = self._check_theta(theta)
        h, J = theta[..., 0], theta[..., 1]
        return eqx.tree_at(lambda s: (s.m, s.length), self, (h * h / J, J / h))


class TwoLinkArm(Model):
    """Spong's planar two-link arm; angles from the horizontal, gravity along ``-y``.

    ``q1`` is link 1's angle from the ``x`` axis, ``q2`` link 2's angle relative to link 1.
    With ``h = -m2 l1 lc2 sin q2``::

        M11 = m1 lc1^2 + m2 (l1^2 + lc2^2 + 2 l1 lc2 cos q2) + I1 + I2
        M12 = m2 (lc2^2 + l1 lc2 cos q2) + I2,      M22 = m2 lc2^2 + I2
        C   = [[h v2, h (v1 + v2)], [-h v1, 0]]
        g1  = (m1 lc1 + m2 l1) g cos q1 + m2 lc2 g cos(q1 + q2),   g2 = m2 lc2 g cos(q1 + q2)

    (Spong, Hutchinson & Vidyasagar, *Robot Modeling and Control*, Sec. 7.4.)

    Args:
        m1, m2: link masses (kg); l1, l2: link lengths (m; ``l2`` only fixes the geometry);
        lc1, lc2: joint-to-centre-of-mass distances (m); I1, I2: link inertias about their
        centres of mass (kg m^2); gravity: ``g`` (m/s^2). Each a scalar or ``(N,)``.
    """

    m1: jax.Array
    m2: jax.Array
    l1: jax.Array
    l2: jax.Array
    lc1: jax.Array
    lc2: jax.Array
    I1: jax.Array
    I2: jax.Array
    g0: jax.Array
    dim: int = eqx.field(static=True, default=2)
    arg_names = {"g0": "gravity"}

    def __init__(self, m1=1.0, m2=1.0, l1=1.0, l2=1.0, lc1=0.5, lc2=0.5, I1=1 / 12, I2=1 / 12, gravity=9.81):
        self.m1, self.m2 = _param(m1, "m1"), _param(m2, "m2")
        self.l1, self.l2 = _param(l1, "l1"), _param(l2, "l2")
        self.lc1, self.lc2 = _param(lc1, "lc1"), _param(lc2, "lc2")
        self.I1, self.I2 = _nonneg(I1, "I1"), _nonneg(I2, "I2")
        self.g0 = _nonneg(gravity, "gravity")
        self.dim = 2

    def _terms(self, q):
        c2 = jnp.cos(q[1])
        m11 = self.m1 * self.lc1**2 + self.m2 * (self.l1**2 + self.lc2**2 + 2 * self.l1 * self.lc2 * c2) + self.I1 + self.I2
        m12 = self.m2 * (self.lc2**2 + self.l1 * self.lc2 * c2) + self.I2
        m22 = self.m2 * self.lc2**2 + self.I2
        h = -self.m2 * self.l1 * self.lc2 * jnp.sin(q[1])
        return m11, m12, m22, h

    def mass(self, q):
        m11, m12, m22, _ = self._terms(q)
        return jnp.stack([jnp.stack([m11, m12]), jnp.stack([m12, m22])])

    def coriolis(self, q, v):
        _, _, _, h = self._terms(q)
        return jnp.stack([jnp.stack([h * v[1], h * (v[0] + v[1])]), jnp.stack([-h * v[0], jnp.zeros_like(h)])])

    def coriolis_times(self, q, v, w):
        _, _, _, h = self._terms(q)
        return jnp.stack([h * (v[1] * w[0] + (v[0] + v[1]) * w[1]), -h * v[0] * w[0]])

    def gravity(self, q):
        c12 = jnp.cos(q[0] + q[1])
        g2 = self.m2 * self.lc2 * self.g0 * c12
        return jnp.stack([(self.m1 * self.lc1 + self.m2 * self.l1) * self.g0 * jnp.cos(q[0]) + g2, g2])

    def mass_upper_bound(self):
        """``max_q lambda_max(M(q))``, exact: ``M`` is affine in ``c = cos q2`` and ``lambda_max`` is
        convex, so the maximum over ``c in [-1, 1]`` is at ``c = 1`` or ``c = -1``."""
        def lam(c):
            m11 = self.m1 * self.lc1**2 + self.m2 * (self.l1**2 + self.lc2**2 + 2 * self.l1 * self.lc2 * c) + self.I1 + self.I2
            m12 = self.m2 * (self.lc2**2 + self.l1 * self.lc2 * c) + self.I2
            m22 = self.m2 * self.lc2**2 + self.I2
            return 0.5 * (m11 + m22) + jnp.sqrt(0.25 * (m11 - m22) ** 2 + m12 * m12)

        return jnp.maximum(lam(1.0), lam(-1.0))

    def potential_energy(self, q):
        """``(m1 lc1 + m2 l1) g sin q1 + m2 lc2 g sin(q1 + q2)`` (J)."""
        return (self.m1 * self.lc1 + self.m2 * self.l1) * self.g0 * jnp.sin(q[0]) + self.m2 * self.lc2 * self.g0 * jnp.sin(q[0] + q[1])

    def inverse_dynamics(self, q, v, a, w):
        m11, m12, m22, h = self._terms(q)
        c12 = jnp.cos(q[0] + q[1])
        g2 = self.m2 * self.lc2 * self.g0 * c12
        g1 = (self.m1 * self.lc1 + self.m2 * self.l1) * self.g0 * jnp.cos(q[0]) + g2
        t1 = m11 * a[0] + m12 * a[1] + h * (v[1] * w[0] + (v[0] + v[1]) * w[1]) + g1
        t2 = m12 * a[0] + m22 * a[1] - h * v[0] * w[0] + g2
        return jnp.stack([t1, t2])

    def forward_dynamics(self, q, v, tau):
        m11, m12, m22, h = self._terms(q)
        c12 = jnp.cos(q[0] + q[1])
        g2 = self.m2 * self.lc2 * self.g0 * c12
        g1 = (self.m1 * self.lc1 + self.m2 * self.l1) * self.g0 * jnp.cos(q[0]) + g2
        f = tau + self.passive(q, v)
        r1 = f[0] - h * (v[1] * v[0] + (v[0] + v[1]) * v[1]) - g1
        r2 = f[1] + h * v[0] * v[0] - g2
        det = m11 * m22 - m12 * m12
        return jnp.stack([m22 * r1 - m12 * r2, m11 * r2 - m12 * r1]) / det

    # inertial parameters: per link (m_i, m_i lc_i, I_i + m_i lc_i^2), the planar rigid-body parameters
    # (mass, first moment along the link, inertia about the joint); l1 and gravity are geometry
    def inertial_parameters(self):
        """``theta = (m1, m1 lc1, J1, m2, m2 lc2, J2)``, ``J_i = I_i + m_i lc_i^2`` the inertia about
        joint ``i`` (kg, kg m, kg m^2): ``(6,)``, or ``(N, 6)`` per agent. ``m1`` alone does not act
        (its column of :meth:`regressor` is zero): only ``m1 lc1`` and ``J1`` do."""
        return _stack(self.m1, self.m1 * self.lc1, self.I1 + self.m1 * self.lc1**2,
                      self.m2, self.m2 * self.lc2, self.I2 + self.m2 * self.lc2**2)

    def inertial_parameter_names(self):
        return ("m1", "m1*lc1", "I1+m1*lc1^2", "m2", "m2*lc2", "I2+m2*lc2^2")

    def regressor(self, q, v, a, w):
        """``Y (2, 6)`` with ``Y theta = M(q) a + C(q, v) w + g(q)`` (no passive term), from the
        closed forms of the class docstring: ``M11 = J1 + m2 l1^2 + J2 + 2 l1 (m2 lc2) cos q2``,
        ``M12 = J2 + l1 (m2 lc2) cos q2``, ``M22 = J2``, ``h = -l1 (m2 lc2) sin q2``,
        ``g1 = (m1 lc1 + m2 l1) g cos q1 + (m2 lc2) g cos(q1 + q2)``, ``g2 = (m2 lc2) g cos(q1 + q2)``."""
        l1, g = self.l1, self.g0
        c1, c2, s2, c12 = jnp.cos(q[0]), jnp.cos(q[1]), jnp.sin(q[1]), jnp.cos(q[0] + q[1])
        z = jnp.zeros_like(c1)
        cw1 = v[1] * w[0] + (v[0] + v[1]) * w[1]  # C w = h * (cw1, -v1 w1)
        row1 = [z, g * c1, a[0], l1 * l1 * a[0] + l1 * g * c1,
                l1 * c2 * (2 * a[0] + a[1]) - l1 * s2 * cw1 + g * c12, a[0] + a[1]]
        row2 = [z, z, z, z, l1 * c2 * a[0] + l1 * s2 * v[0] * w[0] + g * c12, a[0] + a[1]]
        return jnp.stack([jnp.stack(jnp.broadcast_arrays(*row1)), jnp.stack(jnp.broadcast_arrays(*row2))]).astype(q.dtype)

    def with_inertial_parameters(self, theta):
        """A :class:`TwoLinkArm` with ``m_i = theta``'s masses, ``lc_i = (m_i lc_i) / m_i`` and
        ``I_i = J_i - (m_i lc_i)^2 / m_i`` (``l1``, ``l2`` and gravity kept; ``theta`` may be traced;
        masses must be non-zero)."""
        theta = self._check_theta(theta)
        t = [theta[..., k] for k in range(6)]
        lc1, lc2 = t[1] / t[0], t[4] / t[3]
        return eqx.tree_at(lambda s: (s.m1, s.lc1, s.I1, s.m2, s.lc2, s.I2), self,
                           (t[0], lc1, t[2] - t[1] * lc1, t[3], lc2, t[5] - t[4] * lc2))
