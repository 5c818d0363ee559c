"""The sweep's streaming certificate and ``certify`` share one verdict (netpbc.certificate_math):
a custom convex edge potential is certified "S non-increasing" and a run that starts at the
equilibrium holds, in both."""

import jax.numpy as jnp
import numpy as np
import pytest

import netpbc as npc


def log_cosh(z, k, zd):
    return jnp.sum(k * jnp.log(jnp.cosh(z - zd)))


@pytest.mark.slow
def test_sweep_certifies_custom_potential_and_equilibrium_like_certify():
    net = npc.Network(npc.Graph.ring(4), npc.models.PointMass(1.0), npc.controllers.ArtificialSpring(potential=log_cosh),
                      npc.reference.Constant(0.3))
    # sample 0 starts at the equilibrium (S(0) = 0), sample 1 away from it
    q0 = np.stack([np.full((4, 1), 0.3), 0.3 + np.linspace(-1, 1, 4)[:, None]])
    v0 = np.zeros_like(q0)
    df = npc.sweep(net, npc.sampling.from_arrays(q0=q0, v0=v0), t_final=1.0, dt=1e-3, num_workers=1)
    cert = npc.certify(net, npc.simulate(net, q0, v0, t_final=1.0, dt=1e-3, save_every=1))
    assert cert.guarantee == npc.controllers.NON_INCREASING
    assert df.certificate_holds.tolist() == cert.holds.tolist() == [True, True]
    # the decreasing sample really decreased: S(T) < S(0) in both
    S = np.asarray(npc.simulate(net, q0, v0, t_final=1.0, dt=1e-3, save_every=1000).storage)
    assert S[1, -1] < S[1, 0] and S[0, 0] == 0.0


@pytest.mark.slow
def test_certify_and_the_sweep_agree_on_an_arm_with_saturation():
    """One certificate maths (netpbc.certificate_math, netpbc.effects.certificate): on two-link
    arms (n = 2) under Saturation, certify on simulate(save_every=1) and the sweep's streaming
    metrics give the same measured rate, decay rate, residual, violation, lambda bound, coverage
    and verdict to round-off. Sample 0 hits the torque limit (no rate claimed, S rises: fails
    the non-increasing check), sample 1 stays inside (certified with the nominal rate)."""
    from netpbc import effects as fx

    arm = npc.Network(npc.Graph.ring(3), npc.models.TwoLinkArm(), npc.controllers.ArtificialSpring(),
                      npc.reference.Constant(0.2), effects=(fx.Saturation(20.0),))
    d = np.array([[1.0, -0.5], [0.0, 0.3], [-0.6, 0.2]])
    q0 = np.stack([0.2 + 0.8 * d, 0.2 + 0.01 * d])
    v0 = np.zeros_like(q0)
    T, dt = 1.0, 1e-3
    cert = npc.certify(arm, npc.simulate(arm, q0, v0, t_final=T, dt=dt, save_every=1))
    df = npc.sweep(arm, npc.sampling.from_arrays(q0=q0, v0=v0), t_final=T, dt=dt, num_workers=1, progress=False,
                   metrics=[*npc.sweeps.DEFAULT_METRICS, "max_increase", "lambda_bound_M"])
    assert cert.covered.tolist() == df.covered.tolist() == [False, True]
    assert cert.holds.tolist() == df.certificate_holds.tolist() == [False, True]
    close = dict(rtol=1e-10, atol=1e-10)
    np.testing.assert_allclose(df.measured_rate, cert.measured_rate, **close)
    np.testing.assert_allclose(df.min_decay_rate, cert.min_decay_rate, **close)
    np.testing.assert_allclose(df.rate_residual, cert.rate_residual, **close)
    np.testing.assert_allclose(df.lambda_max_M, cert.lambda_max_M, **close)
    np.testing.assert_allclose(df.lambda_bound_M, cert.lambda_bound_M, **close)
    np.testing.assert_allclose(df.beta_tight, cert.beta_tight, **close)  # NaN where not covered, in both
    np.testing.assert_allclose(df.beta_paper, cert.beta_paper, **close)
    # the violation: of "S non-increasing" where not covered (the same number), of the rate where covered
    assert cert.max_violation[0] > 1e-6
    np.testing.assert_allclose(df.max_increase[0], cert.max_violation[0], **close)
    assert cert.max_violation[1] <= 0 and df.min_decay_rate[1] >= df.beta_tight[1]


@pytest.mark.slow
def test_sweep_and_certify_agree_on_which_switched_networks_stay_covered():
    """Switching: Prop. 1's storage does not depend on the graph (covered, the nominal rate),
    Cor. 1's jumps at a switch (no rate, "S non-increasing"); the sweep's monitor at every step
    and certify on save_every=1 say the same, sample by sample."""
    from netpbc import effects as fx

    sw = fx.Switching([0.0, 1.0], [[1.0, 1.0, 1.0], [1.0, 0.0, 1.0]])
    q0 = np.array([[[1.0], [0.0], [-0.5]], [[0.01], [0.0], [-0.005]]])
    v0 = np.zeros_like(q0)
    for law, covered in ((npc.controllers.ArtificialSpring(), True), (npc.controllers.SlotineLiSync(K=4.0), False)):
        net = npc.Network(npc.Graph.ring(3), npc.models.PointMass(1.0, dim=1), law, effects=(sw,))
        cert = npc.certify(net, npc.simulate(net, q0, v0, t_final=2.0, dt=1e-2, save_every=1))
        df = npc.sweep(net, npc.sampling.from_arrays(q0=q0, v0=v0), t_final=2.0, dt=1e-2, num_workers=1,
                       progress=False)
        assert cert.covered.tolist() == df.covered.tolist() == [covered, covered]
        assert cert.holds.tolist() == df.certificate_holds.tolist()
        np.testing.assert_allclose(df.beta_tight, cert.beta_tight, rtol=1e-12)
        np.testing.assert_allclose(df.min_decay_rate, cert.min_decay_rate, rtol=1e-10)
        # covered is the storage bound only: with an edge state the formation is not certified
        assert any("formation" in n for n in cert.notes) == law.has_edge_state
