"""models.base.solve_spd (the LAPACK-free Cholesky of every model's forward dynamics) against
numpy.linalg.solve, on both of its paths (entry by entry up to n = 12, rank-one updates above),
vmapped over a batch, and a non-positive-definite matrix giving NaN instead of an exception."""

from __future__ import annotations

import jax
import numpy as np
import pytest

from netpbc.models import solve_spd


@pytest.mark.parametrize("n", [2, 7, 13])
def test_solve_spd_matches_numpy_vmapped(n):
    rng = np.random.default_rng(n)
    G = rng.normal(size=(5, n, n))
    M = G @ G.transpose(0, 2, 1) + 0.1 * np.eye(n)  # SPD, condition numbers up to ~1e3
    b = rng.normal(size=(5, n))
    x = np.asarray(jax.jit(jax.vmap(solve_spd))(M, b))
    ref = np.linalg.solve(M, b[..., None])[..., 0]
    np.testing.assert_allclose(x, ref, rtol=1e-9, atol=1e-9 * np.abs(ref).max())


def test_solve_spd_not_positive_definite_is_nan():
    M = np.diag([1.0, -2.0, 3.0, 4.0])
    assert np.isnan(np.asarray(solve_spd(M, np.ones(4)))).any()
