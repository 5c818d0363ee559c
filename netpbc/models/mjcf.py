"""Agent models from MuJoCo MJCF files: ``M``, ``C(q, v) w`` and ``g`` of any hinge/slide robot.

:func:`from_mjcf` loads an MJCF file (or XML text) with MuJoCo, converts it with
``mjx.put_model`` and wraps it in an :class:`MJCFModel`, an agent model with the interface of
:class:`~netpbc.models.base.Model` (``q, v: (n,)`` with ``n = nv``, one entry per hinge or
slide joint, in MuJoCo's dof order; ``q`` is MuJoCo's ``qpos``).

Backend ``"mjx"`` (MJX's own pipeline):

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

Backend ``"tree"`` (the default whenever the model allows it): the recursive rigid-body kernel
of :mod:`netpbc.models.rigid_body` on the geometry of the same compiled model (Featherstone's
algorithms on spatial vectors, as Pinocchio and MuJoCo use): a modified recursive Newton-Euler
pass gives ``M a + C(q, v) w + g`` with the Christoffel ``C`` (``Mdot - 2C`` skew), the
composite-rigid-body algorithm gives ``M``, and ``computed_torque_dynamics`` runs the
kinematics once, a two-column RNEA, the CRBA and a Cholesky solve. ``O(n)`` to ``O(n^2)``
array operations per agent: a 7-joint arm's ``computed_torque_dynamics`` compiles in a few
seconds (the scalar expressions it replaces took about a minute). Equal to MuJoCo's C API and
to Pinocchio to round-off (``tests/test_rigid_body.py``, ``tests/test_mjcf.py``).

* ``passive(q, v)``: MuJoCo's ``qfrc_passive`` (joint ``damping`` and ``stiffness`` about
  ``springref``, tendon springs and dampers, gravity compensation, fluid forces). The *plant*
  applies it (both plants: ``forward_dynamics`` and ``mjx.step``); the laws do not cancel it.
  The storage-rate identities of NOTES.md assume it is zero, so with damping or springs
  :func:`netpbc.certify`'s ``rate_residual`` reports the passive term's contribution.

What is refused, with :class:`MJCFError` (a ``ValueError``):

* MJCF that MuJoCo or MJX cannot load (syntax error, missing file, unsupported feature): the
  message keeps MuJoCo's own text (also in ``err.mujoco_message``);
* free and ball joints (their quaternion coordinates are not ``q in R^n``): the message names
  the joint;
* at :class:`~netpbc.Network` construction (:meth:`MJCFModel.validate_agents`), a model whose
  actuators do not drive every dof: every law of the paper needs full actuation. The laws'
  torques reach the plant as generalized forces (``qfrc_applied``); the MJCF's actuators only
  declare *which* dofs the robot can drive (their gains, biases, ranges and dynamics are not
  applied: actuation is disabled in the plant). ``from_mjcf(..., actuation="generalized")``
  skips the check and treats every dof as driven by an ideal generalized force.

Constraints (joint limits, contacts, equality constraints, friction loss) are physics of the
MJX plant only: the laws and ``plant="model"`` see ``M``, ``C``, ``g`` and the passive forces.
:func:`from_mjcf` warns when the model has any.

Per-agent parameters: ``body_mass (nb,) or (N, nb)`` and ``body_inertia (nb, 3) or (N, nb, 3)``
(principal moments about each body's centre of mass, kg m^2), ``nb = nbody - 1`` the bodies
other than the world, in MuJoCo's body order. They are traced leaves, so a network of unequal
arms is one vmapped call and new masses reuse a compiled rollout. The kernel's geometry
(``tree``: joint frames, axes, offsets, armature, springs, gravity) is traced leaves too, shared
by every agent (``vmap``'s ``in_axes=None``) or, for a network of different robots with the same
kinematic tree (``from_mjcf([path_a, path_b, ...])``, :func:`stack_mjcf`), stacked per agent.
The ``mjx.Model`` is a static field (a new MJCF recompiles the MJX backend). Changing a mass scales that body's
inertia by the same factor (same shape, different density) unless ``body_inertia`` is given or
``scale_inertia=False``. MuJoCo's constraint-softness scaling (``dof_invweight0``) keeps the
MJCF's masses.

Precision: everything runs in the dtype of ``q`` (float64 once ``jax_enable_x64`` is on, as the
tests do; then equal to MuJoCo's C API to ~1e-15; float32 otherwise, ~1e-6 relative).

MuJoCo is imported on first use, so ``import netpbc`` stays fast.
"""

from __future__ import annotations

import functools
import os
import warnings
from pathlib import Path
from typing import Any, ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._checks import as_float, is_concrete
from .base import Model, solve_spd
from . import rigid_body
from .rigid_body import RigidBodyTree

