"""The law interface and the certificates it feeds, against closed forms and exact solutions.

References: per-agent rates from docs/THEORY.md's formulas evaluated here with numpy; exact
solutions of linear closed loops (``scipy.linalg.expm`` of a matrix assembled in this file from
the law's torque and ``M v' = tau``); ``lambda_max(M)`` from MuJoCo's C API (``mj_fullM``).
"""

from __future__ import annotations

import warnings
from pathlib import Path

import equinox as eqx
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
import scipy.linalg

import netpbc as npc
from _reference import expm_trajectory, incidence, point_mass_closed_loop, split_state
from netpbc.controllers import LAWS, NON_INCREASING, Controller
from netpbc.models.mass_bound import chain_mass_bound

C = npc.controllers
EXAMPLES = Path(__file__).resolve().parents[1] / "examples"
MASSES = np.array([1.0, 4.0, 1.0, 4.0])
K_AGENT = np.array([5.0, 20.0, 5.0, 20.0])


# ---------------------------------------------------------------------- the interface
def test_registry_holds_every_law_by_its_name_and_abstract_storage_is_enforced():
    assert set(LAWS) == {"arcak", "artificial_spring", "slotine_li_sync", "backstepping_sync", "passive_output_sync",
                         "adaptive_slotine_li_sync", "adaptive_backstepping_sync"}
    assert all(cls.name == key for key, cls in LAWS.items())
    with pytest.raises(ValueError, match="unknown law 'nope'"):
        C.law_class("nope")

    class NoStorage(Controller):
        name = "no_storage"

    with pytest.raises(TypeError):
        NoStorage()
    # the reference gains tuning uses are the paper's Section 5 gains, one per tunable gain
    for cls in LAWS.values():
        assert set(cls.reference_gains) == set(cls.node_gains + cls.edge_gains)


# ---------------------------------------------------------------------- per-agent tight rates
def four_masses(law, **gains):
    return npc.Network(npc.Graph.ring(4), npc.models.PointMass(MASSES), law(**gains), npc.reference.Constant(0.3))


@pytest.mark.parametrize("law,gains,beta", [
    (C.SlotineLiSync, dict(Pi=3.5, Delta=1.0, K=K_AGENT), 10.0),  # min_i 2 K_i / m_i = 10, not 2 * 5 / 4
    (C.ArtificialSpring, dict(Pi=6.0, K=K_AGENT, K_zeta=7.0), 10.0),  # min(2 * 6, 10, 2 * 7)
    (C.BacksteppingSync, dict(Pi=6.0, Delta=1.0, K=K_AGENT), 10.0),  # lambda_min(6 I + L) = 6: min(12, 10)
    (C.ArtificialSpring, dict(Pi=4.0, K=K_AGENT, K_zeta=7.0), 8.0),  # the Pi block binds
])
def test_tight_rate_is_taken_per_agent(law, gains, beta):
    net = four_masses(law, **gains)
    rates = net.controller.rates(net, np.array([4.0]))
    np.testing.assert_allclose(rates["beta_tight"], beta, rtol=1e-14)


def test_cor1_per_agent_rate_is_the_exact_decay_rate():
    """On masses (1, 4, 1, 4) with K = (5, 20, 5, 20) every agent's S_s decays at exactly 10/s
    (expm of the closed loop): the certificate says 10 and holds."""
    gains = dict(Pi=3.5, Delta=1.0, K=K_AGENT)
    net = four_masses(C.SlotineLiSync, **gains)
    rng = np.random.default_rng(3)
    q0, v0 = 0.3 + rng.uniform(-1, 1, (4, 1)), rng.uniform(-0.5, 0.5, (4, 1))
    traj = npc.simulate(net, q0, v0, dt=1e-3, num_steps=1500, save_every=50)
    cert = npc.certify(net, traj)
    assert cert.holds and float(cert.beta_tight) == pytest.approx(10.0, rel=1e-14)
    # reference: S_s along the exact solution
    edges = npc.Graph.ring(4).edges
    F, L = point_mass_closed_loop("slotine_li_sync", 4, edges, 1, MASSES, gains)
    X = expm_trajectory(F, L, np.concatenate([q0.ravel(), v0.ravel()]), L.reference_vector(0.3, 0, 0), 0.05, 31)
    q, v, _ = split_state(X, 4, len(edges), 1, False)
    B = incidence(4, edges)
    A = 3.5 * np.eye(4) + B @ B.T
    s = v[..., 0] + (q[..., 0] - 0.3) @ A.T
    S = 0.5 * (MASSES * s**2).sum(-1)
    t = 0.05 * np.arange(31)
    np.testing.assert_allclose(S, S[0] * np.exp(-10.0 * t), rtol=1e-12)
    np.testing.assert_allclose(np.asarray(traj.storage), S, rtol=1e-9)
    assert float(cert.measured_rate) == pytest.approx(10.0, rel=1e-8)


