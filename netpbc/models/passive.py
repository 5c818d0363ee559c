"""Which of a model's forces the laws can compensate, and which damping is proven (docs/THEORY.md,
"Passive forces").

The laws compensate :meth:`Model.passive` (``f_p(q, v)``: joint dampers and springs, and in
MuJoCo's ``qfrc_passive`` gravity compensation) in their reference terms. MuJoCo's friction loss
is a constraint force (dry friction), not part of ``qfrc_passive``: nothing in the laws cancels
it, and the theorems (smooth ``M, C, g``) do not cover it. :func:`uncompensated_forces` names it.
"""

from __future__ import annotations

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