ACTUATION_MODES = ("actuators", "generalized")
BACKENDS = ("auto", "tree", "mjx")
MJX_INTEGRATORS = ("euler", "rk4", "implicitfast")  # what mjx.step (JAX backend) implements


class MJCFError(ValueError):
    """An MJCF model netpbc cannot use. ``mujoco_message`` holds MuJoCo's own text, if any."""

    def __init__(self, message: str, mujoco_message: str | None = None):
        super().__init__(message)
        self.mujoco_message = mujoco_message


class StaticMJX:
    """An ``mjx.Model`` holding numpy arrays, hashable by content: a static field of a PyTree.

    ``model`` is the wrapped ``mjx.Model``; two wrappers are equal when every array and every
    static setting agree (a SHA-256 digest), so the same MJCF loaded twice reuses compilations.
    """

    __slots__ = ("model", "_digest")

    def __init__(self, mx: Any):
        import hashlib

        self.model = jax.tree_util.tree_map(np.asarray, mx)
        h = hashlib.sha256()
        _digest(self.model, h)
        self._digest = h.hexdigest()

    def __hash__(self) -> int:
        return hash(self._digest)

    def __eq__(self, other) -> bool:
        return isinstance(other, StaticMJX) and other._digest == self._digest

    def __repr__(self) -> str:
        return f"StaticMJX({self._digest[:12]})"


# ---------------------------------------------------------------------- the model
def _digest(x: Any, h) -> None:
    """Feed the content of an ``mjx`` dataclass tree (arrays, enums, numbers) into ``h``."""
    import dataclasses

    if dataclasses.is_dataclass(x) and not isinstance(x, type):
        h.update(type(x).__name__.encode())
        for f in dataclasses.fields(x):
            h.update(f.name.encode())
            _digest(getattr(x, f.name), h)
    elif isinstance(x, (list, tuple)):
        h.update(f"seq{len(x)}".encode())
        for y in x:
            _digest(y, h)
    elif isinstance(x, (np.ndarray, np.generic, jax.Array)):
        a = np.asarray(x)
        h.update(f"{a.dtype}{a.shape}".encode())
        h.update(np.ascontiguousarray(a).tobytes())
    else:
        h.update(repr(x).encode())


