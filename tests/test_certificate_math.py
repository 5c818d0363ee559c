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
