"""Corollary 1 (paper Section 4.1): Slotine-Li synchronized tracking.

Equation numbers are the paper's as compiled. With ``A = Pi + B Delta B^T`` (``N x N``, positive
definite; per dof ``A_d`` when gains are ``(N, n)`` / ``(E, n)``), eqs. (29)-(30)::

    v_r  = 1 (x) q_d' - (A (x) I) q~,     s = v - v_r,     v_r' = 1 (x) q_d'' - (A (x) I)(v - 1 (x) q_d')
    tau  = M v_r' + C(q, v) v_r + g - K s + u,      u = 0

Agent ``i`` needs only its own and its neighbours' ``q, v``:
``(A q~)_i = Pi_i q~_i + sum_{k at i} Delta_k (q_i - q_other(k))``, computed by an edge gather
and a segment sum, never a dense ``A``. Closed loop (eq. 31): ``q~' = -(A (x) I) q~ + s``,
``M s' + C s + K s = u``. Storage (eq. 32) ``S_s = 1/2 s^T M s``, ``S_s' = -s^T K s``; the
paper gives no rate, and ``S_s(t) <= S_s(0) exp(-2 lmin(K)/lmax(M) t)`` follows (docs/THEORY.md#cor-1-slotine-li-synchronisation).

With one agent and no edges this is Theorem 1 (Slotine-Li); ``Delta`` is then unused.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from .base import Controller, concrete_edge, concrete_node, edge, inverse_dynamics, kinetic_form, node, reference_terms, weighted_square


class SlotineLiSync(Controller):
    """Corollary 1: Slotine-Li synchronized tracking.

    Args:
        Pi: tracking gain ``Pi`` (1/s): scalar, ``(N,)`` or ``(N, n)``.
        Delta: synchronization weights ``Delta`` (1/s): scalar, ``(E,)`` or ``(E, n)``.
        K: damping gain ``K``: scalar, ``(N,)`` or ``(N, n)``.
    """

    Pi: jax.Array
    Delta: jax.Array
    K: jax.Array

    name = "slotine_li_sync"
    title = "Cor. 1: Slotine-Li sync"
    node_gains = ("Pi", "K")
    edge_gains = ("Delta",)
    needs_connected = True

    def __init__(self, Pi=3.5, Delta=1.0, K=12.0):
        self._set_gains(Pi=Pi, Delta=Delta, K=K)

    def apply_A(self, net, x):
        """``(A (x) I) x = Pi x + B Delta B^T x`` for ``x: (N, n, B)``, by gather and segment sum."""
        return node(self.Pi) * x + net.graph.laplacian_apply(x, edge(self.Delta))

    def _errors(self, net, t, q, v):
        qd, dqd, ddqd = reference_terms(net, t)
        qt = q - qd
        Aqt = self.apply_A(net, qt)
        vr = dqd - Aqt
        vr_dot = ddqd - self.apply_A(net, v - dqd)
        return qt, Aqt, vr, v - vr, vr_dot

    def closed_loop(self, net, t, q, v, zeta):
        _, _, vr, s, vr_dot = self._errors(net, t, q, v)
        return inverse_dynamics(net, q, v, vr_dot, vr) - node(self.K) * s, None

    def computed_torque(self, net, t, q, v, zeta):
        _, _, vr, s, vr_dot = self._errors(net, t, q, v)
        return vr_dot, vr, -node(self.K) * s, None

    def storage(self, net, t, q, v, zeta):
        _, _, _, s, _ = self._errors(net, t, q, v)
        return kinetic_form(net, q, s)

    def storage_rate(self, net, t, q, v, zeta):
        _, _, _, s, _ = self._errors(net, t, q, v)
        return -weighted_square(node(self.K), s)

    def spectrum_A(self, net) -> tuple[float, float]:
        """``(lmin(A), lmax(A))`` over all dofs (concrete gains; sparse Lanczos for large N)."""
        return sync_spectrum(net.graph, self.Pi, self.Delta, net.dim)

    def rates(self, net, lam_max_M):
        lam_max_M = np.asarray(lam_max_M, dtype=float)
        kmin = concrete_node(self.K, net.num_agents, net.dim).min()
        return {"beta_paper": np.full(lam_max_M.shape, np.nan), "beta_tight": 2.0 * kmin / lam_max_M}


def sync_spectrum(graph, Pi, Delta, n: int) -> tuple[float, float]:
    """Extreme eigenvalues of ``A_d = diag(Pi_d) + B diag(Delta_d) B^T`` over dofs ``d``."""
    N, E = graph.num_agents, graph.num_edges
    P = concrete_node(Pi, N, n)
    D = concrete_edge(Delta, E, n) if E else np.zeros((0, n))
    t, h = np.asarray(graph.tail), np.asarray(graph.head)
    lo, hi = np.inf, -np.inf
    for d in range(n):
        rows = np.concatenate([t, h, t, h])
        cols = np.concatenate([t, h, h, t])
        vals = np.concatenate([D[:, d], D[:, d], -D[:, d], -D[:, d]])
        A = sp.coo_matrix((vals, (rows, cols)), shape=(N, N)).tocsr() + sp.diags(P[:, d])
        if N <= 2000:
            ev = np.linalg.eigvalsh(A.toarray())
            lo, hi = min(lo, ev[0]), max(hi, ev[-1])
        else:
            hi = max(hi, float(spla.eigsh(A, k=1, which="LA", return_eigenvectors=False)[0]))
            lo = min(lo, float(spla.eigsh(A, k=1, sigma=0, which="LM", return_eigenvectors=False)[0]))
    return float(lo), float(hi)
