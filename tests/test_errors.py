"""Refused inputs raise ``ValueError`` naming the argument; the one-agent case is accepted.

The single-agent tests (one node, no edges: the paper's Theorems 1 and 2) compare the rollout
with the numpy reference (:class:`_reference.NumpyNetwork`, DOP853) and check tracking.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.integrate import solve_ivp

import netpbc as npc
from _reference import NumpyNetwork, SpongArms, sinusoid

C = npc.controllers
PM = npc.models.PointMass()


def ring_net(controller=None, model=None, N=4):
    return npc.Network(npc.Graph.ring(N), model or PM, controller or C.ArtificialSpring())


# ---------------------------------------------------------------------- graphs
@pytest.mark.parametrize("edges,match", [
    ([(0, 1), (2, 2)], r"edges\[1\] = \(2, 2\) is a self-loop"),
    ([(0, 1), (1, 2), (0, 1)], r"edges \[0, 2\] join the same agents \(0, 1\)"),
    ([(0, 1), (1, 2), (1, 0)], r"edges \[0, 2\] join the same agents \(0, 1\)"),
    ([(0, 1), (1, 3)], r"edges\[1\] = \(1, 3\) has an agent index out of range"),
    ([(-1, 1)], r"edges\[0\] = \(-1, 1\) has an agent index out of range"),
])
def test_graph_refuses_bad_edges(edges, match):
    """Self-loops, duplicate edges (either orientation) and out-of-range indices name ``edges``."""
    with pytest.raises(ValueError, match=match):
        npc.Graph(3, edges)


@pytest.mark.parametrize("weights", [0.0, -1.0, [1.0, 0.0], [1.0, -2.0], [1.0, np.nan]])
def test_graph_refuses_non_positive_weights(weights):
    """Zero, negative or NaN edge weights name ``weights``."""
    with pytest.raises(ValueError, match="weights"):
        npc.Graph(3, [(0, 1), (1, 2)], weights=weights)


def test_graph_refuses_bad_num_agents_and_weight_shape():
    with pytest.raises(ValueError, match="num_agents"):
        npc.Graph(0, [])
    with pytest.raises(ValueError, match="weights has shape"):
        npc.Graph(3, [(0, 1), (1, 2)], weights=[1.0, 2.0, 3.0])


@pytest.mark.parametrize("graph", [npc.Graph(1), npc.Graph(4)])
def test_arcak_refuses_empty_edge_list(graph):
    """ArcakDiffusive needs edges: the message says the edge list is empty."""
    with pytest.raises(ValueError, match="ArcakDiffusive needs at least one edge.*edge list is empty"):
        npc.Network(graph, PM, C.ArcakDiffusive())


@pytest.mark.parametrize("law", [C.ArcakDiffusive])
def test_sync_laws_refuse_disconnected_graph_listing_components(law):
    """A disconnected graph is refused by Arcak (agreement needs one component; issue 24 item 7:
    Cor. 1 and Prop. 2 accept it, below), and the message lists the components it found."""
    g = npc.Graph(6, [(0, 1), (2, 3), (3, 4)])
    with pytest.raises(ValueError) as err:
        npc.Network(g, PM, law())
    msg = str(err.value)
    assert "connected" in msg and "3 components" in msg
    for comp in ("[0, 1]", "[2, 3, 4]", "[5]"):
        assert comp in msg
    npc.Network(g, PM, C.ArtificialSpring())  # Prop. 1 does not need connectivity


@pytest.mark.parametrize("law", [C.SlotineLiSync, C.BacksteppingSync, C.PassiveOutputSync])
def test_sync_laws_warn_on_disconnected_graph_listing_components(law):
    """Cor. 1 and Prop. 2 need only A = Pi + B Delta B^T > 0: a disconnected graph is accepted, with
    a UserWarning that lists the components and says they agree only through q_d."""
    g = npc.Graph(6, [(0, 1), (2, 3), (3, 4)])
    with pytest.warns(UserWarning) as rec:
        npc.Network(g, PM, law())
    msg = " ".join(str(w.message) for w in rec)
    assert "3 components" in msg and "through q_d" in msg
    for comp in ("[0, 1]", "[2, 3, 4]", "[5]"):
        assert comp in msg


# ---------------------------------------------------------------------- gains
@pytest.mark.parametrize("make,name", [
    (lambda: C.ArtificialSpring(Pi=0.0), "Pi"),
    (lambda: C.ArtificialSpring(K=-1.0), "K"),
    (lambda: C.ArtificialSpring(K_zeta=np.array([1.0, 0.0, 2.0, 1.0])), "K_zeta"),
    (lambda: C.SlotineLiSync(Delta=-0.5), "Delta"),
    (lambda: C.BacksteppingSync(Pi=np.array([[1.0], [-1.0], [1.0], [1.0]])), "Pi"),
    (lambda: C.ArcakDiffusive(K_z=0.0), "K_z"),
    (lambda: C.ArcakDiffusive(K=np.nan), "K"),
    (lambda: C.ArtificialSpring(zeta_d=np.inf), "zeta_d"),
    (lambda: npc.models.PointMass(mass=0.0), "mass"),
    (lambda: npc.models.TwoLinkArm(m2=np.array([1.0, -1.0])), "m2"),
    (lambda: npc.models.Pendulum(length=-1.0), "length"),
])
def test_non_positive_gains_and_parameters(make, name):
    """Non-positive (or non-finite) gains and model parameters name themselves."""
    with pytest.raises(ValueError, match=rf"^{re.escape(name)} must be"):
        make()


@pytest.mark.parametrize("controller,name", [
    (C.ArtificialSpring(Pi=np.ones(5)), "Pi"),
    (C.ArtificialSpring(K=np.ones((4, 2))), "K"),
    (C.ArtificialSpring(K_zeta=np.ones(3)), "K_zeta"),
    (C.ArtificialSpring(zeta_d=np.zeros((4, 2))), "zeta_d"),
    (C.ArcakDiffusive(z_d=np.zeros(3)), "z_d"),
    (C.SlotineLiSync(Delta=np.ones((4, 3))), "Delta"),
    (C.BacksteppingSync(K=np.ones((2, 2, 1))), "K"),
])
def test_wrong_gain_shapes(controller, name):
    """Gains of the wrong shape for N = 4, E = 4, n = 1 name the gain and the expected shapes."""
    with pytest.raises(ValueError, match=rf"^{re.escape(name)} has shape .* expected"):
        ring_net(controller)


@pytest.mark.parametrize("model,name", [
    (npc.models.PointMass(mass=np.ones(5)), "mass"),
    (npc.models.Pendulum(mass=np.ones(3)), "mass"),
    (npc.models.TwoLinkArm(m1=np.ones(2)), "m1"),
    (npc.models.TwoLinkArm(gravity=np.ones(7)), "gravity"),
])
def test_per_agent_parameter_with_wrong_length(model, name):
    """A per-agent parameter whose length is not N names the constructor argument and N."""
    with pytest.raises(ValueError, match=rf": {name} has shape .*N = 4"):
        ring_net(model=model)


# ---------------------------------------------------------------------- simulate
@pytest.fixture(scope="module")
def net():
    return ring_net()


@pytest.mark.parametrize("q0,v0,match", [
    (np.zeros(4), np.zeros((4, 1)), r"q0 has shape \(4,\).*q0\[\.\.\., None\]"),
    (np.zeros((3, 1)), np.zeros((3, 1)), r"q0 has shape \(3, 1\)"),
    (np.zeros((4, 2)), np.zeros((4, 2)), r"q0 has shape \(4, 2\)"),
    (np.zeros((4, 1)), np.zeros((5, 1)), r"v0 has shape \(5, 1\)"),
    (np.zeros((2, 4, 1)), np.zeros((3, 4, 1)), r"q0 .* and v0 .* incompatible"),
])
def test_wrong_initial_state_shapes(net, q0, v0, match):
    with pytest.raises(ValueError, match=match):
        npc.simulate(net, q0, v0, t_final=0.01)


def test_non_finite_initial_state(net):
    """NaN / inf in q0, v0 or zeta0 is refused and located."""
    q = np.zeros((4, 1))
    q[2, 0] = np.nan
    with pytest.raises(ValueError, match=r"q0 contains a non-finite value \(nan\) at index \(2, 0\)"):
        npc.simulate(net, q, np.zeros((4, 1)), t_final=0.01)
    with pytest.raises(ValueError, match=r"v0 contains a non-finite value \(inf\)"):
        npc.simulate(net, np.zeros((4, 1)), np.full((4, 1), np.inf), t_final=0.01)
    with pytest.raises(ValueError, match=r"zeta0 contains a non-finite"):
        npc.simulate(net, np.zeros((4, 1)), np.zeros((4, 1)), t_final=0.01, zeta0=np.full((4, 1), np.nan))
    with pytest.raises(ValueError, match=r"zeta0 has shape \(3, 1\)"):
        npc.simulate(net, np.zeros((4, 1)), np.zeros((4, 1)), t_final=0.01, zeta0=np.zeros((3, 1)))


def test_horizon_and_save_every(net):
    """t_final not a multiple of dt names both; save_every not dividing the steps names it."""
    z = np.zeros((4, 1))
    with pytest.raises(ValueError, match=r"t_final = 1.0005 is not a whole number of steps of dt = 0.001"):
        npc.simulate(net, z, z, t_final=1.0005, dt=1e-3)
    with pytest.raises(ValueError, match=r"save_every = 7 does not divide the 1000 steps"):
        npc.simulate(net, z, z, t_final=1.0, dt=1e-3, save_every=7)
    with pytest.raises(ValueError, match=r"save_every must be a positive integer"):
        npc.simulate(net, z, z, t_final=1.0, dt=1e-3, save_every=0)
    with pytest.raises(ValueError, match=r"dt must be positive"):
        npc.simulate(net, z, z, t_final=1.0, dt=-1e-3)
    with pytest.raises(ValueError, match=r"check_dt"):
        npc.simulate(net, z, z, t_final=1.0, check_dt="maybe")
    sync = ring_net(C.SlotineLiSync())
    with pytest.raises(ValueError, match=r"zeta0 was given but SlotineLiSync has no edge state"):
        npc.simulate(sync, z, z, t_final=0.01, zeta0=np.zeros((4, 1)))


# ---------------------------------------------------------------------- one agent, no edges
SINGLE = {  # law: (controller, model); the arm for Theorem 1, a pendulum (cheaper to compile) otherwise
    "artificial_spring": (lambda: C.ArtificialSpring(Pi=3.0, K=8.0, K_zeta=5.0), "pendulum"),  # Theorem 2
    "slotine_li_sync": (lambda: C.SlotineLiSync(Pi=3.0, K=8.0), "arm"),  # Theorem 1
    "backstepping_sync": (lambda: C.BacksteppingSync(Pi=3.0, K=8.0), "pendulum"),  # Theorem 2 as Prop. 2, N = 1
}


class PendulumNp:
    """One pendulum in numpy: ``M = m l^2``, ``C = 0``, ``g = m g l sin q`` (m = 1.3, l = 0.8)."""

    N, dim, m, l, g = 1, 1, 1.3, 0.8, 9.81

    def M(self, q):
        return np.full((1, 1, 1), self.m * self.l**2)

    def C(self, q, v):
        return np.zeros((1, 1, 1))

    def g_vec(self, q):
        return self.m * self.g * self.l * np.sin(q)


@pytest.mark.parametrize("law", [pytest.param(k, marks=pytest.mark.slow) if SINGLE[k][1] == "arm" else k for k in SINGLE])
def test_single_agent_no_edges_tracks(law):  # the arm (about 5 s of compile) is marked slow
    """One node and no edges is a valid network for Prop. 1 and both sync laws (Theorems 1 and 2):
    the agent tracks a sinusoid (error / 1000 in 4 s) and the rollout matches the numpy reference
    (DOP853)."""
    make, kind = SINGLE[law]
    g = npc.Graph(1)
    assert g.num_edges == 0 and g.is_connected()
    n = 2 if kind == "arm" else 1
    ref = dict(amplitude=np.array([0.5, 0.4])[:n], omega=np.array([1.0, 1.7])[:n], phase=np.array([0.0, 0.3])[:n],
               offset=np.array([0.2, 0.4])[:n])
    model = npc.models.TwoLinkArm() if kind == "arm" else npc.models.Pendulum(mass=1.3, length=0.8)
    net = npc.Network(g, model, make(), npc.reference.Sinusoid(**ref))
    q0, v0 = np.array([[1.0, -0.6]])[:, :n], np.array([[0.3, -0.2]])[:, :n]
    traj = npc.simulate(net, q0, v0, t_final=4.0, dt=1e-3, save_every=500, check_dt="off")
    assert traj.ok
    if law == "artificial_spring":
        assert traj.zeta.shape == (9, 0, n)
    t = np.asarray(traj.t)
    qd = np.array([sinusoid(tk, *ref.values(), n)[0] for tk in t])
    err = np.abs(np.asarray(traj.q)[:, 0] - qd).max(axis=1)
    assert err[-1] <= 1e-3 * err[0]
    gains = {"Pi": 3.0, "K": 8.0, **({"K_zeta": 5.0, "zeta_d": 0.0} if law == "artificial_spring" else {"Delta": 1.0})}
    agents = SpongArms(1) if kind == "arm" else PendulumNp()
    npn = NumpyNetwork(law, agents, np.zeros((0, 2), int), gains, lambda s: sinusoid(s, *ref.values(), n))
    sol = solve_ivp(npn.rhs, (0, 4.0), np.concatenate([q0.ravel(), v0.ravel()]), method="DOP853", rtol=1e-11,
                    atol=1e-11, t_eval=t)
    q_ref = sol.y.T[:, :n]
    np.testing.assert_allclose(np.asarray(traj.q)[:, 0], q_ref, rtol=0, atol=1e-8 * np.abs(q_ref).max())
    if law == "artificial_spring":  # Theorem 2's certificate: M = m l^2, no edges (K_zeta drops out)
        cert = npc.certify(net, traj)
        M = 1.3 * 0.8**2
        assert bool(cert.holds)
        np.testing.assert_allclose(cert.beta_tight, 2 * min(3.0, 8.0 / M), rtol=1e-12)
        np.testing.assert_allclose(cert.beta_paper, min(3.0**2, 8.0) / max(3.0, M), rtol=1e-12)


# ---------------------------------------------------------------------- no silent acceptance (issue 15)
SCENARIO = """\
[graph]
kind = "ring"
num_agents = 6
[model]
kind = "point_mass"
[reference]
kind = "constant"
value = 0.36
[law]
kind = "artificial_spring"
Pi = 3.5
K = 12.0
K_zeta = 5.0
[simulation]
t_final = 0.05
dt = 0.01
save_every = 1
[initial]
"""


def scenario(tmp_path, text=SCENARIO, name="s.toml"):
    p = tmp_path / name
    p.write_text(text)
    return p


def line_of(text, start):
    return next(i for i, line in enumerate(text.splitlines(), 1) if line.startswith(start))


@pytest.mark.parametrize("q0,shape", [
    ("[0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6]", "(12,)"),  # not a batch of 2
    ("[[0.1, 0.2], [0.3, 0.4], [0.5, 0.6], [0.1, 0.2], [0.3, 0.4], [0.5, 0.6]]", "(6, 2)"),
    ("[[0.1], [0.2], [0.3]]", "(3, 1)"),
])
def test_scenario_refuses_ambiguous_initial_shapes(tmp_path, q0, shape):
    """An explicit q0 is (N, n), (B, N, n) or, for n = 1, N numbers; anything else names the line
    and the accepted shapes instead of being reshaped into a batch."""
    from netpbc.scenario import ScenarioError, load

    text = SCENARIO + f"q0 = {q0}\n"
    with pytest.raises(ScenarioError) as err:
        load(scenario(tmp_path, text))
    msg = str(err.value)
    assert f"s.toml:{line_of(text, 'q0')}: 'initial.q0': has shape {shape}" in msg
    assert "(N, n) = (6, 1)" in msg and "(B, N, n) = (B, 6, 1)" in msg and "N = 6 numbers" in msg


def test_scenario_accepts_the_documented_initial_shapes(tmp_path):
    from netpbc.scenario import ScenarioError, load

    q = np.arange(6.0) / 10
    sc = load(scenario(tmp_path, SCENARIO + f"q0 = {q.tolist()}\n"))
    q0, v0 = sc.initial_state()
    np.testing.assert_array_equal(q0, q[:, None])
    np.testing.assert_array_equal(v0, np.zeros((6, 1)))
    batch = [q.tolist(), (2 * q).tolist()]
    sc = load(scenario(tmp_path, SCENARIO + f"q0 = {[[[x] for x in r] for r in batch]}\nv0 = {q.tolist()}\n"))
    q0, v0 = sc.initial_state()
    np.testing.assert_array_equal(q0, np.array(batch)[:, :, None])
    np.testing.assert_array_equal(v0, np.broadcast_to(q[:, None], (2, 6, 1)))
    with pytest.raises(ScenarioError, match=r"'initial.v0': has shape \(3, 6, 1\) but q0 has \(2, 6, 1\)"):
        load(scenario(tmp_path, SCENARIO + f"q0 = {[[[x] for x in r] for r in batch]}\nv0 = {[[[0.0]] * 6] * 3}\n"))
    with pytest.raises(ScenarioError, match=r"'initial.zeta0': has shape \(5,\); expected \(E, n\) = \(6, 1\)"):
        load(scenario(tmp_path, SCENARIO + "zeta0 = [0.0, 0.0, 0.0, 0.0, 0.0]\n"))


def test_scenario_warns_about_a_missing_gain(tmp_path):
    """A gain left out of a law's table takes the constructor's default, and a ScenarioWarning names
    it, its value and the table's line."""
    from netpbc.scenario import ScenarioWarning, load

    text = SCENARIO.replace("K = 12.0\n", "")
    with pytest.warns(ScenarioWarning) as rec:
        sc = load(scenario(tmp_path, text))
    assert float(sc.laws["artificial_spring"].K) == 12.0
    (msg,) = [str(w.message) for w in rec]
    assert f"s.toml:{line_of(text, '[law]')}: [law] gives no K; using the default K = 12.0" in msg


