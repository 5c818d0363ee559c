"""Proposition 1 (paper Section 3): node backstepping and edge artificial springs.

Equation numbers are the paper's as compiled (older notes' numbering in brackets, docs/THEORY.md#equation-numbers).

Node (eq. 13 [12], the law of Theorem 2, with the erratum ``v_r = q_d' - Pi q~``, docs/THEORY.md#the-v_r-of-theorem-1)::

    v_r   = q_d' - Pi q~,        s = v - v_r,        v_r' = q_d'' - Pi (v - q_d')
    tau_i = M_i v_r' + C_i(q_i, v_i) v_r + g_i - K_i s_i - Pi_i q~_i + u_i

Edge ``k`` (eq. 15 [14] with phi = tau_k; potential eq. 20 [19])::

    zeta_k' = mu_k - grad P_k(zeta_k),   P_k = 1/2 (zeta_k - zeta_d)^T K_zeta,k (zeta_k - zeta_d)
    mu = B^T s,   u = -B grad P(zeta)                                       (eq. 17 [16])

Closed loop (eq. 22 [21]): ``q~' = -Pi q~ + s``, ``M s' + C s + K s = -Pi q~ - B grad P``,
``zeta' = B^T s - grad P``. Storage (eq. 23 [22]) ``S = 1/2 q~^T Pi q~ + 1/2 s^T M s + P(zeta)`` with
``S' = -q~^T Pi^2 q~ - s^T K s - |grad P|^2``. Rate (eq. 21) ``beta = k3/k2`` with
``k2 = max{lmax(Pi), lmax(M), lmax(K_zeta)}``, ``k3 = min{lmin(Pi^2), lmin(K), lmin(K_zeta^2)}``;
tight ``beta* = 2 min{lmin(Pi), lmin(K)/lmax(M), lmin(K_zeta)}`` (docs/THEORY.md#prop-1-artificial-springs).

With one agent and no edges this is Theorem 2 (Fossen backstepping).
"""

from __future__ import annotations

from typing import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._checks import as_float
from .base import (
    Controller,
    concrete_edge,
    concrete_node,
    edge,
    edge_setpoint,
    inverse_dynamics,
    kinetic_form,
    node,
    reference_terms,
    weighted_square,
)


