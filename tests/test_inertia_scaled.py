"""Inertia-scaled damping gains K(q) = k M(q) (netpbc.gains, docs/THEORY.md "Inertia-scaled gains").

References: the same law with the explicit matrix gain ``K = k M(q)`` evaluated at each state; the
closed form ``S(t) = S(0) exp(-2 k t)`` of Cor. 1's storage and its central difference; the
Jacobian eigenvalues of the field (``netpbc.stability.closed_loop_eigenvalues``); central finite
differences of a rollout loss in ``k``.
"""

from __future__ import annotations

import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import netpbc as npc
from netpbc.gains import InertiaScaled
from netpbc.simulation import _check_step, prepare_state
from netpbc.stability import _equilibrium, closed_loop_eigenvalues, max_stable_dt

ARM = npc.models.TwoLinkArm()
N, n = 3, 2
LAWS = [npc.controllers.SlotineLiSync, npc.controllers.BacksteppingSync, npc.controllers.PassiveOutputSync]


def _states(seed=0, B=3):
    rng = np.random.default_rng(seed)
    return rng.uniform(-0.8, 0.8, (B, N, n)), rng.uniform(-1.0, 1.0, (B, N, n))


def _mass(q):  # (N, n) -> (N, n, n), numpy
    return np.stack([np.asarray(ARM.mass(jnp.asarray(qi))) for qi in q])


@pytest.mark.parametrize("law", LAWS)
@pytest.mark.parametrize("k", [4.0, np.array([3.0, 5.0, 7.0]), np.array([[3.0, 6.0], [5.0, 5.0], [2.0, 8.0]])],
                         ids=["scalar", "per-agent", "per-dof"])
def test_equals_the_explicit_matrix_gain_per_state(law, k):
    """The field and the storage rate with InertiaScaled(k) equal those with K = k M(q) (per dof
    D^{1/2} M D^{1/2}) built at each state, to 1e-12."""
    graph = npc.Graph.ring(N)
    scaled = npc.Network(graph, ARM, law(Pi=2.0, Delta=0.7, K=InertiaScaled(k)), 0.3)
    Q, V = _states()
    for q, v in zip(Q, V):
        r = np.sqrt(np.broadcast_to(np.reshape(k, (-1, 1)) if np.ndim(k) == 1 else k, (N, n)))
        Kq = r[:, :, None] * _mass(q) * r[:, None, :]
        explicit = npc.Network(graph, ARM, law(Pi=2.0, Delta=0.7, K=Kq), 0.3)
        x = npc.State(jnp.asarray(q[..., None]), jnp.asarray(v[..., None]), None)
        a, _ = scaled.vector_field(0.1, x)
        b, _ = explicit.vector_field(0.1, x)
        np.testing.assert_allclose(np.asarray(a.v), np.asarray(b.v), rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(np.asarray(scaled.storage_rate(0.1, x)), np.asarray(explicit.storage_rate(0.1, x)),
                                   rtol=1e-12, atol=1e-12)


@pytest.mark.slow
def test_cor1_storage_decays_at_exactly_2k_and_certify_reports_it():
    """Along a Cor. 1 run each agent's S_i = 1/2 s_i^T M_i s_i is S_i(0) exp(-2 k_i t) (RK4 at dt 1e-3,
    1e-9 relative), the storage's central difference is the closed-form rate -2 sum k_i S_i, and
    certify's beta_tight is 2 min k with the certificate holding."""
    from netpbc.controllers.base import agent_map

    k = np.array([2.0, 3.0, 4.0])
    net = npc.Network(npc.Graph.ring(N), ARM, npc.controllers.SlotineLiSync(K=InertiaScaled(k)), 0.2)
    q0, v0 = _states(1, 1)
    tr = npc.simulate(net, q0[0], v0[0], dt=1e-3, t_final=1.0, save_every=10)
    t = np.asarray(tr.t)
    q = jnp.moveaxis(jnp.asarray(tr.q).reshape(len(t), N, n), 0, -1)  # (N, n, T): saved points on the batch axis
    v = jnp.moveaxis(jnp.asarray(tr.v).reshape(len(t), N, n), 0, -1)
    _, _, _, s, _ = net.controller._errors(net, 0.0, q, v)  # constant q_d: t does not matter
    Si = np.asarray(agent_map(net, lambda m, qa, sa: 0.5 * sa @ (m.mass(qa) @ sa), q, s))  # (N, T)
    np.testing.assert_allclose(Si, Si[:, :1] * np.exp(-2.0 * k[:, None] * t[None, :]), rtol=1e-9, atol=1e-14)
    S = np.asarray(net.storage(0.0, npc.State(q, v, None)))
    np.testing.assert_allclose(S, Si.sum(0), rtol=1e-12)
    rate = np.asarray(net.storage_rate(0.0, npc.State(q, v, None)))
    np.testing.assert_allclose(rate, -2.0 * (k[:, None] * Si).sum(0), rtol=1e-11)
    dS = (S[2:] - S[:-2]) / (t[2:] - t[:-2])
    np.testing.assert_allclose(dS, rate[1:-1], rtol=1e-3)
    cert = npc.certify(net, tr)
    assert bool(np.all(cert.holds))
    np.testing.assert_allclose(cert.beta_tight, 2.0 * k.min(), rtol=1e-12)


def _iiwa():
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "benchmarks"))
    import rigid_body

    return npc.models.from_mjcf(rigid_body.iiwa14(), warn_constraints=False)


