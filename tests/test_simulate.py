"""The RK4 rollout: order, batching, save_every, compile reuse, float32, divergence, dt check, AD.

References: DOP853 of the numpy arm network (:class:`_reference.NumpyNetwork`) for the order,
loops of single runs for batching, the full run for ``save_every``, the float64 run for float32,
a batch without the bad samples for divergence, the closed loop's eigenvalues from
:func:`_reference.point_mass_closed_loop` with a bisection of RK4's stability boundary for the
dt check, and central finite differences for ``jax.grad``.
"""

from __future__ import annotations

import re
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.integrate import solve_ivp

import netpbc as npc
from _reference import NumpyNetwork, SpongArms, point_mass_closed_loop, rk4_dt_limit_bisect, sinusoid

# ---------------------------------------------------------------------- a nonlinear arm network
N_ARM = 3
ARM = dict(m1=np.array([2.0, 1.5, 2.5]), m2=np.array([1.5, 2.0, 1.8]), lc1=0.5, lc2=0.5, I1=0.4,
           I2=np.array([0.4, 0.5, 0.3]))
ARM_GAINS = dict(Pi=1.5, K=np.array([2.0, 2.5, 3.0]), K_zeta=2.0, zeta_d=0.1)
REF = dict(amplitude=np.array([0.5, 0.3]), omega=np.array([1.5, 2.0]), phase=np.array([0.0, 0.4]),
           offset=np.array([0.2, 0.6]))
H = 0.005  # finest step of the order test
S = 160  # steps per run (static): t* = S H = 0.8 s


def arm_net(**gains):
    return npc.Network(npc.Graph.ring(N_ARM), npc.models.TwoLinkArm(**ARM),
                       npc.controllers.ArtificialSpring(**{**ARM_GAINS, **gains}), npc.reference.Sinusoid(**REF))


def arm_ics(batch=(), seed=0):
    rng = np.random.default_rng(seed)
    q0 = REF["offset"] + rng.uniform(-0.8, 0.8, batch + (N_ARM, 2))
    v0 = rng.uniform(-1.0, 1.0, batch + (N_ARM, 2))
    return q0, v0


def flat(traj, k):
    return np.concatenate([np.asarray(traj.q[k]).ravel(), np.asarray(traj.v[k]).ravel(), np.asarray(traj.zeta[k]).ravel()])


def test_rk4_order_four():
    """Error at t* = 0.8 s vs DOP853 (rtol 1e-13) of the numpy arm network for dt = 0.005 .. 0.04:
    the slope of log error against log dt is 4 +- 0.2. The four runs share one compiled rollout
    (same number of steps; the coarser runs simply go further and are read at step S / 2^j)."""
    net = arm_net()
    q0, v0 = arm_ics()
    npn = NumpyNetwork("artificial_spring", SpongArms(N_ARM, **ARM), net.graph.edges, ARM_GAINS,
                       lambda t: sinusoid(t, *REF.values(), 2))
    x0 = np.concatenate([q0.ravel(), v0.ravel(), np.full(2 * N_ARM, ARM_GAINS["zeta_d"])])  # zeta(0) = zeta_d
    sol = solve_ivp(npn.rhs, (0.0, S * H), x0, method="DOP853", rtol=1e-13, atol=1e-13)
    x_ref = sol.y[:, -1]
    dts, errs = [], []
    count = None
    for j in range(4):
        dt = H * 2**j
        traj = npc.simulate(net, q0, v0, dt=dt, num_steps=S, save_every=1)
        count = npc.trace_count() if count is None else count
        k = S // 2**j
        assert abs(float(traj.t[k]) - S * H) < 1e-12
        dts.append(dt)
        errs.append(np.abs(flat(traj, k) - x_ref).max() / np.abs(x_ref).max())
    assert npc.trace_count() == count  # dt changes, steps do not: no retrace
    slope = np.polyfit(np.log(dts), np.log(errs), 1)[0]
    assert abs(slope - 4.0) <= 0.2, (slope, errs)
    assert errs[0] > 1e3 * 1e-13  # the finest error is well above the reference's


