"""netpbc.effects against independent references.

References: the closed-form delay margin of a two-agent Arcak network and the roots of its
characteristic equation (Newton on ``m s^2 + K s + K_z (1 + e^{-sT}) = 0``); ``solve_ivp`` loops
on the numpy network of ``_reference.py`` for saturation, sampled data and switching; the
stationary covariance of a noisy sampled linear network from ``solve_discrete_lyapunov`` with
a zero-order-hold discretisation by ``expm``; ``netpbc.trace_count()`` for recompilation.
"""

from __future__ import annotations

import math
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg as sla
from scipy.integrate import solve_ivp

import netpbc as npc
from netpbc import effects as fx
from _reference import NumpyNetwork, PointMasses, SpongArms


# ---------------------------------------------------------------------- delay margin (closed form)
M1, K1, KZ1 = 1.0, 1.0, 4.0  # two point masses, Arcak: crossing exists when K^2 < 2 m K_z


def delay_margin(m, K, Kz):
    """Smallest ``T`` at which ``m s^2 + K s + K_z (1 + e^{-sT})`` (the disagreement mode) has a root on
    the imaginary axis: ``|K_z - m w^2 + j K w| = K_z`` gives ``w``, the phase ``pi - w T`` gives ``T``."""
    w = math.sqrt(2 * m * Kz - K * K) / m
    return (math.pi - math.atan2(K * w, Kz - m * w * w)) / w, w


def rightmost_root(m, K, Kz, T, s0):
    """Newton on the disagreement mode's characteristic function from ``s0``."""
    s = complex(s0)
    for _ in range(100):
        e = np.exp(-s * T)
        f = m * s * s + K * s + Kz * (1 + e)
        s -= f / (2 * m * s + K - Kz * T * e)
    return s


@pytest.fixture(scope="module")
def delayed_pair():
    net = npc.Network(npc.Graph(2, [(0, 1)]), npc.models.PointMass(M1, dim=1), npc.controllers.ArcakDiffusive(K=K1, K_z=KZ1))
    return net


def test_delay_margin_matches_characteristic_roots(delayed_pair):
    Tstar, w = delay_margin(M1, K1, KZ1)
    dt = 2e-3
    q0, v0 = np.array([[0.5], [-0.5]]), np.zeros((2, 1))
    before = npc.trace_count()
    for factor in (0.85, 1.15):
        T = round(factor * Tstar / dt) * dt
        # continue the crossing root from (T*, j w) to T along the delay
        s = complex(0.0, w)
        for TT in np.linspace(Tstar, T, 20):
            s = rightmost_root(M1, K1, KZ1, TT, s)
        net = delayed_pair.replace(effects=(fx.Delay(T, max_seconds=0.4),))
        tr = npc.simulate(net, q0, v0, t_final=24.0, dt=dt, save_every=5)
        d = np.asarray(tr.q[:, 0, 0] - tr.q[:, 1, 0])
        t = np.asarray(tr.t)
        # log envelope slope from the local maxima of |d| after the transient
        a = np.abs(d)
        peaks = np.flatnonzero((a[1:-1] > a[:-2]) & (a[1:-1] >= a[2:])) + 1
        peaks = peaks[t[peaks] > 6.0]
        slope = np.polyfit(t[peaks], np.log(a[peaks]), 1)[0]
        assert np.sign(slope) == np.sign(s.real) == (1 if factor > 1 else -1)
        assert slope == pytest.approx(s.real, rel=0.03, abs=2e-3)
    assert npc.trace_count() - before <= 1  # a new delay value reuses the compiled rollout


@pytest.mark.slow
def test_zero_delay_all_on_and_loose_limits_are_the_nominal_loop(delayed_pair):
    q0, v0 = np.array([[0.5], [-0.5]]), np.array([[0.1], [0.0]])
    nom = npc.simulate(delayed_pair, q0, v0, t_final=0.5, dt=1e-2, method=npc.steppers.RK4())
    for eff in ((fx.Delay(0.0),), (fx.Switching([0.0], [[1.0]]),), (fx.Saturation(1e6),)):
        tr = npc.simulate(delayed_pair.replace(effects=eff), q0, v0, t_final=0.5, dt=1e-2, key=jax.random.key(1))
        np.testing.assert_allclose(tr.q, nom.q, rtol=0, atol=1e-13)
        np.testing.assert_allclose(tr.tau, nom.tau, rtol=0, atol=1e-12)


