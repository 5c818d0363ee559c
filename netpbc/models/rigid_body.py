"""Recursive rigid-body dynamics of a kinematic tree of hinge and slide joints (Featherstone).

The kernel behind :func:`netpbc.models.from_mjcf` (``backend="tree"``, the default): the
physics of MuJoCo's ``mj_fullM`` / ``mj_rne`` for hinge and slide joints, computed by the
recursive algorithms of Featherstone's *Rigid Body Dynamics Algorithms* (2008) on spatial
vectors, as Pinocchio and MuJoCo do. One agent; vmap it over agents and samples.

**Links.** Every dof is one link ``l = 0..n-1`` (MuJoCo's dof order, so ``parent[l] < l``;
``-1`` is the world). A body with several joints (MuJoCo applies them in order) is a chain of
links, the last one carrying the body's inertia; a body with no joint is welded to its
parent's link (its inertia is added there, in that link's frame); bodies welded to the world
are dropped. The frame of link ``l`` is its body's frame with the later joints of that body at
zero. Link-to-parent transform (a point ``x`` in link coordinates is ``R x + t`` in the
parent's)::

    R = R0 Rj(q),  t = R0 tj(q) + t0,
    hinge: Rj = Rot(a, theta), tj = p - Rj p;   slide: Rj = 1, tj = a theta;   theta = q - qpos0

with ``(R0, t0)`` the fixed offset (MJCF ``body pos/quat`` of the body and of welded bodies in
between), ``a`` the unit joint axis and ``p`` the joint anchor (MJCF ``joint pos``) in link
coordinates. Motion subspace (constant in link coordinates): hinge ``S = (a, p x a)``,
slide ``S = (0, a)``.

**Spatial vectors** in world coordinates with the world origin as reference point (one frame
for every link, so sums over the tree need no transforms): motions ``V = (omega, v)`` (``v`` the
velocity of the body-fixed point at the origin), forces ``F = (n, f)`` (moment about the origin,
force). A link's inertia: mass ``m``, first moment ``h = m c`` and rotational inertia ``Ibar``
about the origin; ``I V = (Ibar omega + h x v, m v + omega x h)``; cross products
``V x W = (w x w', w x v' + v x w')``, ``V x* F = (w x n + v x f, w x f)``. The world poses
``(R_w, p_w)`` come from one loop over the links (``R_w = R_w,parent R``, ``p_w = R_w,parent t +
p_w,parent``); the subspaces ``S_l`` and inertias ``I_l`` are then mapped to world coordinates
for all links at once.

**Modified RNEA** (Niemeyer & Slotine 1991; Echeandia & Wensing 2021, "Numerical methods to
compute the Coriolis matrix and Christoffel symbols for rigid-body systems"), the recursion
``V_l = V_p + S_l v_l`` etc. written as sums over ancestors (``j <= l``) and subtrees
(``l >= j``), with ``dS_j/dt = V_j x S_j``::

    V_l = sum_{j <= l} S_j v_j,   W_l = sum_{j <= l} S_j w_j,
    A_l = (0, -gravity) + sum_{j <= l} (S_j a_j + V_j x S_j w_j),
    F_l = I_l A_l + 1/2 [V_l x* (I_l W_l) + W_l x* (I_l V_l) - I_l (V_l x W_l)],
    tau_j = S_j . sum_{l >= j} F_l + armature_j a_j

gives ``tau = M(q) a + C(q, v) w + g(q)`` with the Christoffel ``C``
(``C_ij = sum_k Gamma_ijk v_k``, ``Gamma_ijk = 1/2 (dM_ij/dq_k + dM_ik/dq_j - dM_jk/dq_i)``;
so ``Mdot - 2C`` is skew). ``B(V) = 1/2 [(V x*) I - I (V x) + (I V) xbar]`` is the
Christoffel-consistent body Coriolis matrix; with ``w = v`` it is the usual ``V x* I V``. The
pass is linear in ``(a, w, gravity)`` at fixed ``(q, v)``: :func:`rnea` runs ``K`` right-hand
sides at once (leading axis ``K``), sharing the kinematics and ``V``; the computed-torque pair
``(a_r, w, g)``, ``(0, w - v, 0)`` also shares ``I V`` and ``V x W`` (:func:`_rnea_torque_pair`).

**CRBA**: composite inertias ``Ic_j = sum_{l >= j} I_l``; ``M_ij = S_i . Ic_j S_j`` for ``i``
an ancestor of (or equal to) ``j``, mirrored, zero between links on different branches, plus
``armature`` on the diagonal. ``M^{-1} b`` by :func:`netpbc.models.base.solve_spd`, a Cholesky
factorisation written out entry by entry (no LAPACK call).

Shapes: ``q, v, w, a: (n,)`` (rad and rad/s for hinges, m and m/s for slides); geometry in m;
masses kg; inertias kg m^2; gravity m/s^2; outputs N m (hinges) or N (slides). Everything runs
in ``q``'s dtype. Arithmetic is array operations on ``(n, 3)`` and ``(n, 3, 3)`` arrays (all
links at once) and short Python loops over links for the world poses and the tree sums (``n``
additions of slices): the graph grows linearly with ``n`` and compiles in seconds. On a CPU,
under ``vmap``: 3x3 products are written as sums of three broadcast products (a ``reduce`` or
``dot`` over a length-3 axis becomes a slow library call per sample), and optimisation barriers
between the stages keep XLA from fusing a whole pass into loops that recompute each link's
ancestors for every output element (2x faster).

Geometry (:class:`RigidBodyTree`) is traced leaves, so agents of different robots with the
same topology are one vmapped call (:func:`stack`); topology and joint types are static.
"""

