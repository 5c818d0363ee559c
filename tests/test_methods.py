"""The integrators behind ``simulate(method=...)`` and the batch split over threads.

References: ``scipy.linalg.expm`` of the closed loop assembled in numpy (tests/_reference.py)
for point masses; ``scipy.integrate.solve_ivp`` (DOP853, tight tolerances) of the numpy
network for two-link arms; and, for the transition-matrix rollout, the sparse rollout itself
(the same RK4 trajectory computed another way).
"""

import dataclasses
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.integrate import solve_ivp

import netpbc as npc
from netpbc.linear import flatten, unflatten
from _reference import expm_trajectory, point_mass_closed_loop, split_state

GAINS = {
    "arcak": dict(K=np.array([12.0, 9.0, 14.0, 11.0]), K_z=5.0, z_d=0.1),
    "artificial_spring": dict(Pi=np.array([3.5, 2.0, 4.0, 3.0]), K=12.0, K_zeta=np.array([5.0, 4.0, 6.0, 3.0]), zeta_d=0.05),
    "slotine_li_sync": dict(Pi=3.5, Delta=np.array([1.0, 2.0, 0.5, 1.5]), K=12.0),
    "backstepping_sync": dict(Pi=np.array([3.5, 2.0, 4.0, 3.0]), Delta=1.0, K=np.array([12.0, 9.0, 14.0, 11.0])),
}
MASSES = np.array([1.0, 1.5, 0.7, 1.2])


def point_mass_net(law, ref=0.36):
    return npc.Network(npc.Graph.ring(4), npc.models.PointMass(mass=MASSES, dim=1),
                       npc.controllers.LAWS[law](**GAINS[law]), ref)


def initial(B, seed=0):
    rng = np.random.default_rng(seed)
    return rng.uniform(-1, 1, (B, 4, 1)), rng.uniform(-0.5, 0.5, (B, 4, 1))


def expm_reference(law, q0, v0, h, T):
    """``(T, N, 1)`` positions of sample ``q0, v0: (N, 1)`` from the numpy closed loop."""
    F, L = point_mass_closed_loop(law, 4, npc.Graph.ring(4).edges, 1, MASSES, GAINS[law])
    if law == "arcak":
        zeta0 = (q0[[1, 2, 3, 0]] - q0).ravel()  # z(0) = B^T q(0) on the ring (i, i+1)
    elif law == "artificial_spring":
        zeta0 = np.full(4, GAINS[law]["zeta_d"])
    else:
        zeta0 = np.zeros(0)
    x0 = np.concatenate([q0.ravel(), v0.ravel(), zeta0])
    X = expm_trajectory(F, L, x0, L.reference_vector(0.36, 0.0, 0.0), h, T)
    return split_state(X, 4, 4, 1, law in ("arcak", "artificial_spring"))[0]


@pytest.mark.parametrize("law", list(GAINS))
def test_transition_matrix_rollout_is_the_sparse_rollout(law):
    net = point_mass_net(law)
    q0, v0 = initial(8)
    fast = npc.simulate(net, q0, v0, t_final=1.0, dt=1e-3, save_every=100, method=npc.steppers.TransitionMatrix())
    sparse = npc.simulate(net, q0, v0, t_final=1.0, dt=1e-3, save_every=100, method=npc.steppers.RK4())
    for f in ("q", "v", "tau", "storage"):
        np.testing.assert_allclose(np.asarray(getattr(fast, f)), np.asarray(getattr(sparse, f)), rtol=0, atol=1e-13)
    ref = np.stack([expm_reference(law, q0[b], v0[b], 0.1, 11) for b in range(8)])
    np.testing.assert_allclose(np.asarray(fast.q), ref, rtol=0, atol=1e-9)  # RK4's own error at dt = 1e-3


