"""Corollary 1 (paper Section 4.1): Slotine-Li synchronized tracking.

Equation numbers are the paper's as compiled (docs/THEORY.md, "Corollary 1"). With
``A = Pi + B Delta B^T`` (``N x N``, positive definite; per dof ``A_d`` when gains are ``(N, n)`` /
``(E, n)``; ``blockdiag(Pi_i) + B Delta B^T (x) I`` with matrix gains ``Pi_i``), eqs. (29)-(30)::

    v_r  = 1 (x) q_d' - (A (x) I) q~,     s = v - v_r,     v_r' = 1 (x) q_d'' - (A (x) I)(v - 1 (x) q_d')
    tau  = M v_r' + C(q, v) v_r + g - f_p(q, v_r) - K s + u,      u = 0

Agent ``i`` needs only its own and its neighbours' ``q, v``:
``(A q~)_i = Pi_i q~_i + sum_{k at i} Delta_k (q_i - q_other(k))``, computed by an edge gather
and a segment sum, never a dense ``A``. Closed loop (eq. 31): ``q~' = -(A (x) I) q~ + s``,
``M s' + C s + K s = u`` (``K + D`` with linear joint dampers ``D``, compensated at ``v_r``).
Storage (eq. 32) ``S_s = 1/2 s^T M s``, ``S_s' = -s^T K s``; the paper gives no rate, and per
agent ``S_s(t) <= S_s(0) exp(-beta* t)`` with ``beta* = min_i 2 lmin(K_i + D_i) / lmax(M_i)``
follows (docs/THEORY.md, "Certificates and tight rates").

``S_s`` does not involve ``Pi`` or ``Delta`` (they enter only through ``s(0)``), so tuning uses
the storage of the whole cascade (docs/THEORY.md, "Corollary 1" and "Tuning cost")::

    V = 1/2 q~^T (A (x) I) q~ + c 1/2 s^T M s,      c = 1 / min_i lmin(K_i)

(``c > 1/(2 min_i lmin(K_i))`` makes ``V' <= -1/2 q~^T A^2 q~ - sum_i (c lmin(K_i) - 1/2)|s_i|^2 < 0``),
in :meth:`SlotineLiSync.tuning_storage`.

With one agent and no edges this is Theorem 1 (Slotine-Li); ``Delta`` is then unused.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from .._checks import is_concrete
from .base import (
    Controller,
    apply_edge,
    apply_node,
    concrete_edge,
    concrete_node,
    edge,
    gain_max,
    kinetic_form,
    node_matrices,
    passive_power,
    reference_terms,
    register,
)
from .inertia_scaled import damp, damping_cap, damping_power, damping_rate_max, damping_rates, equilibrium_spectrum, is_inertia_scaled


@register
class SlotineLiSync(Controller):
    """Corollary 1: Slotine-Li synchronized tracking.

    Args:
        Pi: tracking gain ``Pi`` (1/s): scalar, ``(N,)``, ``(N, n)`` or ``(N, n, n)`` (SPD per agent).
        Delta: synchronization weights ``Delta`` (1/s): scalar, ``(E,)``, ``(E, n)`` or ``(E, n, n)`` (SPD per edge).
        K: damping gain ``K``: scalar, ``(N,)``, ``(N, n)`` or ``(N, n, n)``, or
            ``netpbc.gains.InertiaScaled(k)``, ``K(q) = k M(q)`` (``S_s' = -2 k S_s``: docs/THEORY.md,
            "Inertia-scaled gains").
    """

    Pi: jax.Array
    Delta: jax.Array
    K: jax.Array

    name = "slotine_li_sync"
    title = "Cor. 1: Slotine-Li synchronization"
    node_gains = ("Pi", "K")
    edge_gains = ("Delta",)
    matrix_gains = ("Pi", "K", "Delta")
    inertia_gains = ("K",)
    reference_gains = {"Pi": 3.5, "Delta": 1.0, "K": 12.0}
    # any graph with A = Pi + B Delta B^T > 0 (Pi > 0 suffices): q~ -> 0 on every component
    needs_connected = False

    def __init__(self, Pi=3.5, Delta=1.0, K=12.0):
        self._set_gains(Pi=Pi, Delta=Delta, K=K)

    def validate(self, graph, n: int) -> None:
        """Shapes as every law, then the graph the theorem needs: any graph with
        ``A = Pi + B Delta B^T`` positive definite (docs/THEORY.md, "Connectivity"). ``Pi > 0``
        makes it so on any graph; with concrete gains ``lambda_min(A) > 0`` is checked here (outside
        jit). A disconnected graph is accepted with a UserWarning naming its components: agents in
        different components agree only through ``q_d`` (each tracks it), not through edges."""
        super().validate(graph, n)
        check_sync_graph(type(self).__name__, graph, self.Pi, self.Delta, n)

    def apply_A(self, net, x):
        """``(A (x) I) x = Pi x + B Delta B^T x`` for ``x: (N, n, B)``, by gather and segment sum."""
        if self.Delta.ndim == 3:  # matrix weights: B (Delta_k B^T x)
            return apply_node(self.Pi, x) + net.graph.apply_B(apply_edge(self.Delta, net.graph.apply_BT(x)))
        return apply_node(self.Pi, x) + net.graph.laplacian_apply(x, edge(self.Delta))

    def _errors(self, net, t, q, v):
        qd, dqd, ddqd = reference_terms(net, t)
        qt = q - qd
        Aqt = self.apply_A(net, qt)
        vr = dqd - Aqt
        vr_dot = ddqd - self.apply_A(net, v - dqd)
        return qt, Aqt, vr, v - vr, vr_dot

    def computed_torque(self, net, t, q, v, zeta):
        _, _, vr, s, vr_dot = self._errors(net, t, q, v)
        a_r, f = damp(net, self.K, q, s, vr_dot, jnp.zeros_like(s))
        return a_r, vr, f, None

    def is_affine(self) -> bool:
        return True

    def storage(self, net, t, q, v, zeta):
        _, _, _, s, _ = self._errors(net, t, q, v)
        return kinetic_form(net, q, s)

    def storage_rate(self, net, t, q, v, zeta):
        _, _, vr, s, _ = self._errors(net, t, q, v)
        return -damping_power(net, self.K, q, s) + passive_power(net, q, v, vr, s)

    def cascade_weight(self) -> jax.Array:
        """``c = 1 / min_i lmin(K_i)`` of the cascade storage (twice the smallest valid weight);
        ``1 / min k`` for an inertia-scaled ``K = k M`` (a weight that depends on ``k``)."""
        if is_inertia_scaled(self.K):
            return 1.0 / self.K.k.min()
        kmin = jnp.linalg.eigvalsh(self.K)[..., 0].min() if self.K.ndim == 3 else self.K.min()
        return 1.0 / kmin

    def tuning_storage(self, net, t, q, v, zeta):
        """The cascade storage ``V = 1/2 q~^T (A (x) I) q~ + c 1/2 s^T M s``, ``(B,)``, ``c = 1/min lmin(K)``:
        it depends on ``Pi``, ``Delta`` (through ``q~`` and ``A``) and ``K``, where ``S_s`` misses the first two."""
        qt, Aqt, _, s, _ = self._errors(net, t, q, v)
        return 0.5 * (qt * Aqt).reshape(-1, q.shape[-1]).sum(0) + self.cascade_weight() * kinetic_form(net, q, s)

    def spectrum_A(self, net) -> tuple[float, float]:
        """``(lmin(A), lmax(A))`` over all dofs (concrete gains; sparse Lanczos for large N)."""
        return sync_spectrum(net.graph, self.Pi, self.Delta, net.dim)

    def block_rates(self, net, lam_bar):
        return {"beta_paper": np.full(lam_bar.shape[:1], np.nan), "beta_tight": damping_rates(net, self.K, lam_bar)}

    def equilibrium_spectrum(self, net):
        return equilibrium_spectrum(net, self.K, sync_matrix(net.graph, self.Pi, self.Delta, net.dim), coupled=False)

    def fastest_rate(self, net, m, L1):
        d = gain_max(self.Delta) * L1 if net.num_edges else 0.0
        return gain_max(self.Pi) + d + damping_rate_max(self.K, m)

    def gain_caps(self, net, r, m, L1):
        if net.num_edges == 0:
            return {"Pi": r / 2, "Delta": np.inf, "K": damping_cap(self.K, r, m)}
        return {"Pi": r / 4, "Delta": r / (4 * L1), "K": damping_cap(self.K, r, m)}


_SPECTRUM_CHECK_MAX = 20_000  # above: A > 0 from Pi > 0 (checked on the gains), no eigenvalue solve


def check_sync_graph(law: str, graph, Pi, Delta, n: int) -> None:
    """Cor. 1 / Prop. 2 on ``graph``: refuse ``A = Pi + B Delta B^T`` not positive definite (concrete
    gains), warn when the graph has several components. Connected graphs pass silently.

    Args:
        law: the class name, for the messages.
        graph: the :class:`~netpbc.Graph`; ``Pi``: node gain; ``Delta``: edge gain; ``n``: dofs.
    """
    import warnings

    N = graph.num_agents
    if N <= 1 or graph.is_connected():
        return
    if is_concrete(Pi) and is_concrete(Delta):
        lam_pi = _gain_min_eig(Pi)
        if not lam_pi > 0:
            raise ValueError(f"{law}: Pi has smallest eigenvalue {lam_pi:.4g}; on a disconnected graph "
                             "A = Pi + B Delta B^T is positive definite only with Pi > 0 on every agent: pass Pi > 0.")
        if N <= _SPECTRUM_CHECK_MAX:
            amin = sync_spectrum(graph, Pi, Delta, n)[0]
            if not amin > 0:
                raise ValueError(f"{law}: A = Pi + B Delta B^T has lambda_min = {amin:.4g} <= 0 on this disconnected "
                                 "graph, so the theorem does not apply: pass Pi > 0 (or join the components).")
    comps = graph.components()
    shown = "; ".join(str(c) for c in comps[:5]) + ("; ..." if len(comps) > 5 else "")
    warnings.warn(
        f"{law}: the graph has {len(comps)} components ({shown}). A = Pi + B Delta B^T > 0, so every agent "
        "still tracks q_d (the theorem and its rate hold), but agents in different components agree only "
        "through q_d: no edge synchronises their transients. Add edges joining them for synchronisation.",
        UserWarning, stacklevel=4,
    )


def _gain_min_eig(x) -> float:
    """Smallest entry (eigenvalue, for matrix gains) of a concrete gain."""
    a = np.asarray(x, dtype=float)
    return float(np.linalg.eigvalsh(a)[..., 0].min()) if a.ndim == 3 else float(a.min())


def sync_spectrum(graph, Pi, Delta, n: int) -> tuple[float, float]:
    """Extreme eigenvalues of ``A = blockdiag(Pi_i) + B Delta B^T`` (per dof ``A_d`` for diagonal gains)."""
    N, E = graph.num_agents, graph.num_edges
    t, h = np.asarray(graph.tail), np.asarray(graph.head)
    if np.ndim(Pi) == 3 or np.ndim(Delta) == 3:  # matrix gains couple the dofs: one dense (N n) x (N n) matrix
        ev = np.linalg.eigvalsh(sync_matrix(graph, Pi, Delta, n))
        return float(ev[0]), float(ev[-1])
    D = concrete_edge(Delta, E, n) if E else np.zeros((0, n))
    P = concrete_node(Pi, N, n)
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


def sync_matrix(graph, Pi, Delta, n: int) -> np.ndarray:
    """``A (x) I = blockdiag(Pi_i) + B Delta B^T`` as one dense ``(N n, N n)`` numpy matrix (concrete gains)."""
    N, E = graph.num_agents, graph.num_edges
    t, h = np.asarray(graph.tail), np.asarray(graph.head)
    A = np.zeros((N, n, N, n))
    A[np.arange(N), :, np.arange(N), :] = node_matrices(Pi, N, n)
    D = node_matrices(Delta, E, n) if E else np.zeros((0, n, n))
    for k in range(E):
        for a, b, sgn in ((t[k], t[k], 1), (h[k], h[k], 1), (t[k], h[k], -1), (h[k], t[k], -1)):
            A[a, :, b, :] += sgn * D[k]
    return A.reshape(N * n, N * n)
