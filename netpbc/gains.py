"""Gains shaped by the model: :class:`InertiaScaled` and :func:`suggest`.

With one constant ``K`` on every joint the fastest closed-loop rate of Cor. 1 / Prop. 2 is ``K``
over the lightest inertia (a 7-joint arm's wrist: 1e4-1e5 1/s at ``K = 12``, an RK4 step of
1e-4-1e-5 s). The damping gain ``K(q) = k M(q)`` makes the ``s`` block decay at ``k`` on every
joint: Cor. 1's storage ``S = 1/2 s^T M s`` obeys ``dS/dt = -2 k S`` exactly (docs/THEORY.md,
"Inertia-scaled gains")::

    import netpbc as npc
    law = npc.controllers.SlotineLiSync(Pi=3.5, Delta=1.0, K=npc.gains.InertiaScaled(12.0))
    s = npc.gains.suggest(model, rate=20.0, graph=npc.Graph.ring(6))   # gains for a target rate
    s.controller, s.rate, s.dt_max

In a scenario file: ``K = { inertia_scaled = 12.0 }``.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np
import scipy.optimize as so

from .controllers.base import Controller, law_class
from .controllers.inertia_scaled import InertiaScaled, is_inertia_scaled
from .graph import Graph
from .network import Network
from .stability import rk4_dt_limit

__all__ = ["InertiaScaled", "Suggestion", "is_inertia_scaled", "suggest"]

#: the paper's Section 5 proportions ``Pi : Delta : K = 3.5 : 1 : 12``, kept by :func:`suggest`
PAPER_RATIO = {"Pi": 3.5 / 12.0, "Delta": 1.0 / 12.0}


class Suggestion(NamedTuple):
    """What :func:`suggest` returns.

    Attributes:
        controller: the law with the suggested gains (``K = InertiaScaled(k)``).
        gains: ``{"Pi", "Delta", "k"}`` (1/s).
        rate: the fastest closed-loop rate ``max |lambda|`` (1/s) of the linearization at the equilibrium.
        dt_max: the largest stable RK4 step (s) for it (:func:`netpbc.stability.rk4_dt_limit`).
        eigenvalues: that linearization's eigenvalues, ``(2 N n,)`` complex (1/s).
    """

    controller: Controller
    gains: dict
    rate: float
    dt_max: float
    eigenvalues: np.ndarray


def suggest(model: Any, rate: float, law: Any = "slotine_li_sync", graph: Graph | None = None,
            reference: Any = 0.0) -> Suggestion:
    """Gains for ``model`` whose closed loop's fastest rate is ``rate`` (1/s).

    Which gains: the damping ``K = InertiaScaled(k)`` (so no light link makes the loop stiff) and
    ``Pi``, ``Delta`` in the paper's Section 5 proportions to ``k`` (``Pi = 3.5/12 k``,
    ``Delta = 1/12 k``), with ``Delta`` lowered where needed so that ``lambda_max(A) <= k/2``
    (``A = Pi + B Delta B^T``: the tracking block is then never the fastest). Why: the ``s`` block's
    eigenvalues are ``-k`` for Cor. 1 (``q~`` block: ``-eig(A)``), so ``k = rate`` exactly; Prop. 2's
    feed-forward ``-A q~`` couples the blocks through ``M^{-1}`` (roots of
    ``lambda^2 + (a + k) lambda + a k + a mu``, ``mu`` an eigenvalue of ``M^{-1}``), so ``k`` is found by
    a root search on the closed-form spectrum. The result's ``rate`` and ``dt_max`` (the RK4 step
    it allows; ``dt_max ~ 2.785 / rate`` for real eigenvalues) are computed from the linearization at
    the equilibrium ``(q_d(0), q_d'(0))`` (:meth:`Controller.equilibrium_spectrum`).

    Args:
        model: the agent model (a netpbc model, e.g. ``netpbc.models.from_mjcf(...)``).
        rate: the target fastest rate (1/s), positive.
        law: a law name or class that accepts an inertia-scaled ``K`` (``inertia_gains``).
        graph: the network's graph (default one agent, no edges).
        reference: the reference ``q_d`` (anything :class:`~netpbc.Network` takes).

    Returns:
        A :class:`Suggestion`.
    """
    rate = float(rate)
    if not np.isfinite(rate) or rate <= 0:
        raise ValueError(f"suggest: rate must be a positive finite rate in 1/s, got {rate!r}.")
    cls = law_class(law) if isinstance(law, str) else law
    if "K" not in getattr(cls, "inertia_gains", ()):
        raise ValueError(f"suggest: {getattr(cls, '__name__', cls)!r} takes no inertia-scaled K (its inertia_gains are "
                         f"{list(getattr(cls, 'inertia_gains', ()))}); pass a law that damps s, e.g. 'slotine_li_sync'.")
    graph = Graph(1) if graph is None else graph
    L1 = 0.0
    if graph.num_edges:
        B = np.asarray(graph.incidence(), dtype=float)
        L1 = float(np.linalg.eigvalsh(B @ B.T)[-1])

    def build(k: float):
        pi = PAPER_RATIO["Pi"] * k
        delta = PAPER_RATIO["Delta"] * k if L1 == 0 else min(PAPER_RATIO["Delta"] * k, (0.5 * k - pi) / L1)
        c = cls(Pi=pi, Delta=delta, K=InertiaScaled(k))
        net = Network(graph, model, c, reference)
        lam = c.equilibrium_spectrum(net)
        if lam is None:
            raise ValueError(f"suggest: {cls.__name__} gives no closed-form spectrum for this model (a model with "
                             "passive forces): pick k by netpbc.stability.max_stable_dt instead.")
        return c, {"Pi": pi, "Delta": delta, "k": k}, np.asarray(lam)

    def fastest(k):
        return float(np.abs(build(k)[2]).max())

    k, f0 = rate, fastest(rate)
    if abs(f0 - rate) > 1e-12 * rate:  # Prop. 2: the coupling moves the spectrum off k; it grows with k
        lo, hi = (rate * 1e-6, rate) if f0 > rate else (rate, rate)
        while f0 < rate and fastest(hi) < rate and hi < 1e6 * rate:
            hi *= 2.0
        if fastest(lo) >= rate or fastest(hi) < rate:
            raise ValueError(f"suggest: no k gives a fastest rate of {rate:g} 1/s for {cls.__name__} on this model "
                             "(the feed-forward through M^{-1} dominates); ask for another rate.")
        k = so.brentq(lambda x: fastest(x) - rate, lo, hi, xtol=1e-13 * rate, rtol=1e-15)
    c, gains, lam = build(k)
    return Suggestion(c, gains, float(np.abs(lam).max()), float(rk4_dt_limit(lam)), lam)