def test_batch_equals_loop_and_shapes():
    """A (2, 3) batch equals the (6,) batch and six single runs (to 1e-13); every field has the
    batch axes first: (..., T, N, n), (..., T, E, n), (..., T) and (...,)."""
    net = arm_net()
    q0, v0 = arm_ics((2, 3), seed=1)
    b2 = npc.simulate(net, q0, v0, dt=H, num_steps=S, save_every=1)
    b1 = npc.simulate(net, q0.reshape(6, N_ARM, 2), v0.reshape(6, N_ARM, 2), dt=H, num_steps=S, save_every=1)
    T, E = S + 1, net.num_edges
    assert b2.q.shape == b2.v.shape == b2.tau.shape == (2, 3, T, N_ARM, 2)
    assert b2.zeta.shape == (2, 3, T, E, 2) and b2.storage.shape == (2, 3, T)
    assert b2.status.shape == b2.failure_time.shape == (2, 3) and b2.t.shape == (T,)
    assert b1.q.shape == (6, T, N_ARM, 2) and b1.status.shape == (6,)
    fields = ("q", "v", "zeta", "tau", "storage")
    for f in fields:
        np.testing.assert_array_equal(np.asarray(getattr(b2, f)).reshape(np.shape(getattr(b1, f))), getattr(b1, f))
    for i in range(6):
        one = npc.simulate(net, q0.reshape(6, N_ARM, 2)[i], v0.reshape(6, N_ARM, 2)[i], dt=H, num_steps=S, save_every=1)
        assert one.q.shape == (T, N_ARM, 2) and one.storage.shape == (T,) and one.status.shape == ()
        for f in fields:
            a, b = np.asarray(getattr(b1, f))[i], np.asarray(getattr(one, f))
            np.testing.assert_allclose(a, b, rtol=1e-13, atol=1e-13 * np.abs(b).max(), err_msg=f)
        sample = b2[divmod(i, 3)]
        np.testing.assert_array_equal(np.asarray(sample.q), np.asarray(b1.q)[i])


def pendulum_net():
    """Three pendulums on a path under Prop. 1 with a Sinusoid reference (cheap to compile)."""
    return npc.Network(npc.Graph.path(3), npc.models.Pendulum(mass=np.array([1.0, 1.5, 0.7]), length=0.8),
                       npc.controllers.ArtificialSpring(Pi=3.0, K=10.0, K_zeta=4.0, zeta_d=0.1),
                       npc.reference.Sinusoid(0.4, 1.5, offset=0.2))


PEND_Q0 = np.array([[[0.5], [-0.3], [1.0]], [[0.1], [0.2], [0.3]], [[-1.0], [0.4], [0.0]], [[0.7], [0.7], [-0.7]]])
PEND_V0 = np.array([[[0.0], [0.5], [-0.5]], [[1.0], [0.0], [0.0]], [[0.2], [-0.2], [0.1]], [[0.0], [0.3], [0.0]]])


@pytest.mark.slow
def test_save_every_subsamples_the_full_run():
    """save_every = 10 keeps T = 200/10 + 1 points, equal to the full run's every 10th point."""
    net = pendulum_net()
    full = npc.simulate(net, PEND_Q0, PEND_V0, dt=2e-3, num_steps=200, save_every=1, check_dt="off")
    sub = npc.simulate(net, PEND_Q0, PEND_V0, dt=2e-3, num_steps=200, save_every=10, check_dt="off")
    assert sub.q.shape == (4, 21, 3, 1) and sub.t.shape == (21,) and full.q.shape == (4, 201, 3, 1)
    np.testing.assert_allclose(np.asarray(sub.t), np.asarray(full.t)[::10], rtol=0, atol=1e-15)
    for f in ("q", "v", "zeta", "tau", "storage"):
        a, b = np.asarray(getattr(sub, f)), np.asarray(getattr(full, f))[:, ::10]
        np.testing.assert_allclose(a, b, rtol=1e-13, atol=1e-13 * np.abs(b).max(), err_msg=f)


def test_divergent_sample_is_flagged_and_isolated():
    """In a batch of 4 pendulum networks, one sample gets a huge initial velocity (|x| > 1e10 after
    a step: DIVERGED) and one a position whose control torque overflows (NONFINITE); the other two
    are bit-identical to the same batch without them; saved values after the failure are NaN."""
    net = pendulum_net()
    bad_q, bad_v = PEND_Q0.copy(), PEND_V0.copy()
    bad_v[1, 2, 0] = 2e10
    bad_q[3, 0, 0] = 1e307
    good = npc.simulate(net, PEND_Q0, PEND_V0, dt=2e-3, num_steps=200, save_every=10, check_dt="off")
    bad = npc.simulate(net, bad_q, bad_v, dt=2e-3, num_steps=200, save_every=10, check_dt="off")
    status = np.asarray(bad.status)
    assert status[1] == npc.Status.DIVERGED and status[3] == npc.Status.NONFINITE
    assert list(bad.status_labels) == ["ok", "diverged", "ok", "nonfinite"]
    assert np.all(np.asarray(good.status) == npc.Status.OK) and list(bad.ok) == [True, False, True, False]
    assert float(bad.failure_time[1]) == pytest.approx(2e-3) and np.isinf(float(bad.failure_time[0]))
    keep = [0, 2]
    for f in ("q", "v", "zeta", "tau", "storage"):
        np.testing.assert_array_equal(np.asarray(getattr(bad, f))[keep], np.asarray(getattr(good, f))[keep], err_msg=f)
    q1 = np.asarray(bad.q)[1]
    assert np.all(np.isfinite(q1[0])) and np.all(np.isnan(q1[1:]))
    assert np.all(np.isnan(np.asarray(bad.storage)[3, 1:]))


