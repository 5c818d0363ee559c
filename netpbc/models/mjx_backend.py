"""``backend="mjx"``: the MJCF model whose ``M``, ``C w``, ``g`` come from MJX's own pipeline.

:class:`MJXMJCFModel`, the cross-check of the recursive kernel and the backend for what the
kernel does not model (tendons, gravcomp, fluid forces, nonlinear springs, mocap bodies):

* ``M(q)``: MJX's composite-rigid-body inertia after the position stage
  (``kinematics, com_pos, tendon, crb, tendon_armature``; then ``mjx.full_m``), the equivalent
  of ``mj_fullM``. Joint ``armature`` is on its diagonal.
* ``h(q, v) = C(q, v) v + g(q)``: ``qfrc_bias`` of the velocity stage (``mjx.fwd_velocity``:
  recursive Newton-Euler with zero acceleration), the equivalent of ``mj_rne(flg_acc=0)``.
* ``g(q) = h(q, 0)``.
* ``C(q, v) w = 1/2 d/de h(q, v + e w)|_{e=0}`` (a JVP; ``C`` is never formed). ``h - g`` is a
  quadratic form in ``v`` whose symmetric bilinear form is the Christoffel term
  ``Gamma(v, w) = C(q, v) w`` (docs/THEORY.md), so ``d/de h(v + e w) = 2 Gamma(v, w)``: this is the
  Christoffel ``C`` (``Mdot - 2C`` skew), not just any factorisation of the Coriolis vector.
  ``inverse_dynamics`` uses the equivalent polarisation ``1/4 [h(v + w) - h(v - w)]`` in one
  batched velocity stage together with ``g = h(0)``.
* ``passive(q, v)``: MuJoCo's ``qfrc_passive`` (joint damping and springs, tendon springs and
  dampers, gravity compensation, fluid forces).

Every MJX call runs on the ``mjx.Model`` with its array leaves as constants of the compiled
program (:meth:`~netpbc.models.mjx_support.StaticMJX.traced`) and inside
:func:`~netpbc.models.mjx_support.unfused_mjx_scans`. Everything runs in the dtype of ``q``.
``q, v, w, a, tau: (n,)`` with ``n = nv``.
"""

from __future__ import annotations

from typing import ClassVar

import jax
import jax.numpy as jnp

from .base import solve_spd
from .mjcf_model import MJCFModel
from .mjx_support import unfused_mjx_scans


class MJXMJCFModel(MJCFModel):
    """An MJCF agent on MJX's pipeline (``backend="mjx"``); fields as :class:`MJCFModel`.

    Build it with :func:`~netpbc.models.from_mjcf` (``backend="mjx"``, or ``"auto"`` for a model
    the recursive kernel does not cover).
    """

    backend: ClassVar[str] = "mjx"

    def _position(self, q):
        """``(mjx.Model, mjx.Data)`` after the position stage that ``M`` needs, at ``q (n,)``."""
        from mujoco import mjx

        m = self._mjx(q.dtype)
        with unfused_mjx_scans():
            d = mjx.make_data(m, impl="jax").replace(qpos=q)
            d = mjx.kinematics(m, d)
            d = mjx.com_pos(m, d)
            d = mjx.tendon(m, d)
            d = mjx.crb(m, d)
            d = mjx.tendon_armature(m, d)
        return m, d

    @staticmethod
    def _velocity(m, d, v):
        """The velocity stage at ``v (n,)``: ``mjx.Data`` with ``qfrc_bias``, ``qfrc_passive``."""
        from mujoco import mjx

        with unfused_mjx_scans():
            return mjx.fwd_velocity(m, d.replace(qvel=v))

    def mass(self, q):
        """``M(q)``: ``q (n,)`` to ``(n, n)`` (kg m^2 or kg), armature included (``mjx.full_m``)."""
        from mujoco import mjx

        m, d = self._position(q)
        return mjx.full_m(m, d)

    def bias(self, q, v):
        """``h = C(q, v) v + g(q)`` (MuJoCo's ``qfrc_bias``), ``(n,)``."""
        m, d = self._position(q)
        return self._velocity(m, d, v).qfrc_bias

    def gravity(self, q):
        """``g(q)`` = the bias at zero velocity, ``(n,)`` (N m or N)."""
        m, d = self._position(q)
        return self._velocity(m, d, jnp.zeros_like(q)).qfrc_bias

    def coriolis_times(self, q, v, w):
        """``C(q, v) w``, ``(n,)``, without forming ``C`` (Christoffel form):
        ``1/2 d/de qfrc_bias(q, v + e w)`` (one JVP)."""
        m, d = self._position(q)
        h = lambda u: self._velocity(m, d, u).qfrc_bias  # noqa: E731
        return 0.5 * jax.jvp(h, (v,), (w,))[1]

    def coriolis(self, q, v):
        """``C(q, v)``, ``(n, n)`` (Christoffel form): ``1/2 dh/dv``."""
        m, d = self._position(q)
        h = lambda u: self._velocity(m, d, u).qfrc_bias  # noqa: E731
        return 0.5 * jax.jacfwd(h)(v)

    def passive(self, q, v):
        """MuJoCo's ``qfrc_passive`` (joint damping and springs, tendons, gravcomp, fluid), ``(n,)``;
        zero when the model has none."""
        if not self.has_passive:
            return jnp.zeros_like(v)
        m, d = self._position(q)
        return self._velocity(m, d, v).qfrc_passive

    def incremental_damping(self, q):
        """``diag(dof_damping)``: a lower bound of MuJoCo's passive damping (tendon dampers add
        ``J^T b J >= 0``); None (no credit) with fluid forces or polynomial dampers, which are not
        shown incrementally dissipative, or when the dampers are disabled."""
        import mujoco
        import numpy as np

        mx = self.mjx_model.model
        if mx is None:
            return None
        opt = mx.opt
        if float(np.asarray(getattr(opt, "density", 0.0))) != 0 or float(np.asarray(getattr(opt, "viscosity", 0.0))) != 0:
            return None
        poly = getattr(mx, "dof_dampingpoly", None)
        if poly is not None and np.any(np.asarray(poly) != 0):
            return None
        if int(np.asarray(opt.disableflags)) & int(mujoco.mjtDisableBit.mjDSBL_DAMPER):
            return None
        return jnp.asarray(np.diag(np.asarray(mx.dof_damping, dtype=float)), q.dtype)

    def inverse_dynamics(self, q, v, a, w):
        """``M(q) a + C(q, v) w + g(q)``, ``(n,)``: one kinematics pass."""
        from mujoco import mjx

        m, d = self._position(q)
        # one batched velocity stage at v + w, v - w, 0: polarisation gives C(q, v) w, the last g
        h = jax.vmap(lambda u: self._velocity(m, d, u).qfrc_bias)(jnp.stack([v + w, v - w, jnp.zeros_like(v)]))
        return mjx.full_m(m, d) @ a + 0.25 * (h[0] - h[1]) + h[2]

    def forward_dynamics(self, q, v, tau):
        """``M^{-1} (tau + passive - C(q, v) v - g)``, ``(n,)``, from one kinematics pass."""
        from mujoco import mjx

        m, d = self._position(q)
        dv = self._velocity(m, d, v)
        rhs = tau - dv.qfrc_bias
        if self.has_passive:
            rhs = rhs + dv.qfrc_passive
        return solve_spd(mjx.full_m(m, d), rhs)
