"""Adaptive Proposition 2: backstepping synchronized tracking with the inertial parameters estimated.

Proposition 2's law (:class:`~netpbc.controllers.BacksteppingSync`) with ``M a_r + C v_r + g``
replaced by ``Y(q, v, v_r, a_r) theta_hat`` and the estimate updated as in the adaptive Cor. 1
(:class:`~netpbc.controllers.AdaptiveSlotineLiSync`, whose agent state, gains and initial estimate
it shares)::

    tau_i = Y_i theta_hat_i - f_p(q_i, v_r,i) - K_i s_i - ((A (x) I) q~)_i,     theta_hat_i' = -Gamma_i Y_i^T s_i

Closed loop: ``q~' = -(A (x) I) q~ + s``, ``M s' + C s + K s + (A (x) I) q~ = Y theta~``. Storage
(Prop. 2's eq. 37 with the parameter error, the plant's mass matrix)::

    S = 1/2 q~^T (A (x) I) q~ + 1/2 s^T M s + 1/2 sum_i theta~_i^T Gamma_i^-1 theta~_i,
    S' = -|(A (x) I) q~|^2 - s^T (K + D) s <= 0

non-increasing; ``q~ -> 0`` and ``s -> 0`` by Barbalat (``S'`` is uniformly continuous along the
bounded solution). No exponential rate without persistent excitation (docs/THEORY.md, "Adaptive laws").
"""

from __future__ import annotations

from .adaptive_slotine_li_sync import AdaptiveSlotineLiSync, plant_model, with_model
from .base import kinetic_form, node_quadratic, passive_power, register, weighted_square


@register
class AdaptiveBacksteppingSync(AdaptiveSlotineLiSync):
    """Adaptive Proposition 2 (same gains, ``Gamma`` and ``theta0`` as :class:`AdaptiveSlotineLiSync`)."""

    name = "adaptive_backstepping_sync"
    title = "Adaptive Prop. 2: backstepping synchronization, estimated parameters"

    def feedback(self, Aqt, s):
        """Prop. 2's ``-K s - (A (x) I) q~``, ``(N, n, B)`` (the estimate's torque is added to it)."""
        return super().feedback(Aqt, s) - Aqt

    def law_storage(self, net, t, q, v, zeta):
        """Prop. 2's ``1/2 q~^T (A (x) I) q~ + 1/2 s^T M s`` with the plant's mass matrix, ``(B,)``."""
        qt, Aqt, _, s, _ = self._errors(net, t, q, v)
        return 0.5 * (qt * Aqt).reshape(-1, q.shape[-1]).sum(0) + kinetic_form(with_model(net, plant_model(net)), q, s)

    def storage_rate(self, net, t, q, v, zeta):
        """``dS/dt = -|(A (x) I) q~|^2 - s^T K s + s^T [f_p(q, v) - f_p(q, v_r)]``."""
        _, Aqt, vr, s, _ = self._errors(net, t, q, v)
        return (-weighted_square(1.0, Aqt) - node_quadratic(self.K, s)
                + passive_power(with_model(net, plant_model(net)), q, v, vr, s))

    def tuning_storage(self, net, t, q, v, zeta):
        """The storage itself (it holds ``q~``, ``s`` and the parameter error: every gain), ``(B,)``."""
        return self.storage(net, t, q, v, zeta)