def test_the_example_iiwa14_file_is_the_benchmarks_arm():
    """examples/iiwa14_like.xml (what the notebooks load) is benchmarks/rigid_body.py's iiwa14():
    every leaf of the two models (body masses, inertias, frames, joint axes) is equal."""
    example = npc.models.from_mjcf(Path(__file__).resolve().parent.parent / "examples" / "iiwa14_like.xml",
                                   warn_constraints=False)
    leaves = [jax.tree.leaves(m) for m in (example, _iiwa())]
    assert len(leaves[0]) == len(leaves[1]) and example.dim == 7
    for a, b in zip(*leaves):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


@pytest.mark.slow
def test_check_dt_accepts_1e3_at_k12_on_a_ring_of_7_joint_arms_where_K12_is_refused():
    """A ring of six iiwa14-like arms: InertiaScaled(12) has fastest rate 12 at the equilibrium
    (closed form, no Jacobian), so dt = 1e-3 passes; K = 12 limits dt to about 2e-4."""
    model = _iiwa()
    graph = npc.Graph.ring(6)
    q0 = np.random.default_rng(0).uniform(-0.3, 0.3, (6, 7))
    stiff = npc.Network(graph, model, npc.controllers.SlotineLiSync(K=12.0), 0.2)
    soft = npc.Network(graph, model, npc.controllers.SlotineLiSync(K=InertiaScaled(12.0)), 0.2)
    x0, _ = prepare_state(soft, q0, 0 * q0, None)
    limit, rate = max_stable_dt(soft, x0)
    lam = soft.controller.equilibrium_spectrum(soft)
    assert limit > 1e-3 and rate == pytest.approx(12.0, rel=1e-12)
    assert np.abs(lam).min() == pytest.approx(soft.controller.spectrum_A(soft)[0], rel=1e-9)  # the q~ block: -eig(A)
    _check_step(soft, npc.steppers.RK4(), x0, 1e-3, "raise")  # simulate's check_dt: passes
    with pytest.raises(ValueError, match=r"outside RK4's stability region .* largest stable dt is about 0.000"):
        _check_step(stiff, npc.steppers.RK4(), x0, 1e-3, "raise")


