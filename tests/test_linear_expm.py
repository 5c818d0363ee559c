"""Point-mass networks under each law against the exact solution of the linear closed loop.

Reference: :func:`_reference.point_mass_closed_loop` assembles, in numpy, the closed loop
``x' = F [x, r]`` of ``N`` point masses from each law's definition in docs/THEORY.md (dense incidence
``B``, Kronecker products ``B (x) I_n``, diagonal gain matrices) and the plant ``M v' = tau``.
``r = [1 (x) q_d, 1 (x) q_d', 1 (x) q_d'', 1]``. With a constant reference the system is affine,
``x' = F_x x + c``; augmenting the state with a constant 1 makes it linear and
``scipy.linalg.expm`` gives the exact solution. With a ``Sinusoid`` reference the closed loop is
time-varying and the reference is ``scipy.integrate.solve_ivp`` (DOP853, rtol = atol = 1e-12).
q, v, zeta, tau and the storage S are compared at every saved point (0.1 s apart) with
``max |error| / max |reference|`` per field <= 1e-8 (measured: <= 1e-9; RK4's error at
dt = 1e-3 with closed-loop rates up to ~25 1/s).

To keep compile time low, the graphs of one case share ``N`` and ``E`` (random_connected seeds
with the same edge count) and are simulated by one ``jax.vmap`` of ``npc.simulate`` over the
stacked networks (graph endpoints, masses, gains and references are traced leaves). Each law
runs on >= 20 distinct random connected graphs with N from 2 to 20, n = 1 and 2, and every gain
shape (scalar, per agent ``(N,)`` / per edge ``(E,)``, per dof ``(N, n)`` / ``(E, n)``).
"""

from __future__ import annotations

import functools
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.integrate import solve_ivp

import netpbc as npc
from _reference import (
    EDGE_LAWS,
    LAWS,
    NumpyNetwork,
    PointMasses,
    expm_trajectory,
    full_setpoint,
    incidence,
    point_mass_closed_loop,
    sinusoid,
    split_state,
)

DT = 1e-3
STEPS = 1000  # t_final = 1 s
SAVE = 100
TOL = 1e-8  # issue 2, item 8

CONTROLLERS = {
    "arcak": npc.controllers.ArcakDiffusive,
    "artificial_spring": npc.controllers.ArtificialSpring,
    "slotine_li_sync": npc.controllers.SlotineLiSync,
    "backstepping_sync": npc.controllers.BacksteppingSync,
}

# (N, n, p, {gain: kind}, set point kind, reference, zeta0 given, number of graphs).
# Kinds: "scalar", "agent" (N,), "edge" (E,), "dof" (N, n) or (E, n); set points "scalar", "dof"
# (n,), "edge" (E, n). Across the table every shape of every gain category appears.
GROUPS = {
    "arcak": [
        (2, 2, 0.3, {"K": "dof", "K_z": "scalar"}, "edge", "constant", False, 1),
        (12, 1, 0.2, {"K": "agent", "K_z": "dof"}, "dof", "sinusoid", True, 20),
    ],
    "artificial_spring": [
        (5, 2, 0.3, {"Pi": "dof", "K": "agent", "K_zeta": "edge"}, "edge", "sinusoid", True, 10),
        (17, 1, 0.1, {"Pi": "scalar", "K": "dof", "K_zeta": "dof"}, "scalar", "constant", False, 10),
    ],
    "slotine_li_sync": [
        (6, 2, 0.3, {"Pi": "agent", "K": "scalar", "Delta": "edge"}, None, "sinusoid", False, 10),
        (20, 1, 0.08, {"Pi": "dof", "K": "agent", "Delta": "dof"}, None, "constant", False, 10),
    ],
    "backstepping_sync": [
        (4, 1, 0.3, {"Pi": "scalar", "K": "dof", "Delta": "scalar"}, None, "sinusoid", False, 10),
        (14, 2, 0.15, {"Pi": "dof", "K": "agent", "Delta": "edge"}, None, "constant", False, 10),
    ],
}

