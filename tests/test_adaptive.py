"""The adaptive laws (adaptive Cor. 1 and Prop. 2, docs/THEORY.md "Adaptive laws") on a small ring of
unequal two-link arms: tracking under model error against the nominal law, the storage with the
parameter error (non-increasing, its dS/dt against a central difference), the closed loop against
a hand-written solve_ivp, and the invariance with the true parameters as the estimate."""

import numpy as np
import pytest
from scipy.integrate import solve_ivp

import netpbc as npc
from netpbc.controllers import AdaptiveBacksteppingSync, AdaptiveSlotineLiSync, BacksteppingSync, SlotineLiSync

N = 3
M1, M2 = np.array([1.0, 1.3, 0.8]), np.array([0.8, 1.1, 0.6])
SCALE1, SCALE2 = np.array([1.3, 1.45, 1.6]), np.array([1.6, 1.35, 1.5])  # true masses 30-60 % above the law's
GAINS = dict(Pi=2.0, Delta=1.0, K=4.0)
REF = npc.reference.Sinusoid(amplitude=np.array([0.6, 0.4]), omega=np.array([1.0, 1.7]), offset=np.array([0.3, 0.5]))
Q0 = np.array([[0.2, 0.4], [0.5, 0.2], [0.1, 0.7]])


def arms(m1=M1, m2=M2):
    return npc.models.TwoLinkArm(m1=m1, m2=m2, lc1=0.5, lc2=0.45, I1=[0.08, 0.1, 0.07], I2=[0.06, 0.07, 0.05])


def network(law, error=True):
    effects = (npc.effects.ModelError(plant=arms(M1 * SCALE1, M2 * SCALE2)),) if error else ()
    return npc.Network(npc.Graph.ring(N), arms(), law, REF, effects=effects)


def tracking_error(traj, t_from):
    t = np.asarray(traj.t)
    qd = np.asarray(REF(t[:, None] * np.ones(2)))  # (T, 2)
    e = np.abs(np.asarray(traj.q) - qd[:, None, :]).max(axis=(1, 2))
    return e[t >= t_from].max()


@pytest.fixture(scope="module")
def runs():
    nominal = network(SlotineLiSync(**GAINS))
    adaptive = network(AdaptiveSlotineLiSync(**GAINS, Gamma=8.0))
    kw = dict(t_final=12.0, dt=4e-3, save_every=5)  # within 30 s: the error is below a tenth after ~5 s
    return adaptive, npc.simulate(nominal, Q0, None, **kw), npc.simulate(adaptive, Q0, None, **kw)


@pytest.mark.slow
def test_adaptive_law_drives_the_tracking_error_below_a_tenth_of_the_nominal_laws(runs):
    adaptive, nom, ada = runs
    e_nom, e_ada = tracking_error(nom, 10.0), tracking_error(ada, 10.0)
    assert e_nom > 2e-2  # the nominal law keeps a visible error under 30-60 % heavier links
    assert e_ada < 0.1 * e_nom
    assert ada.xi.shape == (ada.t.shape[0], N, 6)  # theta_hat saved: (T, N, p)
    # the estimate moved towards the heavier plant: the gravity parameters m2*lc2 grew on every arm
    assert np.all(np.asarray(ada.xi)[-1, :, 4] > np.asarray(ada.xi)[0, :, 4])


def test_storage_with_the_parameter_error_never_increases_and_certifies(runs):
    adaptive, nom, ada = runs
    S = np.asarray(ada.storage)
    assert np.all(np.diff(S) <= 1e-9 * S[0])
    # S recomputed from the saved states with the plant's parameters (independent of the rollout)
    truth = np.asarray(arms(M1 * SCALE1, M2 * SCALE2).inertial_parameters())  # (N, p)
    theta_err = np.asarray(ada.xi)[-1] - truth
    assert S[-1] >= 0.5 * (theta_err**2).sum() / 8.0 - 1e-12  # the parameter term alone is a lower bound
    cert = npc.certify(adaptive, ada)
    assert cert.guarantee == "non-increasing" and bool(np.all(cert.holds)) and bool(np.all(cert.covered))
    assert float(cert.tracking_error.max()) < 0.1 * tracking_error(nom, 9.0)
    assert float(np.max(cert.rate_residual)) < 1e-8  # the closed form of dS/dt against its JVP