# ---------------------------------------------------------------------- guarantees
def log_cosh(z, k, zd):
    """A convex, non-quadratic edge potential: ``sum k log cosh(z - zd)``."""
    return jnp.sum(k * jnp.log(jnp.cosh(z - zd)))


def test_custom_convex_potential_certifies_s_non_increasing():
    net = npc.Network(npc.Graph.ring(4), npc.models.PointMass(1.0), C.ArtificialSpring(K_zeta=5.0, potential=log_cosh),
                      npc.reference.Constant(0.3))
    rng = np.random.default_rng(1)
    traj = npc.simulate(net, rng.uniform(-1, 1, (3, 4, 1)), rng.uniform(-1, 1, (3, 4, 1)), dt=1e-3, num_steps=2000,
                        save_every=20, zeta0=rng.uniform(-2, 2, (3, 4, 1)))
    cert = npc.certify(net, traj)
    assert cert.guarantee == NON_INCREASING and net.controller.guarantee() == NON_INCREASING
    assert cert.all_hold, cert.summary()
    assert np.all(np.isnan(cert.beta_tight)) and np.all(cert.max_violation <= 0)
    S = np.asarray(traj.storage)
    assert np.all(np.diff(S, axis=-1) <= 0) and np.all(S[:, -1] < 0.1 * S[:, 0])  # it does decay
    assert np.all(cert.rate_residual <= 1e-8)  # -|grad P|^2 holds for any P


@pytest.mark.parametrize("law", sorted(LAWS))
@pytest.mark.slow
def test_a_run_that_starts_at_equilibrium_holds(law):
    net = npc.Network(npc.Graph.ring(3), npc.models.PointMass(1.0), LAWS[law](), npc.reference.Constant(0.3))
    eq = net.controller.equilibrium(net, 0.0)
    assert float(net.storage(0.0, eq)[0]) == 0.0
    traj = npc.simulate(net, np.full((3, 1), 0.3), np.zeros((3, 1)), dt=1e-3, num_steps=200, save_every=10)
    cert = npc.certify(net, traj)
    assert float(traj.storage[0]) == 0.0 and cert.holds, cert.summary()


# ---------------------------------------------------------------------- matrix gains
def spd(rng, n, lo, hi):
    Q, _ = np.linalg.qr(rng.normal(size=(n, n)))
    return Q @ np.diag(rng.uniform(lo, hi, n)) @ Q.T