from __future__ import annotations

from typing import ClassVar, Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .base import solve_spd

# ---------------------------------------------------------------------- 3-vector algebra
# (..., 3) vectors and (..., 3, 3) matrices; leading axes broadcast.


def _ix(x, k, axis: int = -1, keep: bool = False):
    """``x[..., k]`` along ``axis`` (negative: from the end) by one slice: the same program as basic
    indexing, cheaper to trace (these helpers are traced thousands of times per rollout)."""
    return jax.lax.index_in_dim(x, k, axis=axis % x.ndim, keepdims=keep)


def _cross(a, b):
    a0, a1, a2 = (_ix(a, k) for k in range(3))
    b0, b1, b2 = (_ix(b, k) for k in range(3))
    return jnp.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], -1)


def _mv(R, x):
    """``R x``."""
    return _ix(R, 0) * _ix(x, 0, keep=True) + _ix(R, 1) * _ix(x, 1, keep=True) + _ix(R, 2) * _ix(x, 2, keep=True)


def _mm(A, B):
    """``A B``."""
    return sum(_ix(A, k, keep=True) * _ix(B, k, axis=-2, keep=True) for k in range(3))


def _dot(a, b):
    return _ix(a, 0) * _ix(b, 0) + _ix(a, 1) * _ix(b, 1) + _ix(a, 2) * _ix(b, 2)


def _outer(a, b):
    return a[..., :, None] * b[..., None, :]


_EYE3 = np.eye(3)