def test_lossless_messages_every_period_against_solve_ivp_per_period(delayed_pair):
    """PacketLoss(p=0, P): each endpoint holds the neighbour's state received at t_j = j P and keeps
    its own copy of Arcak's z (tail: z_t' = v_b(t_j) - v_a, head: z_h' = v_b - v_a(t_j))."""
    P, dt, periods = 0.05, 5e-3, 20
    q0, v0 = np.array([[0.5], [-0.5]]), np.array([[0.3], [0.0]])
    x = np.array([q0[0, 0], q0[1, 0], v0[0, 0], v0[1, 0], q0[1, 0] - q0[0, 0], q0[1, 0] - q0[0, 0]])
    out = [x]
    for _ in range(periods):
        va_held, vb_held = x[2], x[3]

        def rhs(t, y, va_held=va_held, vb_held=vb_held):
            qa, qb, va, vb, zt, zh = y
            return [va, vb, -K1 * va + KZ1 * zt, -K1 * vb - KZ1 * zh, vb_held - va, vb - va_held]

        x = solve_ivp(rhs, (0, P), x, rtol=1e-12, atol=1e-13, method="DOP853").y[:, -1]
        out.append(x)
    ref = np.array(out)
    net = delayed_pair.replace(effects=(fx.PacketLoss(0.0, P),))
    tr = npc.simulate(net, q0, v0, t_final=periods * P, dt=dt, save_every=round(P / dt), key=jax.random.key(0))
    np.testing.assert_allclose(np.asarray(tr.q)[:, :, 0], ref[:, :2], atol=1e-10)
    np.testing.assert_allclose(np.asarray(tr.zeta)[:, :, 0], ref[:, 4:], atol=1e-10)


# ---------------------------------------------------------------------- saturation and sampled data vs scipy
ARM = dict(m1=1.2, m2=0.8)
GAINS = dict(Pi=2.0, Delta=1.0, K=6.0)
LIMIT = np.array([3.0, 1.5])
QD = np.array([0.4, -0.3])


@pytest.fixture(scope="module")
def arm_case():
    N = 2
    net = npc.Network(npc.Graph(N, [(0, 1)]), npc.models.TwoLinkArm(**ARM), npc.controllers.BacksteppingSync(**GAINS),
                      npc.reference.Constant(QD))
    npn = NumpyNetwork("backstepping_sync", SpongArms(N, **ARM), [(0, 1)], GAINS,
                       lambda t: (QD, np.zeros(2), np.zeros(2)))
    rng = np.random.default_rng(3)
    return net, npn, rng.uniform(-0.8, 0.8, (N, 2)), rng.uniform(-0.5, 0.5, (N, 2))


def _plant(npn, q, v, tau):
    ag = npn.agents
    return np.linalg.solve(ag.M(q), (tau - np.einsum("ijk,ik->ij", ag.C(q, v), v) - ag.g_vec(q))[..., None])[..., 0]


@pytest.mark.slow
def test_saturation_against_solve_ivp(arm_case):
    net, npn, q0, v0 = arm_case
    N, n = 2, 2

    def rhs(t, x):
        q, v = x[: N * n].reshape(N, n), x[N * n:].reshape(N, n)
        tau = np.clip(npn.control(t, q, v, None)[0], -LIMIT, LIMIT)
        return np.concatenate([v.ravel(), _plant(npn, q, v, tau).ravel()])

    T, dt = 1.5, 1e-3
    ts = np.linspace(0, T, 16)
    ref = solve_ivp(rhs, (0, T), np.concatenate([q0.ravel(), v0.ravel()]), t_eval=ts, rtol=1e-11, atol=1e-12,
                    method="DOP853", max_step=5e-3)
    tr = npc.simulate(net.replace(effects=(fx.Saturation(LIMIT),)), q0, v0, t_final=T, dt=dt, save_every=100)
    np.testing.assert_allclose(np.asarray(tr.q).reshape(16, -1), ref.y[: N * n].T, atol=2e-6)
    assert np.all(np.abs(np.asarray(tr.tau)) <= LIMIT + 1e-12)
    assert np.any(np.isclose(np.abs(np.asarray(tr.tau)), LIMIT))  # the limit is active
    # the applied torque is the clipped law: against the numpy law at the saved states
    q, v = np.asarray(tr.q[3]), np.asarray(tr.v[3])
    np.testing.assert_allclose(tr.tau[3], np.clip(npn.control(0.0, q, v, None)[0], -LIMIT, LIMIT), atol=1e-10)