def test_matrix_gains_against_expm_and_their_tight_rate():
    """Prop. 1 with full SPD ``Pi_i``, ``K_i`` (``(N, n, n)``), ``K_zeta,k`` (``(E, n, n)``) on point masses: the rollout equals
    the exact solution of the linear closed loop assembled here, and the rate is per block."""
    rng = np.random.default_rng(7)
    N, n, qd = 3, 2, np.array([0.2, -0.1])
    m = np.array([1.0, 2.0, 1.5])
    Pi = np.stack([spd(rng, n, 1.0, 3.0) for _ in range(N)])
    K = np.stack([spd(rng, n, 2.0, 6.0) for _ in range(N)])
    Kz = np.stack([spd(rng, n, 3.0, 5.0) for _ in range(N)])  # the ring has N edges
    graph = npc.Graph.ring(N)
    net = npc.Network(graph, npc.models.PointMass(m, dim=n), C.ArtificialSpring(Pi=Pi, K=K, K_zeta=Kz),
                      npc.reference.Constant(qd))
    # the law: v_r = -Pi qt, s = v + Pi qt, tau = m v_r' - K s - Pi qt - (B (x) I) K_zeta zeta;
    # zeta' = B^T s - K_zeta zeta (K_zeta block-diagonal over edges)
    B = np.kron(incidence(N, graph.edges), np.eye(n))
    P, Kb, Mi = scipy.linalg.block_diag(*Pi), scipy.linalg.block_diag(*K), np.kron(np.diag(1 / m), np.eye(n))
    Zb = scipy.linalg.block_diag(*Kz)
    E = graph.num_edges
    Z = np.zeros
    # state x = [qt, v, zeta]; m v' = -m Pi v - K (v + Pi qt) - Pi qt - B K_zeta zeta
    F = np.block([
        [Z((N * n, N * n)), np.eye(N * n), Z((N * n, E * n))],
        [-Mi @ (Kb @ P + P), -P - Mi @ Kb, -Mi @ B @ Zb],
        [B.T @ P, B.T, -Zb],
    ])
    q0, v0, z0 = qd + rng.uniform(-1, 1, (N, n)), rng.uniform(-1, 1, (N, n)), rng.uniform(-1, 1, (E, n))
    traj = npc.simulate(net, q0, v0, zeta0=z0, dt=1e-3, num_steps=1000, save_every=100)
    x0 = np.concatenate([(q0 - qd).ravel(), v0.ravel(), z0.ravel()])
    X = np.stack([scipy.linalg.expm(F * t) @ x0 for t in np.asarray(traj.t)])
    got = np.concatenate([(np.asarray(traj.q) - qd).reshape(len(X), -1), np.asarray(traj.v).reshape(len(X), -1),
                          np.asarray(traj.zeta).reshape(len(X), -1)], axis=1)
    np.testing.assert_allclose(got, X, atol=1e-9 * np.abs(X).max())
    beta = min(2 * min(np.linalg.eigvalsh(p)[0] for p in Pi), min(2 * np.linalg.eigvalsh(k)[0] / mi for k, mi in zip(K, m)),
               2 * min(np.linalg.eigvalsh(z)[0] for z in Kz))
    cert = npc.certify(net, traj)
    assert cert.holds and float(cert.beta_tight) == pytest.approx(beta, rel=1e-12)
    # Prop. 2 with matrices Pi_i, Delta_k: A = blockdiag(Pi_i) + (B (x) I) blockdiag(Delta_k) (B (x) I)^T,
    # its spectrum from the dense matrix
    Dl = np.stack([spd(rng, n, 0.5, 1.0) for _ in range(N)])
    sync = npc.Network(graph, npc.models.PointMass(m, dim=n), C.BacksteppingSync(Pi=Pi, Delta=Dl, K=K))
    A = P + B @ scipy.linalg.block_diag(*Dl) @ B.T
    ev = np.linalg.eigvalsh(A)
    x = rng.normal(size=(N, n, 2))
    got = np.asarray(sync.controller.apply_A(sync, jnp.asarray(x)))
    np.testing.assert_allclose(got.transpose(2, 0, 1).reshape(2, -1), (A @ x.transpose(2, 0, 1).reshape(2, -1).T).T,
                               rtol=1e-13, atol=1e-13)
    assert sync.controller.spectrum_A(sync) == pytest.approx((ev[0], ev[-1]), rel=1e-12)
    kmin = np.array([np.linalg.eigvalsh(k)[0] for k in K])
    rates = sync.controller.rates(sync, np.zeros(1))
    assert float(rates["beta_tight"][0]) == pytest.approx(min(2 * ev[0], np.min(2 * kmin / m)), rel=1e-12)