class ArtificialSpring(Controller):
    """Proposition 1: Fossen backstepping at the nodes, artificial springs on the edges.

    Args:
        Pi: position gain ``Pi`` (1/s): scalar, ``(N,)`` or ``(N, n)``.
        K: damping gain ``K`` (N s/m or N m s/rad): scalar, ``(N,)`` or ``(N, n)``.
        K_zeta: spring stiffness ``K_zeta`` (1/s): scalar, ``(E,)`` or ``(E, n)``.
        zeta_d: desired spring state ``zeta_d``: scalar, ``(n,)`` or ``(E, n)``.
        potential: optional convex edge potential ``P(zeta_k, K_zeta_k, zeta_d_k) -> scalar``
            (arrays ``(n,)``); its gradient by autodiff. Default the quadratic of eq. (19).
            With a custom potential the rates ``beta`` are not defined (reported NaN).

    The edge state ``zeta`` starts at ``zeta_d`` unless ``simulate(..., zeta0=...)`` is given.
    """

    Pi: jax.Array
    K: jax.Array
    K_zeta: jax.Array
    zeta_d: jax.Array
    potential: Callable | None = eqx.field(static=True)

    name = "artificial_spring"
    title = "Prop. 1: artificial springs"
    node_gains = ("Pi", "K")
    edge_gains = ("K_zeta",)
    setpoints = ("zeta_d",)
    has_edge_state = True

    def __init__(self, Pi=3.5, K=12.0, K_zeta=5.0, zeta_d=0.0, potential: Callable | None = None):
        self._set_gains(Pi=Pi, K=K, K_zeta=K_zeta, zeta_d=zeta_d)
        self.potential = potential

    def is_affine(self) -> bool:
        return self.potential is None

    def init_edge_state(self, net, q0, zeta0):
        E, n, B = net.num_edges, net.dim, q0.shape[-1]
        if zeta0 is not None:
            return zeta0
        return jnp.broadcast_to(edge_setpoint(self.zeta_d), (E, n, B)).astype(q0.dtype)

    def _potential_grad(self, zeta):
        dz = zeta - edge_setpoint(self.zeta_d)
        if self.potential is None:
            return edge(self.K_zeta) * dz
        E, n, B = zeta.shape
        Kz = jnp.broadcast_to(edge(self.K_zeta), (E, n, 1))[..., 0]
        zd = jnp.broadcast_to(edge_setpoint(self.zeta_d), (E, n, 1))[..., 0]
        g = jax.vmap(jax.vmap(jax.grad(self.potential), in_axes=(-1, None, None), out_axes=-1))
        return g(zeta, Kz, zd)

    def _potential_value(self, zeta):
        dz = zeta - edge_setpoint(self.zeta_d)
        if self.potential is None:
            return 0.5 * weighted_square(edge(self.K_zeta), dz)
        E, n, B = zeta.shape
        Kz = jnp.broadcast_to(edge(self.K_zeta), (E, n, 1))[..., 0]
        zd = jnp.broadcast_to(edge_setpoint(self.zeta_d), (E, n, 1))[..., 0]
        p = jax.vmap(jax.vmap(self.potential, in_axes=(-1, None, None), out_axes=-1))
        return p(zeta, Kz, zd).sum(0)

    def _errors(self, net, t, q, v):
        qd, dqd, ddqd = reference_terms(net, t)
        Pi = node(self.Pi)
        qt = q - qd
        vr = dqd - Pi * qt
        return qt, vr, v - vr, ddqd - Pi * (v - dqd)

    def closed_loop(self, net, t, q, v, zeta):
        qt, vr, s, vr_dot = self._errors(net, t, q, v)
        gradP = self._potential_grad(zeta)
        u = -net.graph.apply_B(gradP)
        tau = inverse_dynamics(net, q, v, vr_dot, vr) - node(self.K) * s - node(self.Pi) * qt + u
        zeta_dot = net.graph.apply_BT(s) - gradP
        return tau, zeta_dot

    def storage(self, net, t, q, v, zeta):
        qt, _, s, _ = self._errors(net, t, q, v)
        return 0.5 * weighted_square(node(self.Pi), qt) + kinetic_form(net, q, s) + self._potential_value(zeta)

    def storage_rate(self, net, t, q, v, zeta):
        qt, _, s, _ = self._errors(net, t, q, v)
        gradP = self._potential_grad(zeta)
        Pi = node(self.Pi)
        return -weighted_square(Pi * Pi, qt) - weighted_square(node(self.K), s) - weighted_square(1.0, gradP)

    def rates(self, net, lam_max_M):
        N, E, n = net.num_agents, net.num_edges, net.dim
        lam_max_M = np.asarray(lam_max_M, dtype=float)
        if self.potential is not None:
            return super().rates(net, lam_max_M)
        Pi = concrete_node(self.Pi, N, n)
        K = concrete_node(self.K, N, n)
        Kz = concrete_edge(self.K_zeta, E, n) if E else np.zeros((0, n))
        pmin, pmax, kmin = Pi.min(), Pi.max(), K.min()
        zmin, zmax = (Kz.min(), Kz.max()) if E else (np.inf, 0.0)
        k2 = np.maximum(max(pmax, zmax), lam_max_M)
        k3 = min(pmin**2, kmin, zmin**2)
        beta_paper = k3 / k2
        beta_tight = 2.0 * np.minimum(min(pmin, zmin), kmin / lam_max_M)
        return {"beta_paper": beta_paper, "beta_tight": beta_tight}
