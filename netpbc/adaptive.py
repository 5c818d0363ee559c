"""Adaptive and implicit integration with diffrax (:class:`netpbc.steppers.Diffrax`).

``simulate(..., method="tsit5" | "dopri5" | "dopri8", rtol=..., atol=...)`` (or
``method=netpbc.steppers.Diffrax(diffrax.Tsit5(), rtol, atol)``) integrates the closed loop
(:meth:`Network.vector_field`, batch axis last) with a diffrax Runge-Kutta pair and a PID
step-size controller: one ``diffeqsolve`` over the whole horizon, the states at
``t0 + j h`` (``h = save_every * dt``) taken from the pair's own dense output, so no step is cut
to land on a saved point (``Diffrax(one_solve=False)``: one solve per saved block instead, the
step size and the solver's state carried from block to block; the default for implicit solvers).
Sharing one step size over the batch keeps every solver operation a wide vector operation
(the layout XLA runs best); its cost is that the stiffest sample sets the step for all. When
a sample fails in the shared solve (a divergent sample drives the step to zero, or
``max_steps`` is reached), the batch is solved again sample by sample (``vmap``, inside the
same jitted program through ``lax.cond``), so a divergent sample is flagged in ``status`` and
never costs the others their result.

``method="kvaerno5"``: diffrax's implicit ESDIRK ``Kvaerno5`` (L-stable, order 5), solved
per sample. A stiff closed loop (a light wrist under a large gain: fastest linearized rate
``|lambda|`` of 1e4 1/s or more) limits RK4 to ``dt < 2.785 / |lambda|``; Kvaerno5's step is
set by the tolerance alone. See ``benchmarks/stiff.py`` for cost against RK4.
"""

from __future__ import annotations

from .steppers import ADAPTIVE as SOLVERS  # noqa: F401  (the adaptive method names)
from .steppers import Diffrax, diffrax_solver  # noqa: F401