# ---------------------------------------------------------------------- the tree
class RigidBodyTree(eqx.Module):
    """Geometry of a hinge/slide kinematic tree with ``n`` links (one per dof), ``nb`` bodies.

    Array fields are traced leaves (float, metres and radians); each may carry a leading agent
    axis ``N`` (:func:`stack`). Static fields are the topology.

    Attributes:
        rot0: ``(n, 3, 3)`` fixed rotation of each link's frame in its parent link's frame.
        pos0: ``(n, 3)`` fixed offset (m) of each link's frame in its parent link's frame.
        axis: ``(n, 3)`` unit joint axis, link coordinates.
        jpos: ``(n, 3)`` joint anchor (m), link coordinates (unused by slides).
        qpos0: ``(n,)`` joint reference (MJCF ``ref``): the joint displacement is ``q - qpos0``.
        armature: ``(n,)`` rotor inertia added to ``M``'s diagonal (kg m^2 or kg).
        stiffness, qpos_spring, damping: ``(n,)`` linear joint springs (N m/rad or N/m) about
            ``qpos_spring`` and dampers (N m s/rad or N s/m).
        gravity: ``(3,)`` world gravity (m/s^2; zero when the MJCF disables it).
        body_rot: ``(nb, 3, 3)`` each body's inertial (principal) frame in its link's frame.
        body_pos: ``(nb, 3)`` each body's centre of mass (m) in its link's frame.
        parent: ``(n,)`` parent link of each link, ``-1`` for the world (static).
        hinge: ``(n,)`` True for a hinge, False for a slide (static).
        body_link: ``(nb,)`` the link carrying each body, ``-1`` for bodies welded to the world.
    """

    rot0: jax.Array
    pos0: jax.Array
    axis: jax.Array
    jpos: jax.Array
    qpos0: jax.Array
    armature: jax.Array
    stiffness: jax.Array
    qpos_spring: jax.Array
    damping: jax.Array
    gravity: jax.Array
    body_rot: jax.Array
    body_pos: jax.Array
    parent: tuple = eqx.field(static=True)
    hinge: tuple = eqx.field(static=True)
    body_link: tuple = eqx.field(static=True)

    # base ndim of each leaf (one agent)
    leaf_ndim: ClassVar[dict] = {"rot0": 3, "pos0": 2, "axis": 2, "jpos": 2, "qpos0": 1, "armature": 1, "stiffness": 1,
                 "qpos_spring": 1, "damping": 1, "gravity": 1, "body_rot": 3, "body_pos": 2}

    @property
    def nv(self) -> int:
        return len(self.parent)

    @property
    def num_models(self) -> int | None:
        """The leading agent axis of stacked geometry (:func:`stack`), or None when shared."""
        return int(self.rot0.shape[0]) if self.rot0.ndim == 4 else None

    def topology(self) -> tuple:
        return (self.parent, self.hinge, self.body_link)

    def agent(self, i: int) -> "RigidBodyTree":
        """Agent ``i``'s geometry of stacked geometry (itself when shared)."""
        if self.num_models is None:
            return self
        return jax.tree_util.tree_map(lambda x: x[i], self)

    def astype(self, dtype) -> "RigidBodyTree":
        return jax.tree_util.tree_map(lambda x: jnp.asarray(x).astype(dtype), self)

    # ------------------------------------------------------------------ kinematics
    def transforms(self, q: jax.Array):
        """Link-to-parent rotations ``R (n, 3, 3)`` and translations ``t (n, 3)`` (m) at ``q (n,)``."""
        hm = np.asarray(self.hinge, dtype=float)
        th = q - self.qpos0
        c, s = jnp.cos(th * hm), jnp.sin(th * hm)  # slides: the identity
        a, p = self.axis, self.jpos
        K = jnp.stack([jnp.stack([0 * a[:, 0], -a[:, 2], a[:, 1]], -1),
                       jnp.stack([a[:, 2], 0 * a[:, 0], -a[:, 0]], -1),
                       jnp.stack([-a[:, 1], a[:, 0], 0 * a[:, 0]], -1)], -2)
        Rj = c[:, None, None] * _EYE3 + s[:, None, None] * K + (1 - c)[:, None, None] * _outer(a, a)
        tj = p - _mv(Rj, p) + a * (th * (1 - hm))[:, None]
        return _mm(self.rot0, Rj), _mv(self.rot0, tj) + self.pos0

    def subspace(self):
        """Motion subspaces ``(S_omega, S_v)``, each ``(n, 3)``: hinge ``(a, p x a)``, slide ``(0, a)``."""
        hm = np.asarray(self.hinge, dtype=float)[:, None]
        return self.axis * hm, _cross(self.jpos, self.axis) * hm + self.axis * (1 - hm)

    def link_inertia(self, body_mass: jax.Array, body_inertia: jax.Array):
        """Per link ``(m (n,), h (n, 3), Ibar (n, 3, 3))`` about the link origin, link coordinates.

        ``body_mass (nb,)`` (kg), ``body_inertia (nb, 3)`` principal moments about each body's
        centre of mass (kg m^2). ``Ibar_b = Rb diag(I_b) Rb^T + m_b (|c_b|^2 1 - c_b c_b^T)``.
        """
        P = np.zeros((self.nv, len(self.body_link)))
        for b, l in enumerate(self.body_link):
            if l >= 0:
                P[l, b] = 1.0
        P = jnp.asarray(P, body_mass.dtype)
        Rb, c = self.body_rot, self.body_pos
        Ic = _mm(Rb * body_inertia[:, None, :], jnp.swapaxes(Rb, -1, -2))
        Ib = Ic + body_mass[:, None, None] * (_dot(c, c)[:, None, None] * _EYE3 - _outer(c, c))
        m = (P * body_mass[None, :]).sum(1)
        h = (P[:, :, None] * (body_mass[:, None] * c)[None]).sum(1)
        Ibar = (P[:, :, None, None] * Ib[None]).sum(1)
        return m, h, Ibar

    def passive(self, q: jax.Array, v: jax.Array) -> jax.Array:
        """``-stiffness (q - qpos_spring) - damping v``, ``(n,)`` (N m or N)."""
        return -self.stiffness * (q - self.qpos_spring) - self.damping * v


