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
    """

    q: jax.Array
    v: jax.Array
    zeta: jax.Array | None