class MJCFModel(Model):
    """An agent described by MJCF; see the module docstring for the equations.

    Build it with :func:`from_mjcf`. ``q, v, w, a, tau: (n,)`` with ``n = nv`` (rad for hinges,
    m for slides; torques in N m or N).

    Attributes:
        mjx_model: the ``mjx.Model`` with numpy arrays, wrapped as a static (hashable) field:
            shared by all agents, a compile-time constant (XLA folds it, which compiles MJX's
            pipeline about 25% faster than passing it as traced arrays). Its masses are replaced
            by the traced ``body_mass`` / ``body_inertia`` at every evaluation.
        tree: the kernel's :class:`~netpbc.models.rigid_body.RigidBodyTree` (traced geometry;
            leaves ``(N, ...)`` when models are stacked), or None when the model has features
            only MJX handles.
        body_mass: ``(nb,)`` or ``(N, nb)`` body masses (kg), world body excluded.
        body_inertia: ``(nb, 3)`` or ``(N, nb, 3)`` principal inertias about each body's centre
            of mass (kg m^2).
        dim: ``n = nv`` (static).
        name: the MJCF model name (static).
        joint_names, body_names: MuJoCo's names (world excluded; unnamed ones as ``#i``).
        actuation: ``"actuators"`` or ``"generalized"`` (see :func:`from_mjcf`).
        undriven: names of the joints no actuator drives (static).
        integrator: the MJCF's integrator (``"euler"``, ``"rk4"``, ...), used by ``plant="mjx"``.
        timestep: the MJCF's timestep (s); ``simulate(..., plant="mjx")`` steps at its ``dt``.
        has_passive: the model has passive forces (damping, springs, gravcomp, fluid).
        num_constraints: MJX's constraint rows (limits, contacts, equality, friction loss).
        mixed: for models stacked by :func:`stack_mjcf`, each agent's model name (static);
            empty for one model. ``plant="mjx"`` refuses a mixed model.
    """

    body_mass: jax.Array
    body_inertia: jax.Array
    tree: RigidBodyTree | None
    mjx_model: "StaticMJX" = eqx.field(static=True)
    dim: int = eqx.field(static=True)
    backend: str = eqx.field(static=True)
    name: str = eqx.field(static=True)
    joint_names: tuple = eqx.field(static=True)
    body_names: tuple = eqx.field(static=True)
    actuation: str = eqx.field(static=True)
    undriven: tuple = eqx.field(static=True)
    integrator: str = eqx.field(static=True)
    timestep: float = eqx.field(static=True)
    has_passive: bool = eqx.field(static=True)
    num_constraints: int = eqx.field(static=True)
    mixed: tuple = eqx.field(static=True, default=())

    param_ndim: ClassVar[dict] = {"body_mass": 1, "body_inertia": 2}

    # ------------------------------------------------------------------ MJX plumbing
    def _mjx(self, dtype) -> Any:
        """This agent's ``mjx.Model``: masses and inertias set, floats in ``dtype``."""
        m = self.mjx_model.model
        if m.body_pos.dtype != dtype:
            m = jax.tree_util.tree_map(lambda x: x.astype(dtype) if np.issubdtype(x.dtype, np.floating) else x, m)
        mass = jnp.concatenate([jnp.zeros((1,), dtype), self.body_mass.astype(dtype)])
        inertia = jnp.concatenate([jnp.zeros((1, 3), dtype), self.body_inertia.astype(dtype)])
        subtree = jnp.asarray(_subtree_matrix(tuple(int(p) for p in m.body_parentid)), dtype) @ mass
        return m.replace(body_mass=mass, body_inertia=inertia, body_subtreemass=subtree)

    def _position(self, q):
        """``(mjx.Model, mjx.Data)`` after the position stage that ``M`` needs, at ``q (n,)``."""
        from mujoco import mjx

        m = self._mjx(q.dtype)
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

        return mjx.fwd_velocity(m, d.replace(qvel=v))

    # ------------------------------------------------------------------ the "tree" backend
    def _kin(self, q):
        """The recursive kernel's :class:`~netpbc.models.rigid_body.Kinematics` at ``q (n,)``."""
        return rigid_body.kinematics(self.tree, q, self.body_mass, self.body_inertia)

    def _rnea(self, q, v, a, w, gravity_scale, kin=None):
        """``M a_k + C(q, v) w_k + s_k g`` for ``a, w: (K, n)``, ``gravity_scale: (K,)``; ``(K, n)``."""
        kin = self._kin(q) if kin is None else kin
        return rigid_body.rnea(self.tree, kin, v, a, w, jnp.asarray(gravity_scale, q.dtype))

    def _tree_passive(self, q, v):
        return self.tree.astype(q.dtype).passive(q, v)

    # ------------------------------------------------------------------ the interface
    def mass(self, q):
        """``M(q)``: ``q (n,)`` to ``(n, n)`` (kg m^2 or kg), armature included (CRBA)."""
        if self.backend == "tree":
            return rigid_body.crba(self.tree, self._kin(q))
        from mujoco import mjx

        m, d = self._position(q)
        return mjx.full_m(m, d)

    def bias(self, q, v):
        """``h = C(q, v) v + g(q)`` (MuJoCo's ``qfrc_bias``), ``(n,)``."""
        if self.backend == "tree":
            return self._rnea(q, v, jnp.zeros((1, self.dim), q.dtype), v[None], [1.0])[0]
        m, d = self._position(q)
        return self._velocity(m, d, v).qfrc_bias

    def gravity(self, q):
        """``g(q)`` = the bias at zero velocity, ``(n,)`` (N m or N)."""
        if self.backend == "tree":
            z = jnp.zeros((1, self.dim), q.dtype)
            return self._rnea(q, z[0], z, z, [1.0])[0]
        m, d = self._position(q)
        return self._velocity(m, d, jnp.zeros_like(q)).qfrc_bias

    def coriolis_times(self, q, v, w):
        """``C(q, v) w``, ``(n,)``, without forming ``C`` (Christoffel form).

        Tree backend: the modified recursive Newton-Euler pass of
        :mod:`~netpbc.models.rigid_body` with ``a = 0`` and no gravity; MJX backend:
        ``1/2 d/de qfrc_bias(q, v + e w)`` (one JVP).
        """
        if self.backend == "tree":
            return self._rnea(q, v, jnp.zeros((1, self.dim), q.dtype), w[None], [0.0])[0]
        m, d = self._position(q)
        h = lambda u: self._velocity(m, d, u).qfrc_bias  # noqa: E731
        return 0.5 * jax.jvp(h, (v,), (w,))[1]

    def coriolis(self, q, v):
        """``C(q, v)``, ``(n, n)`` (Christoffel form; tree: ``n`` RNEA columns in one pass;
        MJX backend: ``1/2 dh/dv``)."""
        if self.backend == "tree":
            eye = jnp.eye(self.dim, dtype=q.dtype)
            return self._rnea(q, v, jnp.zeros_like(eye), eye, jnp.zeros(self.dim)).T
        m, d = self._position(q)
        h = lambda u: self._velocity(m, d, u).qfrc_bias  # noqa: E731
        return 0.5 * jax.jacfwd(h)(v)

    def passive(self, q, v):
        """MuJoCo's ``qfrc_passive`` (joint damping and springs; MJX backend also tendons,
        gravcomp, fluid), ``(n,)``; zero when the model has none."""
        if not self.has_passive:
            return jnp.zeros_like(v)
        if self.backend == "tree":
            return self._tree_passive(q, v)
        m, d = self._position(q)
        return self._velocity(m, d, v).qfrc_passive

    def inverse_dynamics(self, q, v, a, w):
        """``M(q) a + C(q, v) w + g(q)``, ``(n,)``: one modified RNEA pass (tree backend) or
        one kinematics pass (MJX)."""
        if self.backend == "tree":
            return self._rnea(q, v, a[None], w[None], [1.0])[0]
        from mujoco import mjx

        m, d = self._position(q)
        # one batched velocity stage at v + w, v - w, 0: polarisation gives C(q, v) w, the last g
        h = jax.vmap(lambda u: self._velocity(m, d, u).qfrc_bias)(jnp.stack([v + w, v - w, jnp.zeros_like(v)]))
        return mjx.full_m(m, d) @ a + 0.25 * (h[0] - h[1]) + h[2]

    def forward_dynamics(self, q, v, tau):
        """``M^{-1} (tau + passive - C(q, v) v - g)``, ``(n,)``, from one kinematics pass
        (tree: RNEA for the bias, CRBA for ``M``, an unrolled Cholesky solve)."""
        if self.backend == "tree":
            return rigid_body.forward_dynamics(self.tree, q, v, tau, self.body_mass, self.body_inertia,
                                               passive=self.has_passive)
        from mujoco import mjx

        m, d = self._position(q)
        dv = self._velocity(m, d, v)
        rhs = tau - dv.qfrc_bias
        if self.has_passive:
            rhs = rhs + dv.qfrc_passive
        return solve_spd(mjx.full_m(m, d), rhs)

    def computed_torque_dynamics(self, q, v, a_r, w, f):
        """``(tau, a)``: ``tau = M a_r + C(q, v) w + g + f``, ``a = a_r + M^{-1}(C(q, v)(w - v) + f_p + f)``.

        Tree backend: one kinematics pass, one two-column modified RNEA (``(a_r, w, g)`` and
        ``(0, w - v, 0)``), one CRBA and one Cholesky solve
        (:func:`~netpbc.models.rigid_body.computed_torque`). All ``(n,)``.
        """
        if self.backend == "tree":
            return rigid_body.computed_torque(self.tree, q, v, a_r, w, f, self.body_mass, self.body_inertia,
                                              passive=self.has_passive)
        return super().computed_torque_dynamics(q, v, a_r, w, f)

    def plant_step(self, q, v, tau, dt):
        """One ``mjx.step`` of length ``dt`` (s) with ``tau (n,)`` held as ``qfrc_applied``.

        Returns ``(q, v)`` after the step, each ``(n,)``. The integrator is the MJCF's
        (``<option integrator=...>``); actuators are disabled, constraints and passive forces act.
        """
        from mujoco import mjx

        self._single_model("plant='mjx'")
        m = self._mjx(q.dtype)
        m = m.replace(opt=m.opt.replace(timestep=jnp.asarray(dt, q.dtype)))
        d = mjx.make_data(m, impl="jax").replace(qpos=q, qvel=v, qfrc_applied=tau)
        d = mjx.step(m, d)
        return d.qpos, d.qvel

    # ------------------------------------------------------------------ agents
    def validate_agents(self, N: int) -> None:
        """Shapes against ``N`` (see :class:`Model`) and full actuation (the laws need it)."""
        k = self.tree.num_models if self.tree is not None else None
        if k is not None and k != N:
            raise MJCFError(f"MJCF models stacked for {k} agents ({', '.join(map(repr, self.mixed))}), but the "
                            f"network has N = {N} agents; stack one model per agent.")
        super().validate_agents(N)
        if self.actuation == "actuators" and self.undriven:
            raise MJCFError(
                f"MJCF model {self.name!r}: no actuator drives joint(s) {', '.join(map(repr, self.undriven))} "
                f"({self.dim - len(self.undriven)} of its nv = {self.dim} dofs are actuated), but every law in "
                "netpbc needs full actuation (one independent torque per dof). Add an actuator per joint, "
                "e.g. <motor joint='...'/> in <actuator>, or pass from_mjcf(..., actuation='generalized') to "
                "apply the laws' torques as ideal generalized forces on every dof."
            )

    def agent_axes(self):
        """``vmap`` axes: 0 for ``body_mass``, ``body_inertia`` (and for stacked geometry).

        The ``mjx.Model`` is a static field (no leaves); the kernel's geometry (``tree``) is
        shared by every agent (``None``: not mapped) unless models were stacked
        (:func:`stack_mjcf`), then mapped along its leading agent axis.
        """
        axes = jax.tree_util.tree_map(lambda _: 0, self)
        if self.tree is not None and self.tree.num_models is None:
            axes = eqx.tree_at(lambda m: m.tree, axes, jax.tree_util.tree_map(lambda _: None, self.tree),
                               is_leaf=lambda x: x is None)
        return axes

    def num_agents_given(self):
        """The ``N`` of per-agent masses, inertias or stacked geometry (None when all shared)."""
        n = super().num_agents_given()
        k = self.tree.num_models if self.tree is not None else None
        if n is not None and k is not None and n != k:
            raise ValueError(f"MJCFModel: per-agent masses give N = {n} but {k} models are stacked.")
        return n if n is not None else k

    def agent(self, i: int) -> "MJCFModel":
        """Agent ``i``'s one-agent model (masses, inertias and stacked geometry indexed at ``i``)."""
        out = super().agent(i)
        if self.tree is not None and self.tree.num_models is not None:
            out = eqx.tree_at(lambda m: m.tree, out, self.tree.agent(i))  # keeps ``mixed``: its MJX model is not i's
        return out

    def _single_model(self, what: str) -> None:
        """Refuse ``what`` on a network that mixes robot models (:func:`stack_mjcf`)."""
        if self.mixed:
            raise MJCFError(
                f"{what} needs one MJCF model for every agent, but this network mixes {len(set(self.mixed))} "
                f"models ({', '.join(map(repr, dict.fromkeys(self.mixed)))}); use plant='model' (the laws and "
                "the model plant use each agent's own geometry), or one model with per-agent body_mass."
            )

    def with_body_mass(self, body_mass, scale_inertia: bool = True) -> "MJCFModel":
        """A copy with new masses ``(nb,)`` or ``(N, nb)`` (kg; may be traced).

        With ``scale_inertia`` each body's inertia is scaled by ``new / old`` mass (same
        shape, other density); the old masses must then be positive where they change.
        """
        nb = len(self.body_names)
        mass = _body_array(body_mass, "body_mass", nb, ())
        inertia = self.body_inertia
        if scale_inertia:
            inertia = _scaled_inertia(self.body_mass, inertia, mass, self.body_names)
        return eqx.tree_at(lambda m: (m.body_mass, m.body_inertia), self, (mass, inertia))

    def __repr__(self) -> str:
        per = self.num_agents_given()
        who = f", per-agent masses for N = {per}" if per else ""
        return f"MJCFModel({self.name!r}, n = {self.dim}, joints = {list(self.joint_names)}{who})"


