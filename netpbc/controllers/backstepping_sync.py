"""Proposition 2 (paper Section 4.2): backstepping synchronized tracking.

Equation numbers are the paper's as compiled (older notes' in brackets, docs/THEORY.md#equation-numbers). Corollary 1's law plus
the feed-forward term ``-(A (x) I) q~`` (eq. 35)::

    tau = M v_r' + C(q, v) v_r + g - K s - (A (x) I) q~ + u,     A = Pi + B Delta B^T

Closed loop (eq. 36 [27]): ``q~' = -(A (x) I) q~ + s``, ``M s' + C s + K s + (A (x) I) q~ = u``.
Storage (eq. 37 [28]) ``S = 1/2 q~^T (A (x) I) q~ + 1/2 s^T M s`` with
``S' = -q~^T (A^2 (x) I) q~ - s^T K s`` (``u = 0``; eq. 40). Rate (eq. 38) ``beta = k3/k2``,
``k2 = max{lmax(A), lmax(M)}``, ``k3 = min{lmin(A^2), lmin(K)}``; tight
``beta* = 2 min{lmin(A), lmin(K)/lmax(M)}`` (docs/THEORY.md#prop-2-backstepping-synchronisation).
"""

from __future__ import annotations

import numpy as np

from .base import concrete_node, inverse_dynamics, kinetic_form, node, weighted_square
from .slotine_li_sync import SlotineLiSync


class BacksteppingSync(SlotineLiSync):
    """Proposition 2: backstepping synchronized tracking (same gains as :class:`SlotineLiSync`)."""

    name = "backstepping_sync"
    title = "Prop. 2: backstepping sync"

    def closed_loop(self, net, t, q, v, zeta):
        _, Aqt, vr, s, vr_dot = self._errors(net, t, q, v)
        return inverse_dynamics(net, q, v, vr_dot, vr) - node(self.K) * s - Aqt, None

    def computed_torque(self, net, t, q, v, zeta):
        _, Aqt, vr, s, vr_dot = self._errors(net, t, q, v)
        return vr_dot, vr, -node(self.K) * s - Aqt, None

    def storage(self, net, t, q, v, zeta):
        qt, Aqt, _, s, _ = self._errors(net, t, q, v)
        return 0.5 * (qt * Aqt).reshape(-1, q.shape[-1]).sum(0) + kinetic_form(net, q, s)

    def storage_rate(self, net, t, q, v, zeta):
        _, Aqt, _, s, _ = self._errors(net, t, q, v)
        return -weighted_square(1.0, Aqt) - weighted_square(node(self.K), s)

    def rates(self, net, lam_max_M):
        lam_max_M = np.asarray(lam_max_M, dtype=float)
        amin, amax = self.spectrum_A(net)
        kmin = concrete_node(self.K, net.num_agents, net.dim).min()
        beta_paper = min(amin**2, kmin) / np.maximum(amax, lam_max_M)
        beta_tight = 2.0 * np.minimum(amin, kmin / lam_max_M)
        return {"beta_paper": beta_paper, "beta_tight": beta_tight}
