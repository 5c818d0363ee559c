"""Proposition 2 (paper Section 4.2): backstepping synchronized tracking.

Equation numbers are the paper's as compiled (docs/THEORY.md, "Proposition 2"). Corollary 1's
law plus the feed-forward term ``-(A (x) I) q~`` (eq. 35)::

    tau = M v_r' + C(q, v) v_r + g - f_p(q, v_r) - K s - (A (x) I) q~ + u,     A = Pi + B Delta B^T

Closed loop (eq. 36): ``q~' = -(A (x) I) q~ + s``, ``M s' + C s + K s + (A (x) I) q~ = u``.
Storage (eq. 37) ``S = 1/2 q~^T (A (x) I) q~ + 1/2 s^T M s`` with
``S' = -q~^T (A^2 (x) I) q~ - s^T K s`` (``u = 0``; eq. 40; ``K + D`` with linear joint dampers).
Rate (eq. 38) ``beta = k3/k2``, ``k2 = max{lmax(A), lmax(M)}``, ``k3 = min{lmin(A^2), lmin(K)}``;
tight, per block (the ``q~`` block is coupled through ``A``, the ``s`` blocks are per agent)::

    beta* = 2 min{ lmin(A), min_i lmin(K_i + D_i) / lmax(M_i) }

(docs/THEORY.md, "Certificates and tight rates"). With ``K = k M(q)`` (``netpbc.gains.InertiaScaled``)
``beta* = min{ 2 lmin(A), min_i 2 k_i + 2 lmin(D_i) / lmax(M_i) }`` (docs/THEORY.md, "Inertia-scaled
gains"); the paper's (38) then gives no rate (NaN).
"""

from __future__ import annotations

import numpy as np

from .base import Controller, damped_gain_min, kinetic_form, passive_power, register, weighted_square
from .inertia_scaled import damp, damping_power, damping_rates, equilibrium_spectrum, is_inertia_scaled
from .slotine_li_sync import SlotineLiSync, sync_matrix


@register
class BacksteppingSync(SlotineLiSync):
    """Proposition 2: backstepping synchronized tracking (same gains as :class:`SlotineLiSync`)."""

    name = "backstepping_sync"
    title = "Prop. 2: backstepping synchronization"

    def computed_torque(self, net, t, q, v, zeta):
        _, Aqt, vr, s, vr_dot = self._errors(net, t, q, v)
        a_r, f = damp(net, self.K, q, s, vr_dot, -Aqt)
        return a_r, vr, f, None

    def storage(self, net, t, q, v, zeta):
        qt, Aqt, _, s, _ = self._errors(net, t, q, v)
        return 0.5 * (qt * Aqt).reshape(-1, q.shape[-1]).sum(0) + kinetic_form(net, q, s)

    # the storage (37) holds q~ and s and so every gain: tuning decays it, not Cor. 1's cascade storage
    tuning_storage = Controller.tuning_storage

    def storage_rate(self, net, t, q, v, zeta):
        _, Aqt, vr, s, _ = self._errors(net, t, q, v)
        return -weighted_square(1.0, Aqt) - damping_power(net, self.K, q, s) + passive_power(net, q, v, vr, s)

    def block_rates(self, net, lam_bar):
        amin, amax = self.spectrum_A(net)
        beta_tight = np.minimum(2.0 * amin, damping_rates(net, self.K, lam_bar))
        if is_inertia_scaled(self.K):
            return {"beta_paper": np.full(lam_bar.shape[:1], np.nan), "beta_tight": beta_tight}
        kmin = damped_gain_min(net, self.K)
        beta_paper = min(amin**2, kmin.min()) / np.maximum(amax, lam_bar.max(axis=1))
        return {"beta_paper": beta_paper, "beta_tight": beta_tight}

    def equilibrium_spectrum(self, net):
        return equilibrium_spectrum(net, self.K, sync_matrix(net.graph, self.Pi, self.Delta, net.dim), coupled=True)
