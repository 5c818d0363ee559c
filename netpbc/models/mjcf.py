"""Agent models from MuJoCo MJCF files: ``M``, ``C(q, v) w`` and ``g`` of any hinge/slide robot.

:func:`from_mjcf` loads an MJCF file (or XML text) with MuJoCo (:func:`~netpbc.models.from_urdf`:
a URDF, through MuJoCo's URDF compiler), converts it with ``mjx.put_model`` and wraps it in an
:class:`MJCFModel`, an agent model with the interface of :class:`~netpbc.models.base.Model`
(``q, v: (n,)`` with ``n = nv``, one entry per hinge or slide joint, in MuJoCo's dof order;
``q`` is MuJoCo's ``qpos``).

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
  applies it (both plants: ``forward_dynamics`` and ``mjx.step``); the laws compensate it at
  their reference velocity (``tau`` holds ``-f_p(q, v_r)``), so the closed loop sees ``-D s``
  and the theorems hold with ``K + D`` (docs/THEORY.md#passive-forces). Friction loss is
  outside them: :class:`~netpbc.Network` warns about it.

What MuJoCo compiles, netpbc uses for the laws. What only MuJoCo's own stepping uses does not
stop :func:`from_mjcf`; **one** warning lists what is ignored or changed (``warn_constraints=False``
silences it):

* constraints (joint and tendon limits, contacts, equality constraints, friction loss): physics of
  the MJX plant only; the laws and ``plant="model"`` see ``M``, ``C``, ``g`` and the passive forces;
* actuator ``ctrlrange`` / ``forcerange``: applied by neither plant (see actuation below);
* ``integrator="implicit"``, which MJX lacks: ``plant="mjx"`` steps with ``"implicitfast"`` (the
  same implicit damping, without the velocity derivatives of the Coriolis forces);
  :attr:`MJCFModel.integrator` says ``"implicitfast"``;
* anything else ``mjx.put_model`` refuses (a collision pair MJX lacks, such as cylinder-box,
  mesh margins, contact sensors, unsupported solver options): the model stays usable for the laws
  and ``plant="model"``; only ``simulate(..., plant="mjx")`` is refused, with MJX's message kept
  and the MJCF edit that fixes it (:meth:`MJCFModel.require_mjx`). ``backend="mjx"`` still works
  on a copy without contacts and solver options (``M``, ``C``, ``g`` do not depend on them),
  unless MJX refuses that too (flex bodies, unsupported tendon wraps).

What is refused, with :class:`MJCFError` (a ``ValueError``):

* MJCF that MuJoCo cannot compile (syntax error, missing file, bad inertia): the message keeps
  MuJoCo's whole text (also in ``err.mujoco_message``) and quotes the line it names;
* free and ball joints (their quaternion coordinates are not ``q in R^n``, so the laws have no
  ``M, C, g`` for them): the message names the joint and its body;
* ``backend="mjx"`` when MJX cannot load even the stripped copy;
* at :class:`~netpbc.Network` construction (:meth:`MJCFModel.validate_agents`), a model whose
  actuators do not drive every dof: every law of the paper needs full actuation. The laws'
  torques reach the plant as generalized forces (``qfrc_applied``); the MJCF's actuators only
  declare *which* dofs the robot can drive (their gains, biases, ranges and dynamics are not
  applied: actuation is disabled in the plant). ``from_mjcf(..., actuation="generalized")``
  skips the check and treats every dof as driven by an ideal generalized force.

URDF: :func:`netpbc.models.from_urdf` compiles it with MuJoCo's URDF compiler and returns the
same :class:`MJCFModel` (mesh URIs resolved, missing meshes refused or dropped; see
:mod:`netpbc.models.urdf`).

The MJX pipeline (``backend="mjx"``, ``plant="mjx"``) runs on the ``mjx.Model`` with its array
leaves as constants of the compiled program (:meth:`StaticMJX.traced`: MJX indexes them with
traced indices, which numpy leaves broke for joint limits and for sibling bodies with different
frames) and inside :func:`unfused_mjx_scans` (without it XLA's CPU fusion recomputes MJX's tree
levels exponentially: about 7 ms per ``M(q)`` of a 7-joint arm instead of 0.2 ms).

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

import contextlib
import functools
import os
import re
import sys
import warnings
from pathlib import Path
from typing import Any, ClassVar, NamedTuple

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
    """An ``mjx.Model`` held as numpy arrays, hashable by content: a static field of a PyTree.

    Attributes:
        model: the wrapped ``mjx.Model`` (numpy leaves), or None when MJX cannot load the model at
            all (then ``error`` says why).
        error: None when ``mjx.step`` can step ``model``; otherwise why ``plant="mjx"`` is refused
            (MJX's own message and the fix). ``model`` is then either None or a copy without what
            MJX lacks (contacts, MuJoCo-only solver options), good for ``M``, ``C``, ``g`` only
            (``backend="mjx"``).

    Two wrappers are equal when every array and every static setting agree (a SHA-256 digest),
    so the same MJCF loaded twice reuses compilations.
    """

    __slots__ = ("model", "error", "_digest")

    def __init__(self, mx: Any, error: str | None = None):
        import hashlib

        self.model = None if mx is None else jax.tree_util.tree_map(np.asarray, mx)
        self.error = error
        h = hashlib.sha256()
        _digest(self.model, h)
        h.update(repr(error).encode())
        self._digest = h.hexdigest()

    @property
    def can_step(self) -> bool:
        """``mjx.step`` can step ``model`` (``plant="mjx"`` is available)."""
        return self.model is not None and self.error is None

    def traced(self, dtype) -> Any:
        """``model`` with its array leaves as ``jnp`` arrays of float dtype ``dtype`` (inside a trace:
        constants of the compiled program).

        MJX indexes these leaves with traced indices (``vmap`` over joints, bodies, limits), which
        numpy arrays do not allow; MJX's own static fields (joint types, tree structure, limit flags)
        stay numpy, as ``mjx.put_model`` leaves them.
        """
        if self.model is None:  # pragma: no cover - callers check require_mjx first
            raise MJCFError(self.error or "no MJX model")

        def leaf(x):
            x = np.asarray(x)
            return jnp.asarray(x, dtype) if np.issubdtype(x.dtype, np.floating) else jnp.asarray(x)

        return jax.tree_util.tree_map(leaf, self.model)

    def __hash__(self) -> int:
        return hash(self._digest)

    def __eq__(self, other) -> bool:
        return isinstance(other, StaticMJX) and other._digest == self._digest

    def __repr__(self) -> str:
        return f"StaticMJX({self._digest[:12]})"


@contextlib.contextmanager
def unfused_mjx_scans():
    """While tracing MJX inside this block, MJX's tree scans keep each level's result unfused.

    MJX walks the kinematic tree level by level and gathers every level's outputs back into body
    order (``mjx._src.scan._take``). XLA's CPU loop fusion inlines the producers of those gathers
    into each consumer, recomputing the chain of levels above every element: the work grows
    exponentially with the tree depth (a 7-joint arm: ~7 ms per ``M(q)``, ~20 ms per state at a
    batch of 256). An ``optimization_barrier`` (the identity, also under ``vmap`` and AD) on each
    gathered operand stops that (~0.2 ms, ~8 us per state). Only MJX calls traced inside the
    block see it (MJX's private ``_take`` is swapped and restored); without that private function
    (another MJX version) this does nothing.
    """
    try:
        import_mjx()
        from mujoco.mjx._src import scan
    except ImportError:  # pragma: no cover - MJX reorganised
        yield
        return
    take = getattr(scan, "_take", None)
    if take is None or getattr(take, "_netpbc_unfused", False):
        yield
        return

    def unfused_take(obj, idx):
        if isinstance(obj, np.ndarray):
            return take(obj, idx)
        barrier = lambda x: x if isinstance(x, np.ndarray) else jax.lax.optimization_barrier(x)  # noqa: E731
        return take(jax.tree_util.tree_map(barrier, obj), idx)

    unfused_take._netpbc_unfused = True
    scan._take = unfused_take
    try:
        yield
    finally:
        scan._take = take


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
        mjx_model: the :class:`StaticMJX` (the ``mjx.Model`` with numpy arrays, hashable): a
            static field shared by all agents; its arrays enter the compiled program as
            constants (:meth:`StaticMJX.traced`). Its masses are replaced by the traced
            ``body_mass`` / ``body_inertia`` at every evaluation. ``mjx_model.error`` says why
            ``plant="mjx"`` is refused, if it is (:meth:`require_mjx`).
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
        integrator: the integrator ``plant="mjx"`` steps with: the MJCF's (``"euler"``, ``"rk4"``,
            ``"implicitfast"``), ``"implicitfast"`` for an MJCF ``"implicit"``.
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
        """This agent's ``mjx.Model``: masses and inertias set, leaves ``jnp`` arrays, floats in ``dtype``."""
        m = self.mjx_model.traced(dtype)
        mass = jnp.concatenate([jnp.zeros((1,), dtype), self.body_mass.astype(dtype)])
        inertia = jnp.concatenate([jnp.zeros((1, 3), dtype), self.body_inertia.astype(dtype)])
        subtree = jnp.asarray(_subtree_matrix(tuple(int(p) for p in m.body_parentid)), dtype) @ mass
        return m.replace(body_mass=mass, body_inertia=inertia, body_subtreemass=subtree)

    def require_mjx(self, what: str = "plant='mjx'") -> None:
        """Raise :class:`MJCFError` unless MJX can do ``what`` for this model, before any tracing.

        ``what``: ``"plant='mjx'"`` (needs ``mjx.step``) or ``"backend='mjx'"`` (needs MJX's
        position and velocity stages only).
        """
        static = self.mjx_model
        if static.can_step or (static.model is not None and "plant" not in what):
            return
        raise MJCFError(
            f"{what} is not available for MJCF model {self.name!r}: {static.error} "
            "The laws and plant='model' (netpbc's own kernel) do not need MJX and work as they are.",
            mujoco_message=static.error,
        )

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
        (``<option integrator=...>``; ``"implicit"``, which MJX lacks, steps as ``"implicitfast"``:
        :attr:`integrator` says which); actuators are disabled, constraints (joint limits,
        contacts) and passive forces act. :func:`netpbc.simulate` calls :meth:`require_mjx` first.
        """
        from mujoco import mjx

        self._single_model("plant='mjx'")
        self.require_mjx("plant='mjx'")
        m = self._mjx(q.dtype)
        m = m.replace(opt=m.opt.replace(timestep=jnp.asarray(dt, q.dtype)))
        with unfused_mjx_scans():
            d = mjx.make_data(m, impl="jax").replace(qpos=q, qvel=v, qfrc_applied=tau)
            d = mjx.step(m, d)
        return d.qpos, d.qvel

    # ------------------------------------------------------------------ agents
    def mass_upper_bound(self):
        """A bound of ``lambda_max(M(q))`` over every ``q`` from the compiled geometry
        (:func:`netpbc.models.mass_bound.chain_mass_bound`), scalar or ``(N,)`` (kg m^2 or kg);
        None for robots stacked by :func:`stack_mjcf` (each agent's geometry differs from the
        first model's) or when MJX could not load the model."""
        if self.mixed or self.mjx_model.model is None:
            return None
        from .mass_bound import chain_mass_bound

        return chain_mass_bound(self.mjx_model.model, self.body_mass, self.body_inertia)

    def uncompensated_forces(self) -> tuple[str, ...]:
        """MuJoCo forces outside :meth:`passive` (friction loss), one phrase each."""
        if self.mjx_model.model is None:
            return ()
        from .passive import mjcf_uncompensated

        return mjcf_uncompensated(self.mjx_model.model, self.joint_names)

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
        warn_constraints: one warning listing what only MuJoCo's own stepping uses and netpbc
            ignores or changes (constraints, which act in ``plant="mjx"`` only; actuator ranges;
            ``integrator="implicit"`` stepped as ``"implicitfast"``; what MJX refuses, which makes
            ``plant="mjx"`` unavailable). Default True.

    Returns:
        An :class:`MJCFModel` with ``dim = nv``.

    Raises:
        MJCFError: MuJoCo cannot compile the model (its message kept, the line quoted), a free or
            ball joint (named), no joints, ``backend="mjx"`` that MJX cannot load (MJX's message
            kept), or bad ``body_mass`` / ``body_inertia`` / ``actuation``. What MJX cannot
            *step* is not refused here: ``simulate(..., plant="mjx")`` refuses it.
    """
    import mujoco

    if isinstance(source, (list, tuple)) and not isinstance(source, _Compiled):  # one per agent: stack_mjcf
        opts = dict(actuation=actuation, backend=backend, warn_constraints=warn_constraints)
        out = stack_mjcf([from_mjcf(s, **opts) for s in source])
        return out if body_mass is None else out.with_body_mass(body_mass, scale_inertia)
    if actuation not in ACTUATION_MODES:
        raise MJCFError(f"actuation must be one of {ACTUATION_MODES}, got {actuation!r}.")
    if backend not in BACKENDS:
        raise MJCFError(f"backend must be one of {BACKENDS}, got {backend!r}.")
    mj, desc, notes = _load(source)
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
    static, put_notes = _put(mj, desc)
    _check_backend(backend, static, desc, missing)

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

    num_constraints = _num_constraints(static)
    name = mj.names[: mj.names.find(b"\0")].decode() if mj.names else ""
    model = MJCFModel(
        mjx_model=static,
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
    if warn_constraints:
        _warn_ignored(model.name, mj, static, notes + put_notes)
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


class _Compiled(NamedTuple):
    """A model another front end compiled (:func:`netpbc.models.from_urdf`), for :func:`_load`.

    ``mj``: the ``mujoco.MjModel``; ``desc``: how messages name the source; ``notes``: what that
    front end ignored or dropped, for :func:`from_mjcf`'s one warning.
    """

    mj: Any
    desc: str
    notes: tuple = ()


def _load(source: Any):
    """``(mujoco.MjModel, description, notes)``; MuJoCo's errors become :class:`MJCFError`."""
    import mujoco

    if isinstance(source, _Compiled):
        return source.mj, source.desc, list(source.notes)
    source, is_xml = source_string(source, "from_mjcf", "MJCF")
    desc = "<MJCF string>" if is_xml else source
    try:
        mj = mujoco.MjModel.from_xml_string(source) if is_xml else mujoco.MjModel.from_xml_path(source)
    except Exception as err:  # MuJoCo raises ValueError with its compiler's message
        resolved = "" if is_xml or os.path.abspath(source) == source else f" (resolved to {os.path.abspath(source)!r})"
        where = "the MJCF string" if is_xml else f"MJCF file {source!r}{resolved}"
        raise load_error("from_mjcf", where, err, source if is_xml else None, None if is_xml else source) from err
    return mj, desc, []


def source_string(source: Any, caller: str, kind: str) -> tuple[str, bool]:
    """``(path or XML text, is it XML text)`` of a model ``source``; anything else is refused."""
    if isinstance(source, os.PathLike):
        source = os.fspath(source)
    if not isinstance(source, str):
        raise MJCFError(
            f"{caller}(source=...) needs {'an' if kind == 'MJCF' else 'a'} {kind} file path (str or pathlib.Path) or the XML text (a str "
            f"starting with '<'), got {type(source).__name__}."
        )
    return source, source.lstrip().startswith("<")


def load_error(caller: str, where: str, err: Exception, text: str | None = None, path: str | None = None) -> MJCFError:
    """:class:`MJCFError` for a MuJoCo compiler error: MuJoCo's whole message, then the line it names.

    ``text`` (the XML) or ``path`` (its file) lets the message quote the offending line
    (MuJoCo reports ``line N`` / ``Line number=N``); a missing file gets the fix too.
    """
    msg = str(err).strip()
    out = f"{caller}: MuJoCo could not load {where}:\n{msg}"
    line = re.search(r"[Ll]ine(?: number)?\s*[=:]?\s*(\d+)", msg)
    if line:
        if text is None and path is not None and os.path.isfile(path):
            try:
                text = Path(path).read_text(errors="replace")
            except OSError:  # pragma: no cover - unreadable file: MuJoCo's message alone
                text = None
        lines = text.splitlines() if text is not None else []
        k = int(line.group(1))
        if 1 <= k <= len(lines):
            out += f"\nline {k}: {lines[k - 1].strip()[:200]}"
    if path is not None and not os.path.exists(path):
        out += f"\nNo such file: {os.path.abspath(path)!r}; check the path (relative paths start at {os.getcwd()!r})."
    elif "rror opening file" in msg or "could not open" in msg.lower():
        out += ("\nA file the model references (mesh, texture, include) is missing: paths are relative to the "
                "model file's directory (or its <compiler meshdir=...>).")
    return MJCFError(out, mujoco_message=msg)


_MJX_IMPORT_NOISE = re.compile(r"^Failed to import (warp|mujoco_warp): No module named 'warp'\s*$")


def import_mjx():
    """``mujoco.mjx``, imported without the lines it prints when the optional ``warp`` package (MJX's
    GPU backend, unused by netpbc) is absent; anything else it prints is passed on."""
    if "mujoco.mjx" not in sys.modules:
        import io

        buf = io.StringIO()
        with contextlib.redirect_stdout(buf):
            from mujoco import mjx  # noqa: F401
        kept = [line for line in buf.getvalue().splitlines() if not _MJX_IMPORT_NOISE.match(line)]
        if kept:
            print("\n".join(kept))
    return sys.modules["mujoco.mjx"]


def _put(mj, desc: str) -> tuple[StaticMJX, list]:
    """``mjx.put_model`` (JAX backend), actuation disabled: ``(StaticMJX, notes for the warning)``.

    What MJX cannot step does not refuse the model: ``integrator="implicit"`` steps as
    ``"implicitfast"``; on any other MJX refusal the ``StaticMJX`` records MJX's message (so only
    ``plant="mjx"`` is refused) and holds, when MJX accepts it, a copy stripped of contacts and
    MuJoCo-only options for ``backend="mjx"`` (``M``, ``C``, ``g`` do not depend on them).
    """
    import mujoco

    mjx = import_mjx()
    notes = []
    mj.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_ACTUATION)  # torques enter as qfrc_applied
    if int(mj.opt.integrator) == int(mujoco.mjtIntegrator.mjINT_IMPLICIT):
        mj.opt.integrator = int(mujoco.mjtIntegrator.mjINT_IMPLICITFAST)
        notes.append(
            "integrator='implicit': MJX has no such integrator, so plant='mjx' steps with 'implicitfast' (the same "
            "implicit joint damping, without the velocity derivatives of the Coriolis forces); set "
            "<option integrator=\"implicitfast\"/> (or \"RK4\") in the MJCF to make this explicit"
        )
    try:
        return StaticMJX(mjx.put_model(mj, impl="jax")), notes
    except Exception as err:  # NotImplementedError for features MJX lacks
        reason = f"{type(err).__name__}: {err}"
    error = f"MJX cannot step {desc} ({reason}); {_mjx_fix(reason)}."
    try:
        mx = mjx.put_model(_dynamics_only(mj), impl="jax")
    except Exception:  # MJX lacks something M, C, g depend on too (tendon wraps, flex, ...)
        mx = None
    notes.append(
        f"MJX cannot step this model ({reason}): simulate(..., plant='mjx') is refused"
        + ("" if mx is not None else " and so is backend='mjx'")
        + "; the laws and plant='model' do not need MJX"
    )
    return StaticMJX(mx, error), notes


def _mjx_fix(reason: str) -> str:
    """The MJCF edit that makes MJX accept a model it refused with ``reason``."""
    if "collisions not implemented" in reason or "margin/gap" in reason:
        return ("for plant='mjx', change the type of one geom of that pair, or exclude the pair from collisions "
                "(contype=\"0\" conaffinity=\"0\" on the geom, or <contact><exclude body1=... body2=.../>)")
    if "fluid" in reason:
        return "for plant='mjx', set <option integrator=\"RK4\"/> or \"Euler\" (MJX's implicitfast lacks fluid drag)"
    if "Flex" in reason or "Plasticity" in reason:
        return "MJX's JAX backend has no deformable (flex) bodies; remove them for plant='mjx'"
    return "for plant='mjx', remove or replace that MJCF feature (see MuJoCo's MJX documentation, 'Feature parity')"


def _dynamics_only(mj):
    """A copy of ``mj`` without what only MuJoCo's stepping uses: no contacts, default solver
    options and integrator, no actuator dynamics (actuation is disabled anyway)."""
    import copy

    import mujoco

    m = copy.copy(mj)
    m.geom_contype[:] = 0
    m.geom_conaffinity[:] = 0
    m.opt.integrator = int(mujoco.mjtIntegrator.mjINT_EULER)
    m.opt.cone = int(mujoco.mjtCone.mjCONE_PYRAMIDAL)
    m.opt.solver = int(mujoco.mjtSolver.mjSOL_NEWTON)
    m.opt.jacobian = int(mujoco.mjtJacobian.mjJAC_DENSE)
    m.opt.enableflags = 0
    m.opt.density = m.opt.viscosity = 0.0
    m.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_CONTACT)
    if m.nu:
        m.actuator_dyntype[:] = int(mujoco.mjtDyn.mjDYN_NONE)
        m.actuator_gaintype[:] = int(mujoco.mjtGain.mjGAIN_FIXED)
        m.actuator_biastype[:] = int(mujoco.mjtBias.mjBIAS_NONE)
    return m


def _check_backend(backend: str, static: StaticMJX, desc: str, missing) -> None:
    """Refuse ``backend="mjx"`` (asked for, or needed by ``"auto"``) when MJX cannot load the model."""
    if backend != "mjx" or static.model is not None:
        return
    why = f" (netpbc's kernel does not model {', '.join(missing)}, so this model needs MJX)" if missing else ""
    raise MJCFError(
        f"from_mjcf({desc}): backend='mjx'{why} is not available: {static.error} "
        + ("" if missing else "Use backend='tree' (or 'auto'), which does not need MJX."),
        mujoco_message=static.error,
    )


def _warn_ignored(name: str, mj, static: StaticMJX, notes: list) -> None:
    """One warning listing what the laws and ``plant="model"`` ignore, and what MJX changes or refuses."""
    items = list(notes)
    kinds = _constraint_kinds(mj)
    if kinds:
        how = ("only plant='mjx' applies them" if static.can_step
               else "only MuJoCo's own stepping would apply them (plant='mjx' is refused, see below)")
        items.insert(0, f"constraints ({', '.join(kinds)}): {how}; the laws and plant='model' see M, C, g and the "
                        "passive forces only")
    if mj.nu and (np.any(mj.actuator_ctrllimited) or np.any(mj.actuator_forcelimited)):
        items.append("actuator ctrlrange/forcerange: not applied in either plant (the laws' torques enter as "
                     "generalized forces, qfrc_applied)")
    if not items:
        return
    body = "\n".join(f"  - {x}" for x in items)
    warnings.warn(f"MJCF model {name!r}: what netpbc ignores or changes:\n{body}\n"
                  "(warn_constraints=False silences this warning.)", stacklevel=3)


def _constraint_kinds(mj) -> list:
    """What MuJoCo's constraint solver would act on: ``["7 joint limits", "contacts", ...]``."""
    import mujoco

    flags = int(mj.opt.disableflags)
    out = []
    if not flags & int(mujoco.mjtDisableBit.mjDSBL_LIMIT):
        k = int(np.sum(mj.jnt_limited)) + int(np.sum(mj.tendon_limited))
        if k:
            out.append(f"{k} joint/tendon limit(s)")
    if not flags & int(mujoco.mjtDisableBit.mjDSBL_CONTACT) and _has_contact_pairs(mj):
        out.append("contacts")
    if not flags & int(mujoco.mjtDisableBit.mjDSBL_EQUALITY) and mj.neq:
        out.append(f"{mj.neq} equality constraint(s)")
    if not flags & int(mujoco.mjtDisableBit.mjDSBL_FRICTIONLOSS) and (
        np.any(mj.dof_frictionloss > 0) or np.any(mj.tendon_frictionloss > 0)
    ):
        out.append("friction loss")
    return out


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


def _has_contact_pairs(mj) -> bool:
    """Some pair of geoms can collide (MJX's pair filter: contype/conaffinity, parent-child,
    ``<exclude>``, explicit ``<pair>``)."""
    try:
        from mujoco.mjx._src.collision_driver import geom_pairs

        return next(iter(geom_pairs(mj)), None) is not None
    except Exception:  # pragma: no cover - MJX reorganised: any collidable geom counts
        return bool(mj.npair or np.any((mj.geom_contype != 0) | (mj.geom_conaffinity != 0)))


def _num_constraints(static: StaticMJX) -> int:
    """MJX's constraint rows (limits, contacts, equality, friction loss) of the plant; 0 without one."""
    from mujoco import mjx

    if not static.can_step:
        return 0
    try:
        return int(mjx.make_data(static.model, impl="jax")._impl.nefc)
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
