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

import equinox as eqx
import jax
import jax.numpy as jnp

from . import rigid_body
from .mjcf_model import MJCFModel
from .rigid_body_regressor import link_inertia


class TreeMJCFModel(MJCFModel):
    """An MJCF agent on netpbc's recursive kernel (``backend="tree"``); fields as :class:`MJCFModel`.

    Build it with :func:`~netpbc.models.from_mjcf` (the default backend whenever the model
    allows it) or :func:`~netpbc.models.stack_mjcf` (only tree models can be stacked).

    Attributes:
        inertial: None (the dynamics come from ``body_mass``, ``body_inertia`` and the geometry),
            or the model's :meth:`inertial_parameters` ``theta`` (``(p,)`` or ``(N, p)``, set by
            :meth:`with_inertial_parameters`): then each body's inertia, the armature and the
            damping come from ``theta`` (``body_mass`` is kept equal to its masses; ``body_inertia``
            and the geometry's centres of mass are not read).
    """

    inertial: jax.Array | None = None

    backend: ClassVar[str] = "tree"
    param_ndim: ClassVar[dict] = {**MJCFModel.param_ndim, "inertial": 1}
    # joint dampers and springs only: passive(q, v) = -k (q - q_s) - diag(damping) v, so the
    # certificates credit diag(damping) exactly (Model.damping_matrix)
    passive_linear_damper: ClassVar[bool] = True

    def _tree(self):
        """The geometry, with armature and damping from :attr:`inertial` when it is set (one agent)."""
        if self.inertial is None:
            return self.tree
        n, theta = self.dim, self.inertial
        k = 10 * len(self.body_names)
        tree = eqx.tree_at(lambda t: t.armature, self.tree, theta[..., k:k + n])
        if self._regresses_damping():
            tree = eqx.tree_at(lambda t: t.damping, tree, theta[..., k + n:k + 2 * n])
        return tree

    def _kin(self, q):
        """The recursive kernel's :class:`~netpbc.models.rigid_body.Kinematics` at ``q (n,)``."""
        inertia = None
        if self.inertial is not None:
            inertia = link_inertia(self.tree, self.inertial[:10 * len(self.body_names)].reshape(-1, 10))
        return rigid_body.kinematics(self.tree, q, self.body_mass, self.body_inertia, inertia=inertia)

    def _rnea(self, q, v, a, w, gravity_scale, kin=None):
        """``M a_k + C(q, v) w_k + s_k g`` for ``a, w: (K, n)``, ``gravity_scale: (K,)``; ``(K, n)``."""
        kin = self._kin(q) if kin is None else kin
        return rigid_body.rnea(self._tree(), kin, v, a, w, jnp.asarray(gravity_scale, q.dtype))

    def mass(self, q):
        """``M(q)``: ``q (n,)`` to ``(n, n)`` (kg m^2 or kg), armature included (CRBA)."""
        return rigid_body.crba(self._tree(), self._kin(q))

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
        return self._tree().astype(q.dtype).passive(q, v)

    def inverse_dynamics(self, q, v, a, w):
        """``M(q) a + C(q, v) w + g(q)``, ``(n,)``: one modified RNEA pass."""
        return self._rnea(q, v, a[None], w[None], [1.0])[0]

    def forward_dynamics(self, q, v, tau):
        """``M^{-1} (tau + passive - C(q, v) v - g)``, ``(n,)``, from one kinematics pass (RNEA for
        the bias, CRBA for ``M``, an unrolled Cholesky solve)."""
        return rigid_body.forward_dynamics(self._tree(), q, v, tau, self.body_mass, self.body_inertia,
                                           passive=self.has_passive, kin=self._kin(q))

    def computed_torque_dynamics(self, q, v, a_r, w, f):
        """``(tau, a)``: ``tau = M a_r + C(q, v) w + g + f``, ``a = a_r + M^{-1}(C(q, v)(w - v) + f_p + f)``.

        One kinematics pass, one two-column modified RNEA (``(a_r, w, g)`` and ``(0, w - v, 0)``),
        one CRBA and one Cholesky solve (:func:`~netpbc.models.rigid_body.computed_torque`).
        All ``(n,)``.
        """
        return rigid_body.computed_torque(self._tree(), q, v, a_r, w, f, self.body_mass, self.body_inertia,
                                          passive=self.has_passive, kin=self._kin(q))

    # ------------------------------------------------------------------ inertial parameters
    def inertial_parameters(self):
        """``theta (p,)`` or ``(N, p)``: :meth:`MJCFModel.inertial_parameters`, or :attr:`inertial` when set."""
        return super().inertial_parameters() if self.inertial is None else self.inertial

    def with_inertial_parameters(self, theta):
        """This model with inertial parameters ``theta`` (``(p,)`` or ``(N, p)``, may be traced; order:
        :meth:`inertial_parameter_names`): its dynamics are those of ``theta`` exactly (each body's
        ``(m, m c, I)`` in its link's frame, the armature, the damping). ``body_mass`` becomes
        ``theta``'s masses. ``plant="mjx"`` and :meth:`mass_upper_bound` refuse such a model (MJX's
        model and the bound hold principal inertias about the MJCF's centres of mass)."""
        theta = self._check_theta(theta)
        nb = len(self.body_names)
        mass = theta[..., :10 * nb].reshape(theta.shape[:-1] + (nb, 10))[..., 0]
        return eqx.tree_at(lambda m: (m.inertial, m.body_mass), self, (theta, mass), is_leaf=lambda x: x is None)

    def with_body_mass(self, body_mass, scale_inertia: bool = True):
        """:meth:`MJCFModel.with_body_mass`; with :attr:`inertial` set, each body's ten parameters
        scale with its mass (same centre of mass; inertia scaled only with ``scale_inertia``)."""
        out = super().with_body_mass(body_mass, scale_inertia=scale_inertia)
        if self.inertial is None:
            return out
        nb = len(self.body_names)
        theta = self.inertial
        body = theta[..., :10 * nb].reshape(theta.shape[:-1] + (nb, 10))
        old = body[..., 0]
        ratio = jnp.where(old == 0, 0.0, out.body_mass / jnp.where(old == 0, 1.0, old))
        scale = jnp.concatenate([jnp.broadcast_to(ratio[..., None], ratio.shape + (4,)),
                                 jnp.broadcast_to((ratio if scale_inertia else jnp.ones_like(ratio))[..., None],
                                                  ratio.shape + (6,))], -1)
        body = body * scale
        tail = theta[..., 10 * nb:]
        tail = jnp.broadcast_to(tail, body.shape[:-2] + tail.shape[-1:])
        theta = jnp.concatenate([body.reshape(body.shape[:-2] + (-1,)), tail], -1)
        return eqx.tree_at(lambda m: m.inertial, out, theta)

    def mass_upper_bound(self):
        """:meth:`MJCFModel.mass_upper_bound`; None with :attr:`inertial` set (the bound reads the
        MJCF's principal inertias and centres of mass)."""
        return super().mass_upper_bound() if self.inertial is None else None

    def require_mjx(self, what: str = "plant='mjx'") -> None:
        """:meth:`MJCFModel.require_mjx`; refused with :attr:`inertial` set (MJX holds the MJCF's inertias)."""
        if self.inertial is not None:
            from .mjx_support import MJCFError

            raise MJCFError(f"{what} is not available for MJCF model {self.name!r} with inertial parameters set by "
                            "with_inertial_parameters: MJX's model holds the MJCF's principal inertias and centres of "
                            "mass. Use plant='model' (netpbc's kernel runs theta exactly).")
        super().require_mjx(what)