# ---------------------------------------------------------------------- loading
def from_mjcf(
    source: Any,
    *,
    body_mass: Any = None,
    body_inertia: Any = None,
    scale_inertia: bool = True,
    actuation: str = "actuators",
    backend: str = "auto",
    warn_constraints: bool = True,
) -> MJCFModel:
    """An agent model from MJCF: a file path (``str`` or ``Path``) or the XML text itself.

    Args:
        source: path to an ``.xml`` file, or a string holding the MJCF (starts with ``<``); or
            a list of them, one per agent, for a network of different robots with the same
            kinematic tree (:func:`stack_mjcf`; ``body_mass (N, nb)`` then rescales them).
        body_mass: ``(nb,)`` (all agents) or ``(N, nb)`` (per agent) body masses (kg), in
            MuJoCo's body order without the world body (``nb = nbody - 1``); a leading world
            column (``nbody`` entries, 0 for the world) is accepted too. Default: the MJCF's.
        body_inertia: ``(nb, 3)`` or ``(N, nb, 3)`` principal inertias about each body's centre
            of mass (kg m^2). Default: the MJCF's, scaled with ``body_mass`` (see below).
        scale_inertia: when ``body_mass`` is given and ``body_inertia`` is not, scale each
            body's inertia by ``new / MJCF`` mass (default True); False keeps the MJCF's.
        actuation: ``"actuators"`` (default): building a :class:`~netpbc.Network` refuses a model
            whose actuators do not drive every dof; ``"generalized"``: every dof is driven by
            an ideal generalized force, actuators or not.
        backend: how ``M``, ``C w``, ``g`` are computed. ``"mjx"``: MJX's own pipeline
            (``kinematics, com_pos, crb`` then ``full_m``; ``qfrc_bias`` by ``fwd_velocity``,
            ``C w`` by its JVP), the cross-check. ``"tree"``: netpbc's recursive rigid-body
            kernel (:mod:`netpbc.models.rigid_body`: modified RNEA, CRBA) on the same compiled
            model, equal to MuJoCo's and Pinocchio's to round-off, compiling in seconds.
            ``"auto"`` (default): ``"tree"``
            unless the model has tendons, gravcomp, fluid forces, nonlinear springs or mocap
            bodies. ``plant="mjx"`` always steps with MJX.
        warn_constraints: warn when the model has joint limits, contacts, equality constraints
            or friction loss (they act in ``plant="mjx"`` only).

    Returns:
        An :class:`MJCFModel` with ``dim = nv``.

    Raises:
        MJCFError: MuJoCo or MJX cannot load the model (MuJoCo's message kept), a free or ball
            joint (named), no joints, or bad ``body_mass`` / ``body_inertia`` / ``actuation``.
    """
    import mujoco

    if isinstance(source, (list, tuple)):  # one model per agent: mixed robots (stack_mjcf)
        opts = dict(actuation=actuation, backend=backend, warn_constraints=warn_constraints)
        out = stack_mjcf([from_mjcf(s, **opts) for s in source])
        return out if body_mass is None else out.with_body_mass(body_mass, scale_inertia)
    if actuation not in ACTUATION_MODES:
        raise MJCFError(f"actuation must be one of {ACTUATION_MODES}, got {actuation!r}.")
    if backend not in BACKENDS:
        raise MJCFError(f"backend must be one of {BACKENDS}, got {backend!r}.")
    mj, desc = _load(source)
    _check_joints(mj, desc)
    nb = mj.nbody - 1
    body_names = tuple(_name(mj, mujoco.mjtObj.mjOBJ_BODY, i) for i in range(1, mj.nbody))
    joint_names = tuple(_name(mj, mujoco.mjtObj.mjOBJ_JOINT, j) for j in range(mj.njnt))
    undriven = _undriven(mj, joint_names)
    missing = rigid_body.unsupported(mj)
    if backend == "tree" and missing:
        raise MJCFError(
            f"from_mjcf({desc}, backend='tree'): the tree backend does not model {', '.join(missing)}; "
            "use backend='mjx' (or 'auto')."
        )
    backend = ("mjx" if missing else "tree") if backend == "auto" else backend
    tree = None if missing else rigid_body.from_mujoco(mj)
    mx = _put(mj, desc)

    base_mass = as_float(np.array(mj.body_mass[1:]), "body_mass")
    base_inertia = as_float(np.array(mj.body_inertia[1:]), "body_inertia")
    mass = base_mass if body_mass is None else _body_array(body_mass, "body_mass", nb, ())
    if body_inertia is not None:
        inertia = _body_array(body_inertia, "body_inertia", nb, (3,))
    elif body_mass is not None and scale_inertia:
        inertia = _scaled_inertia(base_mass, base_inertia, mass, body_names)
    else:
        inertia = base_inertia
    if mass.ndim == 2 and inertia.ndim == 2:
        inertia = jnp.broadcast_to(inertia, mass.shape + (3,))
    if mass.ndim == 2 and inertia.ndim == 3 and inertia.shape[0] != mass.shape[0]:
        raise MJCFError(
            f"body_mass has {mass.shape[0]} agents but body_inertia has {inertia.shape[0]}; give both with the same N."
        )

    num_constraints = _num_constraints(mx)
    name = mj.names[: mj.names.find(b"\0")].decode() if mj.names else ""
    model = MJCFModel(
        mjx_model=StaticMJX(mx),
        tree=tree,
        body_mass=mass,
        body_inertia=inertia,
        dim=int(mj.nv),
        backend=backend,
        name=name or Path(desc).stem,
        joint_names=joint_names,
        body_names=body_names,
        actuation=actuation,
        undriven=undriven,
        integrator=_integrator_name(mj),
        timestep=float(mj.opt.timestep),
        has_passive=_has_passive(mj),
        num_constraints=num_constraints,
    )
    if warn_constraints and num_constraints:
        warnings.warn(
            f"MJCF model {model.name!r} has {num_constraints} constraint row(s) (joint limits, contacts, "
            "equality constraints or friction loss): only plant='mjx' applies them; the laws and "
            "plant='model' see M, C, g and the passive forces only.",
            stacklevel=2,
        )
    return model