# ---------------------------------------------------------------------- spatial operations
def _ancestors(parent: tuple) -> np.ndarray:
    """``anc[l, j] = 1`` when link ``j`` is link ``l`` or one of its ancestors (static)."""
    n = len(parent)
    anc = np.eye(n)
    for l in range(n):
        j = parent[l]
        while j >= 0:
            anc[l, j] = 1.0
            j = parent[j]
    return anc


def _stage(x):
    """Materialise ``x`` (an optimisation barrier): keeps XLA from fusing a whole pass into one
    loop that recomputes every link's ancestors for every output element."""
    return jax.lax.optimization_barrier(x)


def _tree_sum(parent: tuple, X, tail: int, up: bool):
    """Sums over the tree along the link axis of ``X`` (``tail`` trailing axes after it).

    ``up``: ``out[l] = X[l] + out[parent[l]]`` (each link's ancestors and itself, root first);
    otherwise ``out[l] = X[l] + sum of out[c]`` over the children ``c`` (each link's subtree,
    leaves first). ``n`` additions of slices, not an ``n x n`` mask product.
    """
    ax = X.ndim - 1 - tail
    n = X.shape[ax]
    out = [jax.lax.index_in_dim(X, l, axis=ax, keepdims=False) for l in range(n)]
    if up:
        for l in range(n):
            if parent[l] >= 0:
                out[l] = out[l] + out[parent[l]]
    else:
        for l in reversed(range(n)):
            if parent[l] >= 0:
                out[parent[l]] = out[parent[l]] + out[l]
    return jnp.stack(out, axis=ax)


def _cross_m(V, W):
    """``V x W = (w x w', w x v' + v x w')``."""
    return _cross(V[0], W[0]), _cross(V[0], W[1]) + _cross(V[1], W[0])


def _cross_f(V, F):
    """``V x* F = (w x n + v x f, w x f)``."""
    return _cross(V[0], F[0]) + _cross(V[1], F[1]), _cross(V[0], F[1])


def _apply_inertia(I, V):
    """``I (w, v) = (Ibar w + h x v, m v + w x h)`` for ``I = (m, h, Ibar)``."""
    m, h, Ib = I
    w, v = V
    return _mv(Ib, w) + _cross(h, v), m[..., None] * v + _cross(w, h)


def _inertia_to_parent(R, t, I):
    """``X^T I X``: the inertia ``(m, h, Ibar)`` of a child frame in its parent's frame.

    ``(R, t)`` the child-to-parent transform; ``Ibar' = R Ibar R^T - t hr^T - hr t^T +
    (2 t.hr + m |t|^2) 1 - m t t^T``, ``h' = hr + m t`` with ``hr = R h``.
    """
    m, h, Ib = I
    hr = _mv(R, h)
    mm = m[..., None, None]
    Ip = (_mm(_mm(R, Ib), jnp.swapaxes(R, -1, -2)) - _outer(t, hr) - _outer(hr, t)
          + (2 * _dot(t, hr) + m * _dot(t, t))[..., None, None] * _EYE3 - mm * _outer(t, t))
    return m, hr + m[..., None] * t, Ip


class Kinematics(eqx.Module):
    """What every pass shares at one ``q``, in world coordinates (reference point: the world
    origin): motion subspaces ``Sw, Sv (n, 3)`` and link inertias ``m (n,)``, ``h (n, 3)``,
    ``Ibar (n, 3, 3)``."""

    Sw: jax.Array
    Sv: jax.Array
    m: jax.Array
    h: jax.Array
    Ibar: jax.Array


def frames(tree: RigidBodyTree, q: jax.Array):
    """World poses of the links at ``q (n,)`` (one loop over links) and their motion subspaces in
    world coordinates: ``(Rw (n, 3, 3), pw (n, 3), Sw (n, 3), Sv (n, 3))``; ``tree`` in ``q``'s dtype."""
    R, t = tree.transforms(q)
    Rw, pw = [None] * tree.nv, [None] * tree.nv
    for l, p in enumerate(tree.parent):  # R_w = R_w,parent R, p_w = R_w,parent t + p_w,parent
        Rw[l], pw[l] = (R[l], t[l]) if p < 0 else (_mm(Rw[p], R[l]), _mv(Rw[p], t[l]) + pw[p])
    Rw, pw = jnp.stack(Rw), jnp.stack(pw)
    sw, sv = tree.subspace()
    Sw = _mv(Rw, sw)
    return Rw, pw, Sw, _mv(Rw, sv) + _cross(pw, Sw)  # Sv: velocity of the point at the world origin


