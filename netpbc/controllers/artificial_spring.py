"""Proposition 1 (paper Section 3): node backstepping and edge artificial springs.

Equation numbers are the paper's as compiled (docs/THEORY.md, "Proposition 1", gives the
derivation and the erratum ``v_r = q_d' - Pi q~`` of Theorem 1).

Node (eq. 13, the law of Theorem 2)::

    v_r   = q_d' - Pi q~,        s = v - v_r,        v_r' = q_d'' - Pi (v - q_d')
    tau_i = M_i v_r' + C_i(q_i, v_i) v_r + g_i - f_p,i(q_i, v_r) - K_i s_i - Pi_i q~_i + u_i

Edge ``k`` (eq. 15 with phi = tau_k; potential eq. 20)::

    zeta_k' = mu_k - grad P_k(zeta_k),   P_k = 1/2 (zeta_k - zeta_d)^T K_zeta,k (zeta_k - zeta_d)
    mu = B^T s,   u = -B grad P(zeta)                                       (eq. 17)

Closed loop (eq. 22): ``q~' = -Pi q~ + s``, ``M s' + C s + K s = -Pi q~ - B grad P``,
``zeta' = B^T s - grad P``. Storage (eq. 23) ``S = 1/2 q~^T Pi q~ + 1/2 s^T M s + P(zeta)`` with
``S' = -q~^T Pi^2 q~ - s^T K s - |grad P|^2`` (plus ``s^T [f_p(q, v) - f_p(q, v_r)] = -s^T D s``
with linear joint dampers ``D``). Rate (eq. 21) ``beta = k3/k2`` with
``k2 = max{lmax(Pi), lmax(M), lmax(K_zeta)}``, ``k3 = min{lmin(Pi^2), lmin(K), lmin(K_zeta^2)}``;
tight, per block (docs/THEORY.md, "Certificates and tight rates")::

    beta* = min{ min_i 2 lmin(Pi_i), min_i 2 lmin(K_i + D_i) / lmax(M_i), min_k 2 lmin(K_zeta,k) }

With one agent and no edges this is Theorem 2 (Fossen backstepping).
"""

from __future__ import annotations

from typing import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .base import (
    EXPONENTIAL,
    NON_INCREASING,
    Controller,
    agent_extremes,
    apply_edge,
    apply_node,
    damped_gain_min,
    edge,
    edge_setpoint,
    gain_max,
    kinetic_form,
    min_over_agents,
    node_quadratic,
    passive_power,
    reference_terms,
    register,
    weighted_square,
)


@register
class ArtificialSpring(Controller):
    """Proposition 1: Fossen backstepping at the nodes, artificial springs on the edges.

    Args:
        Pi: position gain ``Pi`` (1/s): scalar, ``(N,)``, ``(N, n)`` or ``(N, n, n)`` (SPD per agent).
        K: damping gain ``K`` (N s/m or N m s/rad): scalar, ``(N,)``, ``(N, n)`` or ``(N, n, n)``.
        K_zeta: spring stiffness ``K_zeta`` (1/s): scalar, ``(E,)``, ``(E, n)`` or ``(E, n, n)`` (SPD per edge).
        zeta_d: desired spring state ``zeta_d``: scalar, ``(n,)`` or ``(E, n)``.
        potential: optional convex edge potential ``P(zeta_k, K_zeta_k, zeta_d_k) -> scalar``
            (arrays ``(n,)``; ``K_zeta_k`` ``(n, n)`` for a matrix gain); its gradient by autodiff. Default the quadratic of eq. (20).
            With a custom potential the paper gives no rate: the certificate is "S non-increasing"
            (``beta`` reported NaN).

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
    matrix_gains = ("Pi", "K", "K_zeta")
    reference_gains = {"Pi": 3.5, "K": 12.0, "K_zeta": 5.0}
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

    def equilibrium_edge_state(self, net, q):
        return jnp.broadcast_to(edge_setpoint(self.zeta_d), (net.num_edges, net.dim, q.shape[-1]))

    def _edge_args(self, zeta):
        E, n, _ = zeta.shape
        Kz = (jnp.broadcast_to(self.K_zeta, (E, n, n)) if self.K_zeta.ndim == 3
              else jnp.broadcast_to(edge(self.K_zeta), (E, n, 1))[..., 0])
        zd = jnp.broadcast_to(edge_setpoint(self.zeta_d), (E, n, 1))[..., 0]
        return Kz, zd

    def _potential_grad(self, zeta):
        if self.potential is None:
            return apply_edge(self.K_zeta, zeta - edge_setpoint(self.zeta_d))
        g = jax.vmap(jax.vmap(jax.grad(self.potential), in_axes=(-1, None, None), out_axes=-1))
        return g(zeta, *self._edge_args(zeta))

    def _potential_value(self, zeta):
        if self.potential is None:
            return 0.5 * node_quadratic(self.K_zeta, zeta - edge_setpoint(self.zeta_d))
        p = jax.vmap(jax.vmap(self.potential, in_axes=(-1, None, None), out_axes=-1))
        return p(zeta, *self._edge_args(zeta)).sum(0)

    def _errors(self, net, t, q, v):
        qd, dqd, ddqd = reference_terms(net, t)
        qt = q - qd
        vr = dqd - apply_node(self.Pi, qt)
        return qt, vr, v - vr, ddqd - apply_node(self.Pi, v - dqd)

    def computed_torque(self, net, t, q, v, zeta):
        qt, vr, s, vr_dot = self._errors(net, t, q, v)
        gradP = self._potential_grad(zeta)
        f = -apply_node(self.K, s) - apply_node(self.Pi, qt) - net.graph.apply_B(gradP)
        return vr_dot, vr, f, net.graph.apply_BT(s) - gradP

    def storage(self, net, t, q, v, zeta):
        qt, _, s, _ = self._errors(net, t, q, v)
        return 0.5 * node_quadratic(self.Pi, qt) + kinetic_form(net, q, s) + self._potential_value(zeta)

    def storage_rate(self, net, t, q, v, zeta):
        qt, vr, s, _ = self._errors(net, t, q, v)
        gradP = self._potential_grad(zeta)
        Piqt = apply_node(self.Pi, qt)
        return (-weighted_square(1.0, Piqt) - node_quadratic(self.K, s) - weighted_square(1.0, gradP)
                + passive_power(net, q, v, vr, s))

    def guarantee(self):
        return EXPONENTIAL if self.potential is None else NON_INCREASING

    def block_rates(self, net, lam_bar):
        N, E, n = net.num_agents, net.num_edges, net.dim
        pmin, pmax = agent_extremes(self.Pi, N, n)
        kmin = damped_gain_min(net, self.K)
        zlo, zhi = agent_extremes(self.K_zeta, E, n) if E else (np.array([np.inf]), np.array([0.0]))
        zmin, zmax = zlo.min(), zhi.max()
        k2 = np.maximum(max(pmax.max(), zmax), lam_bar.max(axis=1))
        k3 = min(pmin.min() ** 2, kmin.min(), zmin**2)
        beta_tight = np.minimum(2.0 * min(pmin.min(), zmin), min_over_agents(kmin, lam_bar))
        return {"beta_paper": k3 / k2, "beta_tight": beta_tight}

    def fastest_rate(self, net, m, L1):
        kz = gain_max(self.K_zeta) if net.num_edges else 0.0
        return gain_max(self.Pi) + gain_max(self.K) / m + kz

    def gain_caps(self, net, r, m, L1):
        return {"Pi": r / 3, "K": r * m / 3, "K_zeta": r / 3}
