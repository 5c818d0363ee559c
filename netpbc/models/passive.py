"""Which of a model's forces the laws can compensate, and which damping is proven (docs/THEORY.md,
"Passive forces").

The laws compensate :meth:`Model.passive` (``f_p(q, v)``: joint dampers and springs, and in
MuJoCo's ``qfrc_passive`` gravity compensation) in their reference terms. MuJoCo's friction loss
is a constraint force (dry friction), not part of ``qfrc_passive``: nothing in the laws cancels
it, and the theorems (smooth ``M, C, g``) do not cover it. :func:`uncompensated_forces` names it.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np


def mjcf_uncompensated(mjx_model, joint_names=()) -> tuple[str, ...]:
    """Forces of a MuJoCo model outside ``qfrc_passive``: friction loss on dofs and tendons."""
    out = []
    fl = np.asarray(getattr(mjx_model, "dof_frictionloss", np.zeros(0)), dtype=float)
    if np.any(fl != 0):
        idx = np.flatnonzero(fl)
        names = [joint_names[i] if i < len(joint_names) else f"dof {i}" for i in idx]
        out.append(f"friction loss (dry friction) on {', '.join(map(str, names))}")
    tfl = np.asarray(getattr(mjx_model, "tendon_frictionloss", np.zeros(0)), dtype=float)
    if np.any(tfl != 0):
        out.append("tendon friction loss")
    return tuple(out)


def uncompensated_forces(model) -> tuple[str, ...]:
    """:meth:`Model.uncompensated_forces` (MuJoCo models: their friction loss)."""
    return tuple(model.uncompensated_forces())


def known_damping(model, q):
    """The damping ``D (n, n)`` a built-in model's passive force provably has and cannot declare in
    its own class: MuJoCo's ``qfrc_passive`` of an :class:`~netpbc.models.MJCFModel` (whose own
    ``passive`` it is). None for any other model.

    * tree backend: joint dampers and springs only, ``-diag(damping) v - k (q - q_s)``: exactly
      ``diag(damping)`` (zero when the MJCF disables dampers);
    * MJX backend: ``diag(dof_damping)``, a lower bound (tendon dampers add ``J^T b J >= 0``);
      None (no credit) with fluid forces or polynomial dampers, which are not shown incrementally
      dissipative, or when the dampers are disabled.
    """
    # the class whose body defines ``passive`` must be the one holding the MuJoCo model (MJCFModel,
    # not a subclass with a passive force of its own); structural, so this module imports no model
    owner = next((c for c in type(model).__mro__ if "passive" in c.__dict__), None)
    if owner is None or "mjx_model" not in getattr(owner, "__annotations__", {}) or not hasattr(model, "backend"):
        return None
    n = model.dim
    if model.backend == "tree" and model.tree is not None:
        d = jnp.asarray(model.tree.damping, q.dtype)
        return d[..., :, None] * jnp.eye(n, dtype=q.dtype)
    mx = model.mjx_model.model
    if mx is None:
        return None
    opt = mx.opt
    if float(np.asarray(getattr(opt, "density", 0.0))) != 0 or float(np.asarray(getattr(opt, "viscosity", 0.0))) != 0:
        return None
    poly = getattr(mx, "dof_dampingpoly", None)
    if poly is not None and np.any(np.asarray(poly) != 0):
        return None
    import mujoco

    if int(np.asarray(opt.disableflags)) & int(mujoco.mjtDisableBit.mjDSBL_DAMPER):
        return None
    d = np.asarray(mx.dof_damping, dtype=float)
    return jnp.asarray(np.diag(d), q.dtype)