def test_matrix_gain_errors_name_the_gain():
    bad = np.tile(np.eye(2), (3, 1, 1))
    bad[1, 0, 1] = 0.5
    with pytest.raises(ValueError, match=r"^K\[1\] is not symmetric"):
        C.SlotineLiSync(K=bad)
    indefinite = np.tile(np.diag([1.0, -2.0]), (3, 1, 1))
    with pytest.raises(ValueError, match=r"^Pi\[0\] is not positive definite"):
        C.ArtificialSpring(Pi=indefinite)
    with pytest.raises(ValueError, match=r"^Gamma has shape \(3, 2, 2\)"):  # Gamma tanh(s) is elementwise
        npc.Network(npc.Graph.ring(3), npc.models.PointMass(1.0, dim=2),
                    C.PassiveOutputSync(Gamma=np.tile(np.eye(2), (3, 1, 1))))


# ---------------------------------------------------------------------- lambda_max(M) over all q
def test_chain_mass_bound_bounds_mujoco_everywhere():
    """For examples/three_link_arm.xml the bound is >= lambda_max(M(q)) of MuJoCo's C API at many
    random q (and within a factor 2 of the largest one met: it is not vacuous)."""
    mj = mujoco.MjModel.from_xml_path(str(EXAMPLES / "three_link_arm.xml"))
    model = npc.models.from_mjcf(str(EXAMPLES / "three_link_arm.xml"))
    bound = float(chain_mass_bound(model.mjx_model.model, model.body_mass, model.body_inertia))
    d = mujoco.MjData(mj)
    rng = np.random.default_rng(0)
    lam = []
    for q in rng.uniform(-np.pi, np.pi, (2000, mj.nv)):
        d.qpos[:] = q
        mujoco.mj_forward(mj, d)
        M = np.zeros((mj.nv, mj.nv))
        mujoco.mj_fullM(mj, d, M)
        lam.append(np.linalg.eigvalsh(M)[-1])
    assert max(lam) <= bound <= 2 * max(lam)


def test_two_link_arm_bound_is_exact():
    """``max_q lambda_max(M)`` of Spong's arm is at ``cos q2 = +-1`` (convexity): equal to a dense scan."""
    arm = npc.models.TwoLinkArm(m1=1.3, m2=0.8, lc1=0.4, I1=0.1)
    qs = np.linspace(-np.pi, np.pi, 4001)
    lam = [np.linalg.eigvalsh(np.asarray(arm.mass(jnp.array([0.0, q]))))[-1] for q in qs[::40]]
    assert float(arm.mass_upper_bound()) == pytest.approx(max(lam), rel=1e-12)


# ---------------------------------------------------------------------- passive forces
DAMPING, STIFFNESS, SPRINGREF = 0.8, 2.0, 0.3


def damped_two_link(frictionloss: float = 0.0) -> str:
    xml = (EXAMPLES / "two_link_arm.xml").read_text()
    extra = f' frictionloss="{frictionloss}"' if frictionloss else ""
    return xml.replace('damping="0" armature="0"', f'damping="{DAMPING}" stiffness="{STIFFNESS}" springref="{SPRINGREF}" '
                       f'armature="0"{extra}')


