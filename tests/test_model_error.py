"""ModelError: the plant is another model than the law's (netpbc.effects.model_error).

References: the closed loop written by hand in numpy (the law's torque from the nominal
:class:`_reference.SpongArms`, Spong's closed-form ``M``, ``C``, ``g``; the acceleration from
arms with heavier links), integrated by ``scipy.integrate.solve_ivp(DOP853, rtol = atol = 1e-11)``;
central differences for ``jax.grad``; the invariance ``ModelError(plant=nominal) == no effect``.
RK4 at ``dt = 1e-3`` over 0.6 s has a truncation error below 1e-9 rad on these arms (halving dt
divides it by 16, as in tests/test_arm_solve_ivp.py); a wrong plant (nominal instead of true)
is off by > 1e-2.
"""

from __future__ import annotations

from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.integrate import solve_ivp

import netpbc as npc
from _reference import NumpyNetwork, SpongArms, sinusoid
from netpbc.controllers.base import reference_torque
from netpbc.effects import Delay, ModelError, Saturation

N, n = 2, 2
EDGES = [(0, 1)]
T_FINAL, DT, SAVE = 0.6, 1e-3, 100
REF = dict(amplitude=np.array([0.4, 0.3]), omega=np.array([1.3, 2.1]), phase=np.array([0.2, -0.5]),
           offset=np.array([0.3, 0.5]))
NOMINAL = dict(m1=np.array([1.0, 1.1]), m2=np.array([0.8, 0.9]), l1=1.0, l2=0.9, lc1=0.5, lc2=0.45,
               I1=np.array([0.08, 0.09]), I2=0.07, gravity=9.81)
# the true arms: links 30-60 % heavier than the law's model (per agent), inertias alike
TRUE = dict(NOMINAL, m1=NOMINAL["m1"] * np.array([1.3, 1.45]), m2=NOMINAL["m2"] * np.array([1.6, 1.5]),
            I1=NOMINAL["I1"] * np.array([1.3, 1.45]), I2=0.07 * np.array([1.6, 1.5]))
GAINS = dict(Pi=np.array([2.0, 2.5]), Delta=0.8, K=np.array([2.5, 3.0]))
Q0 = np.array([[0.6, -0.2], [-0.3, 0.9]])
V0 = np.array([[0.1, 0.0], [0.0, -0.2]])


class ClosedLoopSync(npc.controllers.SlotineLiSync):
    """Cor. 1 given as a torque (``closed_loop``) instead of computed-torque terms."""

    def computed_torque(self, net, t, q, v, zeta):
        return None

    def closed_loop(self, net, t, q, v, zeta):
        a_r, w, f, _ = npc.controllers.SlotineLiSync.computed_torque(self, net, t, q, v, zeta)
        return reference_torque(net, q, v, a_r, w) + f, None


def network(effects=()):
    return npc.Network(npc.Graph(N, EDGES), npc.models.TwoLinkArm(**NOMINAL), npc.controllers.SlotineLiSync(**GAINS),
                       reference=npc.reference.Sinusoid(**REF), effects=effects)


def true_arm(**over):
    return npc.models.TwoLinkArm(**dict(TRUE, **over))


def run(net, method="rk4", t_final=T_FINAL):
    return npc.simulate(net, Q0, V0, t_final=t_final, dt=DT, save_every=SAVE, method=method)


def reference_solution(true_params, limit=None, t_final=T_FINAL):
    """The hand-written closed loop: Cor. 1's torque on the nominal arms, clipped to ``limit``,
    driving the true arms; ``q (T, N, n)`` at the saved times."""
    law = NumpyNetwork("slotine_li_sync", SpongArms(N, **NOMINAL), EDGES, GAINS,
                       lambda t: sinusoid(t, n=n, **REF))
    plant = SpongArms(N, **true_params)

    def rhs(t, x):
        q, v = x[:N * n].reshape(N, n), x[N * n:].reshape(N, n)
        tau, _ = law.control(t, q, v, None)
        if limit is not None:
            tau = np.clip(tau, -limit, limit)
        rhs_ = tau - np.einsum("nij,nj->ni", plant.C(q, v), v) - plant.g_vec(q)
        a = np.linalg.solve(plant.M(q), rhs_[..., None])[..., 0]
        return np.concatenate([v.ravel(), a.ravel()])

    ts = np.linspace(0.0, t_final, int(round(t_final / (DT * SAVE))) + 1)
    sol = solve_ivp(rhs, (0.0, t_final), np.concatenate([Q0.ravel(), V0.ravel()]), method="DOP853", t_eval=ts,
                    rtol=1e-11, atol=1e-11)
    assert sol.success
    return sol.y[:N * n].T.reshape(-1, N, n)