# ---------------------------------------------------------------------- point-mass network
PM_MASSES = np.array([1.0, 0.5, 2.0, 1.0])


def pm_net(law="artificial_spring", **gains):
    g = npc.Graph.ring(4)
    ctrl = {"artificial_spring": npc.controllers.ArtificialSpring, "arcak": npc.controllers.ArcakDiffusive}[law]
    return npc.Network(g, npc.models.PointMass(mass=PM_MASSES, dim=1), ctrl(**gains), npc.reference.Constant(0.36))


STIFF = {
    # fast real modes K_i / m_i up to 300 1/s
    "artificial_spring": dict(Pi=3.5, K=np.array([200.0, 150.0, 300.0, 120.0]), K_zeta=5.0, zeta_d=0.0),
    # lightly damped springs: complex eigenvalues near the imaginary axis
    "arcak": dict(K=0.5, K_z=np.array([400.0, 900.0, 300.0, 600.0]), z_d=0.0),
}


@pytest.mark.parametrize("law", list(STIFF))
def test_unstable_dt_is_refused_naming_the_limit(law):
    """A dt beyond RK4's stability region raises ValueError naming dt and the largest stable dt,
    which equals (to the 4 printed digits) the limit from the eigenvalues of the numpy closed-loop
    matrix and a bisection of |R(lambda dt)| = 1; check_dt="warn" warns and runs; dt just below
    the limit runs."""
    gains = STIFF[law]
    net = pm_net(law, **gains)
    F, L = point_mass_closed_loop(law, 4, net.graph.edges, 1, PM_MASSES, gains)
    limit = rk4_dt_limit_bisect(np.linalg.eigvals(F[:, : L.nx]))
    q0 = np.array([[0.1], [0.4], [-0.2], [0.3]])
    v0 = np.zeros((4, 1))
    with pytest.raises(ValueError, match=r"dt = [0-9.e-]+ s is outside RK4's stability region") as err:
        npc.simulate(net, q0, v0, dt=1.02 * limit, num_steps=10)
    msg = str(err.value)
    reported = float(re.search(r"largest stable dt is about ([0-9.e-]+) s", msg).group(1))
    assert reported == pytest.approx(limit, rel=1e-3)
    assert f"{1.02 * limit:g}" in msg
    with pytest.warns(UserWarning, match="largest stable dt"):
        traj = npc.simulate(net, q0, v0, dt=1.02 * limit, num_steps=10, check_dt="warn")
    assert traj.q.shape == (11, 4, 1)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        traj = npc.simulate(net, q0, v0, dt=0.98 * limit, num_steps=10)
    assert traj.ok


def test_trace_count_reuse():
    """Gains, masses, initial conditions, dt (same number of steps), the reference value and the
    edge endpoints (same N, E) are traced: none retraces the rollout; a new step count does."""
    net = pm_net(**STIFF["artificial_spring"])
    q0 = np.array([[0.1], [0.4], [-0.2], [0.3]])
    v0 = np.zeros((4, 1))
    run = lambda n, q=q0, v=v0, dt=1e-3, steps=10: npc.simulate(n, q, v, dt=dt, num_steps=steps)  # noqa: E731
    base = run(net)
    count = npc.trace_count()
    outs = [
        run(net.replace(K=np.array([20.0, 15.0, 30.0, 12.0]), Pi=1.5, K_zeta=2.0, zeta_d=0.3)),
        run(net.replace(model=npc.models.PointMass(mass=np.array([3.0, 1.0, 1.0, 0.7]), dim=1))),
        run(net, q=q0[::-1] * 2, v=q0),
        run(net, dt=2e-3),
        run(net.replace(reference=npc.reference.Constant(-1.0))),
        run(net.replace(graph=npc.Graph(4, [(0, 1), (0, 2), (0, 3), (1, 2)]))),  # another graph, same N and E
    ]
    assert npc.trace_count() == count
    for o in outs:  # each change did change the result
        assert not np.array_equal(np.asarray(o.q), np.asarray(base.q))
    run(net, steps=20)
    assert npc.trace_count() == count + 1