@pytest.mark.slow
def test_damped_arms_track_and_certify_with_k_plus_d():
    """Three damped, sprung MJCF arms under Cor. 1 at the README gains: the rollout equals a
    solve_ivp reference of ``M v' + C v + g = tau - D v - k (q - q_ref)`` with the law's torque
    ``tau = M v_r' + C v_r + g - K s + D v_r + k (q - q_ref)`` (Spong's closed forms, no netpbc);
    the certificate holds and its rate is ``2 (K + D) / lambda_bound``."""
    from scipy.integrate import solve_ivp

    from _reference import NumpyNetwork, SpongArms, sinusoid

    model = npc.models.from_mjcf(damped_two_link())
    graph = npc.Graph.ring(3)
    ref = dict(amplitude=np.array([0.4, 0.3]), omega=np.array([1.3, 2.1]), phase=np.array([0.2, -0.5]),
               offset=np.array([0.3, 0.5]))
    gains = dict(Pi=3.5, Delta=1.0, K=12.0)
    net = npc.Network(graph, model, C.SlotineLiSync(**gains), npc.reference.Sinusoid(**ref))
    rng = np.random.default_rng(4)
    q0, v0 = ref["offset"] + rng.uniform(-0.6, 0.6, (3, 2)), rng.uniform(-0.5, 0.5, (3, 2))
    traj = npc.simulate(net, q0, v0, dt=1e-3, num_steps=3000, save_every=100)
    refn = lambda t: sinusoid(t, ref["amplitude"], ref["omega"], ref["phase"], ref["offset"], 2)  # noqa: E731
    npn = NumpyNetwork("slotine_li_sync", SpongArms(3), graph.edges, gains, refn)

    def passive(q, w):
        return -STIFFNESS * (q - SPRINGREF) - DAMPING * w

    def rhs(t, x):
        q, v, _ = npn.split(x)
        qd, dqd, _ = refn(t)
        tau, _ = npn.control(t, q, v, None)
        vr = dqd - npn.apply_A(q - qd)
        tau = tau - passive(q, vr)
        M, Cm, g = npn.agents.M(q), npn.agents.C(q, v), npn.agents.g_vec(q)
        acc = np.linalg.solve(M, (tau + passive(q, v) - np.einsum("nij,nj->ni", Cm, v) - g)[..., None])[..., 0]
        return np.concatenate([v.ravel(), acc.ravel()])

    t = np.asarray(traj.t)
    sol = solve_ivp(rhs, (0, t[-1]), np.concatenate([q0.ravel(), v0.ravel()]), method="DOP853", t_eval=t,
                    rtol=1e-11, atol=1e-11)
    np.testing.assert_allclose(np.asarray(traj.q).reshape(len(t), -1), sol.y[:6].T, atol=2e-8)
    qd = np.stack([refn(s)[0] for s in t])
    err = np.abs(np.asarray(traj.q) - qd[:, None]).max(axis=(1, 2))
    assert err[-1] < 1e-3 * err[0]  # tracking at the README gains
    cert = npc.certify(net, traj)
    assert cert.holds, cert.summary()
    lam_bound = 0.25 + 1 / 12 + (1.5**2 + 0.5**2) + 2 / 12  # the chain bound by hand (m = 1, Izz = 1/12)
    assert float(cert.lambda_bound_M) == pytest.approx(lam_bound, rel=1e-12)
    assert float(cert.beta_tight) == pytest.approx(2 * (12.0 + DAMPING) / lam_bound, rel=1e-12)
    assert float(cert.lambda_max_M) <= lam_bound


def test_friction_loss_warns_at_network_construction():
    with warnings.catch_warnings():  # from_mjcf's own note that only plant="mjx" applies friction loss
        warnings.simplefilter("ignore")
        model = npc.models.from_mjcf(damped_two_link(frictionloss=0.1))
    with pytest.warns(UserWarning, match="friction loss"):
        npc.Network(npc.Graph.ring(2), model, C.SlotineLiSync())
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        npc.Network(npc.Graph.ring(2), npc.models.from_mjcf(damped_two_link()), C.SlotineLiSync())


# ---------------------------------------------------------------------- scale
@pytest.mark.slow
def test_certify_a_ring_of_three_link_arms_over_many_saved_points():
    """certify of six 3-joint MJCF arms over 400 saved points runs (no batched LAPACK in its
    program: unrolled Cholesky solves, host eigenvalues) and holds."""
    model = npc.models.from_mjcf(str(EXAMPLES / "three_link_arm.xml"))
    net = npc.Network(npc.Graph.ring(6), model, C.BacksteppingSync(), npc.reference.Constant(np.array([0.2, -0.3, 0.1])))
    rng = np.random.default_rng(2)
    traj = npc.simulate(net, rng.uniform(-0.5, 0.5, (6, 3)), rng.uniform(-0.3, 0.3, (6, 3)), dt=1e-3, num_steps=400,
                        save_every=1)
    cert = npc.certify(net, traj)
    assert np.asarray(traj.t).shape == (401,)
    assert cert.holds, cert.summary()
    assert 0 < float(cert.beta_tight) <= float(cert.measured_rate)