def test_sampled_data_with_saturation_against_solve_ivp_per_hold(arm_case):
    net, npn, q0, v0 = arm_case
    N, n = 2, 2
    period, dt, holds = 0.02, 2e-3, 40
    x = np.concatenate([q0.ravel(), v0.ravel()])
    out = [x]
    for j in range(holds):  # the reference: one solve_ivp per hold interval with the torque held
        q, v = x[: N * n].reshape(N, n), x[N * n:].reshape(N, n)
        tau = np.clip(npn.control(j * period, q, v, None)[0], -LIMIT, LIMIT)

        def rhs(t, y, tau=tau):
            qq, vv = y[: N * n].reshape(N, n), y[N * n:].reshape(N, n)
            return np.concatenate([vv.ravel(), _plant(npn, qq, vv, tau).ravel()])

        x = solve_ivp(rhs, (0, period), x, rtol=1e-12, atol=1e-13, method="DOP853").y[:, -1]
        out.append(x)
    ref = np.array(out)
    sd = net.replace(effects=(fx.SampledData(period), fx.Saturation(LIMIT)))
    tr = npc.simulate(sd, q0, v0, t_final=holds * period, dt=dt, save_every=round(period / dt))
    np.testing.assert_allclose(np.asarray(tr.q).reshape(holds + 1, -1), ref[:, : N * n], atol=1e-9)
    np.testing.assert_allclose(np.asarray(tr.v).reshape(holds + 1, -1), ref[:, N * n:], atol=1e-8)
    with pytest.raises(ValueError, match="SampledData.period = 0.021 s is not a whole number of steps"):
        npc.simulate(net.replace(effects=(fx.SampledData(0.021),)), q0, v0, t_final=0.1, dt=dt)


def test_switching_against_piecewise_solve_ivp():
    N, n = 3, 1
    edges = [(0, 1), (1, 2), (2, 0)]
    gains = dict(Pi=1.0, Delta=2.0, K=3.0)
    net = npc.Network(npc.Graph(N, edges), npc.models.PointMass(np.array([1.0, 2.0, 1.5]), dim=1),
                      npc.controllers.SlotineLiSync(**gains))
    sw = fx.Switching.from_graphs(net.graph, [npc.Graph(N, edges), npc.Graph(N, edges[:2])], [0.0, 0.5])
    q0, v0 = np.array([[1.0], [-0.5], [0.2]]), np.zeros((N, 1))
    tr = npc.simulate(net.replace(effects=(sw,)), q0, v0, t_final=1.0, dt=1e-3, save_every=500)
    x = np.concatenate([q0.ravel(), v0.ravel()])
    zero = lambda t: (np.zeros(1), np.zeros(1), np.zeros(1))  # noqa: E731
    for es in (edges, edges[:2]):
        npn = NumpyNetwork("slotine_li_sync", PointMasses(np.array([1.0, 2.0, 1.5]), 1), es, gains, zero)
        x = solve_ivp(npn.rhs, (0, 0.5), x, rtol=1e-12, atol=1e-13, method="DOP853").y[:, -1]
    np.testing.assert_allclose(np.asarray(tr.q[-1]).ravel(), x[:N], atol=1e-10)