NODE_GAINS = {"arcak": ("K",), "artificial_spring": ("Pi", "K"), "slotine_li_sync": ("Pi", "K"),
              "backstepping_sync": ("Pi", "K")}
EDGE_GAINS = {"arcak": ("K_z",), "artificial_spring": ("K_zeta",), "slotine_li_sync": ("Delta",),
              "backstepping_sync": ("Delta",)}
EDGE_KEYS = {"K_z", "K_zeta", "Delta"}
SETPOINT = {"arcak": "z_d", "artificial_spring": "zeta_d"}
RANGES = {"Pi": (1.0, 4.0), "K": (2.0, 12.0), "K_z": (1.0, 6.0), "K_zeta": (1.0, 6.0), "Delta": (0.2, 1.0)}


@functools.lru_cache(maxsize=None)
def same_size_seeds(N: int, p: float, count: int, base: int) -> list[int]:
    """``count`` seeds of ``Graph.random_connected(N, p)`` giving distinct graphs with one edge count."""
    buckets: dict[int, list] = {}
    for seed in range(base, base + 400):
        g = npc.Graph.random_connected(N, p, seed=seed)
        key = tuple(map(tuple, g.edges.tolist()))
        bucket = buckets.setdefault(g.num_edges, [])
        if key not in [k for _, k in bucket]:
            bucket.append((seed, key))
        if len(bucket) == count or (N == 2 and bucket):
            return [s for s, _ in bucket]
    raise RuntimeError("not enough graphs")


def random_gain(rng, key, kind, count, n):
    lo, hi = RANGES[key]
    shape = {"scalar": (), "agent": (count,), "edge": (count,), "dof": (count, n)}[kind]
    return rng.uniform(lo, hi, shape)


def random_setpoint(rng, kind, B, n):
    """``zeta_d`` / ``z_d``: scalar, ``(n,)`` or ``(E, n)``; per edge as ``B^T p`` (realisable)."""
    if kind == "scalar":
        return rng.uniform(-0.5, 0.5)
    if kind == "dof":
        return rng.uniform(-0.5, 0.5, (n,))
    return B.T @ rng.uniform(-0.5, 0.5, (B.shape[0], n))


def build_case(law, group_index):
    """The networks of one case and everything the reference needs, per graph."""
    N, n, p, kinds, sk, ref_kind, zeta_given, count = GROUPS[law][group_index]
    base = 1000 * LAWS.index(law) + 100 * group_index
    seeds = same_size_seeds(N, p, count, base)
    rng = np.random.default_rng(base + 7)
    cases = []
    for seed in seeds:
        graph = npc.Graph.random_connected(N, p, seed=seed)
        E = graph.num_edges
        B = incidence(N, graph.edges)
        gains = {k: random_gain(rng, k, kind, E if k in EDGE_KEYS else N, n) for k, kind in kinds.items()}
        if law in SETPOINT:
            gains[SETPOINT[law]] = random_setpoint(rng, sk, B, n)
        masses = rng.uniform(0.5, 2.0, N)
        if ref_kind == "constant":
            ref = dict(value=rng.uniform(-1, 1, (n,)))
            reference = npc.reference.Constant(ref["value"])
        else:
            ref = dict(amplitude=rng.uniform(0.2, 1.0, (n,)), omega=rng.uniform(1.0, 3.0, (n,)),
                       phase=rng.uniform(-1, 1, (n,)), offset=rng.uniform(-0.5, 0.5, (n,)))
            reference = npc.reference.Sinusoid(**ref)
        q0 = rng.normal(size=(N, n))
        v0 = rng.normal(size=(N, n))
        zeta0 = rng.normal(size=(E, n)) if (law in EDGE_LAWS and zeta_given) else None
        with warnings.catch_warnings():
            warnings.simplefilter("error")  # realisable set points: no warning expected
            net = npc.Network(graph, npc.models.PointMass(mass=masses, dim=n), CONTROLLERS[law](**gains), reference)
        cases.append(dict(graph=graph, gains=gains, masses=masses, ref_kind=ref_kind, ref=ref, q0=q0, v0=v0,
                          zeta0=zeta0, net=net, N=N, E=E, n=n))
    return cases