@pytest.mark.parametrize("key,value", [("t_final", "-2.0"), ("dt", "0.0")])
def test_scenario_refuses_non_positive_horizon_and_step(tmp_path, key, value):
    from netpbc.scenario import ScenarioError, load

    text = SCENARIO.replace(f"{key} = ", f"{key} = {value}\n# was ", 1)
    with pytest.raises(ScenarioError, match=rf"s.toml:{line_of(text, key)}: 'simulation.{key}': must be > 0 \(s\)"):
        load(scenario(tmp_path, text))


def test_negative_t_final_names_t_final(net):
    z = np.zeros((4, 1))
    for t_final in (-2.0, 0.0, np.inf):
        with pytest.raises(ValueError, match=r"^t_final must be a finite horizon > 0 \(s\), got t_final = "):
            npc.simulate(net, z, z, t_final=t_final, dt=1e-3)
    with pytest.raises(ValueError, match=r"num_steps must be a positive integer, got 0"):
        npc.simulate(net, z, z, num_steps=0)


@pytest.mark.parametrize("make,name", [
    (lambda: npc.reference.Constant(np.nan), "value"),
    (lambda: npc.reference.Constant([0.1, np.inf]), "value"),
    (lambda: npc.reference.Sinusoid(omega=np.nan), "omega"),
    (lambda: npc.reference.Sinusoid(offset=[0.0, np.nan]), "offset"),
])
def test_non_finite_reference_refused_at_construction(make, name):
    with pytest.raises(ValueError, match=rf"^reference {name} must be finite"):
        make()