def test_network_replace_keeps_matrix_gains():
    rng = np.random.default_rng(0)
    K = np.stack([spd(rng, 2, 1, 2) for _ in range(3)])
    net = npc.Network(npc.Graph.ring(3), npc.models.PointMass(1.0, dim=2), C.SlotineLiSync())
    net2 = net.replace(K=K)
    np.testing.assert_array_equal(np.asarray(net2.controller.K), K)
    assert eqx.tree_equal(net2.replace(K=12.0).controller, net.controller)


@pytest.mark.slow
def test_storage_rate_autodiff_fallback_for_a_law_without_closed_form():
    """A law that gives no ``storage_rate`` gets the JVP of its storage along the vector field:
    on Cor. 1 it equals the closed form ``-s^T K s``; certify notes that the residual is not independent."""

    class NoClosedForm(C.SlotineLiSync):
        name = "no_closed_form"
        storage_rate = Controller.storage_rate

    net = npc.Network(npc.Graph.ring(3), npc.models.PointMass(MASSES[:3]), NoClosedForm(K=K_AGENT[:3]),
                      npc.reference.Constant(0.3))
    ref = net.replace(controller=C.SlotineLiSync(K=K_AGENT[:3]))
    rng = np.random.default_rng(5)
    x = npc.State(jnp.asarray(rng.normal(size=(3, 1, 4))), jnp.asarray(rng.normal(size=(3, 1, 4))), None)
    np.testing.assert_allclose(np.asarray(net.storage_rate(0.0, x)), np.asarray(ref.storage_rate(0.0, x)), rtol=1e-13)
    assert not net.controller.has_closed_form_rate() and ref.controller.has_closed_form_rate()
    traj = npc.simulate(net, np.full((3, 1), 0.8), np.zeros((3, 1)), dt=1e-3, num_steps=300, save_every=30)
    cert = npc.certify(net, traj)
    assert cert.holds and any("no closed-form dS/dt" in s for s in cert.notes)


@pytest.mark.slow
def test_a_user_model_with_a_passive_force_is_compensated():
    """A model that overrides ``passive`` (a linear damper ``-d v`` on a point mass) is compensated
    by every law: Cor. 1's closed loop is ``m s' = -(K + d) s`` exactly, so ``S_s`` decays at
    ``2 (K + d) / m`` (the certified rate, the damper being declared linear) and the closed form of
    ``dS/dt`` has zero residual. Undeclared, the same damper earns no credit: ``2 K / m`` (issue 24)."""

    class DampedMass(npc.models.PointMass):
        passive_linear_damper = True

        def passive(self, q, v):
            return -0.5 * v

    class UndeclaredDampedMass(npc.models.PointMass):
        def passive(self, q, v):
            return -0.5 * v

    net = npc.Network(npc.Graph.ring(3), DampedMass(2.0), C.SlotineLiSync(K=3.0), npc.reference.Constant(0.3))
    traj = npc.simulate(net, np.array([[0.9], [0.1], [-0.4]]), np.zeros((3, 1)), dt=1e-3, num_steps=1000,
                        save_every=100)
    S, t = np.asarray(traj.storage), np.asarray(traj.t)
    np.testing.assert_allclose(S, S[0] * np.exp(-2 * 3.5 / 2.0 * t), rtol=1e-9)
    cert = npc.certify(net, traj)
    assert cert.holds and float(cert.beta_tight) == pytest.approx(3.5, rel=1e-14)
    undeclared = net.replace(model=UndeclaredDampedMass(2.0))
    cert = npc.certify(undeclared, npc.simulate(undeclared, np.array([[0.9], [0.1], [-0.4]]), np.zeros((3, 1)),
                                                dt=1e-3, num_steps=1000, save_every=100))
    assert cert.holds and float(cert.beta_tight) == pytest.approx(2 * 3.0 / 2.0, rel=1e-14)
    assert float(cert.measured_rate) == pytest.approx(3.5, rel=1e-6)  # the true decay, above the claim
