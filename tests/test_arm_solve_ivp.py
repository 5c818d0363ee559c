"""Two-link-arm networks under each law against an independent numpy implementation.

Reference: :class:`_reference.NumpyNetwork` with :class:`_reference.SpongArms` agents -- Spong's
``M(q)`` and ``g(q)`` written from the textbook, ``C(q, v)`` built from the Christoffel symbols
of ``dM/dq``, and each law of docs/THEORY.md written with a dense incidence matrix -- integrated by
``scipy.integrate.solve_ivp(method="DOP853", rtol=1e-11, atol=1e-11)``. No netpbc code is used
for the reference.

Tolerance: netpbc integrates with fixed-step RK4 at dt = 1e-3, whose global error is
``O(dt^4)`` with a constant set by the fastest closed-loop rates. For these arms
``lambda_min(M) ~ 0.07 kg m^2``, so ``K / lambda_min(M) ~ 20-45 1/s``, and the velocity carries
that fast initial transient. Measured on these cases (max over the saved points, relative to
the largest entry of the field): q <= 4.2e-10, zeta <= 5.3e-10, S <= 4.3e-10, tau <= 1.3e-9,
v <= 1.1e-8; halving dt divides every one by 16 (pure truncation error, not a model mismatch),
and DOP853 at 1e-11 contributes <= 1e-10. The tolerances below are about 4x the measured
error; any modelling error (a sign, a missing ``C`` term, a gain on the wrong axis) is >= 1e-4.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.integrate import solve_ivp

import netpbc as npc
from _reference import EDGE_LAWS, LAWS, NumpyNetwork, SpongArms, incidence, sinusoid, split_state

DT = 1e-3
STEPS = 1000
SAVE = 50
RTOL = {"q": 2e-9, "zeta": 2e-9, "storage": 2e-9, "tau": 5e-9, "v": 4e-8}

CONTROLLERS = {
    "arcak": npc.controllers.ArcakDiffusive,
    "artificial_spring": npc.controllers.ArtificialSpring,
    "slotine_li_sync": npc.controllers.SlotineLiSync,
    "backstepping_sync": npc.controllers.BacksteppingSync,
}


def arm_case(law, seed=0):
    """A 4-arm network with per-agent link masses and inertias, random gains and a Sinusoid."""
    rng = np.random.default_rng(100 + LAWS.index(law))
    N, n = 4, 2
    graph = npc.Graph.random_connected(N, 0.6, seed=seed + LAWS.index(law))
    E = graph.num_edges
    B = incidence(N, graph.edges)
    params = dict(m1=rng.uniform(0.8, 1.5, N), m2=rng.uniform(0.6, 1.2, N), l1=1.0, l2=0.9,
                  lc1=rng.uniform(0.4, 0.6, N), lc2=0.45, I1=rng.uniform(0.05, 0.12, N), I2=0.07, gravity=9.81)
    gains = {
        "arcak": dict(K=rng.uniform(1.5, 3, N), K_z=rng.uniform(2, 5, (E, n)), z_d=B.T @ rng.uniform(-0.3, 0.3, (N, n))),
        "artificial_spring": dict(Pi=rng.uniform(1.5, 3, (N, n)), K=rng.uniform(1.5, 3, N), K_zeta=rng.uniform(2, 5, E),
                                  zeta_d=rng.uniform(-0.3, 0.3, n)),
        "slotine_li_sync": dict(Pi=rng.uniform(1.5, 3, N), Delta=rng.uniform(0.5, 1.0, (E, n)), K=rng.uniform(1.5, 3, (N, n))),
        "backstepping_sync": dict(Pi=2.0, Delta=rng.uniform(0.5, 1.0, E), K=rng.uniform(1.5, 3, (N, n))),
    }[law]
    ref = dict(amplitude=np.array([0.4, 0.3]), omega=np.array([1.3, 2.1]), phase=np.array([0.2, -0.5]),
               offset=np.array([0.3, 0.5]))
    model = npc.models.TwoLinkArm(**params)
    net = npc.Network(graph, model, CONTROLLERS[law](**gains), npc.reference.Sinusoid(**ref))
    q0 = ref["offset"] + rng.uniform(-0.6, 0.6, (2, N, n))  # a batch of two initial conditions
    v0 = rng.uniform(-0.5, 0.5, (2, N, n))
    zeta0 = rng.uniform(-0.3, 0.3, (2, E, n)) if law == "artificial_spring" else None
    agents = SpongArms(N, **params)
    refn = lambda t: sinusoid(t, ref["amplitude"], ref["omega"], ref["phase"], ref["offset"], n)  # noqa: E731
    npn = NumpyNetwork(law, agents, graph.edges, gains, refn)
    return dict(net=net, npn=npn, q0=q0, v0=v0, zeta0=zeta0, B=B, gains=gains, N=N, E=E, n=n)


def reference_run(c, b, times):
    """DOP853 solution of the numpy network for batch sample ``b`` from ``times[0]``."""
    npn, law = c["npn"], c["npn"].law
    q0, v0 = c["q0"][b], c["v0"][b]
    parts = [q0.ravel(), v0.ravel()]
    if law == "arcak":
        parts.append((c["B"].T @ q0).ravel())  # z(0) = B^T q(0)
    elif law == "artificial_spring":
        parts.append(c["zeta0"][b].ravel())
    sol = solve_ivp(npn.rhs, (times[0], times[-1]), np.concatenate(parts), method="DOP853", rtol=1e-11, atol=1e-11,
                    t_eval=times)
    assert sol.success, sol.message
    return sol.y.T


def rel(a, b):
    return float(np.max(np.abs(np.asarray(a) - b)) / np.max(np.abs(b)))


@pytest.mark.parametrize("law", LAWS)
@pytest.mark.slow
def test_arm_network_matches_solve_ivp(law):
    """q, v, zeta, tau and S of a 4-arm network (batch of 2) vs DOP853 of the numpy reference."""
    c = arm_case(law)
    # the default dt check runs once (arcak); it costs a compile and is tested in test_simulate.py
    check = "raise" if law == "arcak" else "off"
    traj = npc.simulate(c["net"], c["q0"], c["v0"], t_final=STEPS * DT, dt=DT, zeta0=c["zeta0"], save_every=SAVE,
                        check_dt=check)
    times = np.asarray(traj.t)
    np.testing.assert_allclose(times, np.arange(STEPS // SAVE + 1) * SAVE * DT, atol=1e-14)
    assert traj.q.shape == (2, len(times), c["N"], c["n"])
    assert np.all(traj.ok)
    npn = c["npn"]
    for b in range(2):
        X = reference_run(c, b, times)
        q, v, z = split_state(X, c["N"], c["E"], c["n"], law in EDGE_LAWS)
        tau = np.array([npn.control(t, q[k], v[k], None if z is None else z[k])[0] for k, t in enumerate(times)])
        S = np.array([npn.storage(t, q[k], v[k], None if z is None else z[k]) for k, t in enumerate(times)])
        errs = {"q": rel(traj.q[b], q), "v": rel(traj.v[b], v), "tau": rel(traj.tau[b], tau),
                "storage": rel(traj.storage[b], S)}
        if z is not None:
            errs["zeta"] = rel(traj.zeta[b], z)
        assert all(errs[k] <= RTOL[k] for k in errs), f"sample {b}: {errs}"
    if law == "backstepping_sync":  # a start time t0 != 0 shifts the (time-varying) reference
        late = npc.simulate(c["net"], c["q0"], c["v0"], dt=DT, num_steps=STEPS, save_every=SAVE, t0=0.3, check_dt="off")
        t_late = np.asarray(late.t)
        np.testing.assert_allclose(t_late, 0.3 + times, rtol=0, atol=1e-14)
        q, v, _ = split_state(reference_run(c, 0, t_late), c["N"], c["E"], c["n"], False)
        assert rel(late.q[0], q) <= RTOL["q"] and rel(late.v[0], v) <= RTOL["v"]


def test_arcak_default_edge_state_is_relative_position():
    """Arcak's z starts at B^T q(0) and, since z' = B^T v, stays equal to B^T q (dense B)."""
    c = arm_case("arcak")
    traj = npc.simulate(c["net"], c["q0"], c["v0"], t_final=STEPS * DT, dt=DT, save_every=SAVE, check_dt="off")
    BTq = np.einsum("ne,btnd->bted", c["B"], np.asarray(traj.q))
    np.testing.assert_allclose(np.asarray(traj.zeta), BTq, rtol=0, atol=1e-12)


@pytest.mark.parametrize("law", LAWS)
@pytest.mark.slow
def test_laws_are_distributed(law):
    """Issue 2 item 4: agent i's torque depends only on its own (q, v), its neighbours' (sync laws:
    through ``A q~`` and ``A v``) and its incident edges' states. The Jacobian of the law's torque
    w.r.t. the whole state (5 arms on a path) is exactly zero outside that pattern and nonzero in it."""
    N, n = 5, 2
    graph = npc.Graph.path(N)
    E = graph.num_edges
    gains = {"arcak": dict(K=2.0, K_z=3.0, z_d=0.1), "artificial_spring": dict(Pi=2.0, K=2.0, K_zeta=3.0, zeta_d=0.1),
             "slotine_li_sync": dict(Pi=2.0, Delta=0.7, K=2.0), "backstepping_sync": dict(Pi=2.0, Delta=0.7, K=2.0)}[law]
    net = npc.Network(graph, npc.models.TwoLinkArm(m1=np.linspace(0.8, 1.6, N)), CONTROLLERS[law](**gains),
                      npc.reference.Sinusoid(0.3, 1.1))
    rng = np.random.default_rng(7)
    x = jnp.asarray(rng.normal(size=(2 * N + E) * n))
    edge_state = law in EDGE_LAWS

    def tau(x):
        q = x[: N * n].reshape(N, n, 1)
        v = x[N * n: 2 * N * n].reshape(N, n, 1)
        z = x[2 * N * n:].reshape(E, n, 1) if edge_state else None
        return net.controller.closed_loop(net, jnp.asarray(0.4), q, v, z)[0][..., 0]

    J = np.asarray(jax.jacfwd(tau)(x)).reshape(N, n, 2 * N + E, n)  # (agent i, dof, block j, dof)
    edges = graph.edges.tolist()
    for i in range(N):
        nbrs = {i} | {h for t, h in edges if t == i} | {t for t, h in edges if h == i}
        allowed_nodes = nbrs if law in ("slotine_li_sync", "backstepping_sync") else {i}
        incident = {k for k, (t, h) in enumerate(edges) if i in (t, h)} if edge_state else set()
        for j in range(N):
            for blk in (j, N + j):  # q_j and v_j
                assert (np.abs(J[i, :, blk]).max() > 0) == (j in allowed_nodes), (i, j, blk)
        for k in range(E):
            assert (np.abs(J[i, :, 2 * N + k]).max() > 0) == (k in incident), (i, k)