# ---------------------------------------------------------------------- noise: stationary covariance
def test_noise_stationary_covariance_against_discrete_lyapunov():
    N, m, Pi, Delta, K = 2, 1.0, 1.0, 1.0, 2.0
    sq, sv, h = 0.05, 0.1, 0.05
    net = npc.Network(npc.Graph(N, [(0, 1)]), npc.models.PointMass(m, dim=1), npc.controllers.SlotineLiSync(Pi=Pi, Delta=Delta, K=K),
                      effects=(fx.MeasurementNoise(sq, sv, period=h),))
    # tau = m vr' + K (vr - v) with vr = -A q: tau = F [q_meas; v_meas] (docs/THEORY.md, Cor. 1)
    Bm = np.array([[-1.0], [1.0]])
    A = Pi * np.eye(N) + Delta * Bm @ Bm.T
    F = np.hstack([-K * A, -(m * A + K * np.eye(N))])
    Ac = np.block([[np.zeros((N, N)), np.eye(N)], [np.zeros((N, N)), np.zeros((N, N))]])
    Bc = np.vstack([np.zeros((N, N)), np.eye(N) / m])
    big = sla.expm(np.block([[Ac, Bc], [np.zeros((N, 2 * N)), np.zeros((N, N))]]) * h)  # zero-order hold
    Ad, Gam = big[: 2 * N, : 2 * N], big[: 2 * N, 2 * N:]
    Phi = Ad + Gam @ F
    Q = (Gam @ F) @ np.diag([sq**2] * N + [sv**2] * N) @ (Gam @ F).T
    P = sla.solve_discrete_lyapunov(Phi, Q)
    steps = 160  # 8 s: the covariance from x0 = 0 is within 1e-6 of stationary
    Pk = np.zeros_like(P)
    for _ in range(steps):
        Pk = Phi @ Pk @ Phi.T + Q
    assert np.abs(Pk - P).max() < 1e-6 * np.abs(P).max()
    B = 4000
    tr = npc.simulate(net, np.zeros((B, N, 1)), np.zeros((B, N, 1)), t_final=steps * h, dt=h / 5, save_every=5 * steps,
                      key=jax.random.key(7))
    X = np.concatenate([np.asarray(tr.q[:, -1, :, 0]), np.asarray(tr.v[:, -1, :, 0])], axis=1)  # (B, 2N)
    S = np.cov(X.T)
    # Gaussian samples: the variance estimate's relative standard error is sqrt(2 / (B - 1)); 5 sigma
    tol = 5 * math.sqrt(2 / (B - 1))
    np.testing.assert_allclose(np.diag(S) / np.diag(P), 1.0, atol=tol)
    # and the off-diagonal covariances (standard error sqrt((P_ii P_jj + P_ij^2) / B))
    se = np.sqrt((np.outer(np.diag(P), np.diag(P)) + P**2) / B)
    assert np.all(np.abs(S - P) <= 5 * se)


@pytest.mark.slow
def test_key_determinism_and_independent_samples():
    net = npc.Network(npc.Graph.ring(3), npc.models.PointMass(1.0, dim=1), npc.controllers.ArcakDiffusive(K=2.0, K_z=1.0),
                      effects=(fx.MeasurementNoise(0.02, 0.02, period=1e-2), fx.PacketLoss(0.3, 0.02)))
    q0 = np.broadcast_to(np.array([[1.0], [0.0], [-0.5]]), (3, 3, 1))
    v0 = np.zeros((3, 3, 1))
    run = lambda key: npc.simulate(net, q0, v0, t_final=0.4, dt=1e-2, key=key)  # noqa: E731
    a, b, c = run(jax.random.key(0)), run(jax.random.key(0)), run(jax.random.key(1))
    np.testing.assert_array_equal(a.q, b.q)
    assert np.abs(np.asarray(a.q - c.q)).max() > 1e-4
    assert np.abs(np.asarray(a.q[0] - a.q[1])).max() > 1e-4  # same initial state, own noise per sample
    # sample b's stream does not depend on the batch size
    one = npc.simulate(net, q0[:1], v0[:1], t_final=0.4, dt=1e-2, key=jax.random.key(0))
    np.testing.assert_allclose(one.q[0], a.q[0], atol=1e-14)
    with pytest.raises(ValueError, match="MeasurementNoise, PacketLoss draw random numbers: pass simulate"):
        npc.simulate(net, q0, v0, t_final=0.4, dt=1e-2)


def test_effect_values_reuse_the_compiled_rollout():
    base = npc.Network(npc.Graph.ring(3), npc.models.PointMass(1.0, dim=1), npc.controllers.ArcakDiffusive(K=2.0, K_z=1.0))
    q0, v0 = np.array([[1.0], [0.0], [-0.5]]), np.zeros((3, 1))

    def make(lim, T, std, p, period):
        return base.replace(effects=(fx.Saturation(lim), fx.Delay(T, max_seconds=0.1), fx.MeasurementNoise(std, std),
                                     fx.PacketLoss(p, 0.02), fx.SampledData(period)))

    run = lambda net: npc.simulate(net, q0, v0, t_final=0.2, dt=1e-2, key=jax.random.key(0), check_dt="off")  # noqa: E731
    a = run(make(1.0, 0.03, 0.01, 0.2, 0.02))
    before = npc.trace_count()
    b = run(make(0.5, 0.07, 0.03, 0.5, 0.04))
    assert npc.trace_count() == before
    assert np.abs(np.asarray(a.q - b.q)).max() > 1e-4