def test_dS_dt_closed_form_against_a_central_difference_of_S_along_the_run(runs):
    adaptive, _, ada = runs
    h = float(ada.t[1] - ada.t[0])
    S = np.asarray(ada.storage)
    ks = np.arange(50, 300, 25)  # from t = 1 s (S changes fastest in the first second)
    central = (S[ks + 1] - S[ks - 1]) / (2 * h)
    rate = np.asarray([adaptive.storage_rate(ada.t[k], _state(ada, k))[0] for k in ks])
    np.testing.assert_allclose(rate, central, rtol=5e-3, atol=1e-3 * np.abs(central).max())  # O(h^2), h = 0.02 s
    assert np.all(rate <= 0)


@pytest.mark.parametrize("law", [AdaptiveSlotineLiSync(**GAINS, Gamma=5.0), AdaptiveBacksteppingSync(**GAINS, Gamma=5.0)],
                         ids=["cor1", "prop2"])
def test_dS_dt_closed_form_against_a_central_difference_along_the_field(law):
    """``(S(t + h, x + h f) - S(t - h, x - h f)) / 2h`` at random states with a wrong estimate."""
    net = network(law)
    rng = np.random.default_rng(2)
    q, v = rng.uniform(-1, 1, (N, 2, 3)), rng.uniform(-1, 1, (N, 2, 3))
    theta = np.asarray(arms().inertial_parameters())[..., None] * rng.uniform(0.5, 1.5, (N, 6, 3))
    x = npc.State(q, v, None, theta)
    dx, _ = net.vector_field(0.4, x)
    h = 1e-5
    shift = lambda c: npc.State(*(a + c * h * np.asarray(d) for a, d in ((q, dx.q), (v, dx.v))), None,  # noqa: E731
                                theta + c * h * np.asarray(dx.xi))
    central = (np.asarray(net.storage(0.4 + h, shift(1))) - np.asarray(net.storage(0.4 - h, shift(-1)))) / (2 * h)
    closed = np.asarray(net.storage_rate(0.4, x))
    np.testing.assert_allclose(closed, central, rtol=1e-6, atol=1e-8)
    assert np.all(closed < 0)


def _state(traj, k):
    x = lambda a: np.moveaxis(np.asarray(a)[k][None], 0, -1)  # noqa: E731  (N, ., 1)
    return npc.State(x(traj.q), x(traj.v), None, x(traj.xi))


