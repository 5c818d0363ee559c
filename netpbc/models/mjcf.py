"""Agent models from MuJoCo MJCF files: ``M``, ``C(q, v) w`` and ``g`` of any hinge/slide robot.

:func:`from_mjcf` loads an MJCF file (or XML text) with MuJoCo (:func:`~netpbc.models.from_urdf`:
a URDF, through MuJoCo's URDF compiler), reads its bodies, joints, inertias, actuators and
options, converts it with ``mjx.put_model`` (:func:`~netpbc.models.mjx_support.put_mjx`) and
wraps it in an :class:`MJCFModel`, an agent model with the interface of
:class:`~netpbc.models.base.Model` (``q, v: (n,)`` with ``n = nv``, one entry per hinge or slide
joint, in MuJoCo's dof order; ``q`` is MuJoCo's ``qpos``). This module is the parser; the
algorithms live in one class per backend, as Pinocchio keeps parsers apart from algorithms:

* ``backend="tree"`` (the default whenever the model allows it):
  :class:`~netpbc.models.tree_backend.TreeMJCFModel`, netpbc's recursive rigid-body kernel
  (:mod:`netpbc.models.rigid_body`: modified RNEA with the Christoffel ``C``, CRBA) on the
  geometry of the compiled model;
* ``backend="mjx"``: :class:`~netpbc.models.mjx_backend.MJXMJCFModel`, MJX's own pipeline
  (``crb``/``full_m``, ``qfrc_bias``, ``C w`` by its JVP), the cross-check and the backend for
  tendons, gravcomp, fluid forces, nonlinear springs and mocap bodies.

Both subclass :class:`~netpbc.models.mjcf_model.MJCFModel` (fields, per-agent masses, the
``plant="mjx"`` step), and both equal MuJoCo's C API and Pinocchio to round-off
(``tests/test_rigid_body.py``, ``tests/test_mjcf.py``).

``passive(q, v)``: MuJoCo's ``qfrc_passive`` (joint ``damping`` and ``stiffness`` about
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
* actuator ``ctrlrange`` / ``forcerange``, joint ``actuatorfrcrange``: applied by neither plant (see
  actuation below); ``Saturation()`` takes the force ranges (:mod:`netpbc.actuators`);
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

The MJX pipeline (``backend="mjx"``, ``plant="mjx"``) runs on :class:`StaticMJX` inside
:func:`unfused_mjx_scans` (:mod:`netpbc.models.mjx_support`). Per-agent parameters
(``body_mass``, ``body_inertia``, stacked geometry): :mod:`netpbc.models.mjcf_model`.

Precision: everything runs in the dtype of ``q`` (float64 once ``jax_enable_x64`` is on, as the
tests do; then equal to MuJoCo's C API to ~1e-15; float32 otherwise, ~1e-6 relative).

MuJoCo is imported on first use, so ``import netpbc`` stays fast.
"""

from __future__ import annotations

import os
import re
import warnings
from pathlib import Path
from typing import Any, NamedTuple

import jax.numpy as jnp
import numpy as np

from .._checks import as_float
from . import rigid_body
from .mjcf_model import MJCFModel, body_array, scaled_inertia
from .mjx_backend import MJXMJCFModel
from .mjx_support import MJX_INTEGRATORS, MJCFError, StaticMJX, import_mjx, num_constraints, put_mjx, unfused_mjx_scans
from .tree_backend import TreeMJCFModel

__all__ = [
    "ACTUATION_MODES",
    "BACKENDS",
    "MJX_INTEGRATORS",
    "MJCFError",
    "MJCFModel",
    "MJXMJCFModel",
    "StaticMJX",
    "TreeMJCFModel",
    "from_mjcf",
    "import_mjx",
    "stack_mjcf",
    "unfused_mjx_scans",
]

