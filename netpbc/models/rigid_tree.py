"""Compact rigid-body terms of a kinematic tree of hinge and slide joints (MJCF's ``"tree"`` backend).

The physics of MuJoCo's ``mj_fullM`` / ``mj_rne`` for hinge and slide joints, read from a compiled
``mujoco.MjModel``. The geometry (offsets, rotations, axes, armature, gravity, springs) is a
compile-time constant and the arithmetic is unrolled into scalar expressions at trace time, with
products by exact zeros and ones dropped, so a planar arm costs about what its hand-derived
closed form does and XLA fuses it into a handful of kernels. MJX's general pipeline (its
``kinematics`` alone is about a thousand operations for a two-link arm) compiles about 15x
slower on a CPU. One agent; bodies ``b = 1..nbody-1``, dofs ``k``:

* forward kinematics as MuJoCo's ``mj_kinematics``: ``R_b = R_parent R(body_quat)``,
  ``p_b = p_parent + R_parent body_pos``; each joint of the body in order: world anchor
  ``o_k = p_b + R_b jnt_pos``, world axis ``a_k = R_b jnt_axis``, then a hinge rotates the body
  about its axis through the anchor by ``q_k - qpos0_k``, a slide translates it by
  ``(q_k - qpos0_k) a_k``;
* centre of mass ``c_b = p_b + R_b body_ipos``; world inertia ``R_i diag(I_b) R_i^T`` with
  ``R_i = R_b R(body_iquat)``;
* Jacobians over the dofs of ``b`` and its ancestors: hinge ``Jp = a_k x (c_b - o_k)``,
  ``Jr = a_k``; slide ``Jp = a_k``, ``Jr = 0``;
* ``M = sum_b m_b Jp_b^T Jp_b + Jr_b^T I_b Jr_b + diag(armature)``;
  ``g = -sum_b m_b Jp_b^T gravity`` (``opt.gravity``; zero when gravity is disabled);
* ``C(q, v) w = Gamma(v, w)``, ``Gamma_i = 1/2 sum_jk (dM_ij/dq_k + dM_ik/dq_j - dM_jk/dq_i) v_k w_j``
  from ``dM/dq`` (the Christoffel form, docs/THEORY.md#agent-model-and-the-christoffel-c);
* passive: ``-stiffness (q - qpos_spring) - damping v`` (linear joint springs and dampers).

Body masses ``(nb,)`` and principal inertias ``(nb, 3)`` are traced inputs (per agent).
"""

from __future__ import annotations

from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

# ---------------------------------------------------------------------- scalar algebra
# A scalar is a Python float (a compile-time constant) or a JAX scalar. Exact zeros and ones
# are folded at trace time, so sparse geometry (planar arms, axis-aligned joints) costs nothing.


def _zero(x) -> bool:
    return isinstance(x, float) and x == 0.0


def _one(x) -> bool:
    return isinstance(x, float) and x == 1.0


def _mul(a, b):
    if _zero(a) or _zero(b):
        return 0.0
    if _one(a):
        return b
    if _one(b):
        return a
    return a * b


def _add(a, b):
    if _zero(a):
        return b
    if _zero(b):
        return a
    return a + b


def _neg(a):
    return -a if not _zero(a) else 0.0


def _sum(xs):
    out = 0.0
    for x in xs:
        out = _add(out, x)
    return out


def _matvec(R, x):
    return tuple(_sum(_mul(R[i][j], x[j]) for j in range(3)) for i in range(3))


def _matmul(A, B):
    return tuple(tuple(_sum(_mul(A[i][k], B[k][j]) for k in range(3)) for j in range(3)) for i in range(3))


def _vadd(x, y):
    return tuple(_add(a, b) for a, b in zip(x, y))


def _vsub(x, y):
    return tuple(_add(a, _neg(b)) for a, b in zip(x, y))


def _vscale(s, x):
    return tuple(_mul(s, a) for a in x)


