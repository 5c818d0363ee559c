"""Rigorous upper bounds of ``lambda_max(M(q))`` over every configuration ``q``.

The certificates' rates divide by ``lambda_max(M_i)`` along the trajectory. The largest value at
the saved points misses what happens between them; a bound over all ``q`` does not. Models give
one with :meth:`Model.mass_upper_bound` (point masses and pendulums exactly, the two-link arm
exactly by convexity); MuJoCo kinematic trees get :func:`chain_mass_bound` below.

**Kinematic trees of hinges (and slides below no hinge).** For a unit joint velocity ``x``
(``|x| = 1``) body ``b``'s centre of mass moves at ``|v_b| <= sum_j |x_j| d_jb <= (sum_j d_jb^2)^(1/2)``
and turns at ``|omega_b| <= sum_j |x_j| <= k_b^(1/2)``, sums over the ``k_b`` joints that move ``b``
(a hinge contributes ``|a_j x r| <= d_jb``, ``d_jb`` an upper bound of the distance of ``b``'s centre
of mass from joint ``j``'s axis point; a slide contributes 1 to the speed and nothing to the
turn). So ``lambda_max(M) = max_{|x|=1} x^T M x <= sum_b [m_b sum_j d_jb^2 + lambda_max(I_b) k_b] +
max(armature)``. ``d_jb`` is the triangle inequality along the tree: ``|jnt_pos_j|`` plus, for every
body ``c`` from below ``j``'s body down to ``b``, ``|body_pos_c| + 2 sum |jnt_pos|`` of ``c``'s hinges (a
hinge whose axis point is off its body's origin moves that origin by at most twice that
offset) plus ``|body_ipos_b|``: valid for every ``q``. A slide above a hinge makes distances
unbounded: no bound then (None).
"""

from __future__ import annotations

import numpy as np

from .._checks import is_concrete

_HINGE, _SLIDE = 3, 2  # mjtJoint: free 0, ball 1, slide 2, hinge 3


def chain_mass_bound(mjx_model, body_mass, body_inertia) -> np.ndarray | None:
    """The bound of the module docstring for a MuJoCo tree: ``body_mass (nb,)`` or ``(N, nb)``,
    ``body_inertia (nb, 3)`` or ``(N, nb, 3)`` (world excluded); ``(...)`` per agent, or None."""
    m = mjx_model
    parent = np.asarray(m.body_parentid)
    nbody = parent.shape[0]
    jtype, jbody = np.asarray(m.jnt_type), np.asarray(m.jnt_bodyid)
    jpos = np.asarray(m.jnt_pos, dtype=float)
    bpos, ipos = np.asarray(m.body_pos, dtype=float), np.asarray(m.body_ipos, dtype=float)
    if np.any((jtype != _HINGE) & (jtype != _SLIDE)):
        return None
    hinge_off = np.zeros(nbody)
    for j in np.flatnonzero(jtype == _HINGE):
        hinge_off[jbody[j]] += 2.0 * np.linalg.norm(jpos[j])

    def chain(b):  # bodies from b up to the world (excluded)
        out = []
        while b > 0:
            out.append(b)
            b = int(parent[b])
        return out

    D = np.zeros(nbody - 1)  # sum_j d_jb^2 per body
    K = np.zeros(nbody - 1)  # joints moving b
    for b in range(1, nbody):
        path = chain(b)  # b, parent(b), ...
        for j in range(jtype.shape[0]):
            a = int(jbody[j])
            if a not in path:
                continue
            if jtype[j] == _SLIDE:
                below = path[: path.index(a)]
                if any(jtype[jj] == _HINGE for jj in range(jtype.shape[0]) if int(jbody[jj]) in below):
                    return None
                D[b - 1] += 1.0
                continue
            below = path[: path.index(a)]  # bodies strictly below a on the way to b
            d = np.linalg.norm(jpos[j]) + sum(np.linalg.norm(bpos[c]) + hinge_off[c] for c in below)
            d += np.linalg.norm(ipos[b])
            D[b - 1] += d * d
            K[b - 1] += 1.0
    mass = np.asarray(body_mass, dtype=float)
    inertia = np.asarray(body_inertia, dtype=float).max(axis=-1)
    arm = float(np.max(np.asarray(m.dof_armature, dtype=float), initial=0.0))
    return (mass * D).sum(-1) + (inertia * K).sum(-1) + arm


def mass_upper_bound(model, N: int) -> np.ndarray | None:
    """``(N,)`` per-agent rigorous bound of ``lambda_max(M_i(q))`` over all ``q``, or None.

    :meth:`Model.mass_upper_bound` (MuJoCo models: :func:`chain_mass_bound`). None for traced
    parameters.
    """
    if not is_concrete(model):
        return None
    b = model.mass_upper_bound()
    if b is None:
        return None
    b = np.asarray(b, dtype=float)
    return np.broadcast_to(b, (N,)).copy() if b.ndim <= 1 else None