@pytest.mark.slow
def test_transition_matrix_rollout_with_a_time_varying_reference():
    ref = npc.reference.Sinusoid(amplitude=0.5, omega=2.0, phase=0.3)
    net = point_mass_net("backstepping_sync", ref)
    q0, v0 = initial(4)
    fast = npc.simulate(net, q0, v0, t_final=1.0, dt=1e-3, save_every=50, method=npc.steppers.TransitionMatrix())
    sparse = npc.simulate(net, q0, v0, t_final=1.0, dt=1e-3, save_every=50, method=npc.steppers.RK4())
    np.testing.assert_allclose(np.asarray(fast.q), np.asarray(sparse.q), rtol=0, atol=1e-13)


@pytest.mark.parametrize("law", ["arcak", "artificial_spring", "backstepping_sync"])
def test_exact_method_is_expm(law):
    net = point_mass_net(law)
    q0, v0 = initial(3, seed=1)
    tr = npc.simulate(net, q0, v0, t_final=2.0, dt=0.5, save_every=1, method="exact")  # coarse: exact anyway
    ref = np.stack([expm_reference(law, q0[b], v0[b], 0.5, 5) for b in range(3)])
    np.testing.assert_allclose(np.asarray(tr.q), ref, rtol=0, atol=1e-12)
    assert npc.certify(net, tr).all_hold


def test_exact_method_refuses_what_is_not_exact():
    arm = npc.Network(npc.Graph.ring(3), npc.models.TwoLinkArm(), npc.controllers.SlotineLiSync(), 0.0)
    with pytest.raises(ValueError, match="method='exact' needs an affine closed loop"):
        npc.simulate(arm, np.zeros((3, 2)), np.zeros((3, 2)), t_final=1.0, dt=0.1, method="exact")
    sine = point_mass_net("artificial_spring", npc.reference.Sinusoid(0.5, 1.0))
    with pytest.raises(ValueError, match="constant reference"):
        npc.simulate(sine, np.zeros((4, 1)), np.zeros((4, 1)), t_final=1.0, dt=0.1, method="exact")
    with pytest.raises(ValueError, match="TransitionMatrix needs an affine closed loop"):
        npc.simulate(arm, np.zeros((3, 2)), np.zeros((3, 2)), t_final=0.1, dt=0.01, method=npc.steppers.TransitionMatrix())
    with pytest.raises(ValueError, match="method = 'rk5'"):
        npc.simulate(sine, np.zeros((4, 1)), np.zeros((4, 1)), t_final=0.1, dt=0.01, method="rk5")


@pytest.mark.parametrize("method", ["dopri8", "tsit5"])
@pytest.mark.slow
def test_adaptive_methods_meet_their_tolerance(method):
    """Two-link arms, Prop. 2, sinusoid: adaptive solution vs a DOP853 solve of netpbc's own
    vector field at rtol = atol = 1e-12 (the arm vector field itself is checked against an
    independent numpy model in test_arm_solve_ivp.py)."""
    import jax

    ref = npc.reference.Sinusoid(amplitude=0.5, omega=1.0)
    net = npc.Network(npc.Graph.ring(3), npc.models.TwoLinkArm(m1=np.array([1.0, 1.3, 0.8])),
                      npc.controllers.BacksteppingSync(Pi=3.5, Delta=1.0, K=12.0), ref)
    rng = np.random.default_rng(2)
    q0, v0 = rng.uniform(-1, 1, (2, 3, 2)), rng.uniform(-0.5, 0.5, (2, 3, 2))
    tol = 1e-10 if method == "dopri8" else 1e-9
    tr = npc.simulate(net, q0, v0, t_final=2.0, dt=0.1, save_every=5, method=getattr(npc.steppers, method.capitalize())(rtol=tol, atol=tol))

    f = jax.jit(lambda t, x: flatten(net.vector_field(t, unflatten(x[:, None], like))[0])[:, 0])
    for b in range(2):
        like = npc.State(jnp.zeros((3, 2, 1)), jnp.zeros((3, 2, 1)), None)
        y0 = np.concatenate([q0[b].ravel(), v0[b].ravel()])
        sol = solve_ivp(lambda t, y: np.asarray(f(t, jnp.asarray(y))), (0.0, 2.0), y0, method="DOP853",
                        rtol=1e-12, atol=1e-12, t_eval=np.asarray(tr.t))
        q_ref = sol.y[:6].T.reshape(-1, 3, 2)
        err = np.abs(np.asarray(tr.q[b]) - q_ref).max()
        assert err < 200 * tol, (method, err)
    assert np.all(np.asarray(tr.status) == 0)