def test_unsupported_combinations_are_refused(delayed_pair):
    q0, v0 = np.array([[0.5], [-0.5]]), np.zeros((2, 1))
    net = delayed_pair.replace(effects=(fx.Delay(0.1),))
    with pytest.raises(ValueError, match="Delay keep a state between fixed steps .* need method='rk4'"):
        npc.simulate(net, q0, v0, t_final=0.1, dt=1e-2, method="tsit5")
    with pytest.raises(ValueError, match="TransitionMatrix"):
        npc.simulate(net, q0, v0, t_final=0.1, dt=1e-2, method=npc.steppers.TransitionMatrix())
    with pytest.raises(ValueError, match="Exact"):
        npc.simulate(delayed_pair.replace(effects=(fx.Saturation(1.0),)), q0, v0, t_final=0.1, dt=1e-2, method="exact")
    with pytest.raises(ValueError, match="Saturation: low has shape"):
        delayed_pair.replace(effects=(fx.Saturation(np.ones(3)),))
    with pytest.raises(ValueError, match="Saturation\\(\\) without limits .* PointMass"):
        delayed_pair.replace(effects=(fx.Saturation(),))


def test_saturation_defaults_to_mjcf_actuator_ranges():
    from pathlib import Path

    xml = (Path(__file__).resolve().parent.parent / "examples" / "two_link_arm.xml").read_text()
    xml = xml.replace('<motor name="shoulder" joint="shoulder"/>',
                      '<motor name="shoulder" joint="shoulder" gear="2" ctrlrange="-1.5 1.5"/>')
    xml = xml.replace('<motor name="elbow" joint="elbow"/>', '<motor name="elbow" joint="elbow" forcerange="-0.5 0.7"/>')
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        model = npc.models.from_mjcf(xml)
    net = npc.Network(npc.Graph(2, [(0, 1)]), model, npc.controllers.SlotineLiSync(), effects=(fx.Saturation(),))
    sat = net.effects[0]
    np.testing.assert_array_equal(np.asarray(sat.low)[0], [-3.0, -0.5])
    np.testing.assert_array_equal(np.asarray(sat.high)[1], [3.0, 0.7])


# ---------------------------------------------------------------------- certificates
@pytest.mark.slow
def test_certificate_claims_no_rate_where_an_effect_voids_the_theorem():
    spring = npc.Network(npc.Graph.ring(3), npc.models.PointMass(1.0, dim=1), npc.controllers.ArtificialSpring())
    q0 = np.array([[[1.0], [0.0], [-0.5]], [[0.01], [0.0], [-0.005]]])  # the second stays inside the limits
    v0 = np.zeros((2, 3, 1))
    sat = spring.replace(effects=(fx.Saturation(1.0),))
    c = npc.certify(sat, npc.simulate(sat, q0, v0, t_final=2.0, dt=1e-2))
    nominal = npc.certify(spring, npc.simulate(spring, q0, v0, t_final=2.0, dt=1e-2))
    np.testing.assert_array_equal(c.covered, [False, True])
    assert np.isnan(c.beta_tight[0]) and c.beta_tight[1] == nominal.beta_tight[1]
    assert c.holds[1] and c.max_violation[1] == pytest.approx(nominal.max_violation[1], abs=1e-12)
    assert any("Saturation was active on 1 of 2 samples" in note for note in c.notes)
    # Prop. 1's edge terms cancel in dS/dt for any weight: switching keeps the theorem; Cor. 1's storage jumps
    sw = fx.Switching([0.0, 1.0], [[1.0, 1.0, 1.0], [1.0, 0.0, 1.0]])
    c = npc.certify(spring.replace(effects=(sw,)), npc.simulate(spring.replace(effects=(sw,)), q0, v0, t_final=2.0, dt=1e-2))
    assert c.covered.all() and c.holds.all() and np.all(c.beta_tight == nominal.beta_tight)
    sync = npc.Network(npc.Graph.ring(3), npc.models.PointMass(1.0, dim=1), npc.controllers.SlotineLiSync(K=4.0), effects=(sw,))
    c = npc.certify(sync, npc.simulate(sync, q0, v0, t_final=2.0, dt=1e-2))
    assert not c.covered.any() and np.isnan(c.beta_tight).all()
    # a delay voids every rate; S non-increasing is what is checked
    de = spring.replace(effects=(fx.Delay(0.05),))
    tr = npc.simulate(de, q0, v0, t_final=2.0, dt=1e-2)
    c = npc.certify(de, tr)
    assert not c.covered.any() and np.isnan(c.beta_tight).all()
    S = np.asarray(tr.storage)
    np.testing.assert_allclose(c.max_violation, np.max(np.diff(S, axis=1), axis=1) / S[:, 0])
    np.testing.assert_array_equal(c.holds, c.max_violation <= c.rtol)
    assert any(note.startswith("Delay: ") for note in c.notes)