ACTUATION_MODES = ("actuators", "generalized")
BACKENDS = ("auto", "tree", "mjx")
#: the class that answers each backend's dynamics
BACKEND_CLASSES = {"tree": TreeMJCFModel, "mjx": MJXMJCFModel}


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
    static, put_notes = put_mjx(mj, desc)
    _check_backend(backend, static, desc, missing)

    base_mass = as_float(np.array(mj.body_mass[1:]), "body_mass")
    base_inertia = as_float(np.array(mj.body_inertia[1:]), "body_inertia")
    mass = base_mass if body_mass is None else body_array(body_mass, "body_mass", nb, ())
    if body_inertia is not None:
        inertia = body_array(body_inertia, "body_inertia", nb, (3,))
    elif body_mass is not None and scale_inertia:
        inertia = scaled_inertia(base_mass, base_inertia, mass, body_names)
    else:
        inertia = base_inertia
    if mass.ndim == 2 and inertia.ndim == 2:
        inertia = jnp.broadcast_to(inertia, mass.shape + (3,))
    if mass.ndim == 2 and inertia.ndim == 3 and inertia.shape[0] != mass.shape[0]:
        raise MJCFError(
            f"body_mass has {mass.shape[0]} agents but body_inertia has {inertia.shape[0]}; give both with the same N."
        )

    constraints = num_constraints(static)
    name = mj.names[: mj.names.find(b"\0")].decode() if mj.names else ""
    model = BACKEND_CLASSES[backend](
        mjx_model=static,
        tree=tree,
        body_mass=mass,
        body_inertia=inertia,
        dim=int(mj.nv),
        name=name or Path(desc).stem,
        joint_names=joint_names,
        body_names=body_names,
        actuation=actuation,
        undriven=undriven,
        integrator=_integrator_name(mj),
        timestep=float(mj.opt.timestep),
        has_passive=_has_passive(mj),
        num_constraints=constraints,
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
        ``tree`` geometry, ``mixed`` = the models' names and ``kinds`` = their MJX models:
        ``plant="mjx"`` steps each robot kind's agents with that kind's own ``mjx.Model``
        (:meth:`MJCFModel.plant_groups`).

    Models whose joints (count, types, tree) agree but whose bodies differ, because one has
    extra welded (jointless) bodies or bodies welded to the world, are stacked after
    :func:`~netpbc.models.merge_welded_bodies` (each link's bodies merged into one, as MuJoCo
    and Pinocchio do; the dynamics are unchanged): ``body_mass``, ``body_inertia`` and the
    inertial parameters then list one body per link, named after the first model's bodies that
    carry the joints.

    Raises:
        MJCFError: fewer than one model, models whose joint count, joint types or tree differ,
            or whose moving links differ (both topologies are described), a model that needs
            the MJX backend, or one that already has per-agent parameters.
    """
    models = [m if isinstance(m, MJCFModel) else from_mjcf(m) for m in models]
    if not models:
        raise MJCFError("stack_mjcf needs at least one model.")
    names = [m.name for m in models] if names is None else list(names)
    for m, name in zip(models, names):
        if not isinstance(m, TreeMJCFModel):
            raise MJCFError(f"stack_mjcf: model {name!r} uses backend={m.backend!r}; only backend='tree' models "
                            "(hinge and slide joints without tendons, gravcomp, fluid forces) can be mixed.")
        if m.num_agents_given() is not None:
            raise MJCFError(f"stack_mjcf: model {name!r} already has per-agent parameters; give one model per agent.")
    if len({m.tree.topology() for m in models}) > 1 and len({m.tree.topology()[:2] for m in models}) == 1:
        from .welded import merge_welded_bodies

        models = [merge_welded_bodies(m) for m in models]  # same joints: only welded bodies differ
    try:
        tree = rigid_body.stack([m.tree for m in models], names)
    except ValueError as err:
        raise MJCFError(f"stack_mjcf: {err}") from None
    first = models[0]
    return TreeMJCFModel(
        body_mass=jnp.stack([jnp.asarray(m.body_mass) for m in models]),
        body_inertia=jnp.stack([jnp.asarray(m.body_inertia) for m in models]),
        tree=tree,
        mjx_model=first.mjx_model,
        dim=first.dim,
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
        kinds=tuple(_kind(m) for m in models),
    )


def _kind(m: MJCFModel) -> tuple:
    """``(StaticMJX, integrator, masses, inertias)`` of one stacked agent (:attr:`MJCFModel.kinds`)."""
    if m.mjx_model.model is None or m.mjx_model.model.nbody - 1 == len(m.body_names):
        return (m.mjx_model, m.integrator, None, None)
    mass = tuple(float(x) for x in np.asarray(m.body_mass))
    return (m.mjx_model, m.integrator, mass, tuple(tuple(float(x) for x in r) for r in np.asarray(m.body_inertia)))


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
    if mj.nu and (np.any(mj.actuator_ctrllimited) or np.any(mj.actuator_forcelimited) or np.any(mj.jnt_actfrclimited)):
        items.append("actuator ctrlrange/forcerange: not applied in either plant (the laws' torques enter as "
                     "generalized forces, qfrc_applied); effects=(netpbc.effects.Saturation(),) clips to the force "
                     "ranges (forcerange, the joints' actuatorfrcrange; a position servo's ctrlrange is no torque "
                     "limit), and simulate warns when the law's initial torque exceeds them")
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