def _cross(a, b):
    return (
        _add(_mul(a[1], b[2]), _neg(_mul(a[2], b[1]))),
        _add(_mul(a[2], b[0]), _neg(_mul(a[0], b[2]))),
        _add(_mul(a[0], b[1]), _neg(_mul(a[1], b[0]))),
    )


def _rotation(axis, c, s):
    """Rotation about the constant unit ``axis`` with ``c = cos``, ``s = sin`` of the angle."""
    x, y, z = axis
    K = ((0.0, -z, y), (z, 0.0, -x), (-y, x, 0.0))
    one_c = 1.0 - c
    return tuple(
        tuple(_add(_add(_mul(c, 1.0 if i == j else 0.0), _mul(s, K[i][j])), _mul(one_c, axis[i] * axis[j])) for j in range(3))
        for i in range(3)
    )


def _const(x) -> Any:
    """Nested tuples of Python floats from an array (zeros exact)."""
    a = np.asarray(x, dtype=float)
    if a.ndim == 0:
        return float(a)
    return tuple(_const(r) for r in a)


# ---------------------------------------------------------------------- the tree
class RigidTree(eqx.Module):
    """Geometry of a hinge/slide kinematic tree, all static (nested tuples of floats).

    Attributes (``nbody`` bodies including the world, ``njnt`` joints, ``nv = njnt`` dofs):
        parent: ``(nbody,)`` parent ids. body_joints: each body's joints, in order.
        hinge: per joint, True for a hinge, False for a slide. dof_of_joint: per joint.
        body_pos ``(nbody, 3)`` (m), body_rot ``(nbody, 3, 3)``: body frame in its parent's.
        body_ipos ``(nbody, 3)`` (m), body_irot ``(nbody, 3, 3)``: inertial frame in the body's.
        jnt_pos ``(njnt, 3)`` (m), jnt_axis ``(njnt, 3)`` (unit): in the body frame.
        qpos0, armature, stiffness, qpos_spring, damping: ``(nv,)``. gravity: ``(3,)`` (m/s^2).
    """

    parent: tuple = eqx.field(static=True)
    body_joints: tuple = eqx.field(static=True)
    hinge: tuple = eqx.field(static=True)
    dof_of_joint: tuple = eqx.field(static=True)
    body_pos: tuple = eqx.field(static=True)
    body_rot: tuple = eqx.field(static=True)
    body_ipos: tuple = eqx.field(static=True)
    body_irot: tuple = eqx.field(static=True)
    jnt_pos: tuple = eqx.field(static=True)
    jnt_axis: tuple = eqx.field(static=True)
    qpos0: tuple = eqx.field(static=True)
    armature: tuple = eqx.field(static=True)
    stiffness: tuple = eqx.field(static=True)
    qpos_spring: tuple = eqx.field(static=True)
    damping: tuple = eqx.field(static=True)
    gravity: tuple = eqx.field(static=True)

    @property
    def nv(self) -> int:
        return len(self.dof_of_joint)

    def _bodies(self, q: jax.Array):
        """Per body ``(R_inertial, com, dofs)`` and per dof ``(hinge, axis, anchor)``, as scalars."""
        nv = self.nv
        qs = [q[k] for k in range(nv)]
        eye = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))
        R, p, dofs = [eye], [(0.0, 0.0, 0.0)], [()]
        dof_info = [None] * nv
        bodies = []
        for b in range(1, len(self.parent)):
            par = self.parent[b]
            Rb = _matmul(R[par], self.body_rot[b])
            pb = _vadd(p[par], _matvec(R[par], self.body_pos[b]))
            own = []
            for j in self.body_joints[b]:
                k = self.dof_of_joint[j]
                anchor = _vadd(pb, _matvec(Rb, self.jnt_pos[j]))
                axis = _matvec(Rb, self.jnt_axis[j])
                angle = _add(qs[k], -self.qpos0[k]) if self.qpos0[k] != 0.0 else qs[k]
                if self.hinge[j]:
                    Rb = _matmul(Rb, _rotation(self.jnt_axis[j], jnp.cos(angle), jnp.sin(angle)))
                    pb = _vsub(anchor, _matvec(Rb, self.jnt_pos[j]))
                else:
                    pb = _vadd(pb, _vscale(angle, axis))
                dof_info[k] = (self.hinge[j], axis, anchor)
                own.append(k)
            R.append(Rb)
            p.append(pb)
            dofs.append(dofs[par] + tuple(own))
            com = _vadd(pb, _matvec(Rb, self.body_ipos[b]))
            bodies.append((_matmul(Rb, self.body_irot[b]), com, dofs[b]))
        return bodies, dof_info

    def mass_gravity(self, q: jax.Array, body_mass: jax.Array, body_inertia: jax.Array):
        """``(M (nv, nv), g (nv,))`` at ``q (nv,)`` for masses ``(nb,)`` (kg), inertias ``(nb, 3)`` (kg m^2)."""
        nv = self.nv
        bodies, dof_info = self._bodies(q)
        M = [[0.0] * nv for _ in range(nv)]
        g = [0.0] * nv
        for i, (Ri, com, dofs) in enumerate(bodies):
            m = body_mass[i]
            I = [body_inertia[i, a] for a in range(3)]
            jp, jr = {}, {}
            for k in dofs:
                hinge, axis, anchor = dof_info[k]
                jp[k] = _cross(axis, _vsub(com, anchor)) if hinge else axis
                if hinge:
                    jr[k] = axis
            # world inertia about the COM, only the entries the rotational Jacobians need
            Iw = tuple(tuple(_sum(_mul(_mul(Ri[x][a], Ri[y][a]), I[a]) for a in range(3)) for y in range(3)) for x in range(3))
            for a_ in dofs:
                for b_ in dofs:
                    if b_ > a_:
                        continue
                    lin = _sum(_mul(jp[a_][x], jp[b_][x]) for x in range(3))
                    term = _mul(m, lin)
                    if a_ in jr and b_ in jr:
                        rot = _sum(_mul(jr[a_][x], _sum(_mul(Iw[x][y], jr[b_][y]) for y in range(3))) for x in range(3))
                        term = _add(term, rot)
                    M[a_][b_] = _add(M[a_][b_], term)
                g[a_] = _add(g[a_], _neg(_mul(m, _sum(_mul(jp[a_][x], self.gravity[x]) for x in range(3)))))
        for k in range(nv):
            M[k][k] = _add(M[k][k], self.armature[k])
        dtype = q.dtype
        full = lambda x: jnp.asarray(x, dtype) if isinstance(x, float) else x  # noqa: E731
        rows = [[full(M[max(i, j)][min(i, j)]) for j in range(nv)] for i in range(nv)]
        Mq = jnp.stack([jnp.stack(jnp.broadcast_arrays(*r)) for r in rows])
        gq = jnp.stack(jnp.broadcast_arrays(*[full(x) for x in g]))
        return Mq.astype(dtype), gq.astype(dtype)

    def passive(self, q: jax.Array, v: jax.Array) -> jax.Array:
        """Linear joint springs and dampers, ``(nv,)`` (N m or N)."""
        k = jnp.asarray(self.stiffness, q.dtype)
        return -k * (q - jnp.asarray(self.qpos_spring, q.dtype)) - jnp.asarray(self.damping, q.dtype) * v