# ---------------------------------------------------------------------- the closed loop by hand
def _hand_closed_loop(Pi, Delta, K, Gamma, m1, m2, true_m1, true_m2):
    """The adaptive Cor. 1 closed loop written from its definition (numpy): ring Laplacian, Spong's
    arm with the true masses as the plant, the regressor of TwoLinkArm's parameters by hand."""
    lc1, lc2, l1, g = 0.5, 0.45, 1.0, 9.81
    I1, I2 = np.array([0.08, 0.1, 0.07]), np.array([0.06, 0.07, 0.05])
    L = 2 * np.eye(N) - np.roll(np.eye(N), 1, 0) - np.roll(np.eye(N), -1, 0)
    A = Pi * np.eye(N) + Delta * L
    amp, om, off = np.array([0.6, 0.4]), np.array([1.0, 1.7]), np.array([0.3, 0.5])

    def Y(q, v, a, w):
        c1, c2, s2, c12 = np.cos(q[0]), np.cos(q[1]), np.sin(q[1]), np.cos(q[0] + q[1])
        cw = v[1] * w[0] + (v[0] + v[1]) * w[1]
        return np.array([[0, g * c1, a[0], l1**2 * a[0] + l1 * g * c1, l1 * c2 * (2 * a[0] + a[1]) - l1 * s2 * cw + g * c12, a[0] + a[1]],
                         [0, 0, 0, 0, l1 * c2 * a[0] + l1 * s2 * v[0] * w[0] + g * c12, a[0] + a[1]]])

    def plant(i, q, v, tau):
        a1, a2 = true_m1[i], true_m2[i]
        m11 = a1 * lc1**2 + a2 * (l1**2 + lc2**2 + 2 * l1 * lc2 * np.cos(q[1])) + I1[i] + I2[i]
        m12 = a2 * (lc2**2 + l1 * lc2 * np.cos(q[1])) + I2[i]
        m22 = a2 * lc2**2 + I2[i]
        h = -a2 * l1 * lc2 * np.sin(q[1])
        Cv = np.array([h * (v[1] * v[0] + (v[0] + v[1]) * v[1]), -h * v[0] * v[0]])
        gq = np.array([(a1 * lc1 + a2 * l1) * g * np.cos(q[0]) + a2 * lc2 * g * np.cos(q[0] + q[1]),
                       a2 * lc2 * g * np.cos(q[0] + q[1])])
        return np.linalg.solve(np.array([[m11, m12], [m12, m22]]), tau - Cv - gq)

    def rhs(t, x):
        q, v, th = x[:2 * N].reshape(N, 2), x[2 * N:4 * N].reshape(N, 2), x[4 * N:].reshape(N, 6)
        qd, dqd, ddqd = off + amp * np.sin(om * t), amp * om * np.cos(om * t), -amp * om**2 * np.sin(om * t)
        vr = dqd - A @ (q - qd)
        ar = ddqd - A @ (v - dqd)
        s = v - vr
        dv, dth = np.zeros((N, 2)), np.zeros((N, 6))
        for i in range(N):
            Yi = Y(q[i], v[i], ar[i], vr[i])
            dv[i] = plant(i, q[i], v[i], Yi @ th[i] - K * s[i])
            dth[i] = -Gamma * Yi.T @ s[i]
        return np.concatenate([v.ravel(), dv.ravel(), dth.ravel()])

    theta0 = np.stack([m1, m1 * lc1, I1 + m1 * lc1**2, m2, m2 * lc2, I2 + m2 * lc2**2], axis=1)
    return rhs, theta0


def test_closed_loop_against_a_hand_written_solve_ivp(runs):
    _, _, traj = runs
    k = np.asarray(traj.t) <= 1.0 + 1e-9
    t = np.asarray(traj.t)[k][::10]
    rhs, theta0 = _hand_closed_loop(2.0, 1.0, 4.0, 8.0, M1, M2, M1 * SCALE1, M2 * SCALE2)
    x0 = np.concatenate([Q0.ravel(), np.zeros(2 * N), theta0.ravel()])
    ref = solve_ivp(rhs, (0.0, 1.0), x0, t_eval=t, rtol=1e-11, atol=1e-12, method="DOP853").y.T
    pick = lambda a, m: np.asarray(a)[k][::10].reshape(t.shape[0], m * N)  # noqa: E731
    np.testing.assert_allclose(pick(traj.q, 2), ref[:, :2 * N], atol=2e-5)  # RK4 at dt = 4 ms: O(dt^4)
    np.testing.assert_allclose(pick(traj.v, 2), ref[:, 2 * N:4 * N], atol=2e-5)
    np.testing.assert_allclose(pick(traj.xi, 6), ref[:, 4 * N:], atol=1e-4)  # (10x smaller at dt = 2 ms)


# ---------------------------------------------------------------------- invariance
@pytest.mark.parametrize("pair", [(AdaptiveSlotineLiSync, SlotineLiSync), (AdaptiveBacksteppingSync, BacksteppingSync)],
                         ids=["cor1", "prop2"])
