"""Numbers off the theorem that do not depend on the integrator (issue 24): a noisy sensor's
statistics do not change with dt, neighbours receive the same measured values whatever carries
them, a delayed loop starts from a consistent history (checked against a hand-written DDE), what
Saturation did between saved points is recorded at every step, and effect parameters that make a
run meaningless are refused.

References: the same draws at the same sensor instants at dt and dt/4; the noise-only loop for
``Delay(0)`` and lossless ``PacketLoss``; ``solve_ivp(DOP853)`` by the method of steps for the
delay; the law's own torque at every step of a ``save_every=1`` rollout for the monitors.
"""

from __future__ import annotations

import jax
import numpy as np
import pytest
from scipy.integrate import solve_ivp

import netpbc as npc
from netpbc import effects as fx

RING = npc.Graph.ring(4)


def _sync(effects=(), K=12.0):
    return npc.Network(RING, npc.models.PointMass(np.ones(4)), npc.controllers.SlotineLiSync(Pi=3.5, Delta=1.0, K=K), 0.0,
                       effects=effects)


Q0 = np.random.default_rng(0).uniform(-1, 1, (6, 4, 1))


def _late_rms(net, dt, key, t_final=3.0):
    tr = npc.simulate(net, Q0, None, t_final=t_final, dt=dt, save_every=int(round(0.01 / dt)), key=jax.random.key(key))
    return float(np.sqrt(np.mean(np.asarray(tr.q)[:, tr.t.shape[0] // 2:] ** 2)))


@pytest.mark.slow
def test_noise_statistics_do_not_change_with_dt():
    """Cor. 1 (Pi 3.5, Delta 1, K 12) on four unit masses, a 1 kHz sensor with q_std = 1e-2: the
    late RMS tracking error at dt = 1e-3 and dt/4 agrees sample path by sample path (the same
    draws at the same sensor instants), for several keys; across keys it scatters by a few %."""
    noisy = _sync((fx.MeasurementNoise(q_std=1e-2, period=1e-3),))
    coarse = [_late_rms(noisy, 1e-3, k) for k in range(3)]
    fine = [_late_rms(noisy, 2.5e-4, k) for k in range(3)]
    np.testing.assert_allclose(fine, coarse, rtol=1e-6)
    assert 1e-4 < min(coarse) and np.std(coarse) / np.mean(coarse) < 0.2
    # a density is a per-sample deviation at the sensor's rate: std = density / sqrt(period)
    dens = _sync((fx.MeasurementNoise(q_density=1e-2 * np.sqrt(1e-3), period=1e-3),))
    np.testing.assert_allclose(_late_rms(dens, 1e-3, 0), coarse[0], rtol=1e-12)
    with pytest.raises(ValueError, match="sample period"):
        npc.simulate(_sync((fx.MeasurementNoise(q_std=1e-2),)), Q0, None, t_final=0.1, dt=1e-3, key=jax.random.key(0))


@pytest.mark.slow
def test_neighbours_receive_the_measured_values():
    """Noise plus a zero delay, or plus packet loss that loses nothing, is the noisy loop: every
    value the law reads from a sensor, its own and its neighbours', carries that sensor's noise."""
    kw = dict(t_final=0.5, dt=1e-3, save_every=50, key=jax.random.key(3))
    noise = fx.MeasurementNoise(q_std=1e-2, v_std=1e-2, period=2e-3)
    ref = npc.simulate(_sync((noise,)), Q0, None, **kw)
    for extra in (fx.Delay(0.0), fx.PacketLoss(0.0, period=1e-3)):
        got = npc.simulate(_sync((noise, extra)), Q0, None, **kw)
        np.testing.assert_allclose(np.asarray(got.q), np.asarray(ref.q), rtol=0, atol=1e-12, err_msg=extra.name)
    clean = npc.simulate(_sync(), Q0, None, t_final=0.5, dt=1e-3, save_every=50)
    assert np.abs(np.asarray(ref.q) - np.asarray(clean.q)).max() > 1e-4  # the noise is really there


def _arcak_dde(T, K, Kz, q0, v0, t_end, history):
    """Two unit masses on one edge (0 -> 1) under Arcak with delay ``T``: each endpoint's copy
    of ``z`` integrates the delayed neighbour velocity minus its own; method of steps, DOP853."""
    past = {"v": lambda t: np.zeros(2) if history == "rest" else np.asarray(v0, float)}
    x = np.array([*q0, *v0, q0[1] - q0[0], q0[1] - q0[0]], float)  # q0, q1, v0, v1, z_tail, z_head
    ts, qs = [0.0], [x[:2].copy()]
    t0 = 0.0
    while t0 < t_end - 1e-12:
        vd = past["v"]

        def rhs(t, y, vd=vd):
            q, v, za, zb = y[:2], y[2:4], y[4], y[5]
            dv = vd(t - T)
            a0 = -K * v[0] + Kz * za
            a1 = -K * v[1] - Kz * zb
            return [v[0], v[1], a0, a1, dv[1] - v[0], v[1] - dv[0]]

        t1 = min(t0 + T, t_end)
        sol = solve_ivp(rhs, (t0, t1), x, method="DOP853", rtol=1e-12, atol=1e-12, dense_output=True)
        x = sol.y[:, -1]
        prev, seg = past["v"], sol.sol
        past["v"] = lambda t, prev=prev, seg=seg, a=t0: prev(t) if t < a else seg(t)[2:4]
        t0 = t1
        ts.append(t1)
        qs.append(x[:2].copy())
    return np.array(ts), np.array(qs), x[2:4]


@pytest.mark.slow
def test_delay_history_is_consistent():
    """Two unit masses under Arcak (K 1, K_z 5), Delay(0.1), v0 = (1, 0): with the default
    history (at rest at q0 before t0) the rollout is the hand-written DDE's (method of steps),
    and the loop comes to rest; the old held history ('hold') makes both agents drift at about
    1/6 m/s for ever, the artefact it was."""
    g = npc.Graph.path(2)
    law = npc.controllers.ArcakDiffusive(K=1.0, K_z=5.0)
    q0, v0 = np.zeros((2, 1)), np.array([[1.0], [0.0]])
    net = npc.Network(g, npc.models.PointMass(np.ones(2)), law, 0.0, effects=(fx.Delay(0.1),))
    tr = npc.simulate(net, q0, v0, t_final=3.0, dt=1e-3, save_every=100)
    ts, qs, _ = _arcak_dde(0.1, 1.0, 5.0, [0.0, 0.0], [1.0, 0.0], 3.0, "rest")
    np.testing.assert_allclose(ts, np.asarray(tr.t), atol=1e-12)
    np.testing.assert_allclose(np.asarray(tr.q)[:, :, 0], qs, rtol=0, atol=2e-5)
    long = npc.simulate(net, q0, v0, t_final=60.0, dt=1e-2, save_every=1000)
    assert np.abs(np.asarray(long.v)[-1]).max() < 1e-3
    held = net.replace(effects=(fx.Delay(0.1, history="hold"),))
    drift = npc.simulate(held, q0, v0, t_final=60.0, dt=1e-2, save_every=1000)
    np.testing.assert_allclose(np.asarray(drift.v)[-1, :, 0], [1 / 6, 1 / 6], atol=5e-3)
    # a history of the user's: agents that were moving at v0 before t0 (q = q0 + v0 t): the DDE's too
    moving = net.replace(effects=(fx.Delay(0.1, history=lambda t: (q0 + v0 * t, v0)),))
    tm = npc.simulate(moving, q0, v0, t_final=1.0, dt=1e-3, save_every=100)
    ts, qs, _ = _arcak_dde(0.1, 1.0, 5.0, [0.0, 0.0], [1.0, 0.0], 1.0, "hold")
    np.testing.assert_allclose(np.asarray(tm.q)[:, :, 0], qs, rtol=0, atol=2e-5)


LIMIT = 35.99


def _peaks():
    ref = npc.reference.Sinusoid(amplitude=1.0, omega=6.0)
    law = npc.controllers.BacksteppingSync(Pi=20.0, Delta=1.0, K=30.0)
    net = npc.Network(npc.Graph.path(2), npc.models.PointMass(np.ones(2)), law, ref, effects=(fx.Saturation(LIMIT),))
    return net, np.zeros((2, 1)), np.full((2, 1), 6.0)


@pytest.mark.slow
def test_saturation_is_recorded_at_every_step():
    """Two unit masses under Prop. 2 on the sinusoid q_d = sin(6t), started on it: the law asks
    m q_d'' = -36 sin(6t), clipped by Saturation(35.99) only around its first peak (t = 0.262 s),
    between the saved points of save_every = 100. The monitors count the steps on which the law
    asked more than the limit exactly as the law's own torque at every step of the save_every = 1
    rollout does, and report the largest ratio; no saved torque is at the limit."""
    net, q0, v0 = _peaks()
    sparse = npc.simulate(net, q0, v0, t_final=0.5, dt=1e-3, save_every=100)
    dense = npc.simulate(net, q0, v0, t_final=0.5, dt=1e-3, save_every=1)
    bare = net.replace(effects=())
    x = npc.State(np.moveaxis(np.asarray(dense.q)[:-1], 0, -1), np.moveaxis(np.asarray(dense.v)[:-1], 0, -1), None)
    asked = np.asarray(jax.vmap(lambda t, q, v: bare.applied_torque(t, npc.State(q[..., None], v[..., None], None))[..., 0],
                                in_axes=(0, -1, -1))(dense.t[:-1], x.q, x.v))  # (T, N, n)
    over = (np.abs(asked) > LIMIT).reshape(asked.shape[0], -1).any(1)
    assert 0 < over.sum() < 100
    assert not (np.abs(np.asarray(sparse.tau)) >= LIMIT - 1e-9).any()  # the saved points never see it
    assert int(sparse.monitors["saturated_steps"]) == int(over.sum()), (sparse.monitors, over.sum())
    np.testing.assert_allclose(float(sparse.monitors["max_torque_ratio"]), np.abs(asked).max() / LIMIT, rtol=1e-12)


@pytest.mark.parametrize("effect, match", [
    (fx.Delay(5.0), "neighbours never update"),
    (fx.SampledData(1.0), "longer than the run"),
    (fx.PacketLoss(0.2, period=1.0), "longer than the run"),
])
def test_effect_parameters_are_checked_against_the_run(effect, match):
    with pytest.raises(ValueError, match="loses every message"):
        fx.PacketLoss(1.0, period=0.01)
    with pytest.raises(ValueError, match=match):
        npc.simulate(_sync((effect,)), Q0[0], None, t_final=0.5, dt=1e-2, key=jax.random.key(0))


def test_certificate_sees_saturation_between_saved_points():
    """The pair of the test above: the certificate reads the monitors, so it does not claim the
    nominal rate where the torque was clipped only between saved points."""
    net, q0, v0 = _peaks()
    tr = npc.simulate(net, q0, v0, t_final=0.5, dt=1e-3, save_every=100)
    assert int(tr.monitors["saturated_steps"]) > 0
    cert = npc.certify(net, tr)
    assert not bool(np.all(cert.covered))


def test_switching_under_arcak_says_the_formation_is_lost():
    """Three unit masses on a path under Arcak (K 1, K_z 5, z_d = 0), the second edge off from
    0.5 s to 3 s while the agents move: ``z - B^T q`` of that edge moves (the integrated relative
    velocity it missed, computed here from the saved trajectory), so the relative positions settle
    off ``z_d``; the certificate does not cover the sample and says the formation is lost. With the
    edge always on the offset stays put and the sample is covered."""
    g = npc.Graph.path(3)
    law = npc.controllers.ArcakDiffusive(K=1.0, K_z=5.0)
    net = npc.Network(g, npc.models.PointMass(np.ones(3)), law, 0.0,
                      effects=(fx.Switching([0.0, 0.5, 3.0], [[1.0, 1.0], [1.0, 0.0], [1.0, 1.0]]),))
    q0, v0 = np.zeros((3, 1)), np.array([[0.0], [0.0], [1.0]])
    tr = npc.simulate(net, q0, v0, t_final=8.0, dt=1e-3, save_every=10)
    q, z = np.asarray(tr.q)[..., 0], np.asarray(tr.zeta)[..., 0]
    rel = q[:, 2] - q[:, 1]  # B^T q of edge (1, 2)
    offset = (z[-1, 1] - rel[-1]) - (z[0, 1] - rel[0])
    # independently: while the edge was off, z stood still and the relative position moved on
    off = (np.asarray(tr.t) >= 0.5) & (np.asarray(tr.t) < 3.0)
    i0, i1 = np.flatnonzero(off)[[0, -1]]
    np.testing.assert_allclose(offset, -(rel[i1 + 1] - rel[i0]), rtol=2e-2)
    assert abs(offset) > 0.03
    cert = npc.certify(net, tr)
    assert not bool(cert.covered)
    assert any("formation is lost" in n for n in cert.notes)
    steady = net.replace(effects=(fx.Switching([0.0], [[1.0, 1.0]]),))
    assert bool(npc.certify(steady, npc.simulate(steady, q0, v0, t_final=8.0, dt=1e-3, save_every=10)).covered)