def test_non_finite_reference_refused_before_tracing(net, tmp_path):
    """A reference function that is NaN at t0 is refused by simulate before any trace; a scenario's
    `value = nan` names the file and the [reference] table."""
    from netpbc.scenario import ScenarioError, load

    bad = net.replace(reference=npc.reference.Function(lambda t: jnp.log(t - 1.0)))
    count = npc.trace_count()
    with pytest.raises(ValueError, match=r"the reference is not finite at t0 = 0 s \(q_d = nan\)"):
        npc.simulate(bad, np.zeros((4, 1)), None, t_final=0.01)
    assert npc.trace_count() == count
    text = SCENARIO.replace("value = 0.36", "value = nan")
    with pytest.raises(ScenarioError, match=rf"s.toml:{line_of(text, '[reference]')}: 'reference': reference value must be finite"):
        load(scenario(tmp_path, text))


def test_v0_none_starts_at_rest(net):
    """``v0=None`` is a start at rest (the same trajectory as zeros); ``q0=None`` is refused."""
    q0 = np.array([[0.1], [0.4], [-0.2], [0.3]])
    a = npc.simulate(net, q0, None, t_final=0.01, dt=1e-3)
    b = npc.simulate(net, q0, np.zeros((4, 1)), t_final=0.01, dt=1e-3)
    np.testing.assert_array_equal(np.asarray(a.q), np.asarray(b.q))
    np.testing.assert_array_equal(np.asarray(a.v)[0], 0.0)
    with pytest.raises(ValueError, match=r"^q0 is None; pass the initial positions, an array of shape \(N, n\) = \(4, 1\)"):
        npc.simulate(net, None, None, t_final=0.01)


