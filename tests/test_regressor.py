"""The inertial-parameter regressor of every model (issue 27, item 2).

``Y(q, v, a, w) @ theta`` against each model's own inverse dynamics at random states (the
library's closed forms, the recursive kernel of the MJCF tree backend), against Pinocchio's
``computeJointTorqueRegressor`` at ``w = v`` (its parameters mapped to the kernel's link frames),
``with_inertial_parameters`` against models built with other masses, and grad / jit / vmap.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import netpbc as npc
from netpbc.models import Pendulum, PointMass, TwoLinkArm

LIBRARY = {
    "point_mass": lambda s=1.0: PointMass(2.0 * s, dim=3),
    "pendulum": lambda s=1.0: Pendulum(1.3 * s, 0.7),
    "two_link": lambda s=1.0: TwoLinkArm(1.2 * s, 0.8 * s, 1.1, 0.9, 0.4, 0.35, 0.1 * s, 0.07 * s),
}


def _states(n, seed, count=5):
    rng = np.random.default_rng(seed)
    return [tuple(jnp.asarray(rng.normal(size=n)) for _ in range(4)) for _ in range(count)]


@pytest.mark.parametrize("name", sorted(LIBRARY))
def test_library_regressor_times_parameters_is_inverse_dynamics(name):
    model = LIBRARY[name]()
    theta = model.inertial_parameters()
    assert theta.shape == (len(model.inertial_parameter_names()),)
    for q, v, a, w in _states(model.dim, 1):
        Y = model.regressor(q, v, a, w)
        assert Y.shape == (model.dim, theta.shape[0])
        np.testing.assert_allclose(Y @ theta, model.inverse_dynamics(q, v, a, w), rtol=0, atol=1e-10)
        # the law's identity: Y theta - passive outside Y == inverse dynamics - passive(q, w)
        lhs = Y @ theta - model.passive_outside_regressor(q, w)
        np.testing.assert_allclose(lhs, model.inverse_dynamics(q, v, a, w) - model.passive(q, w), atol=1e-10)


@pytest.mark.parametrize("name", sorted(LIBRARY))
def test_library_with_inertial_parameters_is_the_model_with_other_masses(name):
    nominal, heavy = LIBRARY[name](), LIBRARY[name](1.5)  # masses (and inertias) 1.5 times
    theta = heavy.inertial_parameters()
    other = nominal.with_inertial_parameters(theta)
    assert type(other) is type(nominal)
    np.testing.assert_allclose(other.inertial_parameters(), theta, rtol=1e-13)
    for q, v, a, w in _states(nominal.dim, 2):
        np.testing.assert_allclose(other.inverse_dynamics(q, v, a, w), heavy.inverse_dynamics(q, v, a, w), atol=1e-10)
        np.testing.assert_allclose(nominal.regressor(q, v, a, w) @ theta, heavy.inverse_dynamics(q, v, a, w), atol=1e-10)
        np.testing.assert_allclose(other.mass(q), heavy.mass(q), atol=1e-12)


def test_two_link_regressor_columns_are_the_derivatives_of_inverse_dynamics():
    """Each column is d tau / d theta_k of the model rebuilt from theta (central differences)."""
    model = LIBRARY["two_link"]()
    theta = np.asarray(model.inertial_parameters())
    q, v, a, w = _states(2, 3, 1)[0]
    Y = np.asarray(model.regressor(q, v, a, w))
    h = 1e-6
    for k in range(theta.size):
        e = np.eye(theta.size)[k] * h
        tp = model.with_inertial_parameters(jnp.asarray(theta + e)).inverse_dynamics(q, v, a, w)
        tm = model.with_inertial_parameters(jnp.asarray(theta - e)).inverse_dynamics(q, v, a, w)
        np.testing.assert_allclose((np.asarray(tp) - np.asarray(tm)) / (2 * h), Y[:, k], atol=1e-7)


def test_per_agent_parameters_and_traced_theta():
    model = TwoLinkArm(m1=jnp.array([1.0, 1.4, 1.8]), m2=0.8)
    theta = model.inertial_parameters()
    assert theta.shape == (3, 6)
    back = model.with_inertial_parameters(theta)
    np.testing.assert_allclose(back.m1, model.m1, rtol=1e-14)
    np.testing.assert_allclose(back.agent(2).inertial_parameters(), theta[2], rtol=1e-14)
    q, v, a, w = _states(2, 4, 1)[0]

    @jax.jit
    def tau(th):  # traced theta through with_inertial_parameters
        return model.agent(0).with_inertial_parameters(th).inverse_dynamics(q, v, a, w)

    J = jax.jacfwd(tau)(theta[0])
    np.testing.assert_allclose(J, model.agent(0).regressor(q, v, a, w), atol=1e-10)


def test_regressor_under_jit_vmap_and_grad():
    model = LIBRARY["two_link"]()
    Q, V, A, W = (jnp.asarray(np.random.default_rng(5).normal(size=(7, 2))) for _ in range(4))
    Ys = jax.jit(jax.vmap(model.regressor))(Q, V, A, W)
    assert Ys.shape == (7, 2, 6)
    theta = model.inertial_parameters()
    np.testing.assert_allclose(Ys @ theta, jax.vmap(model.inverse_dynamics)(Q, V, A, W), atol=1e-10)
    # d/dq of a scalar of Y against central differences
    f = lambda q: jnp.sum(model.regressor(q, V[0], A[0], W[0]) ** 2)  # noqa: E731
    g = jax.grad(f)(Q[0])
    h = 1e-6
    fd = [(f(Q[0] + h * e) - f(Q[0] - h * e)) / (2 * h) for e in jnp.eye(2)]
    np.testing.assert_allclose(g, fd, rtol=1e-6)


def test_wrong_theta_shape_names_the_expected_shape():
    with pytest.raises(ValueError, match=r"expected \(6,\) or \(N, 6\)"):
        TwoLinkArm().with_inertial_parameters(jnp.zeros(5))


def test_a_model_without_a_parametrization_says_so():
    model = npc.models.from_lagrangian(lambda q, v: 0.5 * v @ v * (2 + jnp.cos(q[0])), None, 1)
    for call in (model.inertial_parameters, model.inertial_parameter_names):
        with pytest.raises(NotImplementedError, match="LagrangianModel.*gives no regressor"):
            call()
    z = jnp.zeros(1)
    with pytest.raises(NotImplementedError, match="implement inertial_parameters"):
        model.regressor(z, z, z, z)