def stack_mjcf(models: Any, names: Any = None) -> MJCFModel:
    """One per-agent model from ``N`` one-agent MJCF models of the same kinematic tree.

    A network may mix robots (a UR5e beside another six-joint arm): their geometry, masses,
    inertias, joint offsets, armature, springs and gravity become per-agent traced leaves
    stacked along a leading axis ``N = len(models)`` (agent ``i`` is ``models[i]``), and the
    network's rollout is one vmapped kernel, as for one model with per-agent ``body_mass``.

    Args:
        models: a sequence of :class:`MJCFModel` (``backend="tree"``, each with shared, i.e.
            not per-agent, masses), one per agent, or MJCF paths / XML strings (loaded with
            :func:`from_mjcf` defaults).
        names: optional labels for error messages (default: the models' names).

    Returns:
        An :class:`MJCFModel` with ``body_mass (N, nb)``, ``body_inertia (N, nb, 3)``, stacked
        ``tree`` geometry and ``mixed`` = the models' names. ``plant="mjx"`` refuses it (MJX
        steps one compiled model).

    Raises:
        MJCFError: fewer than one model, models whose joint count, joint types, tree or body
            count differ (both topologies are described), a model that needs the MJX backend,
            or one that already has per-agent parameters.
    """
    models = [m if isinstance(m, MJCFModel) else from_mjcf(m) for m in models]
    if not models:
        raise MJCFError("stack_mjcf needs at least one model.")
    names = [m.name for m in models] if names is None else list(names)
    for m, name in zip(models, names):
        if m.backend != "tree":
            raise MJCFError(f"stack_mjcf: model {name!r} uses backend={m.backend!r}; only backend='tree' models "
                            "(hinge and slide joints without tendons, gravcomp, fluid forces) can be mixed.")
        if m.num_agents_given() is not None:
            raise MJCFError(f"stack_mjcf: model {name!r} already has per-agent parameters; give one model per agent.")
    try:
        tree = rigid_body.stack([m.tree for m in models], names)
    except ValueError as err:
        raise MJCFError(f"stack_mjcf: {err}") from None
    first = models[0]
    return MJCFModel(
        body_mass=jnp.stack([jnp.asarray(m.body_mass) for m in models]),
        body_inertia=jnp.stack([jnp.asarray(m.body_inertia) for m in models]),
        tree=tree,
        mjx_model=first.mjx_model,
        dim=first.dim,
        backend="tree",
        name="+".join(dict.fromkeys(names)),
        joint_names=first.joint_names,
        body_names=first.body_names,
        actuation=first.actuation,
        undriven=tuple(dict.fromkeys(j for m in models for j in m.undriven)),
        integrator=first.integrator,
        timestep=first.timestep,
        has_passive=any(m.has_passive for m in models),
        num_constraints=max(m.num_constraints for m in models),
        mixed=tuple(names),
    )


