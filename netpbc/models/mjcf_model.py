"""The common base of the MJCF agent models: fields, per-agent parameters, the MJX plant step.

:class:`MJCFModel` holds what :func:`~netpbc.models.from_mjcf` read from the compiled model
(masses, inertias, names, flags, the kernel's geometry and the hashable ``mjx.Model``) and what
does not depend on how ``M``, ``C w``, ``g`` are computed: per-agent masses
(:meth:`MJCFModel.with_body_mass`, ``vmap`` axes, one agent's model), full-actuation checks, the
mass bound, and ``plant="mjx"``'s :meth:`MJCFModel.plant_step`. One subclass per backend answers
the dynamics: :class:`~netpbc.models.tree_backend.TreeMJCFModel` (``backend="tree"``, netpbc's
recursive rigid-body kernel) and :class:`~netpbc.models.mjx_backend.MJXMJCFModel`
(``backend="mjx"``, MJX's own pipeline). Callers never branch on the backend: ``isinstance(m,
MJCFModel)`` holds for both, and ``m.backend`` names the subclass's backend.

Per-agent parameters: ``body_mass (nb,) or (N, nb)`` and ``body_inertia (nb, 3) or (N, nb, 3)``
(principal moments about each body's centre of mass, kg m^2), ``nb = nbody - 1`` the bodies
other than the world, in MuJoCo's body order. They are traced leaves, so a network of unequal
arms is one vmapped call and new masses reuse a compiled rollout. The kernel's geometry
(``tree``) is traced leaves too, shared by every agent (``vmap``'s ``in_axes=None``) or, for
models stacked by :func:`~netpbc.models.stack_mjcf`, stacked per agent. The ``mjx.Model`` is a
static field (a new MJCF recompiles the MJX pipeline). Changing a mass scales that body's
inertia by the same factor (same shape, different density) unless ``body_inertia`` is given or
``scale_inertia=False``. MuJoCo's constraint-softness scaling (``dof_invweight0``) keeps the
MJCF's masses.
"""

from __future__ import annotations

import functools
from typing import Any, ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._checks import as_float, is_concrete
from .base import Model
from .mjx_support import MJCFError, StaticMJX, unfused_mjx_scans
from .rigid_body import RigidBodyTree