def kinematics(tree: RigidBodyTree, q: jax.Array, body_mass: jax.Array, body_inertia: jax.Array,
               inertia=None) -> Kinematics:
    """World poses at ``q (n,)`` (:func:`frames`), then subspaces and inertias in world
    coordinates for all links at once; ``body_mass (nb,)``, ``body_inertia (nb, 3)``, or
    ``inertia = (m (n,), h (n, 3), Ibar (n, 3, 3))`` each link's inertia about its origin in
    its own frame (then the body arrays are not read)."""
    tree = tree.astype(q.dtype)
    Rw, pw, Sw, Sv = frames(tree, q)
    if inertia is None:
        inertia = tree.link_inertia(body_mass.astype(q.dtype), body_inertia.astype(q.dtype))
    m, h, Ib = _inertia_to_parent(Rw, pw, tuple(x.astype(q.dtype) for x in inertia))
    return Kinematics(*_stage((Sw, Sv, m, h, Ib)))


def rnea(tree: RigidBodyTree, kin: Kinematics, v: jax.Array, a: jax.Array, w: jax.Array,
         gravity_scale: jax.Array) -> jax.Array:
    """``M(q) a_k + C(q, v) w_k + s_k g(q)`` for ``K`` right-hand sides in one pass, ``(K, n)``.

    In world coordinates the recursion of the module docstring is sums over ancestors and
    subtrees (``Sdot_j = V_j x S_j``): ``V_l = sum_{j <= l} S_j v_j``, ``W_l = sum S_j w_j``,
    ``A_l = (0, -s g) + sum_{j <= l} (S_j a_j + V_j x S_j w_j)``, ``F_l`` as there, and
    ``tau_j = S_j . sum_{l >= j} F_l + armature_j a_j``: every link at once.

    Args:
        tree, kin: the geometry and its :func:`kinematics` at ``q``.
        v: ``(n,)`` joint velocities (define ``C(q, v)``).
        a: ``(K, n)`` joint accelerations.
        w: ``(K, n)`` vectors ``C(q, v)`` multiplies.
        gravity_scale: ``(K,)`` factor ``s_k`` on gravity (1: include ``g``, 0: leave it out).
    """
    par = tree.parent
    dtype = v.dtype
    K = a.shape[0]
    S = (kin.Sw, kin.Sv)
    I = (kin.m, kin.h, kin.Ibar)
    # velocities V (from v) and W_k (from w_k) as K + 1 rows of one pass
    U = jnp.concatenate([v[None], w])
    SU = tuple(s * U[:, :, None] for s in S)  # S_j u_j, (K + 1, n, 3)
    VW = _stage(tuple(_tree_sum(par, x, 1, up=True) for x in SU))
    V = (VW[0][:1], VW[1][:1])
    W = (VW[0][1:], VW[1][1:])
    VS = _cross_m(V, (SU[0][1:], SU[1][1:]))  # V_j x S_j w_j
    g = tree.gravity.astype(dtype)
    A = (_tree_sum(par, S[0] * a[:, :, None] + VS[0], 1, up=True),
         _tree_sum(par, S[1] * a[:, :, None] + VS[1], 1, up=True) - gravity_scale[:, None, None] * g)
    A = _stage(A)
    # F = I (A - 1/2 V x W) + 1/2 [V x* (I W) + W x* (I V)]: one inertia application on the
    # 2K + 1 rows V, W_k, A_k - 1/2 V x W_k
    VxW = _cross_m(V, W)
    rows = tuple(jnp.concatenate([VW[i], A[i] - 0.5 * VxW[i]]) for i in range(2))
    IX = _stage(_apply_inertia(I, rows))
    IV = (IX[0][:1], IX[1][:1])
    IW = (IX[0][1:K + 1], IX[1][1:K + 1])
    IA = (IX[0][K + 1:], IX[1][K + 1:])
    # V x* (I W) + W x* (I V), as one product over 2K rows
    X = _cross_f((jnp.concatenate([jnp.broadcast_to(V[0], W[0].shape), W[0]]),
                  jnp.concatenate([jnp.broadcast_to(V[1], W[1].shape), W[1]])),
                 (jnp.concatenate([IW[0], jnp.broadcast_to(IV[0], IW[0].shape)]),
                  jnp.concatenate([IW[1], jnp.broadcast_to(IV[1], IW[1].shape)])))
    F = _stage(tuple(IA[i] + 0.5 * (X[i][:K] + X[i][K:]) for i in range(2)))  # (K, n, 3)
    Fs = tuple(_tree_sum(par, f, 1, up=False) for f in F)  # sum over each link's subtree
    return _dot(Fs[0], S[0]) + _dot(Fs[1], S[1]) + tree.armature.astype(dtype) * a