def _load(source: Any):
    """``(mujoco.MjModel, description)``; MuJoCo's errors become :class:`MJCFError`."""
    import mujoco

    if isinstance(source, os.PathLike):
        source = os.fspath(source)
    if not isinstance(source, str):
        raise MJCFError(f"from_mjcf needs an MJCF file path or XML string, got {type(source).__name__}.")
    is_xml = source.lstrip().startswith("<")
    desc = "<MJCF string>" if is_xml else source
    try:
        mj = mujoco.MjModel.from_xml_string(source) if is_xml else mujoco.MjModel.from_xml_path(source)
    except Exception as err:  # MuJoCo raises ValueError with its compiler's message
        where = "the MJCF string" if is_xml else f"MJCF file {source!r} (resolved to {os.path.abspath(source)!r})"
        raise MJCFError(f"from_mjcf: MuJoCo could not load {where}: {err}", mujoco_message=str(err)) from err
    return mj, desc


def _put(mj, desc: str):
    """``mjx.put_model`` (JAX backend), actuation disabled; MJX's refusals become :class:`MJCFError`."""
    import mujoco
    from mujoco import mjx

    mj.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_ACTUATION)  # torques enter as qfrc_applied
    try:
        return mjx.put_model(mj, impl="jax")
    except Exception as err:  # NotImplementedError for features MJX lacks
        raise MJCFError(f"from_mjcf: MJX cannot use {desc}: {err}", mujoco_message=str(err)) from err


