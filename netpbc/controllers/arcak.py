"""Baseline: Arcak (2007) diffusive coupling, the paper's Remark after eq. (17) (docs/THEORY.md, "Arcak").

The paper's design with ``phi = 0`` and passive output ``y = v - v_d``::

    s_i   = v_i - q_d'
    tau_i = M_i q_d'' + C_i(q_i, v_i) q_d' + g_i - f_p,i(q_i, q_d') - K_i s_i + u_i
    z'    = B^T v,   z(0) = B^T q(0),   psi_k = K_z,k (z_k - z_d,k),   u = -B psi

Closed loop ``M s' + C s + K s = -B psi(z)``, ``z' = B^T s``. Storage
``S = 1/2 s^T M s + 1/2 sum_k K_z,k |z_k - z_d,k|^2`` with ``S' = -s^T K s <= 0``: velocities
reach ``q_d'`` and relative positions reach ``z_d`` (when ``z_d`` is in the range of ``B^T``; ``K_z`` may be a matrix per edge),
asymptotically (LaSalle); no exponential rate, and absolute positions are not tracked. With the
model's passive force compensated at ``q_d'`` (``f_p``), ``S' = -s^T K s + s^T [f_p(q, v) - f_p(q, q_d')]``
(``-s^T (K + D) s`` for linear dampers). ``K`` may be a matrix per agent ``(N, n, n)``.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from .base import (
    NON_INCREASING,
    Controller,
    apply_edge,
    apply_node,
    edge_setpoint,
    gain_max,
    kinetic_form,
    node_quadratic,
    passive_power,
    reference_terms,
    register,
)


@register
class ArcakDiffusive(Controller):
    """Arcak's passivity-based diffusive coupling (baseline).

    Args:
        K: velocity damping ``K_i``: scalar, ``(N,)``, ``(N, n)`` or ``(N, n, n)`` (SPD per agent).
        K_z: coupling spring stiffness ``K_z,k``: scalar, ``(E,)``, ``(E, n)`` or ``(E, n, n)`` (SPD per edge).
        z_d: desired relative position ``z_d``: scalar, ``(n,)`` or ``(E, n)``.

    The edge state ``z`` starts at ``B^T q(0)`` (it is the relative position) unless
    ``simulate(..., zeta0=...)`` is given.
    """

    K: jax.Array
    K_z: jax.Array
    z_d: jax.Array

    name = "arcak"
    title = "Arcak (2007) diffusive coupling"
    node_gains = ("K",)
    edge_gains = ("K_z",)
    setpoints = ("z_d",)
    matrix_gains = ("K", "K_z")
    reference_gains = {"K": 12.0, "K_z": 5.0}
    has_edge_state = True
    needs_edges = True
    needs_connected = True  # agreement of the relative positions needs one component

    def __init__(self, K=12.0, K_z=5.0, z_d=0.0):
        self._set_gains(K=K, K_z=K_z, z_d=z_d)

    def validate(self, graph, n):
        """Shapes as every law, and a connected graph (docs/THEORY.md, "Connectivity"): Arcak's law
        tracks no absolute position, so its guarantee, agreement, needs one component."""
        N = graph.num_agents
        if N > 1 and graph.num_edges and not graph.is_connected():
            comps = graph.components()
            shown = "; ".join(str(c) for c in comps[:5]) + ("; ..." if len(comps) > 5 else "")
            raise ValueError(
                f"ArcakDiffusive needs a connected graph: its guarantee is agreement (velocities reach q_d', "
                f"relative positions B^T q reach z_d) and it tracks no absolute position, so agents in different "
                f"components would never agree; the graph has {len(comps)} components: {shown}. Add edges joining "
                "them, or use a law that tracks q_d on any graph (SlotineLiSync, BacksteppingSync, ArtificialSpring)."
            )
        super().validate(graph, n)
        _warn_if_not_realizable(graph, np.asarray(self.z_d) if not isinstance(self.z_d, jax.core.Tracer) else None, n)

    def init_edge_state(self, net, q0, zeta0):
        return net.graph.apply_BT(q0) if zeta0 is None else zeta0

    def computed_torque(self, net, t, q, v, zeta):
        _, dqd, ddqd = reference_terms(net, t)
        psi = apply_edge(self.K_z, zeta - edge_setpoint(self.z_d))
        f = -apply_node(self.K, v - dqd) - net.graph.apply_B(psi)
        return jnp.broadcast_to(ddqd, q.shape), jnp.broadcast_to(dqd, q.shape), f, net.graph.apply_BT(v)

    def is_affine(self) -> bool:
        return True

    def storage(self, net, t, q, v, zeta):
        _, dqd, _ = reference_terms(net, t)
        dz = zeta - edge_setpoint(self.z_d)
        return kinetic_form(net, q, v - dqd) + 0.5 * node_quadratic(self.K_z, dz)

    def storage_rate(self, net, t, q, v, zeta):
        _, dqd, _ = reference_terms(net, t)
        s = v - dqd
        return -node_quadratic(self.K, s) + passive_power(net, q, v, jnp.broadcast_to(dqd, q.shape), s)

    def guarantee(self):
        return NON_INCREASING

    def equilibrium_edge_state(self, net, q):
        return jnp.broadcast_to(edge_setpoint(self.z_d), (net.num_edges, net.dim, q.shape[-1]))

    def fastest_rate(self, net, m, L1):
        return gain_max(self.K) / m + math.sqrt(gain_max(self.K_z) * L1 / m)

    def gain_caps(self, net, r, m, L1):
        return {"K": r * m / 2, "K_z": m * (r / 2) ** 2 / max(L1, 1e-300)}


def _warn_if_not_realizable(graph, z_d, n):
    """Warn when ``z_d`` (per edge) is not in the range of ``B^T``: no configuration realises it."""
    import warnings

    if z_d is None or z_d.ndim < 2 or graph.num_edges == 0:
        return
    B = np.asarray(graph.incidence())
    for d in range(n):
        target = z_d[:, d]
        x, *_ = np.linalg.lstsq(B.T, target, rcond=None)
        if np.linalg.norm(B.T @ x - target) > 1e-8 * max(1.0, np.linalg.norm(target)):
            warnings.warn(
                f"ArcakDiffusive: z_d[:, {d}] is not in the range of B^T (it is not a vector of relative "
                "positions of any configuration), so z cannot reach it; the storage still decreases.",
                stacklevel=4,
            )
            return

