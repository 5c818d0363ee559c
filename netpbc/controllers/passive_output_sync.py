"""Corollary 1 / Proposition 2 closed by the paper's passive output feedback ``u = -alpha(s)``.

The fifth law, written against :class:`~netpbc.controllers.base.Controller` as docs/EXTENDING.md
explains. Corollary 1 ends: "by taking ``u = alpha(s)`` with a passive map ``alpha``, ``s -> 0``
and ``q~ -> 0``" (the sign is the feedback's: ``u = -alpha(s)`` with ``s^T alpha(s) >= 0``). Here
``alpha`` is a static, bounded, strictly passive map per agent and dof::

    alpha_i(s_i) = Gamma_i tanh(s_i)            (elementwise; s^T alpha(s) >= 0, = 0 only at s = 0)
    tau = M v_r' + C(q, v) v_r + g - f_p(q, v_r) - K s - alpha(s)             (backstepping=False)
    tau = ... - (A (x) I) q~                                                   (backstepping=True)

with ``v_r``, ``s``, ``A = Pi + B Delta B^T`` of Corollary 1. The bounded term adds damping near
``s = 0`` (slope ``Gamma``) without adding torque for large ``s`` (at most ``Gamma``).

Closed loop: ``M s' + C s + K s + alpha(s) = 0`` (Cor. 1; Prop. 2 adds ``+ (A (x) I) q~``).
Storage: Cor. 1's ``S_s = 1/2 s^T M s`` or Prop. 2's ``S = 1/2 q~^T (A (x) I) q~ + S_s``, with::

    S_s' = -s^T K s - s^T alpha(s)        (Prop. 2: also - |A q~|^2)

Since ``s^T alpha(s) >= 0`` the parent laws' tight rates hold unchanged (``tanh(x)/x <= 1`` gives
no uniform extra rate): ``beta* = min_i 2 lmin(K_i + D_i) / lmax(M_i)`` (Cor. 1) and
``2 min{lmin(A), ...}`` (Prop. 2); docs/THEORY.md, "Certificates and tight rates".
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .base import gain_max, node, passive_power, register, weighted_square
from .inertia_scaled import damping_power
from .backstepping_sync import BacksteppingSync
from .slotine_li_sync import SlotineLiSync


@register
class PassiveOutputSync(SlotineLiSync):
    """Cor. 1 (or Prop. 2) with the passive output feedback ``u = -Gamma tanh(s)``.

    Args:
        Pi, Delta, K: as :class:`SlotineLiSync` (``Pi``, ``K`` may be ``(N, n, n)`` matrices).
        Gamma: bound of the passive feedback ``alpha(s) = Gamma tanh(s)`` (N or N m):
            scalar, ``(N,)`` or ``(N, n)``.
        backstepping: add Prop. 2's feed-forward ``-(A (x) I) q~`` and certify its storage
            (static: changes the compiled program).
    """

    Gamma: jax.Array
    backstepping: bool = eqx.field(static=True)

    name = "passive_output_sync"
    title = "Cor. 1 with passive output feedback"
    node_gains = ("Pi", "K", "Gamma")
    reference_gains = {"Pi": 3.5, "Delta": 1.0, "K": 12.0, "Gamma": 2.0}
    options = {"backstepping": bool}

    def __init__(self, Pi=3.5, Delta=1.0, K=12.0, Gamma=2.0, backstepping: bool = False):
        self._set_gains(Pi=Pi, Delta=Delta, K=K, Gamma=Gamma)
        self.backstepping = bool(backstepping)

    def is_affine(self) -> bool:
        return False  # tanh: no transition-matrix rollout on linear agents

    def alpha(self, s: jax.Array) -> jax.Array:
        """The passive map ``alpha(s) = Gamma tanh(s)``, ``(N, n, B)``."""
        return node(self.Gamma) * jnp.tanh(s)

    def computed_torque(self, net, t, q, v, zeta):
        a_r, w, f, _ = super().computed_torque(net, t, q, v, zeta)  # Cor. 1: f = -K s
        _, Aqt, _, s, _ = self._errors(net, t, q, v)
        f = f - self.alpha(s)
        return a_r, w, (f - Aqt if self.backstepping else f), None

    def storage(self, net, t, q, v, zeta):
        if self.backstepping:
            return BacksteppingSync.storage(self, net, t, q, v, zeta)
        return super().storage(net, t, q, v, zeta)

    def tuning_storage(self, net, t, q, v, zeta):
        """Prop. 2's storage with ``backstepping=True``; else Cor. 1's cascade storage
        (:meth:`SlotineLiSync.tuning_storage`), which depends on ``Pi`` and ``Delta`` too."""
        if self.backstepping:
            return BacksteppingSync.storage(self, net, t, q, v, zeta)
        return super().tuning_storage(net, t, q, v, zeta)

    def storage_rate(self, net, t, q, v, zeta):
        _, Aqt, vr, s, _ = self._errors(net, t, q, v)
        rate = -damping_power(net, self.K, q, s) - (s * self.alpha(s)).reshape(-1, q.shape[-1]).sum(0)
        rate = rate + passive_power(net, q, v, vr, s)
        return rate - weighted_square(1.0, Aqt) if self.backstepping else rate

    def block_rates(self, net, lam_bar):
        if self.backstepping:
            return BacksteppingSync.block_rates(self, net, lam_bar)
        return super().block_rates(net, lam_bar)

    def fastest_rate(self, net, m, L1):
        return super().fastest_rate(net, m, L1) + gain_max(self.Gamma) / m

    def gain_caps(self, net, r, m, L1):
        caps = super().gain_caps(net, r, m, L1)
        return {**caps, "K": caps["K"] / 2, "Gamma": r * m / 4 if np.isfinite(r) else np.inf}