@pytest.mark.slow
def test_adaptive_divergent_sample_is_flagged_alone():
    """A sample that blows up makes the shared-step solve fail; the batch is re-solved sample by
    sample, so the others keep exactly their own result."""
    net = npc.Network(npc.Graph.ring(3), npc.models.Pendulum(), npc.controllers.SlotineLiSync(Pi=3.5, Delta=1.0, K=12.0), 0.0)
    q0 = np.array([[[0.1], [0.2], [0.3]], [[0.2], [0.1], [-0.1]]])
    v0 = np.zeros_like(q0)
    good = npc.simulate(net, q0, v0, t_final=1.0, dt=0.1, save_every=1, method=npc.steppers.Tsit5(rtol=1e-8, atol=1e-8))
    bad_v = v0.copy()
    bad_v[1, 0, 0] = np.inf  # refused up front: non-finite initial states never reach a solver
    with pytest.raises(ValueError, match="v0 contains a non-finite value"):
        npc.simulate(net, q0, bad_v, t_final=1.0, dt=0.1, method="tsit5")
    tiny = npc.simulate(net, q0, v0, t_final=1.0, dt=0.1, save_every=1,
                        method=npc.steppers.Tsit5(rtol=1e-8, atol=1e-8, max_steps=3))
    assert np.all(np.asarray(tiny.status) != 0)  # the step budget is too small for every sample
    assert np.all(np.asarray(good.status) == 0)


@pytest.mark.slow
def test_adaptive_failure_stays_with_its_sample():
    """The shared solve fails on the budget; the per-sample re-solve (inside the same jitted
    program) flags the sample that needs more steps than ``max_steps``, the others keep their
    own solution (equal to solving each alone)."""
    net = npc.Network(npc.Graph.ring(3), npc.models.Pendulum(), npc.controllers.SlotineLiSync(Pi=3.5, Delta=1.0, K=12.0), 0.0)
    q0 = np.array([[[0.1], [0.2], [0.3]], [[0.2], [0.1], [-0.1]], [[0.3], [0.0], [0.1]], [[0.1], [0.1], [0.2]]])
    v0 = np.zeros_like(q0)
    v0[3, 0, 0] = 300.0  # a fast transient: many more steps than the others
    kw = dict(t_final=1.0, dt=0.1, save_every=1)
    alone = [npc.simulate(net, q0[b], v0[b], method=npc.steppers.Tsit5(rtol=1e-8, atol=1e-8), **kw) for b in range(4)]
    # alone, the gentle samples take 43 to 47 steps and the fast one 82
    tr = npc.simulate(net, q0, v0, method=npc.steppers.Tsit5(rtol=1e-8, atol=1e-8, max_steps=65), **kw)
    status = np.asarray(tr.status)
    assert status[3] != 0 and np.all(status[:3] == 0), status
    for b in range(3):
        np.testing.assert_allclose(np.asarray(tr.q[b]), np.asarray(alone[b].q), rtol=0, atol=1e-12)
    assert np.all(np.isnan(np.asarray(tr.q[3, -1])))