def test_certify_refuses_too_few_saved_points(net):
    """Two saved points (t = 0, 0.2) cannot show the bound between them: certify says how many it needs."""
    from netpbc.certify import MIN_SAVED_POINTS

    q0 = np.array([[0.1], [0.4], [-0.2], [0.3]])
    traj = npc.simulate(net, q0, None, t_final=0.2, dt=0.05, save_every=4, check_dt="off")
    assert traj.t.shape == (2,)
    with pytest.raises(ValueError, match=rf"traj has 2 saved point\(s\) \(t = \[0.0, 0.2\]\); certify needs at least "
                                         rf"{MIN_SAVED_POINTS}.*save more often"):
        npc.certify(net, traj)


def test_float32_warns_once_per_process(monkeypatch):
    """With x64 off, the first float32 simulate (or certify) warns that accuracy claims need float64,
    saying how to enable it; later calls do not repeat it."""
    import warnings

    from netpbc import _checks

    monkeypatch.setattr(_checks, "_PRECISION_WARNED", False)
    q0 = np.array([[0.1], [0.4], [-0.2]])
    with jax.enable_x64(False):
        net32 = npc.Network(npc.Graph.ring(3), npc.models.PointMass(), C.ArtificialSpring())
        with pytest.warns(npc.PrecisionWarning, match=r'float32.*jax.config.update\("jax_enable_x64", True\)'):
            traj = npc.simulate(net32, q0, None, t_final=0.01, dt=1e-3)
        with warnings.catch_warnings():
            warnings.simplefilter("error", npc.PrecisionWarning)
            npc.certify(net32, traj)
            npc.simulate(net32, q0, None, t_final=0.01, dt=1e-3)
    assert traj.q.dtype == jnp.float32


