"""The certificate's rate and violation maths, shared by :func:`netpbc.certify` (saved points of a
trajectory) and the sweep's streaming metric (every step): one implementation of each formula.

Pure functions. The accumulator (:func:`accumulate_init` / :func:`accumulate_update` /
:func:`accumulate_final`) is JAX (``(B,)`` arrays, runs inside a rollout's scan or over saved
points); :func:`verdict` and :func:`bound_violation` are host numpy. Quantities, per sample,
with ``S_ref = S(0)`` when ``S(0) > 0`` and ``1`` (absolute, in the storage's units) when the run
starts at the equilibrium (``S(0) = 0``):

* ``min_decay_rate = min_{k >= 1} -log(S(t_k)/S_ref) / (t_k - t_0)`` over points with
  ``S/S_ref > rtol``: ``S(t) <= S(0) e^{-beta t}`` at every point above that floor iff
  ``min_decay_rate >= beta``;
* ``max_increase = max_k [S(t_{k+1}) - S(t_k)] / S_ref`` (``<= 0`` when ``S`` never increases);
* ``rate_residual = max_k |dS/dt - closed form| / max_k |closed form|`` (``dS/dt`` by JVP);
* the verdict (docs/THEORY.md, "Certificates and tight rates"): the sample finished,
  ``rate_residual <= rate_rtol``, and for an exponential guarantee
  ``min_decay_rate >= beta_tight (1 - rtol)``, for a non-increasing one ``max_increase <= rtol``.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from .controllers.base import EXPONENTIAL


def storage_ref(S0):
    """``S(0)`` where positive, else 1 (a run that starts at the equilibrium)."""
    return jnp.where(S0 > 0, S0, jnp.ones_like(S0))


def accumulate_init(S0):
    """The accumulator at ``t_0`` from ``S(t_0): (B,)``."""
    z = jnp.zeros_like(S0)
    return S0, jnp.full_like(S0, jnp.inf), S0, jnp.full_like(S0, -jnp.inf), z, z


def accumulate_update(c, k, elapsed, S, dSdt, closed, rtol):
    """Fold in time point ``k`` (``elapsed = t_k - t_0``; ``S, dSdt, closed: (B,)``).

    Point ``k = 0`` may be folded in too (it only contributes the residual)."""
    S0, rmin, prev, maxinc, maxres, maxcl = c
    rel = S / storage_ref(S0)
    valid = (k >= 1) & jnp.isfinite(rel) & (rel > rtol)
    r = -jnp.log(jnp.where(valid, rel, 1.0)) / jnp.where(k >= 1, elapsed, 1.0)
    rmin = jnp.minimum(rmin, jnp.where(valid, r, jnp.inf))
    maxinc = jnp.where(k >= 1, jnp.maximum(maxinc, S - prev), maxinc)
    maxres = jnp.maximum(maxres, jnp.abs(dSdt - closed))
    maxcl = jnp.maximum(maxcl, jnp.abs(closed))
    return S0, rmin, S, maxinc, maxres, maxcl


def accumulate_final(c):
    """``{"min_decay_rate", "max_increase", "rate_residual", "S0"}``, each ``(B,)``."""
    S0, rmin, _, maxinc, maxres, maxcl = c
    return {
        "min_decay_rate": rmin,
        "max_increase": maxinc / storage_ref(S0),
        "rate_residual": maxres / jnp.where(maxcl > 0, maxcl, 1.0),
        "S0": S0,
    }


def verdict(guarantee: str, ok, beta_tight, min_decay_rate, max_increase, rate_residual, rtol: float,
            rate_rtol: float) -> np.ndarray:
    """``holds (B,)``: the module docstring's test (host numpy; NaN compares false)."""
    ok = np.asarray(ok, dtype=bool)
    with np.errstate(invalid="ignore"):
        resid_ok = np.asarray(rate_residual) <= rate_rtol
        if guarantee == EXPONENTIAL:
            decays = np.asarray(min_decay_rate) >= np.asarray(beta_tight) * (1.0 - rtol)
        else:
            decays = np.asarray(max_increase) <= rtol
    return ok & decays & resid_ok


def bound_violation(guarantee: str, elapsed: np.ndarray, S: np.ndarray, beta) -> np.ndarray:
    """``max_t [S(t) - S(0) e^{-beta t}] / S_ref`` (exponential) or ``max_increase`` (non-increasing)
    for saved ``S: (T, B)`` at ``elapsed: (T,)``; ``<= 0`` where the bound holds exactly."""
    S = np.asarray(S, dtype=float)
    ref = np.where(S[0] > 0, S[0], 1.0)
    if guarantee != EXPONENTIAL:
        return np.nanmax(np.diff(S, axis=0), axis=0) / ref if S.shape[0] > 1 else np.zeros(S.shape[1])
    bound = S[0][None] * np.exp(-np.asarray(beta, dtype=float)[None] * elapsed[:, None])
    return np.nanmax(S - bound, axis=0) / ref