@pytest.mark.slow
def test_float32_rollout():
    """With x64 disabled (jax.enable_x64(False) context) a rollout runs in float32, agrees with the
    float64 run to float32 accuracy, and certifies with the float32 defaults."""
    def build():
        g = npc.Graph.ring(4)
        return npc.Network(g, npc.models.PointMass(mass=PM_MASSES, dim=1),
                           npc.controllers.ArtificialSpring(Pi=3.5, K=12.0, K_zeta=5.0), npc.reference.Constant(0.36))

    q0 = np.array([[0.1], [0.4], [-0.2], [0.3]])
    t64 = npc.simulate(build(), q0, 0 * q0, t_final=1.0, dt=1e-3, save_every=50, check_dt="off")
    with jax.enable_x64(False):
        net32 = build()
        t32 = npc.simulate(net32, q0, 0 * q0, t_final=1.0, dt=1e-3, save_every=50)  # dt check in float32 too
        cert = npc.certify(net32, t32)
        assert t32.q.dtype == jnp.float32 and t32.storage.dtype == jnp.float32 and t32.t.dtype == jnp.float32
    assert t64.q.dtype == jnp.float64
    assert bool(t32.ok)
    np.testing.assert_allclose(np.asarray(t32.q, float), np.asarray(t64.q), rtol=0, atol=2e-6)
    np.testing.assert_allclose(np.asarray(t32.storage, float), np.asarray(t64.storage), rtol=1e-4, atol=1e-7)
    assert bool(cert.holds)


@pytest.mark.slow
def test_grad_of_rollout_equals_finite_differences():
    """jax.grad of a rollout cost w.r.t. a scalar gain K and a per-agent gain Pi (N,) equals
    central finite differences of the same cost (float64, relative step 1e-5). One jitted
    value_and_grad serves the gradient and the finite differences."""
    net = pm_net(Pi=np.array([2.0, 3.0, 2.5, 1.5]), K=6.0, K_zeta=3.0, zeta_d=0.1)
    q0 = np.array([[0.5], [-0.4], [0.2], [0.9]])
    v0 = np.array([[0.0], [0.3], [-0.2], [0.1]])

    def cost(K, Pi):
        traj = npc.simulate(net.replace(K=K, Pi=Pi), q0, v0, dt=1e-2, num_steps=100, save_every=10, check_dt="off")
        return jnp.sum(traj.storage) * 0.1 + jnp.sum(traj.q[-1] ** 2)

    vg = jax.jit(jax.value_and_grad(cost, argnums=(0, 1)))
    K0, Pi0 = 6.0, np.array([2.0, 3.0, 2.5, 1.5])
    _, (gK, gPi) = vg(K0, Pi0)
    f = lambda K, Pi: float(vg(K, Pi)[0])  # noqa: E731
    h = 1e-5 * K0
    fdK = (f(K0 + h, Pi0) - f(K0 - h, Pi0)) / (2 * h)
    np.testing.assert_allclose(float(gK), fdK, rtol=1e-7)
    for i in range(4):
        e = np.zeros(4)
        e[i] = 1e-5 * Pi0[i]
        fd = (f(K0, Pi0 + e) - f(K0, Pi0 - e)) / (2 * e[i])
        np.testing.assert_allclose(float(gPi[i]), fd, rtol=1e-7)
    assert abs(float(gK)) > 1e-6 and np.all(np.abs(np.asarray(gPi)) > 1e-6)


def test_reference_derivatives():
    """Sinusoid's closed-form (q_d, q_d', q_d'') and a user callable's autodiff derivatives equal
    the numpy formulas; per-dof parameters broadcast; numbers become Constant references."""
    amp, om, ph, off = np.array([0.5, 0.3]), np.array([1.5, 2.0]), np.array([0.0, 0.4]), np.array([0.2, 0.6])
    sin_ref = npc.reference.Sinusoid(amp, om, ph, off)
    fn_ref = npc.reference.Function(lambda t: jnp.asarray(off) + jnp.asarray(amp) * jnp.sin(jnp.asarray(om) * t + jnp.asarray(ph)))
    for t in (0.0, 0.37, 2.9):
        expect = sinusoid(t, amp, om, ph, off, 2)
        for ref in (sin_ref, fn_ref):
            got = ref.derivatives(jnp.asarray(t), 2)
            for a, b in zip(got, expect):
                np.testing.assert_allclose(np.asarray(a), b, rtol=1e-14, atol=1e-14)
    const = npc.Network(npc.Graph.ring(3), npc.models.PointMass(dim=2), npc.controllers.SlotineLiSync(), 0.36).reference
    qd, dqd, ddqd = const.derivatives(jnp.asarray(1.0), 2)
    np.testing.assert_array_equal(np.asarray(qd), [0.36, 0.36])
    assert np.all(np.asarray(dqd) == 0) and np.all(np.asarray(ddqd) == 0)