def crba(tree: RigidBodyTree, kin: Kinematics) -> jax.Array:
    """``M(q)``, ``(n, n)``: ``M_ij = S_i . Ic_j S_j`` for ``i <= j`` (``Ic_j`` the composite
    inertia of ``j``'s subtree), mirrored, zero between links on different branches, armature
    on the diagonal."""
    anc = _ancestors(tree.parent)
    par = tree.parent
    Ic = (_tree_sum(par, kin.m, 0, up=False), _tree_sum(par, kin.h, 1, up=False), _tree_sum(par, kin.Ibar, 2, up=False))
    F = _stage(_apply_inertia(_stage(Ic), (kin.Sw, kin.Sv)))  # Ic_j S_j, (n, 3) each
    G = _dot(kin.Sw[:, None, :], F[0][None, :, :]) + _dot(kin.Sv[:, None, :], F[1][None, :, :])  # S_i . F_j
    upper = anc.T  # upper[i, j] = 1 when i <= j
    lower = anc - np.eye(tree.nv)
    return _stage(upper * G + lower * G.T + jnp.diag(tree.armature.astype(G.dtype)))


# ---------------------------------------------------------------------- one-agent dynamics
def _ones(K, dtype):
    return jnp.ones((K,), dtype)


def mass_matrix(tree, q, body_mass, body_inertia) -> jax.Array:
    """``M(q)``, ``(n, n)``."""
    return crba(tree, kinematics(tree, q, body_mass, body_inertia))


def inverse_dynamics(tree, q, v, a, w, body_mass, body_inertia, gravity: bool = True) -> jax.Array:
    """``M(q) a + C(q, v) w + g(q)`` (``g`` only with ``gravity``), ``(n,)``."""
    kin = kinematics(tree, q, body_mass, body_inertia)
    s = _ones(1, q.dtype) * (1.0 if gravity else 0.0)
    return rnea(tree, kin, v, a[None], w[None], s)[0]


def coriolis_matrix(tree, q, v, body_mass, body_inertia) -> jax.Array:
    """``C(q, v)``, ``(n, n)``: :func:`rnea` with ``w = e_j`` as ``n`` right-hand sides."""
    n = tree.nv
    kin = kinematics(tree, q, body_mass, body_inertia)
    eye = jnp.eye(n, dtype=q.dtype)
    return rnea(tree, kin, v, jnp.zeros_like(eye), eye, jnp.zeros((n,), q.dtype)).T


def forward_dynamics(tree, q, v, tau, body_mass, body_inertia, passive: bool = True, kin=None) -> jax.Array:
    """``M^{-1} (tau + f_passive - C(q, v) v - g)``, ``(n,)`` (``kin``: :func:`kinematics` at ``q``, if known)."""
    kin = kinematics(tree, q, body_mass, body_inertia) if kin is None else kin
    h = rnea(tree, kin, v, jnp.zeros((1, tree.nv), q.dtype), v[None], _ones(1, q.dtype))[0]
    rhs = tau - h
    if passive:
        rhs = rhs + tree.astype(q.dtype).passive(q, v)
    return solve_spd(crba(tree, kin), rhs)


