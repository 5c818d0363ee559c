"""Refused inputs raise ``ValueError`` naming the argument; the one-agent case is accepted.

The single-agent tests (one node, no edges: the paper's Theorems 1 and 2) compare the rollout
with the numpy reference (:class:`_reference.NumpyNetwork`, DOP853) and check tracking.
"""

from __future__ import annotations

import re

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


@pytest.mark.parametrize("law", [C.SlotineLiSync, C.BacksteppingSync, C.ArcakDiffusive])
def test_sync_laws_refuse_disconnected_graph_listing_components(law):
    """A disconnected graph is refused, and the message lists the components it found."""
    g = npc.Graph(6, [(0, 1), (2, 3), (3, 4)])
    with pytest.raises(ValueError) as err:
        npc.Network(g, PM, law())
    msg = str(err.value)
    assert "connected" in msg and "3 components" in msg
    for comp in ("[0, 1]", "[2, 3, 4]", "[5]"):
        assert comp in msg
    npc.Network(g, PM, C.ArtificialSpring())  # Prop. 1 does not need connectivity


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


@pytest.mark.parametrize("law", list(SINGLE))
def test_single_agent_no_edges_tracks(law):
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