def test_memory_estimate_closed_form():
    """The estimate's parts for a batch of B runs of N agents (n dofs, E edges, T saved points), in bytes."""
    from netpbc.memory import estimate_bytes

    N, n, E, B, T, w = 10_000_000, 1, 10_000_000, 1, 1001, 8
    p = estimate_bytes(N, n, E, B, T, w, edge_state=True)
    assert p["state"] == 3 * N * w
    assert p["saved_trajectory"] == 2 * T * (3 * N + E + 1) * w  # q, v, tau, zeta, storage; twice
    assert p["total"] == sum(v for k, v in p.items() if k != "total")
    assert p["total"] > 640e9  # the N = 10^7 run cannot fit a laptop
    q = estimate_bytes(6, 2, 0, 4, 11, 4, edge_state=False)
    assert q["state"] == 2 * 6 * 2 * 4 * 4 and q["saved_trajectory"] == 2 * 11 * (3 * 6 * 2 * 4 + 4) * 4


def test_memory_estimate_refuses_before_tracing(net, monkeypatch):
    """A run whose estimate exceeds the available memory (here NETPBC_MEMORY_LIMIT = 1k) is refused
    before anything is traced, naming the estimate, the limit and the fixes; check_memory='off' runs it."""
    from netpbc.memory import _parse_size, available_bytes

    have, where = available_bytes()
    assert have is None or have > 0
    assert _parse_size("8G") == 8 * 1024**3 and _parse_size("512M") == 512 * 1024**2 and _parse_size("100") == 100
    monkeypatch.setenv("NETPBC_MEMORY_LIMIT", "1k")
    z = np.zeros((4, 1))
    count = npc.trace_count()
    with pytest.raises(ValueError, match=r"^this run needs at least .* but 1.02e-06 GB is available \(NETPBC_MEMORY_LIMIT\)"
                                         r".*larger save_every.*check_memory='off'"):
        npc.simulate(net, z, z, t_final=0.01, dt=1e-3)
    assert npc.trace_count() == count
    with pytest.warns(UserWarning, match="this run needs at least"):
        npc.simulate(net, z, z, t_final=0.01, dt=1e-3, check_memory="warn")
    assert bool(npc.simulate(net, z, z, t_final=0.01, dt=1e-3, check_memory="off").ok)
    with pytest.raises(ValueError, match="check_memory must be"):
        npc.simulate(net, z, z, t_final=0.01, check_memory="maybe")