def _rnea_torque_pair(tree: RigidBodyTree, kin: Kinematics, v: jax.Array, a: jax.Array, w: jax.Array):
    """:func:`rnea` of the two columns of :func:`computed_torque`, ``(2, n)``: ``M a + C(q, v) w +
    g`` and ``C(q, v)(w - v)``.

    The second column's velocity is ``W - V``; by linearity it needs no pass of its own:
    ``V x (W - V) = V x W``, ``I (W - V) = I W - I V``, so its force is
    ``F' = I (A' - 1/2 V x W) + 1/2 [V x* (I W) + W x* (I V)] - V x* (I V)`` with
    ``A' = sum_{j <= l} V_j x S_j (w_j - v_j)``: four inertia applications and three force
    cross products for both columns (five and four as two independent columns).
    """
    par = tree.parent
    dtype = v.dtype
    S = (kin.Sw, kin.Sv)
    I = (kin.m, kin.h, kin.Ibar)
    SU = tuple(s * jnp.stack([v, w])[:, :, None] for s in S)  # S_j v_j, S_j w_j: (2, n, 3)
    VW = _stage(tuple(_tree_sum(par, x, 1, up=True) for x in SU))
    V, W = (VW[0][:1], VW[1][:1]), (VW[0][1:], VW[1][1:])
    VS = _cross_m(V, SU)  # V_j x S_j v_j, V_j x S_j w_j
    g = tree.gravity.astype(dtype)
    acc = (jnp.concatenate([S[0][None] * a[None, :, None] + VS[0][1:], VS[0][1:] - VS[0][:1]]),
           jnp.concatenate([S[1][None] * a[None, :, None] + VS[1][1:], VS[1][1:] - VS[1][:1]]))
    A = _stage(tuple(_tree_sum(par, x, 1, up=True) for x in acc))
    A = (A[0], A[1] - jnp.asarray([1.0, 0.0], dtype)[:, None, None] * g)
    VxW = _cross_m(V, W)
    IX = _stage(_apply_inertia(I, tuple(jnp.concatenate([VW[i], A[i] - 0.5 * VxW[i]]) for i in range(2))))
    IV, IW, IA = ((IX[0][:1], IX[1][:1]), (IX[0][1:2], IX[1][1:2]), (IX[0][2:], IX[1][2:]))
    # V x* (I W), W x* (I V), V x* (I V) as one product over three rows
    X = _cross_f((jnp.concatenate([V[0], W[0], V[0]]), jnp.concatenate([V[1], W[1], V[1]])),
                 (jnp.concatenate([IW[0], IV[0], IV[0]]), jnp.concatenate([IW[1], IV[1], IV[1]])))
    F = _stage(tuple(IA[i] + 0.5 * (X[i][:1] + X[i][1:2]) - jnp.asarray([0.0, 1.0], dtype)[:, None, None] * X[i][2:]
                     for i in range(2)))
    Fs = tuple(_tree_sum(par, f, 1, up=False) for f in F)  # sum over each link's subtree
    tau = _dot(Fs[0], S[0]) + _dot(Fs[1], S[1])
    return tau + jnp.stack([tree.armature.astype(dtype) * a, jnp.zeros_like(a)])


def computed_torque(tree, q, v, a_r, w, f, body_mass, body_inertia, passive: bool = True, kin=None):
    """``(tau, a)`` with ``tau = M a_r + C(q, v) w + g + f``, ``a = a_r + M^{-1}(C(q, v)(w - v) + f_p + f)``.

    One kinematics pass, one two-column RNEA (``(a_r, w, g)`` and ``(0, w - v, 0)``, sharing
    their velocities: :func:`_rnea_torque_pair`), one :func:`crba` and one Cholesky solve. All
    ``(n,)``; ``f_p`` the passive force; ``kin``: :func:`kinematics` at ``q``, if known.
    """
    kin = kinematics(tree, q, body_mass, body_inertia) if kin is None else kin
    dt = q.dtype
    out = _rnea_torque_pair(tree, kin, v, a_r, w)
    rhs = out[1] + f
    if passive:
        rhs = rhs + tree.astype(dt).passive(q, v)
    return out[0] + f, a_r + solve_spd(crba(tree, kin), rhs)


# ---------------------------------------------------------------------- from MuJoCo
def _quat2mat(quat) -> np.ndarray:
    import mujoco

    out = np.zeros(9)
    mujoco.mju_quat2Mat(out, np.asarray(quat, dtype=float))
    return out.reshape(3, 3)