@pytest.mark.parametrize("law", ["slotine_li_sync", "backstepping_sync"])
def test_suggest_hits_the_target_rate_of_the_jacobian(law):
    """suggest's gains: the largest |eigenvalue| of the field's Jacobian at the equilibrium equals the
    target rate, its closed-form spectrum equals the Jacobian's, and dt_max is RK4's limit for it."""
    graph = npc.Graph.ring(N)
    s = npc.gains.suggest(ARM, rate=25.0, law=law, graph=graph, reference=0.3)
    net = npc.Network(graph, ARM, s.controller, 0.3)
    x0, _ = prepare_state(net, np.zeros((N, n)), np.zeros((N, n)), None)
    lam = closed_loop_eigenvalues(net, _equilibrium(net, x0))
    assert np.abs(lam).max() == pytest.approx(25.0, rel=1e-9)
    assert s.rate == pytest.approx(25.0, rel=1e-12)
    d = np.abs(np.asarray(s.eigenvalues)[:, None] - lam[None, :])
    assert d.min(axis=1).max() < 1e-8 * 25.0
    from netpbc.stability import rk4_dt_limit

    assert s.dt_max == pytest.approx(rk4_dt_limit(lam), rel=1e-6)
    assert s.dt_max > 1e-3 and s.gains["k"] > 0


@pytest.mark.slow
def test_tuning_gradient_in_k_matches_central_differences_and_tune_moves_k():
    """tuning.cost_and_grad (what tune steps with) w.r.t. log k of an inertia-scaled K against central
    differences of tuning.cost; the default bounds cap k by the rate k (margin / (2 dt)), not by
    K / lambda_min(M); tune keeps the form."""
    import tuning
    from tuning import bounds

    graph = npc.Graph.ring(N)
    q0, v0 = _states(2, 1)
    base = npc.Network(graph, ARM, npc.controllers.SlotineLiSync(K=InertiaScaled(3.0)), 0.2)
    kw = dict(params=("K",), t_final=0.2, dt=1e-2, tau0=1.0)
    J, g = tuning.cost_and_grad(base, q0, v0, **kw)
    h = 1e-5
    Jp, Jm = (tuning.cost(base.replace(K=3.0 * np.exp(e)), q0, v0, t_final=0.2, dt=1e-2, tau0=1.0) for e in (h, -h))
    np.testing.assert_allclose(float(g["K"]), (Jp - Jm) / (2 * h), rtol=1e-6)
    assert np.isfinite(J)
    caps = bounds.default_upper(base, 1e-3)
    assert caps["K"] == pytest.approx(0.5 / 1e-3 / 2)  # margin / dt / 2: the rate k, no mass
    res = tuning.tune(base, q0, v0, steps=2, progress=False, **{k: v for k, v in kw.items() if k != "tau0"})
    assert np.all(np.isfinite(np.asarray(res.gains["K"])))
    assert getattr(res.network.controller.K, "inertia_scaled", False)


@pytest.mark.slow
def test_tuning_gradient_on_a_ring_of_iiwa14_like_arms_matches_central_differences():
    """Issue 25 item 3 on a small ring: three iiwa14-like arms (7 joints, the Menagerie inertials, the
    recursive kernel) under Cor. 1 with ``K = InertiaScaled(12)`` at dt = 1e-3, the benchmark's
    problem (benchmarks/tuning_arms.py) on a 20-step horizon. ``tuning.cost_and_grad`` (what ``tune``
    steps with: forward mode for three scalar gains) w.r.t. every log-gain against central
    differences of the same compiled cost (h = 1e-4: truncation ~1e-8 relative)."""
    import tuning

    net = npc.Network(npc.Graph.ring(3), _iiwa(),
                      npc.controllers.SlotineLiSync(Pi=2.0, Delta=1.0, K=InertiaScaled(12.0)),
                      npc.reference.Sinusoid(0.5, 1.0))
    rng = np.random.default_rng(0)
    q0, v0 = rng.uniform(-0.3, 0.3, (1, 3, 7)), rng.uniform(-0.2, 0.2, (1, 3, 7))
    kw = dict(t_final=0.02, dt=1e-3, effort_weight=0.05, tau0=10.0)
    assert tuning.compiled.use_forward("auto", dict(net.controller.gains))
    J, g = tuning.cost_and_grad(net, q0, v0, **kw)
    assert set(g) == {"Pi", "K", "Delta"} and np.isfinite(J)
    h = 1e-4
    for k, gk in g.items():
        up, dn = (tuning.cost_and_grad(net.replace(**{k: net.controller.gains[k] * np.exp(s * h)}), q0, v0, **kw)[0]
                  for s in (1, -1))
        assert float(gk) == pytest.approx((up - dn) / (2 * h), rel=1e-6), k
        assert abs(float(gk)) > 1e-3 * J, k  # every gain acts on this horizon
    assert getattr(net.replace(K=13.0).controller.K, "inertia_scaled", False)  # a perturbed k keeps the form