@pytest.fixture(scope="module")
def heavy():
    """The RK4 trajectory of the nominal law on the true arms, and the hand-written reference."""
    net = network((ModelError(plant=true_arm()),))
    return net, run(net), reference_solution(TRUE)


@pytest.mark.slow
def test_plant_equal_to_model_is_no_effect():
    """ModelError(plant=the network's model) is the network without it (unfused vs fused pass)."""
    base = run(network())
    same = run(network((ModelError(plant=npc.models.TwoLinkArm(**NOMINAL)),)))
    for f in ("q", "v", "tau", "storage"):
        np.testing.assert_allclose(np.asarray(getattr(same, f)), np.asarray(getattr(base, f)), rtol=0, atol=1e-12)
    # mass_scale = 1 (the MassScaled plant) at random states: the same field to round-off
    net, net1 = network(), network((ModelError(mass_scale=np.ones(N)),))
    rng = np.random.default_rng(1)
    x = npc.State(jnp.asarray(rng.normal(size=(N, n, 3))), jnp.asarray(rng.normal(size=(N, n, 3))), None)
    (dx, tau), (dx1, tau1) = net.vector_field(0.3, x), net1.vector_field(0.3, x)
    np.testing.assert_allclose(np.asarray(dx1.v), np.asarray(dx.v), rtol=0, atol=1e-12)
    np.testing.assert_allclose(np.asarray(tau1), np.asarray(tau), rtol=0, atol=1e-12)
    # a law given as a torque (closed_loop) on the true plant: the same field as the computed-torque terms
    fx = (ModelError(plant=true_arm()),)
    cl = npc.Network(net.graph, net.model, ClosedLoopSync(**GAINS), net.reference, effects=fx)
    (dxc, tauc), (dxt, taut) = cl.vector_field(0.3, x), network(fx).vector_field(0.3, x)
    np.testing.assert_allclose(np.asarray(dxc.v), np.asarray(dxt.v), rtol=0, atol=1e-12)
    np.testing.assert_allclose(np.asarray(taut), np.asarray(tau), rtol=0, atol=1e-12)  # the law's torque: nominal
    assert np.abs(np.asarray(dxt.v) - np.asarray(dx.v)).max() > 1e-2


@pytest.mark.slow
def test_heavier_arms_against_solve_ivp(heavy):
    net, traj, ref = heavy
    q = np.asarray(traj.q)
    np.testing.assert_allclose(q, ref, rtol=0, atol=2e-9)
    nominal_plant = reference_solution(NOMINAL)  # the error is the model's, not the integrator's
    assert np.abs(nominal_plant - ref).max() > 1e-2
    # mass_scale: every mass and inertia times s is the arm built with scaled parameters
    s = np.array([1.3, 1.45])
    scaled = dict(NOMINAL, m1=NOMINAL["m1"] * s, m2=NOMINAL["m2"] * s, I1=NOMINAL["I1"] * s, I2=0.07 * s)
    np.testing.assert_allclose(np.asarray(run(network((ModelError(mass_scale=s),))).q), reference_solution(scaled),
                               rtol=0, atol=2e-9)