def test_certificate_summary_prints_dash_not_nan():
    """Values without a finite number (Arcak's beta_paper, an all-NaN column) print as '-', as the
    paper table does."""
    nan = np.array([np.nan])
    cert = npc.Certificate(law="ArcakDiffusive", beta_paper=nan, beta_tight=nan, measured_rate=nan, max_violation=nan,
                           max_violation_paper=nan, rate_residual=nan, lambda_max_M=nan, holds=np.array([False]),
                           rtol=1e-6, rate_rtol=1e-8)
    text = cert.summary()
    assert "nan" not in text and "n/a" not in text
    assert "beta_paper    = - 1/s" in text and "max violation = - (relative" in text and "dS/dt residual= - (" in text


def test_mjx_import_prints_no_warp_noise():
    """Importing MJX through netpbc drops MuJoCo's 'Failed to import warp' lines (an optional GPU
    backend netpbc does not use)."""
    import subprocess
    import sys

    code = "from netpbc.models.mjcf import import_mjx; import_mjx(); print('done')"
    from pathlib import Path

    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parent.parent)}
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, env=env)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "done"


@pytest.mark.parametrize("table,line,fixed", [
    ("[initial]", "seed = -1", "'initial.seed': must be an integer >= 0, got -1"),
    ("[initial]", "num = 0", "'initial.num': must be an integer >= 1, got 0"),
])
def test_scenario_refuses_negative_seed_and_empty_sample(tmp_path, table, line, fixed):
    from netpbc.scenario import ScenarioError, load

    text = SCENARIO + line + "\n"
    where = line_of(text, line.split(" = ")[0] + " =")
    with pytest.raises(ScenarioError, match=re.escape(f"s.toml:{where}: {fixed}")):
        load(scenario(tmp_path, text))


def test_tuning_table_refuses_zero_steps(tmp_path):
    """``[tuning] steps = 0`` would report the file's gains as tuned: refused, naming the key."""
    from netpbc.scenario import ScenarioError, load
    from tuning.run import options

    src = (Path(__file__).resolve().parents[1] / "examples" / "paper_section5.toml").read_text()
    f = tmp_path / "zero.toml"
    f.write_text(src + "\n[tuning]\nsteps = 0\n")
    with pytest.raises(ScenarioError, match=r"\[tuning\]\.steps = 0 must be a positive integer"):
        options(load(f))