def test_bad_k_is_refused_with_a_clear_message():
    for bad in (0.0, -1.0, np.nan, np.inf):
        with pytest.raises(ValueError, match=r"InertiaScaled\(k\): k must be positive and finite"):
            InertiaScaled(bad)
    with pytest.raises(ValueError, match=r"expected a scalar, \(N,\) \(per agent\)"):
        InertiaScaled(np.ones((2, 2, 2)))
    with pytest.raises(ValueError, match=r"k of shape \(4,\); expected a scalar, \(N,\) = \(3,\)"):
        npc.Network(npc.Graph.ring(N), ARM, npc.controllers.SlotineLiSync(K=InertiaScaled(np.ones(4))))
    with pytest.raises(ValueError, match="does not accept an inertia-scaled gain"):
        npc.controllers.ArtificialSpring(K=InertiaScaled(2.0))
    with pytest.raises(ValueError, match="rate must be a positive"):
        npc.gains.suggest(ARM, rate=-1.0)


def test_scenario_file_takes_the_inertia_scaled_form():
    from netpbc.scenario import loads

    text = """
[graph]
kind = "ring"
num_agents = 3
[model]
kind = "two_link_arm"
[reference]
kind = "constant"
value = 0.2
[law]
kind = "slotine_li_sync"
Pi = 3.5
Delta = 1.0
K = { inertia_scaled = 12.0 }
[simulation]
t_final = 0.1
dt = 1e-3
"""
    net = loads(text).network()
    assert net.controller.K.inertia_scaled and float(net.controller.K.k) == 12.0
    with pytest.raises(Exception, match="inertia_scaled"):
        loads(text.replace("inertia_scaled = 12.0", "inertia = 12.0"))


@pytest.mark.slow
def test_per_agent_k_under_a_communication_effect_and_in_a_sweep():
    """Delay(0) is a no-op with a per-agent InertiaScaled(k) (the law's view agents carry their k), and
    a sweep that samples K on an inertia-scaled law sets k and keeps the form k M(q)."""
    from netpbc.sweeps.fields import _replace_fields

    k = np.array([3.0, 5.0, 7.0])
    net = npc.Network(npc.Graph.ring(N), ARM, npc.controllers.SlotineLiSync(Pi=2.0, Delta=0.7, K=InertiaScaled(k)), 0.3)
    Q, V = _states(seed=3, B=2)
    plain = npc.simulate(net, Q, V, t_final=0.2, dt=2e-3)
    delayed = npc.simulate(net.replace(effects=(npc.effects.Delay(0.0),)), Q, V, t_final=0.2, dt=2e-3)
    np.testing.assert_allclose(np.asarray(delayed.q), np.asarray(plain.q), rtol=0, atol=1e-12)
    swept = _replace_fields(net, {"K": ("gain", "K")}, {"K": jnp.asarray(9.0)})
    assert getattr(swept.controller.K, "inertia_scaled", False) and float(swept.controller.K.k) == 9.0
    x = npc.State(jnp.asarray(Q[0][..., None]), jnp.asarray(V[0][..., None]), None)
    expect = npc.Network(net.graph, ARM, npc.controllers.SlotineLiSync(Pi=2.0, Delta=0.7, K=InertiaScaled(9.0)), 0.3)
    np.testing.assert_allclose(np.asarray(swept.vector_field(0.1, x)[0].v), np.asarray(expect.vector_field(0.1, x)[0].v),
                               rtol=1e-13, atol=1e-13)