def _name(mj, objtype, i: int) -> str:
    import mujoco

    name = mujoco.mj_id2name(mj, objtype, i)
    return name if name else f"#{i}"


def _check_joints(mj, desc: str) -> None:
    import mujoco

    for j in range(mj.njnt):
        typ = int(mj.jnt_type[j])
        if typ in (int(mujoco.mjtJoint.mjJNT_FREE), int(mujoco.mjtJoint.mjJNT_BALL)):
            kind = "free" if typ == int(mujoco.mjtJoint.mjJNT_FREE) else "ball"
            jname = mujoco.mj_id2name(mj, mujoco.mjtObj.mjOBJ_JOINT, j)
            bname = _name(mj, mujoco.mjtObj.mjOBJ_BODY, int(mj.jnt_bodyid[j]))
            label = f"joint {jname!r}" if jname else f"unnamed joint #{j}"
            raise MJCFError(
                f"from_mjcf({desc}): {label} (body {bname!r}) is a {kind} joint; netpbc agents need "
                "q in R^n, so only hinge and slide joints are supported (a quaternion is not a vector "
                "coordinate). Replace it with hinge/slide joints, or fix the base with no joint."
            )
    if mj.nv == 0:
        raise MJCFError(f"from_mjcf({desc}): the model has no joints (nv = 0); an agent needs at least one dof.")