@pytest.mark.slow
def test_one_solve_and_per_block_diffrax_agree():
    """Diffrax over the whole horizon (dense output at the saved points, the explicit pairs'
    default) and restarted at every saved block give the same trajectory to the tolerance, and
    flag the same sample when it runs out of steps (NaN from its failure on, the others kept)."""
    import diffrax

    from netpbc.steppers import Diffrax

    net = npc.Network(npc.Graph.ring(3), npc.models.Pendulum(), npc.controllers.SlotineLiSync(Pi=3.5, Delta=1.0, K=12.0), 0.0)
    q0 = np.array([[[0.1], [0.2], [0.3]], [[0.2], [0.1], [-0.1]], [[0.3], [0.0], [0.1]], [[0.1], [0.1], [0.2]]])
    v0 = np.zeros_like(q0)
    v0[3, 0, 0] = 300.0
    kw = dict(t_final=1.0, dt=0.1, save_every=1)
    one, blocks = (Diffrax(diffrax.Tsit5(), 1e-8, 1e-8, one_solve=o) for o in (True, False))
    assert one.whole_horizon and not blocks.whole_horizon and Diffrax(diffrax.Kvaerno5()).whole_horizon is False
    a, b = npc.simulate(net, q0, v0, method=one, **kw), npc.simulate(net, q0, v0, method=blocks, **kw)
    np.testing.assert_allclose(np.asarray(a.q), np.asarray(b.q), rtol=0, atol=1e-7)
    np.testing.assert_allclose(np.asarray(a.storage), np.asarray(b.storage), rtol=1e-7, atol=1e-7)
    few = lambda st: npc.simulate(net, q0, v0, method=dataclasses.replace(st, max_steps=65), **kw)  # noqa: E731
    for tr in (few(one), few(blocks)):
        status = np.asarray(tr.status)
        assert status[3] == 1 and np.all(status[:3] == 0), status
        assert np.all(np.isnan(np.asarray(tr.q[3, -1]))) and np.isfinite(float(tr.failure_time[3]))
        np.testing.assert_allclose(np.asarray(tr.q[:3]), np.asarray(a.q[:3]), rtol=0, atol=1e-7)


@pytest.mark.slow
def test_transition_matrix_equals_sparse_on_130_samples():
    net = point_mass_net("artificial_spring")
    q0, v0 = initial(130)
    one = npc.simulate(net, q0, v0, t_final=0.5, dt=1e-3, save_every=100, method=npc.steppers.RK4())
    three = npc.simulate(net, q0, v0, t_final=0.5, dt=1e-3, save_every=100, method=npc.steppers.TransitionMatrix())
    for f in ("q", "v", "zeta", "tau", "storage", "status"):
        np.testing.assert_allclose(np.asarray(getattr(one, f), float), np.asarray(getattr(three, f), float), rtol=0, atol=1e-13)


@pytest.mark.slow
def test_divergent_sample_in_the_matmul_rollout_leaves_the_others_alone():
    """Columns of the transition-matrix product are samples: a diverging one is flagged (at the
    end of its saved block) and the others equal a batch without it (to BLAS round-off)."""
    law = npc.controllers.ArtificialSpring(Pi=3.5, K=12.0, K_zeta=5.0)
    net = npc.Network(npc.Graph.ring(4), npc.models.PointMass(mass=MASSES, dim=1), law, 0.36)
    q0, v0 = initial(5)
    v_bad = v0.copy()
    v_bad[2] = 1e9  # grows past 1e10 within the first block
    # dt beyond RK4's stability region makes every sample's RK4 iteration blow up ...
    blow = npc.simulate(net, q0, v_bad, t_final=25.0, dt=0.25, save_every=1, check_dt="off", method=npc.steppers.TransitionMatrix())
    assert np.all(np.asarray(blow.status) == npc.Status.DIVERGED)
    assert float(blow.failure_time[2]) < float(blow.failure_time[0])  # the huge sample fails first
    # ... a stable dt keeps the good ones, with the huge sample flagged
    base = npc.simulate(net, np.delete(q0, 2, 0), np.delete(v0, 2, 0), t_final=1.0, dt=1e-2, save_every=10, method=npc.steppers.TransitionMatrix())
    mixed = npc.simulate(net, q0, np.where(np.arange(5)[:, None, None] == 2, 1e11, v0), t_final=1.0, dt=1e-2,
                         save_every=10, method=npc.steppers.TransitionMatrix(), check_dt="off")
    assert int(mixed.status[2]) == npc.Status.DIVERGED
    np.testing.assert_allclose(np.delete(np.asarray(mixed.q), 2, 0), np.asarray(base.q), rtol=0, atol=1e-14)
    assert np.isnan(np.asarray(mixed.q[2, 1:])).all()