def test_with_the_true_parameters_as_estimate_the_law_is_the_non_adaptive_one(pair):
    adaptive_cls, nominal_cls = pair
    ada, nom = network(adaptive_cls(**GAINS, Gamma=3.0), error=False), network(nominal_cls(**GAINS), error=False)
    rng = np.random.default_rng(1)
    q = rng.uniform(-1, 1, (N, 2, 4)); v = rng.uniform(-1, 1, (N, 2, 4))
    theta = np.broadcast_to(np.asarray(arms().inertial_parameters())[..., None], (N, 6, 4))
    dx_a, tau_a = ada.vector_field(0.3, npc.State(q, v, None, theta))
    dx_n, tau_n = nom.vector_field(0.3, npc.State(q, v, None))
    np.testing.assert_allclose(np.asarray(tau_a), np.asarray(tau_n), rtol=0, atol=1e-12)
    np.testing.assert_allclose(np.asarray(dx_a.v), np.asarray(dx_n.v), rtol=0, atol=1e-12)


@pytest.mark.parametrize("pair", [(AdaptiveSlotineLiSync, SlotineLiSync), (AdaptiveBacksteppingSync, BacksteppingSync)],
                         ids=["cor1", "prop2"])
def test_on_the_sliding_surface_the_estimate_stays_and_the_loop_is_the_nominal_one(pair):
    """``s = 0`` with the true parameters (Prop. 2: and ``q~ = 0``): ``theta_hat' = 0`` and ``s' = 0``,
    so the run stays there and is the non-adaptive run (docs/THEORY.md, "Adaptive laws", Invariance)."""
    adaptive_cls, nominal_cls = pair
    ada, nom = network(adaptive_cls(**GAINS, Gamma=3.0), error=False), network(nominal_cls(**GAINS), error=False)
    t = 0.7
    qd, dqd, ddqd = (np.asarray(a) for a in REF.derivatives(t, 2))
    A = 2.0 * np.eye(N) + 1.0 * (2 * np.eye(N) - np.roll(np.eye(N), 1, 0) - np.roll(np.eye(N), -1, 0))
    q = Q0 if adaptive_cls is AdaptiveSlotineLiSync else np.broadcast_to(qd, Q0.shape)
    v = dqd - A @ (q - qd)  # s = 0
    theta = np.asarray(arms().inertial_parameters())[..., None]
    x = npc.State(q[..., None], v[..., None], None, theta)
    dx, tau = ada.vector_field(t, x)
    dn, tau_n = nom.vector_field(t, npc.State(q[..., None], v[..., None], None))
    assert np.abs(np.asarray(dx.xi)).max() < 1e-12
    np.testing.assert_allclose(np.asarray(dx.v), np.asarray(dn.v), rtol=0, atol=1e-12)
    a_r = ddqd - A @ (v - dqd)  # s' = dv/dt - a_r = 0 on the surface
    np.testing.assert_allclose(np.asarray(dx.v)[..., 0], a_r, rtol=0, atol=1e-10)


def test_gamma_is_a_tunable_gain_and_bad_gammas_are_refused():
    law = AdaptiveSlotineLiSync(Gamma=2.0)
    assert "Gamma" in law.tunable_gains and npc.controllers.law_class("adaptive_backstepping_sync") is AdaptiveBacksteppingSync
    G = np.diag(np.arange(1.0, 7.0))
    assert AdaptiveSlotineLiSync(Gamma=G).Gamma.shape == (6, 6)
    with pytest.raises(ValueError, match="Gamma"):
        AdaptiveSlotineLiSync(Gamma=-1.0)
    with pytest.raises(ValueError, match="not positive definite"):
        AdaptiveSlotineLiSync(Gamma=-G)
    with pytest.raises(ValueError, match="p = 6"):
        npc.simulate(network(AdaptiveSlotineLiSync(Gamma=np.eye(3)), error=False), Q0, None, t_final=0.01, dt=1e-3)
