"""The rollout state: the one PyTree every layer above the laws passes around.

Below the laws (:mod:`netpbc.controllers`) so that laws, the closed loop (:mod:`netpbc.network`),
effects, steppers and the rollout all share it without importing one another.
"""

from __future__ import annotations

from typing import NamedTuple

import jax


class State(NamedTuple):
    """The rollout state, batch axis last.

    Attributes:
        q: positions ``(N, n, B)`` (rad or m).
        v: velocities ``(N, n, B)`` (rad/s or m/s).
        zeta: edge state ``(E, n, B)`` (``zeta`` or Arcak's ``z``), or None.
        xi: the law's agent state ``(N, p, B)``, e.g. the adaptive laws' parameter estimate
            ``theta_hat`` (:class:`~netpbc.controllers.AdaptiveSlotineLiSync`), or None (default:
            laws without one, :attr:`Controller.has_agent_state` False). Its rate comes from the
            law's :meth:`Controller.agent_state_rate`; steppers, the rollout and certify carry it
            as any other leaf.
    """

    q: jax.Array
    v: jax.Array
    zeta: jax.Array | None
    xi: jax.Array | None = None