def christoffel(dM: jax.Array, v: jax.Array, w: jax.Array) -> jax.Array:
    """``Gamma(v, w)_i = 1/2 sum_jk (dM_ij/dq_k + dM_ik/dq_j - dM_jk/dq_i) v_k w_j``, ``(n,)``.

    ``dM[i, j, k] = dM_ij / dq_k``, ``(n, n, n)``. Written as broadcast products and sums (no
    ``dot``), which XLA fuses with the rest of the law on a CPU.
    """
    a = (dM * v[None, None, :] * w[None, :, None]).sum((1, 2))
    b = (dM * w[None, None, :] * v[None, :, None]).sum((1, 2))
    c = (dM * v[:, None, None] * w[None, :, None]).sum((0, 1))
    return 0.5 * (a + b - c)


def christoffel_matrix(dM: jax.Array, v: jax.Array) -> jax.Array:
    """``C(q, v)_ij = sum_k Gamma_ijk v_k``, ``(n, n)``."""
    a = (dM * v[None, None, :]).sum(2)
    b = (jnp.swapaxes(dM, 1, 2) * v[None, None, :]).sum(2)
    c = (jnp.transpose(dM, (2, 0, 1)) * v[None, None, :]).sum(2)
    return 0.5 * (a + b - c)


def from_mujoco(mj) -> RigidTree:
    """The :class:`RigidTree` of a compiled ``mujoco.MjModel`` with only hinge and slide joints."""
    import mujoco

    nbody, njnt = mj.nbody, mj.njnt

    def rot(quat):
        out = np.zeros(9)
        mujoco.mju_quat2Mat(out, np.asarray(quat, dtype=float))
        return _clean(out.reshape(3, 3))

    joint_of_dof = [0] * mj.nv
    for j in range(njnt):
        joint_of_dof[int(mj.jnt_dofadr[j])] = j
    qadr = [int(mj.jnt_qposadr[j]) for j in joint_of_dof]
    flags = int(mj.opt.disableflags)
    off = lambda bit: bool(flags & int(bit))  # noqa: E731
    gravity = np.zeros(3) if off(mujoco.mjtDisableBit.mjDSBL_GRAVITY) else np.array(mj.opt.gravity)
    stiffness = np.array([mj.jnt_stiffness[j] for j in joint_of_dof])
    if off(mujoco.mjtDisableBit.mjDSBL_SPRING):
        stiffness = np.zeros(mj.nv)
    damping = np.zeros(mj.nv) if off(mujoco.mjtDisableBit.mjDSBL_DAMPER) else np.array(mj.dof_damping)
    return RigidTree(
        parent=tuple(int(p) for p in mj.body_parentid),
        body_joints=tuple(tuple(j for j in range(njnt) if mj.jnt_bodyid[j] == b) for b in range(nbody)),
        hinge=tuple(bool(mj.jnt_type[j] == mujoco.mjtJoint.mjJNT_HINGE) for j in range(njnt)),
        dof_of_joint=tuple(int(mj.jnt_dofadr[j]) for j in range(njnt)),
        body_pos=_const(mj.body_pos),
        body_rot=tuple(rot(x) for x in mj.body_quat),
        body_ipos=_const(mj.body_ipos),
        body_irot=tuple(rot(x) for x in mj.body_iquat),
        jnt_pos=_const(mj.jnt_pos),
        jnt_axis=_const(mj.jnt_axis),
        qpos0=_const(np.asarray(mj.qpos0)[qadr]),
        armature=_const(mj.dof_armature),
        stiffness=_const(stiffness),
        qpos_spring=_const(np.asarray(mj.qpos_spring)[qadr]),
        damping=_const(damping),
        gravity=_const(gravity),
    )


def _clean(R: np.ndarray) -> tuple:
    """A rotation matrix with round-off zeros and ones made exact (|err| < 1e-15)."""
    R = np.where(np.abs(R) < 1e-15, 0.0, R)
    R = np.where(np.abs(R - 1.0) < 1e-15, 1.0, R)
    R = np.where(np.abs(R + 1.0) < 1e-15, -1.0, R)
    return _const(R)


def unsupported(mj) -> list[str]:
    """Features of ``mj`` the tree backend does not model (then the MJX backend is used)."""
    out = []
    if mj.ntendon:
        out.append(f"{mj.ntendon} tendon(s)")
    if np.any(mj.body_gravcomp != 0):
        out.append("gravity compensation (gravcomp)")
    if mj.opt.density != 0 or mj.opt.viscosity != 0:
        out.append("fluid forces (density/viscosity)")
    for name in ("jnt_stiffnesspoly", "dof_dampingpoly"):
        if hasattr(mj, name) and np.any(getattr(mj, name) != 0):
            out.append(f"nonlinear springs/dampers ({name})")
    if mj.nmocap:
        out.append("mocap bodies")
    return out
