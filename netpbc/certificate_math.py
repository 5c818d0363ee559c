"""The certificate's maths, shared by :func:`netpbc.certify` (saved points of a trajectory) and the
sweep's streaming metrics (every step): one implementation of each formula.

Pure functions. The accumulators (``accumulate_*``, ``rate_fit_*``) are JAX (``(B,)`` arrays; they
run inside a rollout's scan or, in :func:`netpbc.certify`, in a scan over the saved points);
:func:`mass_lambda` is JAX too; :func:`verdict`, :func:`bound_violation` and :func:`sample_verdict`
are host numpy. Quantities, per sample, with the reference storage :func:`storage_ref`
``S_ref = S(0)`` when ``S(0) > 0`` and ``1`` (absolute, in the storage's units) when the run starts
at the equilibrium (``S(0) = 0``):

* ``min_decay_rate = min_{k >= 1} -log(S(t_k)/S_ref) / (t_k - t_0)`` over points with
  ``S/S_ref > rtol``: ``S(t) <= S(0) e^{-beta t}`` at every point above that floor iff
  ``min_decay_rate >= beta``;
* ``max_increase = max_k [S(t_{k+1}) - S(t_k)] / S_ref`` (``<= 0`` when ``S`` never increases);
* ``rate_residual = max_k |dS/dt - closed form| / max_k |closed form|`` (``dS/dt`` by JVP);
* ``measured_rate`` (1/s): the least-squares slope of ``-log(S/S_ref)`` against ``t - t_0`` over
  the points with ``S/S_ref > floor`` (running Welford sums, :func:`rate_fit_update`);
* ``lambda_max(M)`` (:func:`mass_lambda`): exact, or a rigorous upper bound without LAPACK;
* the verdict (docs/THEORY.md, "Certificates and tight rates"): the sample finished,
  ``rate_residual <= rate_rtol``, and for an exponential guarantee
  ``min_decay_rate >= beta_tight (1 - rtol)``, for a non-increasing one ``max_increase <= rtol``;
  where an effect voids the theorem (``covered`` False, decided by
  :func:`netpbc.effects.certificate.coverage`) no rate is claimed and the test is
  ``max_increase <= rtol`` (:func:`sample_verdict`).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from .controllers.base import EXPONENTIAL, NON_INCREASING
from .models.base import lambda_max_upper


def storage_ref(S0):
    """``S_ref``: ``S(0)`` where positive, else 1 (a run that starts at the equilibrium); numpy in,
    numpy out, JAX in, JAX out."""
    if isinstance(S0, jax.Array):
        return jnp.where(S0 > 0, S0, jnp.ones_like(S0))
    S0 = np.asarray(S0, dtype=float)
    return np.where(S0 > 0, S0, 1.0)


def mass_lambda(model, q, exact: bool) -> jax.Array:
    """``lambda_max(M(q))`` of one agent (``q: (n,)``), a scalar.

    Args:
        model: the agent's model (``mass(q) -> (n, n)``).
        q: ``(n,)`` joint positions.
        exact: True: the largest eigenvalue (closed form for ``n <= 2``, a symmetric eigensolver
            above); False: for ``n >= 3`` the rigorous upper bound ``tr(M) tr(A^16)^(1/16)``,
            ``A = M / tr(M)`` (at most ``n^(1/16)`` times ``lambda_max``, no LAPACK call, what a
            rollout evaluates at every step); exact for ``n <= 2`` either way.
    """
    M = model.mass(q)
    if not exact or M.shape[-1] <= 2:
        return lambda_max_upper(M)
    return jnp.linalg.eigvalsh(0.5 * (M + M.T))[-1]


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


def rate_fit_init(S0):
    """The measured-rate fit at ``t_0`` from ``S(t_0): (B,)`` (no point folded in yet)."""
    z = jnp.zeros_like(S0)
    return S0, z, z, z, z, z


def rate_fit_update(c, elapsed, S, floor):
    """Fold ``(elapsed = t_k - t_0, S(t_k))`` into the least-squares fit of ``-log(S/S_ref)``
    (Welford's running means and co-moments; points with ``S/S_ref <= floor`` are left out)."""
    S0, n, mx, my, cxx, cxy = c
    rel = S / storage_ref(S0)
    w = (jnp.isfinite(rel) & (rel > floor)).astype(rel.dtype)
    x = jnp.broadcast_to(elapsed, rel.shape).astype(rel.dtype)
    y = jnp.log(jnp.where(w > 0, rel, 1.0))
    n1 = n + w
    inv = jnp.where(n1 > 0, w / jnp.where(n1 > 0, n1, 1.0), 0.0)
    dx, dy = x - mx, y - my
    mx1, my1 = mx + inv * dx, my + inv * dy
    return S0, n1, mx1, my1, cxx + w * dx * (x - mx1), cxy + w * dx * (y - my1)


def rate_fit_final(c):
    """``measured_rate (B,)`` (1/s): minus the fitted slope; NaN with fewer than two points."""
    _, n, _, _, cxx, cxy = c
    slope = cxy / jnp.where(cxx > 0, cxx, jnp.nan)
    return jnp.where(n >= 2, -slope, jnp.nan)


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


def sample_verdict(guarantee: str, ok, covered, beta_paper, beta_tight, acc: dict, rtol: float,
                   rate_rtol: float) -> dict:
    """The per-sample certificate, effects included: ``{"beta_paper", "beta_tight", "holds"}``
    (host numpy, ``(B,)``).

    ``acc`` is :func:`accumulate_final`'s output; ``covered (B,)`` says where the theorem still
    applies (None: everywhere). Covered samples get the law's rates and :func:`verdict`; the
    others no rate (NaN) and the test ``S`` non-increasing (``max_increase <= rtol``).
    """
    ok = np.asarray(ok, dtype=bool)
    B = ok.shape[0]
    beta_paper = np.broadcast_to(np.asarray(beta_paper, dtype=float), (B,))
    beta_tight = np.broadcast_to(np.asarray(beta_tight, dtype=float), (B,))
    holds = verdict(guarantee, ok, beta_tight, acc["min_decay_rate"], acc["max_increase"], acc["rate_residual"],
                    rtol, rate_rtol)
    if covered is not None:
        off = ~np.asarray(covered, dtype=bool)
        inc_ok = verdict(NON_INCREASING, ok, np.nan, acc["min_decay_rate"], acc["max_increase"], np.zeros(B), rtol,
                         rate_rtol)
        beta_paper = np.where(off, np.nan, beta_paper)
        beta_tight = np.where(off, np.nan, beta_tight)
        holds = np.where(off, inc_ok, holds)
    return {"beta_paper": beta_paper, "beta_tight": beta_tight, "holds": np.asarray(holds, dtype=bool)}


def bound_violation(guarantee: str, elapsed: np.ndarray, S: np.ndarray, beta) -> np.ndarray:
    """``max_t [S(t) - S(0) e^{-beta t}] / S_ref`` (exponential) or ``max_increase`` (non-increasing)
    for saved ``S: (T, B)`` at ``elapsed: (T,)``; ``<= 0`` where the bound holds exactly."""
    S = np.asarray(S, dtype=float)
    ref = storage_ref(S[0])
    if guarantee != EXPONENTIAL:
        return np.nanmax(np.diff(S, axis=0), axis=0) / ref if S.shape[0] > 1 else np.zeros(S.shape[1])
    bound = S[0][None] * np.exp(-np.asarray(beta, dtype=float)[None] * elapsed[:, None])
    return np.nanmax(S - bound, axis=0) / ref


def last_quarter_max(x: np.ndarray) -> np.ndarray:
    """``max x`` over the last quarter of the saved points (at least one), ``x: (T, B)`` to ``(B,)``."""
    x = np.asarray(x, dtype=float)
    T = x.shape[0]
    with np.errstate(invalid="ignore"):
        return np.nanmax(x[T - max(T // 4, 1):], axis=0)


def ultimate_storage(S: np.ndarray) -> np.ndarray:
    """A measurement, not a bound: ``max S / S_ref`` over the last quarter of the saved points
    (at least one), ``S: (T, B)`` to ``(B,)``."""
    S = np.asarray(S, dtype=float)
    with np.errstate(invalid="ignore"):
        return last_quarter_max(S) / storage_ref(S[0])


def tracking_error(err: np.ndarray) -> np.ndarray:
    """A measurement, not a bound: the tracking error ``max_{i,d} |q_i,d - q_d,d(t)|`` (``err:
    (T, B)``, rad or m, per saved point) at its largest over the last quarter of the run, ``(B,)``."""
    return last_quarter_max(err)