def run_vmapped(cases, law):
    """One ``jax.vmap`` of ``npc.simulate`` over the stacked networks and initial states."""
    stack = lambda *xs: jnp.asarray(np.stack([np.asarray(x) for x in xs]))  # noqa: E731
    nets = jax.tree_util.tree_map(stack, *[c["net"] for c in cases])
    q0 = np.stack([c["q0"] for c in cases])
    v0 = np.stack([c["v0"] for c in cases])
    given = cases[0]["zeta0"] is not None
    z0 = np.stack([c["zeta0"] for c in cases]) if given else np.zeros((len(cases),))

    def one(net, q0, v0, z0):
        return npc.simulate(net, q0, v0, dt=DT, num_steps=STEPS, save_every=SAVE, check_dt="off",
                            zeta0=z0 if given else None)

    traj = jax.vmap(one)(nets, q0, v0, z0)
    return jax.tree_util.tree_map(np.asarray, traj)


def reference_solution(c, law, times):
    """``(T, nx)`` exact (expm) or DOP853 solution of the numpy closed loop."""
    N, E, n = c["N"], c["E"], c["n"]
    F, L = point_mass_closed_loop(law, N, c["graph"].edges, n, c["masses"], c["gains"])
    B = incidence(N, c["graph"].edges)
    if law == "arcak":
        z0 = B.T @ c["q0"] if c["zeta0"] is None else c["zeta0"]  # z(0) = B^T q(0)
    elif law == "artificial_spring":
        z0 = full_setpoint(c["gains"]["zeta_d"], E, n) if c["zeta0"] is None else c["zeta0"]  # zeta(0) = zeta_d
    else:
        z0 = np.zeros((0, n))
    x0 = np.concatenate([c["q0"].ravel(), c["v0"].ravel(), z0.ravel()])
    if c["ref_kind"] == "constant":
        r = L.reference_vector(c["ref"]["value"], 0.0, 0.0)
        X = expm_trajectory(F, L, x0, r, SAVE * DT, len(times))
        refs = [r] * len(times)
    else:
        rp = c["ref"]
        rvec = lambda t: L.reference_vector(*sinusoid(t, rp["amplitude"], rp["omega"], rp["phase"], rp["offset"], n))  # noqa: E731
        Fx, Fr = F[:, : L.nx], F[:, L.nx:]
        # Fr r(t) = Gq q_d(t) + Gdq q_d'(t) + Gddq q_d''(t) + c  (r = [1 (x) q_d, 1 (x) q_d', 1 (x) q_d'', 1])
        P = np.kron(np.ones((N, 1)), np.eye(n))
        nq = N * n
        Gs = [Fr[:, j * nq:(j + 1) * nq] @ P for j in range(3)]
        c0 = Fr[:, -1]

        def rhs(t, x):
            terms = sinusoid(t, rp["amplitude"], rp["omega"], rp["phase"], rp["offset"], n)
            return Fx @ x + Gs[0] @ terms[0] + Gs[1] @ terms[1] + Gs[2] @ terms[2] + c0

        sol = solve_ivp(rhs, (0.0, times[-1]), x0, method="DOP853", rtol=1e-12, atol=1e-12, t_eval=times)
        assert sol.success
        X = sol.y.T
        refs = [rvec(t) for t in times]
    # torque from the same matrix: tau = M v' (point masses)
    m = np.kron(c["masses"], np.ones(n))
    nq = N * n
    tau = np.array([m * (F[nq:2 * nq] @ np.concatenate([x, r])) for x, r in zip(X, refs)])
    return X, tau