def from_mujoco(mj) -> RigidBodyTree:
    """The :class:`RigidBodyTree` of a compiled ``mujoco.MjModel`` with only hinge and slide joints."""
    import mujoco

    nbody, nv = mj.nbody, mj.nv
    hinge_t = int(mujoco.mjtJoint.mjJNT_HINGE)
    link_of_body = [-1] * nbody
    # pose of each body's frame in its link's frame (the world's: identity)
    T_rot, T_pos = [np.eye(3)] * nbody, [np.zeros(3)] * nbody
    parent = [-1] * nv
    hinge = [True] * nv
    rot0, pos0 = np.tile(np.eye(3), (nv, 1, 1)), np.zeros((nv, 3))
    axis, jpos = np.zeros((nv, 3)), np.zeros((nv, 3))
    qpos0, stiffness, qpos_spring = np.zeros(nv), np.zeros(nv), np.zeros(nv)
    for b in range(1, nbody):
        par = int(mj.body_parentid[b])
        Rb = T_rot[par] @ _quat2mat(mj.body_quat[b])
        pb = T_rot[par] @ np.asarray(mj.body_pos[b]) + T_pos[par]
        link = link_of_body[par]
        joints = [j for j in range(mj.njnt) if int(mj.jnt_bodyid[j]) == b]
        for i, j in enumerate(joints):
            k = int(mj.jnt_dofadr[j])
            parent[k] = link
            link = k
            if i == 0:
                rot0[k], pos0[k] = Rb, pb
            hinge[k] = int(mj.jnt_type[j]) == hinge_t
            axis[k], jpos[k] = mj.jnt_axis[j], mj.jnt_pos[j]
            adr = int(mj.jnt_qposadr[j])
            qpos0[k], qpos_spring[k] = mj.qpos0[adr], mj.qpos_spring[adr]
            stiffness[k] = mj.jnt_stiffness[j]
        if joints:
            Rb, pb = np.eye(3), np.zeros(3)
        link_of_body[b], T_rot[b], T_pos[b] = link, Rb, pb
    if any(parent[k] >= k for k in range(nv)):  # pragma: no cover - MuJoCo orders dofs by body
        raise ValueError("dof order is not a topological order of the tree")
    body_rot = np.stack([T_rot[b] @ _quat2mat(mj.body_iquat[b]) for b in range(1, nbody)])
    body_pos = np.stack([T_rot[b] @ np.asarray(mj.body_ipos[b]) + T_pos[b] for b in range(1, nbody)])
    flags = int(mj.opt.disableflags)
    off = lambda bit: bool(flags & int(bit))  # noqa: E731
    gravity = np.zeros(3) if off(mujoco.mjtDisableBit.mjDSBL_GRAVITY) else np.array(mj.opt.gravity, dtype=float)
    if off(mujoco.mjtDisableBit.mjDSBL_SPRING):
        stiffness = np.zeros(nv)
    damping = np.zeros(nv) if off(mujoco.mjtDisableBit.mjDSBL_DAMPER) else np.array(mj.dof_damping, dtype=float)
    arr = lambda x: jnp.asarray(np.asarray(x, dtype=float))  # noqa: E731
    return RigidBodyTree(
        rot0=arr(rot0), pos0=arr(pos0), axis=arr(axis), jpos=arr(jpos), qpos0=arr(qpos0),
        armature=arr(mj.dof_armature), stiffness=arr(stiffness), qpos_spring=arr(qpos_spring),
        damping=arr(damping), gravity=arr(gravity), body_rot=arr(body_rot), body_pos=arr(body_pos),
        parent=tuple(parent), hinge=tuple(hinge), body_link=tuple(link_of_body[1:]),
    )


def describe_topology(tree: RigidBodyTree) -> str:
    kinds = "".join("H" if h else "S" for h in tree.hinge)
    return f"{tree.nv} joints ({kinds}), parents {list(tree.parent)}, {len(tree.body_link)} bodies on links {list(tree.body_link)}"


def stack(trees: Sequence[RigidBodyTree], names: Sequence[str] | None = None) -> RigidBodyTree:
    """Stack one-agent geometries along a leading agent axis ``N = len(trees)``.

    Raises:
        ValueError: the trees differ in topology (joint count, joint types, parents, bodies);
            the message names the first one that differs.
    """
    names = list(names) if names is not None else [f"#{i}" for i in range(len(trees))]
    first = trees[0]
    for t, name in zip(trees[1:], names[1:]):
        if t.topology() != first.topology():
            raise ValueError(
                f"models {names[0]!r} and {name!r} cannot share one network kernel: their kinematic trees "
                f"differ ({describe_topology(first)} vs {describe_topology(t)}). Agents of one network may "
                "differ in geometry and inertia, not in the number, type or tree of their joints and bodies."
            )
        if t.num_models is not None:
            raise ValueError(f"model {name!r} is already stacked")
    return jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *trees)


def unsupported(mj) -> list[str]:
    """Features of ``mj`` this kernel does not model (then the MJX backend is used)."""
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