@pytest.mark.slow
def test_certificate_says_what_is_not_covered(heavy):
    net, traj, ref = heavy
    cert = npc.certify(net, traj)
    assert not np.any(cert.covered)
    assert any(note.startswith("ModelError:") and "mismatch torque" in note for note in cert.notes)
    assert "tracking error" in cert.summary()
    qd = np.stack([sinusoid(t, n=n, **REF)[0] for t in np.asarray(traj.t)])
    err = np.abs(np.asarray(traj.q) - qd[:, None, :]).max(axis=(1, 2))
    np.testing.assert_allclose(cert.tracking_error, err[len(err) - max(len(err) // 4, 1):].max(), rtol=1e-12)
    assert npc.certify(network(), run(network())).tracking_error is None  # no model error: not measured


@pytest.mark.slow
def test_composes_with_saturation_and_delay(heavy):
    """On EffectRK4 (the torque limit recorded, the delay buffer): clipped torques drive the true
    arms as in the hand-written loop; Delay(0) is the undelayed loop, a delay acts."""
    _, plain, _ = heavy
    lim = 12.0

    def with_delay(seconds):
        return run(network((Saturation(lim), Delay(seconds, max_seconds=0.05), ModelError(plant=true_arm()))))

    sat = with_delay(0.0)
    np.testing.assert_allclose(np.asarray(sat.q), reference_solution(TRUE, limit=lim), rtol=0, atol=1e-8)
    assert np.asarray(sat.monitors["saturated_steps"]).max() > 0  # the limit acted
    late = with_delay(0.03)  # the same compiled program (a delay is traced)
    assert np.abs(np.asarray(late.q) - np.asarray(sat.q)).max() > 1e-3
    assert np.abs(np.asarray(sat.q) - np.asarray(plain.q)).max() > 1e-3  # the limit changed the run


@pytest.mark.parametrize("method", ["tsit5", "rosw", "kvaerno5"])
@pytest.mark.slow
def test_every_stepper(heavy, method):
    net, _, ref = heavy
    t_final = 0.1
    traj = npc.simulate(net, Q0, V0, t_final=t_final, dt=DT, save_every=SAVE, method=method)
    np.testing.assert_allclose(np.asarray(traj.q), ref[: int(round(t_final / (DT * SAVE))) + 1], rtol=0, atol=1e-6)


def _final(s, m2=None):
    """``(q(T), max |q~(T)|)`` on the true arms (``plant_m2 = m2``) with masses times ``s`` (0.3 s)."""
    net = network((ModelError(plant=true_arm() if m2 is None else true_arm(m2=m2), mass_scale=s),))
    traj = npc.simulate(net, Q0, V0, num_steps=300, dt=DT, save_every=300, check_dt="off", check_memory="off")
    qd = npc.reference.Sinusoid(**REF).derivatives(jnp.asarray(0.3), n)[0]
    return traj.q[-1], jnp.abs(traj.q[-1] - qd).max()


@pytest.mark.slow
def test_sweep_samples_plant_parameters():
    """The sweep samples ``mass_scale`` (per agent) and ``plant_m2`` (the true model's field)
    like gains: each row is the run of that plant with the law unchanged."""
    net = network((ModelError(plant=true_arm(), mass_scale=np.ones(N)),))
    scales = np.array([[1.3, 1.45], [0.9, 1.6]])
    m2 = np.array([[1.2, 1.5], [1.0, 1.4]])
    samples = npc.sampling.from_arrays(mass_scale=scales, plant_m2=m2, q0=np.stack([Q0, Q0]), v0=np.stack([V0, V0]))
    df = npc.sweep(net, samples, t_final=0.3, dt=DT, metrics=["final_error"], progress=False)
    for i in range(2):
        np.testing.assert_allclose(df["final_error"].iloc[i], float(_final(scales[i], m2[i])[1]), rtol=1e-10)
    assert abs(df["final_error"].iloc[0] - df["final_error"].iloc[1]) > 1e-4
    with pytest.raises(ValueError, match="mass_scale"):
        npc.sweep(net, npc.sampling.from_arrays(mass_scale=np.zeros((1, N)), q0=Q0[None]), t_final=0.3, dt=DT,
                  progress=False)


def _point_masses(s):
    return npc.Network(npc.Graph(N, EDGES), npc.models.PointMass(np.array([1.0, 2.0]), dim=1),
                       npc.controllers.SlotineLiSync(**GAINS), reference=0.2, effects=(ModelError(mass_scale=s),))


@pytest.mark.slow
def test_grad_through_the_plant_against_central_differences():
    """``jax.grad`` of a rollout with respect to the plant's (traced, per agent) mass scale."""
    q0, v0 = np.array([[0.5], [-0.4]]), np.array([[0.0], [0.3]])

    def loss(s):
        traj = npc.simulate(_point_masses(s), q0, v0, num_steps=300, dt=DT, save_every=300, method=npc.steppers.RK4(),
                            check_dt="off", check_memory="off")
        return jnp.sum(traj.q[-1] ** 2) + jnp.sum(traj.v[-1] ** 2)

    s0 = jnp.array([1.3, 0.7])
    g = jax.grad(loss)(s0)
    h = 1e-5
    fd = [(loss(s0.at[i].add(h)) - loss(s0.at[i].add(-h))) / (2 * h) for i in range(N)]
    np.testing.assert_allclose(np.asarray(g), np.asarray(fd), rtol=1e-6)
    assert np.all(np.abs(np.asarray(g)) > 1e-4)


def test_linear_plants_keep_the_exact_steppers():
    """Point masses: the closed loop with a heavier plant is still affine, so method="exact" (expm)
    takes it, and agrees with RK4; a nonlinear plant is refused there."""
    masses = np.array([1.0, 2.0])
    net = _point_masses(np.array([1.5, 0.7]))
    q0, v0 = np.array([[0.5], [-0.4]]), np.array([[0.0], [0.3]])
    exact = npc.simulate(net, q0, v0, t_final=1.0, dt=1e-3, save_every=250, method="exact")
    rk4 = npc.simulate(net, q0, v0, t_final=1.0, dt=1e-3, save_every=250)
    np.testing.assert_allclose(np.asarray(exact.q), np.asarray(rk4.q), rtol=0, atol=1e-11)
    # the hand-written loop: m_p q'' = m (v_r' - K/m s) with v_r = q_d' - A q~ (Cor. 1), here q_d = 0.2
    A = np.diag(GAINS["Pi"]) + GAINS["Delta"] * np.array([[1.0, -1.0], [-1.0, 1.0]])
    mp = masses * np.array([1.5, 0.7])

    def rhs(t, x):
        q, v = x[:2], x[2:]
        s_ = v + A @ (q - 0.2)
        tau = masses * (-(A @ v)) - GAINS["K"] * s_
        return np.concatenate([v, tau / mp])

    sol = solve_ivp(rhs, (0, 1.0), np.concatenate([q0[:, 0], v0[:, 0]]), t_eval=np.linspace(0, 1, 5), rtol=1e-12,
                    atol=1e-12, method="DOP853")
    np.testing.assert_allclose(np.asarray(exact.q)[..., 0], sol.y[:2].T, rtol=0, atol=1e-9)
    with pytest.raises(ValueError, match="affine"):
        npc.simulate(network((ModelError(mass_scale=1.2),)), Q0, V0, t_final=0.1, method="exact")


def test_validation_before_tracing():
    with pytest.raises(ValueError, match="ModelError: pass"):
        ModelError()
    with pytest.raises(ValueError, match="plant must be a netpbc model"):
        ModelError(plant={"m1": 1.4})
    nan_arm = eqx.tree_at(lambda m: m.m1, npc.models.TwoLinkArm(), jnp.array([1.0, jnp.nan]))
    with pytest.raises(ValueError, match=r"ModelError: plant.m1 is not finite"):
        ModelError(plant=nan_arm)
    with pytest.raises(ValueError, match="mass_scale must be finite and > 0"):
        ModelError(mass_scale=np.nan)
    with pytest.raises(ValueError, match="mass_scale must be finite and > 0"):
        ModelError(mass_scale=[1.2, -1.0])
    with pytest.raises(ValueError, match="n = 1 dofs"):
        network((ModelError(plant=npc.models.PointMass(2.0)),))
    with pytest.raises(ValueError, match=r"ModelError: plant: .*N = 2"):
        network((ModelError(plant=npc.models.TwoLinkArm(m1=np.ones(3))),))
    with pytest.raises(ValueError, match=r"mass_scale has shape \(3,\)"):
        network((ModelError(mass_scale=np.ones(3)),))
    with pytest.raises(ValueError, match="two ModelError"):
        network((ModelError(mass_scale=1.2), ModelError(mass_scale=1.3)))
    with pytest.raises(ValueError, match="plant='model'"):
        npc.simulate(network((ModelError(mass_scale=1.2),)), Q0, V0, t_final=0.1, method=npc.steppers.Plant("mjx"))


@pytest.mark.slow
def test_scenario_table_and_tuning_hooks():
    from netpbc.scenario_check import ScenarioError
    from tuning.robust import replace_plant, scale_plant

    text = (Path(__file__).parent.parent / "examples" / "arms_ring.toml").read_text()
    sc = npc.scenario.loads(text + "\n[effects]\nmodel_error = { mass_scale = [1.3, 1.4, 1.5, 1.6, 1.3, 1.4] }\n")
    (e,) = sc.network("slotine_li_sync").effects
    assert e.name == "ModelError" and e.replaces_plant
    np.testing.assert_allclose(np.asarray(e.mass_scale), [1.3, 1.4, 1.5, 1.6, 1.3, 1.4])
    with pytest.raises(ScenarioError, match=r"effects.model_error.mass_scale.*finite number > 0"):
        npc.scenario.loads(text + "\n[effects.model_error]\nmass_scale = -1.0\n")
    with pytest.raises(ScenarioError, match=r"mass_scale has shape \(2,\)"):
        npc.scenario.loads(text + "\n[effects.model_error]\nmass_scale = [1.2, 1.3]\n")
    # robust tuning's draws: the law keeps the nominal model, the plant takes the draw
    net = network()
    heavy_net = replace_plant(net, true_arm())
    np.testing.assert_allclose(np.asarray(heavy_net.model.m1), NOMINAL["m1"])
    x = npc.State(jnp.asarray(Q0[..., None]), jnp.asarray(V0[..., None]), None)
    via_draws = jax.vmap(lambda s: scale_plant(net, s).vector_field(0.1, x)[0].v)(jnp.array([[1.3, 1.45], [1.0, 1.0]]))
    np.testing.assert_allclose(np.asarray(via_draws[1]), np.asarray(net.vector_field(0.1, x)[0].v), atol=1e-12)
    np.testing.assert_allclose(np.asarray(via_draws[0]),
                               np.asarray(network((ModelError(mass_scale=np.array([1.3, 1.45])),)).vector_field(0.1, x)[0].v),
                               atol=1e-12)