def rel_err(a, b):
    a, b = np.asarray(a), np.asarray(b)
    return np.max(np.abs(a - b)) / max(np.max(np.abs(b)), 1e-300)


CASE_IDS = [(law, i) for law in LAWS for i in range(len(GROUPS[law]))]


@pytest.mark.parametrize("law,group", CASE_IDS, ids=[f"{l}-{g}" for l, g in CASE_IDS])
@pytest.mark.slow
def test_point_mass_network_matches_exact_solution(law, group):
    """netpbc's RK4 rollout (dt = 1e-3, 1 s) vs expm / DOP853 of the numpy closed loop: q, v,
    zeta, tau and the storage function, <= 1e-8 relative, on every graph of the case."""
    cases = build_case(law, group)
    traj = run_vmapped(cases, law)
    times = np.arange(STEPS // SAVE + 1) * SAVE * DT
    np.testing.assert_allclose(np.asarray(traj.t[0]), times, rtol=0, atol=1e-15)
    assert np.all(np.asarray(traj.status) == npc.Status.OK)
    for g, c in enumerate(cases):
        X, tau_ref = reference_solution(c, law, times)
        q, v, z = split_state(X, c["N"], c["E"], c["n"], law in EDGE_LAWS)
        errs = {"q": rel_err(traj.q[g], q), "v": rel_err(traj.v[g], v),
                "tau": rel_err(traj.tau[g], tau_ref.reshape(q.shape))}
        if law in EDGE_LAWS:
            errs["zeta"] = rel_err(traj.zeta[g], z)
        else:
            assert traj.zeta is None
        # storage: docs/THEORY.md's S at the reference states
        if c["ref_kind"] == "constant":
            refn = lambda t, c=c: (c["ref"]["value"], np.zeros(c["n"]), np.zeros(c["n"]))  # noqa: E731
        else:
            rp = c["ref"]
            refn = lambda t, rp=rp, c=c: sinusoid(t, rp["amplitude"], rp["omega"], rp["phase"], rp["offset"], c["n"])  # noqa: E731
        npn = NumpyNetwork(law, PointMasses(c["masses"], c["n"]), c["graph"].edges, c["gains"], refn)
        S_ref = [npn.storage(t, q[k], v[k], None if z is None else z[k]) for k, t in enumerate(times)]
        errs["storage"] = rel_err(traj.storage[g], S_ref)
        worst = max(errs, key=errs.get)
        assert errs[worst] <= TOL, f"graph {g} (N={c['N']}, E={c['E']}, n={c['n']}): {errs}"


def test_case_list_covers_the_spec():
    """The case table gives each law >= 20 distinct random connected graphs and n = 1 and 2; over
    the table N runs from 2 to 20 and every gain shape appears (node gains scalar / (N,) / (N, n),
    edge gains scalar / (E,) / (E, n), set points scalar / (n,) / (E, n)), with Sinusoid references."""
    all_N, node_kinds, edge_kinds, sp_kinds = set(), set(), set(), set()
    for law in LAWS:
        graphs, ns, refs = set(), set(), set()
        for i, (N, n, p, kinds, sk, ref, zg, count) in enumerate(GROUPS[law]):
            assert set(kinds) == set(NODE_GAINS[law] + EDGE_GAINS[law])
            for s in same_size_seeds(N, p, count, 1000 * LAWS.index(law) + 100 * i):
                g = npc.Graph.random_connected(N, p, seed=s)
                assert g.is_connected()
                graphs.add((N, tuple(map(tuple, g.edges.tolist()))))
            all_N.add(N), ns.add(n), refs.add(ref)
            node_kinds |= {v for k, v in kinds.items() if k not in EDGE_KEYS}
            edge_kinds |= {v for k, v in kinds.items() if k in EDGE_KEYS}
            if sk is not None:
                sp_kinds.add(sk)
        assert len(graphs) >= 20, law
        assert ns == {1, 2} and "sinusoid" in refs and "constant" in refs, law
    assert min(all_N) == 2 and max(all_N) == 20
    assert node_kinds == {"scalar", "agent", "dof"} and edge_kinds == {"scalar", "edge", "dof"}
    assert sp_kinds == {"scalar", "dof", "edge"}


@pytest.mark.parametrize("law", LAWS)
def test_reference_matrix_obeys_notes_closed_loop(law):
    """Self-check of the reference: the law-derived matrix ``F`` satisfies docs/THEORY.md's closed-loop
    equations at random states, and equals the nonlinear numpy reference with point masses."""
    rng = np.random.default_rng(3)
    N, n = 5, 2
    graph = npc.Graph.random_connected(N, 0.4, seed=11)
    E = graph.num_edges
    B = incidence(N, graph.edges)
    Bn = np.kron(B, np.eye(n))
    gains = {k: rng.uniform(*RANGES[k], (N, n)) for k in NODE_GAINS[law]}
    gains.update({k: rng.uniform(*RANGES[k], (E, n)) for k in EDGE_GAINS[law]})
    if law in SETPOINT:
        gains[SETPOINT[law]] = rng.uniform(-1, 1, (E, n))
    masses = rng.uniform(0.5, 2, N)
    F, L = point_mass_closed_loop(law, N, graph.edges, n, masses, gains)
    qd, dqd, ddqd = rng.normal(size=(3, n))
    ref = lambda t: (qd, dqd, ddqd)  # noqa: E731
    npn = NumpyNetwork(law, PointMasses(masses, n), graph.edges, gains, ref)
    M = np.diag(np.kron(masses, np.ones(n)))
    for _ in range(5):
        x = rng.normal(size=L.nx)
        xdot = F @ np.concatenate([x, L.reference_vector(qd, dqd, ddqd)])
        np.testing.assert_allclose(xdot, npn.rhs(0.0, x), rtol=1e-12, atol=1e-12)
        q, v, z = split_state(x, N, E, n, law in EDGE_LAWS)
        qt = (q - qd).ravel()
        vdot = xdot[N * n:2 * N * n]
        Pi = np.diag(np.broadcast_to(gains.get("Pi", 0.0), (N, n)).ravel())
        K = np.diag(gains["K"].ravel())
        if law == "arcak":
            s = (v - dqd).ravel()
            sdot = vdot - np.tile(ddqd, N)
            psi = gains["K_z"].ravel() * (z - gains["z_d"]).ravel()
            np.testing.assert_allclose(M @ sdot + K @ s, -Bn @ psi, atol=1e-12)
            np.testing.assert_allclose(xdot[2 * N * n:], Bn.T @ s, atol=1e-12)
        elif law == "artificial_spring":
            s = (v - dqd).ravel() + Pi @ qt
            sdot = vdot - (np.tile(ddqd, N) - Pi @ (v - dqd).ravel())
            gradP = gains["K_zeta"].ravel() * (z - gains["zeta_d"]).ravel()
            np.testing.assert_allclose(M @ sdot + K @ s, -Pi @ qt - Bn @ gradP, atol=1e-12)
            np.testing.assert_allclose(xdot[2 * N * n:], Bn.T @ s - gradP, atol=1e-12)
        else:
            A = Pi + Bn @ np.diag(gains["Delta"].ravel()) @ Bn.T
            s = (v - dqd).ravel() + A @ qt
            sdot = vdot - (np.tile(ddqd, N) - A @ (v - dqd).ravel())
            rhs = np.zeros(N * n) if law == "slotine_li_sync" else -A @ qt
            np.testing.assert_allclose(M @ sdot + K @ s, rhs, atol=1e-12)
        # q~' = -Pi q~ + s (resp. -A q~ + s) is the definition of s; checked implicitly above
