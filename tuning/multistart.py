"""A global phase for multimodal costs (``tune(multistart=Multistart(S))``): a start design, its
costs in one vmapped program, and the cheapest point as the optimiser's start."""

from __future__ import annotations

import math
import warnings
from typing import Callable

import numpy as np

from .options import Multistart


def start_design(gains0: dict, box: dict, starts: int, start_range: float, seed: int) -> dict[str, np.ndarray]:
    """``{gain: (S, *shape)}``: the starting gains, then ``S - 1`` points of a scrambled Sobol design.

    Every scalar entry ``g0`` of every tuned gain is one coordinate of the design, drawn uniformly
    (Sobol, ``scipy.stats.qmc``, scrambled with ``seed``) in log-gain over
    ``[max(low, g0 / start_range), min(high, g0 * start_range)]`` (the bounds in force, ``box``),
    kept a relative ``1e-6`` (of the log-width) off each end so every point is strictly inside the
    box. Point 0 is ``gains0`` itself.
    """
    from scipy.stats import qmc

    keys = list(gains0)
    flat0 = [np.ravel(np.asarray(gains0[k], dtype=float)) for k in keys]
    l0 = np.log(np.concatenate(flat0))
    lo = np.concatenate([np.broadcast_to(np.asarray(box[k][0], dtype=float), np.shape(gains0[k])).ravel() for k in keys])
    hi = np.concatenate([np.broadcast_to(np.asarray(box[k][1], dtype=float), np.shape(gains0[k])).ravel() for k in keys])
    with np.errstate(divide="ignore"):
        a = np.maximum(np.where(lo > 0, np.log(np.where(lo > 0, lo, 1.0)), -np.inf), l0 - math.log(start_range))
        b = np.minimum(np.where(np.isfinite(hi), np.log(np.where(np.isfinite(hi), hi, 1.0)), np.inf), l0 + math.log(start_range))
    X = np.empty((starts, l0.size))
    X[0] = l0
    if starts > 1:
        with warnings.catch_warnings():  # "balance properties" of a Sobol sample size that is not a power of 2
            warnings.simplefilter("ignore", UserWarning)
            u = qmc.Sobol(l0.size, scramble=True, seed=seed).random(starts - 1)
        X[1:] = a + np.clip(u, 1e-6, 1 - 1e-6) * (b - a)
    cuts = np.cumsum([0] + [f.size for f in flat0])
    return {k: np.exp(X[:, cuts[i]:cuts[i + 1]]).reshape((starts,) + np.shape(gains0[k])) for i, k in enumerate(keys)}


def choose_start(gains0: dict, box: dict, ms: Multistart, costs: Callable[[dict], np.ndarray], dtype) -> tuple[dict, dict]:
    """``(design, start gains)``: the design's points and costs, and the point the optimiser starts from.

    Args:
        gains0: ``{gain: array}`` the starting gains (the design's point 0).
        box: ``{gain: (low, high)}`` the bounds in force.
        ms: the :class:`~tuning.options.Multistart` options.
        costs: ``{gain: (S, *shape)} -> (S,)`` the costs of the gain sets (one vmapped program).
        dtype: the working numpy dtype of the gains.

    Returns:
        ``{"cost": (S,), "gains": {gain: (S, *shape)}, "best": int}`` and the cheapest finite point's gains.
    """
    cand = start_design(gains0, box, int(ms.starts), float(ms.start_range), int(ms.seed))
    Jd = np.asarray(costs(cand), dtype=np.float64)
    b = int(np.argmin(np.where(np.isfinite(Jd), Jd, np.inf)))
    design = {"cost": Jd, "gains": {k: cand[k].astype(dtype) for k in gains0}, "best": b}
    start = {k: design["gains"][k][b] for k in gains0} if b else gains0
    return design, start