# ---------------------------------------------------------------------- sweeps sample effect parameters
@pytest.mark.slow
def test_sweep_samples_effect_parameters_like_gains():
    from netpbc import sampling

    net = npc.Network(npc.Graph.ring(3), npc.models.PointMass(1.0, dim=1), npc.controllers.ArcakDiffusive(K=2.0, K_z=1.0),
                      effects=(fx.Delay(0.05, max_seconds=0.2), fx.PacketLoss(0.2, 0.02), fx.Saturation(2.0)))
    ics = sampling.initial_conditions(net, num=3, seed=0)
    samples = sampling.product(sampling.grid(delay=[0.0, 0.1], loss=[0.0, 0.5]), ics)
    df = npc.sweep(net, samples, t_final=1.0, dt=1e-2, key=jax.random.key(4), progress=False, metrics=["peak_torque"])
    assert df["stream"].tolist() == list(range(12))
    q0, v0 = np.asarray(ics.values["q0"]), np.asarray(ics.values["v0"])
    for lo in (3, 9):  # rows lo..lo+2: one (delay, loss); sample i draws from fold_in(key, i)
        d, p = float(df["delay"][lo]), float(df["loss"][lo])
        one = net.replace(effects=(fx.Delay(d, max_seconds=0.2), fx.PacketLoss(p, 0.02), fx.Saturation(2.0)))
        tr = npc.simulate(one, np.concatenate([q0, q0, q0, q0])[: lo + 3], np.concatenate([v0, v0, v0, v0])[: lo + 3],
                          t_final=1.0, dt=1e-2, key=jax.random.key(4))
        peak = np.abs(np.asarray(tr.tau[lo:])).max(axis=(1, 2, 3))
        np.testing.assert_allclose(df["peak_torque"].to_numpy()[lo:lo + 3], peak, rtol=1e-12)
    with pytest.raises(ValueError, match="PacketLoss draw random numbers"):
        npc.sweep(net, samples, t_final=1.0, dt=1e-2, progress=False)


# ---------------------------------------------------------------------- scenario files and the CLI
EFFECTS_TOML = """
[effects]
seed = 3
[effects.saturation]
limit = 2.0
[effects.delay]
seconds = 0.04
[effects.packet_loss]
p = 0.2
period = 0.02
"""


@pytest.mark.slow
def test_scenario_effects_table_and_cli(tmp_path, capsys):
    from pathlib import Path

    from netpbc.cli import main
    from netpbc.scenario import ScenarioError, load

    text = (Path(__file__).resolve().parent.parent / "examples" / "paper_section5.toml").read_text()
    text = text.replace("t_final = 10.0", "t_final = 0.5")
    path = tmp_path / "fx.toml"
    path.write_text(text + EFFECTS_TOML)
    sc = load(path)
    net = sc.network("arcak")
    assert [e.name for e in net.effects] == ["Saturation", "Delay", "PacketLoss"]
    assert float(net.effects[1].seconds) == 0.04 and float(net.effects[2].p) == 0.2
    a, b = sc.simulate("arcak"), sc.simulate("arcak", key=jax.random.key(3))  # the file's seed
    np.testing.assert_array_equal(a.q, b.q)
    assert np.abs(np.asarray(a.tau)).max() <= 2.0
    assert main(["certify", str(path)]) == 0
    out = capsys.readouterr().out
    assert "Delay, PacketLoss: the law acts on held, noisy, old or missing values" in out
    path.write_text(text + EFFECTS_TOML.replace("p = 0.2", "p = 1.5"))
    with pytest.raises(ScenarioError, match=r"fx.toml.*effects.packet_loss.*p must be < 1"):
        load(path)
    path.write_text(text + "[effects.lag]\nseconds = 1\n")
    with pytest.raises(ScenarioError, match="unknown effect 'lag'"):
        load(path)