def _undriven(mj, joint_names: tuple) -> tuple:
    """Joints whose dofs no actuator moves (actuator moment matrix at ``qpos0``), with rank check."""
    import mujoco

    d = mujoco.MjData(mj)
    mujoco.mj_forward(mj, d)
    moment = np.zeros((mj.nu, mj.nv))
    for i in range(mj.nu):
        adr, nnz = int(d.moment_rowadr[i]), int(d.moment_rownnz[i])
        moment[i, d.moment_colind[adr : adr + nnz]] = d.actuator_moment[adr : adr + nnz]
    driven = np.abs(moment).sum(0) > 0
    out = [joint_names[int(mj.dof_jntid[k])] for k in range(mj.nv) if not driven[k]]
    if not out and mj.nu and np.linalg.matrix_rank(moment) < mj.nv:  # coupled transmissions
        out = ["(rank-deficient actuator moments)"]
    return tuple(out)


def _has_passive(mj) -> bool:
    import mujoco

    flags = int(mj.opt.disableflags)
    spring = not flags & int(mujoco.mjtDisableBit.mjDSBL_SPRING)
    damper = not flags & int(mujoco.mjtDisableBit.mjDSBL_DAMPER)
    terms = [
        spring and (np.any(mj.jnt_stiffness != 0) or np.any(mj.tendon_stiffness != 0)),
        damper and (np.any(mj.dof_damping != 0) or np.any(mj.tendon_damping != 0)),
        np.any(mj.body_gravcomp != 0),
        mj.opt.density != 0 or mj.opt.viscosity != 0,
    ]
    return bool(any(terms))


def _integrator_name(mj) -> str:
    import mujoco

    return mujoco.mjtIntegrator(int(mj.opt.integrator)).name.removeprefix("mjINT_").lower()


def _num_constraints(mx) -> int:
    from mujoco import mjx

    try:
        return int(mjx.make_data(mx, impl="jax")._impl.nefc)
    except Exception:  # pragma: no cover - private field moved in another MJX version
        return 0


@functools.lru_cache(maxsize=64)
def _subtree_matrix(parentid: tuple) -> np.ndarray:
    """``S[i, j] = 1`` when body ``j`` is in body ``i``'s subtree (``subtreemass = S @ mass``)."""
    nbody = len(parentid)
    S = np.eye(nbody)
    for j in range(1, nbody):
        i = parentid[j]
        while True:
            S[i, j] = 1.0
            if i == 0:
                break
            i = parentid[i]
    return S


def _body_array(x: Any, name: str, nb: int, tail: tuple) -> jax.Array:
    """A per-body parameter as ``(nb, *tail)`` or ``(N, nb, *tail)``; drops a zero world entry."""
    a = as_float(x, name)
    core = a.ndim - len(tail)
    if tuple(a.shape[a.ndim - len(tail):]) != tail or core not in (1, 2) or a.shape[core - 1] not in (nb, nb + 1):
        tail_txt = "".join(f", {t}" for t in tail)
        raise MJCFError(
            f"{name} has shape {tuple(a.shape)}; expected (nb{tail_txt}) = ({nb}{tail_txt}) for all agents or "
            f"(N, nb{tail_txt}) per agent, nb = {nb} bodies without the world body."
        )
    if a.shape[core - 1] == nb + 1:
        world = a[(slice(None),) * (core - 1) + (0,)]
        if is_concrete(world) and np.any(np.asarray(world) != 0):
            raise MJCFError(f"{name} has {nb + 1} entries per agent: the first (the world body) must be 0, got {np.asarray(world)}.")
        a = a[(slice(None),) * (core - 1) + (slice(1, None),)]
    if is_concrete(a):
        v = np.asarray(a)
        if not np.all(np.isfinite(v)) or np.any(v < 0):
            raise MJCFError(f"{name} must be finite and >= 0, got {v}.")
    return a


def _scaled_inertia(old_mass, old_inertia, new_mass, body_names) -> jax.Array:
    """``old_inertia * new / old`` per body (``old = 0`` bodies must keep mass 0)."""
    if is_concrete((old_mass, new_mass)):
        old, new = np.broadcast_arrays(np.asarray(old_mass), np.asarray(new_mass))
        bad = (old == 0) & (new != 0)
        if np.any(bad):
            k = int(np.argwhere(bad)[0][-1])
            raise MJCFError(
                f"body_mass gives body {body_names[k]!r} mass {new[bad].flat[0]:g} but its MJCF mass is 0, so its "
                "inertia cannot be scaled; pass body_inertia too (or scale_inertia=False)."
            )
    safe = jnp.where(old_mass == 0, 1.0, old_mass)
    ratio = jnp.where(old_mass == 0, 0.0, new_mass / safe)
    return old_inertia * ratio[..., None]
