"""``backend="tree"``: the MJCF model whose ``M``, ``C w``, ``g`` come from netpbc's recursive kernel.

:class:`TreeMJCFModel` runs the recursive rigid-body kernel of :mod:`netpbc.models.rigid_body` on
the geometry of the compiled MJCF (Featherstone's algorithms on spatial vectors, as Pinocchio and
MuJoCo use): a modified recursive Newton-Euler pass gives ``M a + C(q, v) w + g`` with the
Christoffel ``C`` (``Mdot - 2C`` skew), the composite-rigid-body algorithm gives ``M``, and
``computed_torque_dynamics`` runs the kinematics once, a two-column RNEA, the CRBA and a
Cholesky solve. ``O(n)`` to ``O(n^2)`` array operations per agent: a 7-joint arm's
``computed_torque_dynamics`` compiles in a few seconds. Equal to MuJoCo's C API and to Pinocchio
to round-off (``tests/test_rigid_body.py``, ``tests/test_mjcf.py``).

``passive(q, v)``: joint ``damping`` and ``stiffness`` about ``springref`` (the kernel models no
tendons, gravcomp or fluid forces: :func:`~netpbc.models.from_mjcf` picks ``backend="mjx"`` for
those). Everything runs in the dtype of ``q``. ``q, v, w, a, tau: (n,)`` with ``n = nv``.
"""

from __future__ import annotations

from typing import ClassVar

import jax.numpy as jnp

from . import rigid_body
from .mjcf_model import MJCFModel


class TreeMJCFModel(MJCFModel):
    """An MJCF agent on netpbc's recursive kernel (``backend="tree"``); fields as :class:`MJCFModel`.

    Build it with :func:`~netpbc.models.from_mjcf` (the default backend whenever the model
    allows it) or :func:`~netpbc.models.stack_mjcf` (only tree models can be stacked).
    """

    backend: ClassVar[str] = "tree"
    # joint dampers and springs only: passive(q, v) = -k (q - q_s) - diag(damping) v, so the
    # certificates credit diag(damping) exactly (Model.damping_matrix)
    passive_linear_damper: ClassVar[bool] = True

    def _kin(self, q):
        """The recursive kernel's :class:`~netpbc.models.rigid_body.Kinematics` at ``q (n,)``."""
        return rigid_body.kinematics(self.tree, q, self.body_mass, self.body_inertia)

    def _rnea(self, q, v, a, w, gravity_scale, kin=None):
        """``M a_k + C(q, v) w_k + s_k g`` for ``a, w: (K, n)``, ``gravity_scale: (K,)``; ``(K, n)``."""
        kin = self._kin(q) if kin is None else kin
        return rigid_body.rnea(self.tree, kin, v, a, w, jnp.asarray(gravity_scale, q.dtype))

    def mass(self, q):
        """``M(q)``: ``q (n,)`` to ``(n, n)`` (kg m^2 or kg), armature included (CRBA)."""
        return rigid_body.crba(self.tree, self._kin(q))

    def bias(self, q, v):
        """``h = C(q, v) v + g(q)`` (MuJoCo's ``qfrc_bias``), ``(n,)``."""
        return self._rnea(q, v, jnp.zeros((1, self.dim), q.dtype), v[None], [1.0])[0]

    def gravity(self, q):
        """``g(q)`` = the bias at zero velocity, ``(n,)`` (N m or N)."""
        z = jnp.zeros((1, self.dim), q.dtype)
        return self._rnea(q, z[0], z, z, [1.0])[0]

    def coriolis_times(self, q, v, w):
        """``C(q, v) w``, ``(n,)``, without forming ``C`` (Christoffel form): the modified
        recursive Newton-Euler pass of :mod:`~netpbc.models.rigid_body` with ``a = 0`` and no
        gravity."""
        return self._rnea(q, v, jnp.zeros((1, self.dim), q.dtype), w[None], [0.0])[0]

    def coriolis(self, q, v):
        """``C(q, v)``, ``(n, n)`` (Christoffel form): ``n`` RNEA columns in one pass."""
        eye = jnp.eye(self.dim, dtype=q.dtype)
        return self._rnea(q, v, jnp.zeros_like(eye), eye, jnp.zeros(self.dim)).T

    def passive(self, q, v):
        """MuJoCo's ``qfrc_passive`` (joint damping and springs), ``(n,)``; zero when the model has none."""
        if not self.has_passive:
            return jnp.zeros_like(v)
        return self.tree.astype(q.dtype).passive(q, v)

    def inverse_dynamics(self, q, v, a, w):
        """``M(q) a + C(q, v) w + g(q)``, ``(n,)``: one modified RNEA pass."""
        return self._rnea(q, v, a[None], w[None], [1.0])[0]

    def forward_dynamics(self, q, v, tau):
        """``M^{-1} (tau + passive - C(q, v) v - g)``, ``(n,)``, from one kinematics pass (RNEA for
        the bias, CRBA for ``M``, an unrolled Cholesky solve)."""
        return rigid_body.forward_dynamics(self.tree, q, v, tau, self.body_mass, self.body_inertia,
                                           passive=self.has_passive)

    def computed_torque_dynamics(self, q, v, a_r, w, f):
        """``(tau, a)``: ``tau = M a_r + C(q, v) w + g + f``, ``a = a_r + M^{-1}(C(q, v)(w - v) + f_p + f)``.

        One kinematics pass, one two-column modified RNEA (``(a_r, w, g)`` and ``(0, w - v, 0)``),
        one CRBA and one Cholesky solve (:func:`~netpbc.models.rigid_body.computed_torque`).
        All ``(n,)``.
        """
        return rigid_body.computed_torque(self.tree, q, v, a_r, w, f, self.body_mass, self.body_inertia,
                                          passive=self.has_passive)