# ---------------------------------------------------------------------- the tuning cost
@pytest.mark.slow
def test_tuning_cost_with_effects_has_the_finite_difference_gradient():
    import tuning

    net = npc.Network(npc.Graph.ring(3), npc.models.PointMass(1.0, dim=1), npc.controllers.SlotineLiSync(),
                      effects=(fx.Saturation(3.0), fx.Delay(0.02, max_seconds=0.05, buffer_steps=12),
                               fx.MeasurementNoise(0.01, 0.01, period=1e-2, seed=1)))
    rng = np.random.default_rng(0)
    q0, v0 = rng.uniform(-1, 1, (4, 3, 1)), np.zeros((4, 3, 1))
    J = lambda K: tuning.cost(net.replace(K=K), q0, v0, t_final=1.0, dt=1e-2)  # noqa: E731
    g = jax.grad(J)(jnp.asarray(12.0))
    h = 1e-4
    assert float(g) == pytest.approx((float(J(12.0 + h)) - float(J(12.0 - h))) / (2 * h), rel=1e-6)
    assert float(J(12.0)) == float(J(12.0))  # the effect's seed: common random numbers


# ---------------------------------------------------------------------- the loss process itself
def _loss_record(net, p, recover, B=200, K=600):
    """Run the PacketLoss stepper's message updates for ``K`` periods (``period = dt``) on a state
    whose value changes every step; a half-edge's message is lost at step k iff its held value is
    not the neighbour's current one. Returns ``lost: (K, 2E, n, B)`` bools."""
    from netpbc.effects import field
    from netpbc.effects.stepper import EffectRK4, sample_keys
    from netpbc.network import State

    dt = 1e-2
    net = net.replace(effects=(fx.PacketLoss(p, period=dt, recover=recover),))
    stepper = EffectRK4(keys=sample_keys(jax.random.key(3), jnp.arange(B)))
    shape = (net.num_agents, net.dim, B)
    x0 = State(jnp.zeros(shape), jnp.zeros(shape), None)
    aux0 = stepper.init(net, x0, 0.0, dt, 1)

    def one(aux, k):
        val = (k + 1.0) * jnp.ones(shape)
        x = State(val, val, None)
        aux = stepper._prepare(net, aux, k * dt, x, dt)
        lost = aux["rq"] != field.current_views(net, x.q, x.v)[0]
        aux["k"] = aux["k"] + 1
        return aux, lost

    _, lost = jax.jit(lambda a: jax.lax.scan(one, a, jnp.arange(K)))(aux0)
    return np.asarray(lost)


def test_packet_loss_rates_and_gilbert_elliott_bursts(delayed_pair):
    """Independent losses occur at rate ``p``; Gilbert-Elliott losses at the stationary rate
    ``p / (p + r)`` with mean burst length ``1 / r`` periods (tolerances: 5 standard errors, the
    Markov chain's correlation ``rho = 1 - p - r`` counted)."""
    lost = _loss_record(delayed_pair, 0.2, None)
    n = lost.size
    assert abs(lost.mean() - 0.2) < 5 * math.sqrt(0.2 * 0.8 / n)
    p, r = 0.1, 0.3
    lost = _loss_record(delayed_pair, p, r)[100:]  # burn-in: every link starts good
    pi, rho = p / (p + r), 1 - p - r
    se = math.sqrt(pi * (1 - pi) / lost.size * (1 + rho) / (1 - rho))
    assert abs(lost.mean() - pi) < 5 * se
    seq = lost.reshape(lost.shape[0], -1).T  # one row per link and sample
    starts = (seq[:, 1:] & ~seq[:, :-1]).sum()  # bursts that begin inside the record
    mean_burst = seq[:, 1:].sum() / starts
    assert abs(mean_burst - 1 / r) < 0.15 * (1 / r), mean_burst