class MJCFModel(Model):
    """An agent described by MJCF: the fields and what every backend shares (see the module docstring).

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
        joint_names: MuJoCo's joint names (unnamed ones as ``#i``).
        body_names: MuJoCo's body names (world excluded; unnamed ones as ``#i``).
        actuation: ``"actuators"`` or ``"generalized"`` (see :func:`from_mjcf`).
        undriven: names of the joints no actuator drives (static).
        integrator: the integrator ``plant="mjx"`` steps with: the MJCF's (``"euler"``, ``"rk4"``,
            ``"implicitfast"``), ``"implicitfast"`` for an MJCF ``"implicit"``.
        timestep: the MJCF's timestep (s); ``simulate(..., plant="mjx")`` steps at its ``dt``.
        has_passive: the model has passive forces (damping, springs, gravcomp, fluid).
        num_constraints: MJX's constraint rows (limits, contacts, equality, friction loss).
        mixed: for models stacked by :func:`stack_mjcf`, each agent's model name (static);
            empty for one model.
        kinds: for stacked models, each agent's own MJX model as ``(StaticMJX, integrator,
            masses, inertias)`` (static; ``masses``/``inertias`` tuples of floats of the merged
            bodies when welded bodies were merged, else None): ``plant="mjx"`` steps each robot
            kind with its own model (:meth:`plant_groups`). Empty for one model.
    """

    body_mass: jax.Array
    body_inertia: jax.Array
    tree: RigidBodyTree | None
    mjx_model: "StaticMJX" = eqx.field(static=True)
    dim: int = eqx.field(static=True)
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
    kinds: tuple = eqx.field(static=True, default=())

    param_ndim: ClassVar[dict] = {"body_mass": 1, "body_inertia": 2}
    #: ``"tree"`` or ``"mjx"``: how the subclass computes ``M``, ``C w``, ``g`` (:func:`from_mjcf`)
    backend: ClassVar[str] = ""

    # ------------------------------------------------------------------ MJX plumbing
    def _mjx(self, dtype) -> Any:
        """This agent's ``mjx.Model``: masses and inertias set, leaves ``jnp`` arrays, floats in ``dtype``."""
        m = self.mjx_model.traced(dtype)
        mass = jnp.concatenate([jnp.zeros((1,), dtype), self.body_mass.astype(dtype)])
        inertia = jnp.concatenate([jnp.zeros((1, 3), dtype), self.body_inertia.astype(dtype)])
        subtree = jnp.asarray(subtree_matrix(tuple(int(p) for p in m.body_parentid)), dtype) @ mass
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

    # ------------------------------------------------------------------ the MJX plant (both backends)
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

    def plant_groups(self, N: int) -> list:
        """Which MJX model steps which agents under ``plant="mjx"``: ``[(agents, model)]``.

        One MJCF model: ``[(None, self)]`` (every agent, one vmapped ``mjx.step``). Models
        stacked by :func:`stack_mjcf`: one entry per robot kind, ``agents`` a tuple of agent
        indices (static) and ``model`` those agents' model (parameters indexed, the kind's own
        ``mjx.Model`` and integrator). A kind whose welded bodies were merged steps its own
        MJCF's bodies with the MJCF's masses, so its agents' ``body_mass`` / ``body_inertia``
        must be the merged MJCF values: with concrete masses that differ, :class:`MJCFError`
        (checked by :func:`~netpbc.simulate` before tracing).
        """
        if not self.kinds:
            return [(None, self)]
        import dataclasses

        groups: dict = {}
        for i, kind in enumerate(self.kinds):
            groups.setdefault(kind[:2], []).append(i)
        full = self.broadcast_agents(N)
        out = []
        for (static, integrator), idx in groups.items():
            ia = np.asarray(idx)
            sub = jax.tree_util.tree_map(lambda x: x[ia], full)
            mass, inertia = sub.body_mass, sub.body_inertia
            merged = self.kinds[idx[0]][2:]
            if merged[0] is not None:
                if is_concrete(mass) and not (np.allclose(np.asarray(mass), np.asarray(merged[0])[None], rtol=1e-12, atol=0)
                                              and np.allclose(np.asarray(inertia), np.asarray(merged[1])[None],
                                                              rtol=1e-12, atol=1e-300)):
                    raise MJCFError(
                        f"plant='mjx': agents {list(idx)} ({self.mixed[idx[0]]!r}) had welded bodies merged to stack "
                        "with the other robots, and MJX steps their own MJCF with its own masses, but their body_mass "
                        "or body_inertia was changed after stacking; change the masses in the MJCF, or use "
                        "plant='model' (netpbc's kernel runs the changed masses)."
                    )
                mj = static.model
                mass = jnp.broadcast_to(jnp.asarray(np.asarray(mj.body_mass)[1:], mass.dtype), (len(idx), mj.nbody - 1))
                inertia = jnp.broadcast_to(jnp.asarray(np.asarray(mj.body_inertia)[1:], mass.dtype), (len(idx), mj.nbody - 1, 3))
            sub = dataclasses.replace(sub, mjx_model=static, integrator=integrator, name=self.mixed[idx[0]], mixed=(),
                                      kinds=(), body_mass=mass, body_inertia=inertia)
            out.append((tuple(idx), sub))
        return out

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
        mass = body_array(body_mass, "body_mass", nb, ())
        inertia = self.body_inertia
        if scale_inertia:
            inertia = scaled_inertia(self.body_mass, inertia, mass, self.body_names)
        return eqx.tree_at(lambda m: (m.body_mass, m.body_inertia), self, (mass, inertia))

    # ------------------------------------------------------------------ inertial parameters
    def _tree(self) -> RigidBodyTree | None:
        """The geometry the dynamics run on (the tree backend replaces armature and damping when
        its inertial parameters are set)."""
        return self.tree

    def _regressor_tree(self, what: str) -> RigidBodyTree:
        if self.tree is None:
            raise NotImplementedError(
                f"{type(self).__name__}.{what}: MJCF model {self.name!r} has features only MJX models (tendons, "
                "gravcomp, fluid forces, nonlinear springs, mocap bodies), so netpbc's kernel gives it no regressor; "
                "remove them to load it on backend='tree', whose regressor is exact."
            )
        return self.tree

    def _regresses_damping(self) -> bool:
        """Whether the regressor has a damping column per dof (static: the model has passive forces)."""
        return bool(self.has_passive)

    def inertial_parameter_names(self) -> tuple[str, ...]:
        """``"<body>.<name>"`` for the ten parameters of each body (world excluded, MuJoCo's body
        order; :data:`~netpbc.models.rigid_body_regressor.PARAMETER_NAMES`), then
        ``"armature[<joint>]"`` per dof and, for a model with passive forces, ``"damping[<joint>]"``."""
        from .rigid_body_regressor import PARAMETER_NAMES

        names = [f"{b}.{k}" for b in self.body_names for k in PARAMETER_NAMES]
        names += [f"armature[{j}]" for j in self.joint_names]
        if self._regresses_damping():
            names += [f"damping[{j}]" for j in self.joint_names]
        return tuple(names)

    def inertial_parameters(self) -> jax.Array:
        """``theta``: each body's ten parameters ``(m, m c, I)`` in its link's frame (``I`` about
        the frame's origin; :mod:`~netpbc.models.rigid_body_regressor`), the joints' armature
        (kg m^2 or kg) and, with passive forces, their damping (N m s/rad or N s/m): ``(p,)`` with
        ``p = 10 nb + n (+ n)``, ``(N, p)`` for per-agent masses or stacked models."""
        from .rigid_body_regressor import body_parameters

        tree = self._regressor_tree("inertial_parameters")
        body = body_parameters(tree, self.body_mass, self.body_inertia)
        batch = body.shape[:-2]
        parts = [body.reshape(batch + (-1,)), jnp.broadcast_to(tree.armature, batch + (self.dim,))]
        if self._regresses_damping():
            parts.append(jnp.broadcast_to(tree.damping, batch + (self.dim,)))
        return jnp.concatenate([jnp.asarray(x, body.dtype) for x in parts], axis=-1)

    def regressor(self, q, v, a, w):
        """``Y (n, p)``: ``Y @ theta = M(q) a + C(q, v) w + g(q) + D w`` (``M`` with the armature,
        ``D = diag(damping)`` only for a model with passive forces). In ``Y``: the rigid bodies
        (:func:`~netpbc.models.rigid_body_regressor.regressor`, one recursive pass), the armature
        (``diag(a)``) and the linear joint dampers (``diag(w)``); not in ``Y``: the joint springs
        ``-stiffness (q - springref)`` (:meth:`passive_outside_regressor`; their constants are
        geometry, not parameters). One agent: ``q, v, a, w: (n,)``, unstacked geometry."""
        from .rigid_body_regressor import regressor

        tree = self._regressor_tree("regressor")
        if tree.num_models is not None:
            raise ValueError(f"{type(self).__name__}.regressor is for one agent; call it on model.agent(i) of "
                             f"these {tree.num_models} stacked models (or inside the network's vmap).")
        cols = [regressor(tree, q, v, a, w), jnp.diag(a)]
        if self._regresses_damping():
            cols.append(jnp.diag(w))
        return jnp.concatenate(cols, axis=1)

    def passive_outside_regressor(self, q, w):
        """``passive(q, w) + D w``: the joint springs, the passive force :meth:`regressor` leaves out, ``(n,)``."""
        if not self._regresses_damping():
            return self.passive(q, w)
        return self.passive(q, w) + self._tree().damping.astype(w.dtype) * w

    def with_inertial_parameters(self, theta):
        """Needs ``backend="tree"`` (:class:`~netpbc.models.tree_backend.TreeMJCFModel`): MJX's model holds
        principal inertias, and a general ``theta`` has no principal form without an eigendecomposition."""
        raise NotImplementedError(
            f"{type(self).__name__}.with_inertial_parameters: MJCF model {self.name!r} runs on backend={self.backend!r}, "
            "whose MJX model holds each body's inertia as principal moments and axes; load it with "
            "from_mjcf(..., backend='tree') (the default) for models with other inertial parameters."
        )

    def __repr__(self) -> str:
        per = self.num_agents_given()
        who = f", per-agent masses for N = {per}" if per else ""
        return f"MJCFModel({self.name!r}, n = {self.dim}, joints = {list(self.joint_names)}{who})"


# ---------------------------------------------------------------------- per-body parameters
@functools.lru_cache(maxsize=64)
def subtree_matrix(parentid: tuple) -> np.ndarray:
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


def body_array(x: Any, name: str, nb: int, tail: tuple) -> jax.Array:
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


def scaled_inertia(old_mass, old_inertia, new_mass, body_names) -> jax.Array:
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
