"""The shared certificate maths (netpbc.certificate_math) against closed forms.

``S(t) = S0 exp(-r t)`` sampled exactly: the accumulator's minimum decay rate is ``r``, its
largest step "increase" the last (negative) step; the verdict and the violation follow the
definitions of docs/THEORY.md ("What certify checks").
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from netpbc import certificate_math as cm
from netpbc.controllers import EXPONENTIAL, NON_INCREASING


def run(t, S, dS, closed, rtol=1e-6):
    c = cm.accumulate_init(jnp.asarray(S[0]))
    for k in range(len(t)):
        c = cm.accumulate_update(c, jnp.asarray(k), jnp.asarray(t[k] - t[0]), jnp.asarray(S[k]), jnp.asarray(dS[k]),
                                 jnp.asarray(closed[k]), rtol)
    return {k: np.asarray(v) for k, v in cm.accumulate_final(c).items()}


def test_exponential_storage_gives_its_rate_and_holds_exactly_at_it():
    t = np.linspace(0.0, 2.0, 41)
    r = np.array([3.0, 5.0])
    S = 2.0 * np.exp(-r[None] * t[:, None])  # (T, B)
    dS = -r * S
    out = run(t, S, dS, dS)
    np.testing.assert_allclose(out["min_decay_rate"], r, rtol=1e-12)
    # the largest step change of a decaying exponential is its last: e^{-r t_{T-1}} (e^{-r h} - 1)
    np.testing.assert_allclose(out["max_increase"], np.exp(-r * 1.95) * np.expm1(-r * 0.05), rtol=1e-10)
    assert np.all(out["rate_residual"] == 0)
    ok = np.array([True, True])
    holds = cm.verdict(EXPONENTIAL, ok, np.array([3.0, 5.0 * (1 + 1e-3)]), out["min_decay_rate"], out["max_increase"],
                       out["rate_residual"], 1e-6, 1e-8)
    assert holds.tolist() == [True, False]
    viol = cm.bound_violation(EXPONENTIAL, t, S, np.array([3.0, 6.0]))
    want = np.max(np.exp(-5.0 * t) - np.exp(-6.0 * t))  # relative to S(0)
    np.testing.assert_allclose(viol, [0.0, want], atol=1e-15)


def test_equilibrium_and_non_increasing_verdicts():
    t = np.linspace(0.0, 1.0, 11)
    S = np.zeros((11, 2))
    S[:, 1] = 1e-30 * np.arange(11)  # round-off above zero, far below rtol in absolute terms
    out = run(t, S, np.zeros_like(S), np.zeros_like(S))
    assert np.all(np.isinf(out["min_decay_rate"]))  # no point above the floor
    for g in (EXPONENTIAL, NON_INCREASING):
        assert cm.verdict(g, [True, True], np.array([7.0, 7.0]), out["min_decay_rate"], out["max_increase"],
                          out["rate_residual"], 1e-6, 1e-8).all()
    bump = np.exp(-t)[:, None].repeat(2, 1)
    bump[5, 1] += 0.1  # S increases once, by about 5 % of S(0)
    out = run(t, bump, -bump, -bump)
    holds = cm.verdict(NON_INCREASING, [True, False], np.full(2, np.nan), out["min_decay_rate"], out["max_increase"],
                       out["rate_residual"], 1e-6, 1e-8)
    assert holds.tolist() == [True, False]
    np.testing.assert_allclose(cm.bound_violation(NON_INCREASING, t, bump, np.nan)[1],
                               bump[5, 1] - bump[4, 1], rtol=1e-12)


def test_accumulator_is_jittable_and_matches_eager():
    t = jnp.linspace(0.0, 1.0, 6)
    S = jnp.exp(-2.0 * t)[:, None]

    @jax.jit
    def f(S):
        c = cm.accumulate_init(S[0])

        def step(c, xs):
            k, e, s = xs
            return cm.accumulate_update(c, k, e, s, -2 * s, -2 * s, 1e-6), None

        c, _ = jax.lax.scan(step, c, (jnp.arange(6), t, S))
        return cm.accumulate_final(c)["min_decay_rate"]

    assert float(f(S)[0]) == pytest.approx(2.0, rel=1e-12)


def test_storage_ref_rate_fit_and_mass_lambda_against_references():
    """S_ref (numpy and JAX alike), the streaming measured-rate fit against numpy's polyfit (with a
    point below the floor left out, and a run that starts at S(0) = 0 fitted in absolute terms),
    and lambda_max(M) exact against eigvalsh, bounded within n^(1/16) above it."""
    S0 = np.array([2.0, 0.0, -1e-30])
    np.testing.assert_array_equal(cm.storage_ref(S0), [2.0, 1.0, 1.0])
    np.testing.assert_array_equal(np.asarray(cm.storage_ref(jnp.asarray(S0))), [2.0, 1.0, 1.0])

    t = np.linspace(0.0, 1.5, 31)
    rng = np.random.default_rng(0)
    y = -3.0 * t + 0.01 * rng.normal(size=t.size)
    S = np.stack([2.0 * np.exp(y), np.r_[0.0, 0.5 * np.exp(y[1:])]], axis=1)  # (T, 2); sample 1 has S(0) = 0
    S[7, 0] = 1e-40  # below the floor: left out of the fit
    c = cm.rate_fit_init(jnp.asarray(S[0]))
    for k in range(t.size):
        c = cm.rate_fit_update(c, jnp.asarray(t[k]), jnp.asarray(S[k]), 1e-20)
    got = np.asarray(cm.rate_fit_final(c))
    keep = np.arange(t.size) != 7
    want0 = -np.polyfit(t[keep], np.log(S[keep, 0] / 2.0), 1)[0]
    want1 = -np.polyfit(t[1:], np.log(S[1:, 1]), 1)[0]  # S_ref = 1: S(0) = 0 is below the floor
    np.testing.assert_allclose(got, [want0, want1], rtol=1e-10)

    A = rng.normal(size=(3, 3))
    M = A @ A.T + np.eye(3)

    class Model:
        def mass(self, q):
            return jnp.asarray(M) * (1.0 + 0.0 * q[0])

    lam = np.linalg.eigvalsh(M)[-1]
    q = jnp.zeros(3)
    assert float(cm.mass_lambda(Model(), q, exact=True)) == pytest.approx(lam, rel=1e-12)
    bound = float(cm.mass_lambda(Model(), q, exact=False))
    assert lam * (1 - 1e-12) <= bound <= lam * 3 ** (1 / 16) * (1 + 1e-12)


def test_sample_verdict_claims_no_rate_where_not_covered():
    """Covered samples keep the law's rates and verdict; the others get NaN rates and the
    non-increasing test, whatever their residual."""
    acc = {"min_decay_rate": np.array([5.0, 1.0, 1.0]), "max_increase": np.array([-1.0, -1.0, 0.1]),
           "rate_residual": np.array([0.0, 0.5, 0.5])}
    v = cm.sample_verdict(EXPONENTIAL, [True, True, True], np.array([True, False, False]), 2.0, 4.0, acc, 1e-6, 1e-8)
    assert v["holds"].tolist() == [True, True, False]
    np.testing.assert_array_equal(v["beta_tight"], [4.0, np.nan, np.nan])
    np.testing.assert_array_equal(v["beta_paper"], [2.0, np.nan, np.nan])
    nominal = cm.sample_verdict(EXPONENTIAL, [True, True, True], None, 2.0, 4.0, acc, 1e-6, 1e-8)
    assert nominal["holds"].tolist() == [True, False, False] and np.all(nominal["beta_tight"] == 4.0)
    np.testing.assert_allclose(cm.ultimate_storage(np.array([[2.0], [1.0], [0.5], [0.4], [0.3], [0.2], [0.1], [0.3]])),
                               [0.15])
