"""The inertial-parameter regressor of a hinge/slide kinematic tree, in one recursive pass.

The inverse dynamics of :mod:`netpbc.models.rigid_body` (``M(q) a + C(q, v) w + g(q)``,
Christoffel ``C``) is linear in each body's ten inertial parameters, in Pinocchio's order
(``Inertia.toDynamicParameters``, the columns of ``computeJointTorqueRegressor``)::

    pi_b = (m, m c_x, m c_y, m c_z, I_xx, I_xy, I_yy, I_xz, I_yz, I_zz)

with ``c`` the centre of mass and ``I`` the rotational inertia about the origin of the frame of
the link that carries the body (``I = I_c + m (|c|^2 1 - c c^T)``), in that frame's
coordinates. A body with its own joint(s) is carried by its last joint's link, whose frame is
the MJCF body frame (at the current joint angle); a body welded to a moving body is carried by
that body's link (its parameters are in that link's frame, which Pinocchio would merge into one
joint inertia as well); a body welded to the world has ten zero columns.

**The body regressor.** With the spatial motions of :func:`~netpbc.models.rigid_body.rnea`
(world coordinates, world origin as reference point) expressed in the link's own frame --
velocity ``V = (omega, nu)``, the second velocity ``W = (varpi, u)`` (from ``w``), and
``A' = A - 1/2 V x W = (alpha, beta)`` (acceleration with gravity, ``A = (0, -g) + sum_{j <= l}
(S_j a_j + V_j x S_j w_j)``) -- the link's force
``F = I A' + 1/2 [V x* (I W) + W x* (I V)]`` is, column by column of ``pi``::

    m:       n = 0,                 f = f_m = beta + 1/2 (omega x u + varpi x nu)
    m c_k:   n = e_k x f_m,         f = alpha x e_k + 1/2 [(omega . e_k) varpi + (varpi . e_k) omega] - (omega . varpi) e_k
    I_(kl):  n = E_kl alpha + 1/2 [omega x E_kl varpi + varpi x E_kl omega],    f = 0

(``E_kl`` the symmetric unit matrix of entry ``kl``). ``Y[j, (b, k)] = S_j . F_(l_b, k)`` for ``j``
an ancestor of (or equal to) the body's link ``l_b``, zero otherwise (``tau = Y pi``), with the
subspace ``S_j`` expressed in link ``l``'s frame (``(R^T S_omega, R^T (S_v + S_omega x p))``, the dual
of mapping the forces to the world), so that only the non-zero parts of the columns enter. One
kinematics pass, one velocity / acceleration pass (as the RNEA's), ``O(n)`` column
constructions and an ``O(n^2)`` projection, all as array operations over the links (no
``jacfwd`` over ``10 nb`` parameters).

Shapes: one agent, ``q, v, a, w: (n,)``; :func:`regressor` returns ``(n, 10 nb)`` (body-major:
the ten columns of body ``b`` are ``10 b .. 10 b + 9``). Units of the columns: those of
``tau`` per unit of each parameter (kg, kg m, kg m^2). Armature and damping columns are added
by the model (:meth:`netpbc.models.mjcf_model.MJCFModel.regressor`).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from . import rigid_body as rb
from .rigid_body import RigidBodyTree

#: the ten parameters of a body, in Pinocchio's order
PARAMETER_NAMES = ("m", "mc_x", "mc_y", "mc_z", "I_xx", "I_xy", "I_yy", "I_xz", "I_yz", "I_zz")
_SYM = ((0, 0), (0, 1), (1, 1), (0, 2), (1, 2), (2, 2))  # the entries I_xx, I_xy, I_yy, I_xz, I_yz, I_zz


def _link_matrix(tree: RigidBodyTree) -> np.ndarray:
    """``P (n, nb)``: ``P[l, b] = 1`` when link ``l`` carries body ``b`` (static)."""
    P = np.zeros((tree.nv, len(tree.body_link)))
    for b, l in enumerate(tree.body_link):
        if l >= 0:
            P[l, b] = 1.0
    return P


def body_parameters(tree: RigidBodyTree, body_mass: jax.Array, body_inertia: jax.Array) -> jax.Array:
    """Each body's ten parameters ``pi_b`` (module docstring) in its link's frame, ``(..., nb, 10)``.

    Args:
        tree: the geometry (``body_rot``, ``body_pos``: each body's principal frame and centre of
            mass in its link's frame), shared or stacked ``(N, ...)``.
        body_mass: ``(..., nb)`` masses (kg).
        body_inertia: ``(..., nb, 3)`` principal moments about each centre of mass (kg m^2).
    """
    Rb, c = tree.body_rot, tree.body_pos
    Ic = rb._mm(Rb * body_inertia[..., None, :], jnp.swapaxes(Rb, -1, -2))
    m = body_mass
    Ib = Ic + m[..., None, None] * (rb._dot(c, c)[..., None, None] * rb._EYE3 - rb._outer(c, c))
    mc = m[..., None] * c
    cols = [m, mc[..., 0], mc[..., 1], mc[..., 2]] + [Ib[..., i, k] for i, k in _SYM]
    return jnp.stack(jnp.broadcast_arrays(*cols), axis=-1)


def link_inertia(tree: RigidBodyTree, params: jax.Array):
    """Per link ``(m (n,), h (n, 3), Ibar (n, 3, 3))`` about the link origin in its frame, from the
    bodies' parameters ``params (nb, 10)`` (bodies on one link add up; world bodies drop out): the
    ``inertia`` argument of :func:`~netpbc.models.rigid_body.kinematics`."""
    P = jnp.asarray(_link_matrix(tree), params.dtype)
    link = (P[:, :, None] * params[None]).sum(1)  # (n, 10)
    sym = [link[:, 4 + k] for k in range(6)]
    Ibar = jnp.stack([jnp.stack([sym[0], sym[1], sym[3]], -1),
                      jnp.stack([sym[1], sym[2], sym[4]], -1),
                      jnp.stack([sym[3], sym[4], sym[5]], -1)], -2)
    return link[:, 0], link[:, 1:4], Ibar


def _to_link(Rw, pw, X):
    """A motion ``(omega, v)`` (world coordinates, world origin) in each link's frame (its origin)."""
    RT = jnp.swapaxes(Rw, -1, -2)
    return rb._mv(RT, X[0]), rb._mv(RT, X[1] + rb._cross(X[0], pw))


def _sym_times(x):
    """``E_kl x`` for the six symmetric unit matrices, ``(..., 6, 3)`` (rows: ``_SYM``'s order)."""
    z = jnp.zeros_like(x[..., 0])
    x0, x1, x2 = x[..., 0], x[..., 1], x[..., 2]
    rows = [(x0, z, z), (x1, x0, z), (z, x1, z), (x2, z, x0), (z, x2, x1), (z, z, x2)]
    return jnp.stack([jnp.stack(r, -1) for r in rows], -2)


def _columns(V, W, Ap):
    """The link force's ten columns in the link frame, by their non-zero parts: the mass column's
    force ``f_m (n, 3)``, the first moments' forces ``f_h (n, 3, 3)`` (``[l, k, :]``; their moments
    are ``e_k x f_m``) and the inertia entries' moments ``n_I (n, 6, 3)`` (their forces are 0)."""
    om, nu = V
    vp, u = W
    al, be = Ap
    fm = be + 0.5 * (rb._cross(om, u) + rb._cross(vp, nu))
    eye = jnp.asarray(rb._EYE3, om.dtype)
    f_h = (rb._cross(al[:, None, :], eye[None]) + 0.5 * (om[:, :, None] * vp[:, None, :] + vp[:, :, None] * om[:, None, :])
           - rb._dot(om, vp)[:, None, None] * eye)
    n_I = _sym_times(al) + 0.5 * (rb._cross(om[:, None, :], _sym_times(vp)) + rb._cross(vp[:, None, :], _sym_times(om)))
    return fm, f_h, n_I


def regressor(tree: RigidBodyTree, q: jax.Array, v: jax.Array, a: jax.Array, w: jax.Array) -> jax.Array:
    """``Y (n, 10 nb)`` with ``Y @ pi = M(q) a + C(q, v) w + g(q)`` without armature (module
    docstring; ``pi`` the bodies' :func:`body_parameters`, flattened body-major). One agent:
    ``q, v, a, w: (n,)``; ``tree`` unstacked."""
    tree = tree.astype(q.dtype)
    par = tree.parent
    Rw, pw, Sw, Sv = rb._stage(rb.frames(tree, q))
    S = (Sw, Sv)
    # the RNEA's motions (K = 1): V, W over ancestors, A = (0, -g) + sum (S_j a_j + V_j x S_j w_j)
    SU = tuple(s * jnp.stack([v, w])[:, :, None] for s in S)
    VW = tuple(rb._tree_sum(par, x, 1, up=True) for x in SU)
    V, W = (VW[0][0], VW[1][0]), (VW[0][1], VW[1][1])
    VS = rb._cross_m(V, (SU[0][1], SU[1][1]))
    A = (rb._tree_sum(par, S[0] * a[:, None] + VS[0], 1, up=True),
         rb._tree_sum(par, S[1] * a[:, None] + VS[1], 1, up=True) - tree.gravity)
    VxW = rb._cross_m(V, W)
    Ap = (A[0] - 0.5 * VxW[0], A[1] - 0.5 * VxW[1])
    local = rb._stage(tuple(_to_link(Rw, pw, X) for X in (V, W, Ap)))
    fm, f_h, n_I = rb._stage(_columns(*local))
    # every subspace S_j in every link l's frame, (j, l, 3): the dual of mapping the forces to the world
    RT = jnp.swapaxes(Rw, -1, -2)[None]
    sw = rb._mv(RT, Sw[:, None, :])
    sv = rb._mv(RT, Sv[:, None, :] + rb._cross(Sw[:, None, :], pw[None]))
    Gm = rb._dot(sv, fm[None])  # the mass column: S_j . (0, f_m)
    # first moments: sw . (e_k x f_m) + sv . f_h[k] = (f_m x sw)_k + sum_c f_h[k, c] sv_c
    Gh = rb._cross(fm[None], sw) + sum(f_h[None, :, :, c] * sv[:, :, None, c] for c in range(3))
    GI = sum(n_I[None, :, :, c] * sw[:, :, None, c] for c in range(3))  # inertia entries: sw . n_I
    G = jnp.concatenate([Gm[..., None], Gh, GI], -1)  # (n_j, n_l, 10)
    anc = rb._ancestors(par)  # anc[l, j] = 1: j is l or one of its ancestors
    links = np.asarray([max(l, 0) for l in tree.body_link])
    mask = anc.T[:, links] * (np.asarray(tree.body_link) >= 0)[None, :]  # (n, nb)
    if np.array_equal(links, np.arange(tree.nv)):  # one body per link, in link order: no gather
        Y = G * jnp.asarray(mask, G.dtype)[:, :, None]
    else:
        Y = G[:, links, :] * jnp.asarray(mask, G.dtype)[:, :, None]
    return Y.reshape(tree.nv, 10 * len(links))
