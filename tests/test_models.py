"""Agent models: library closed forms vs ``from_lagrangian`` of the same energies and vs formulas
written here; ``check_model`` accepts good models and refuses broken ones.

References:
* ``from_lagrangian`` of energies written from first principles: the two-link arm's kinetic
  energy from the velocities of its link centres of mass and its link rotations (not from
  Spong's ``M``), potentials ``m g y``;
* Spong's ``M``, Christoffel ``C`` and ``g`` in numpy (:class:`_reference.SpongArms`), the
  pendulum's ``m l^2``, ``m g l sin q`` and the point mass's ``m I``.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import netpbc as npc
from _reference import SpongArms, christoffel_C

N_AGENTS = 3
N_STATES = 120
RNG = np.random.default_rng(2024)
ARM_PARAMS = dict(m1=np.array([1.0, 1.7, 0.6]), m2=np.array([0.8, 1.1, 1.9]), l1=np.array([1.0, 0.7, 1.3]),
                  l2=1.0, lc1=np.array([0.5, 0.3, 0.6]), lc2=np.array([0.45, 0.5, 0.2]),
                  I1=np.array([0.08, 0.12, 0.05]), I2=np.array([0.07, 0.03, 0.1]), gravity=np.array([9.81, 3.7, 1.6]))
PEND_PARAMS = dict(mass=np.array([1.0, 2.5, 0.4]), length=np.array([1.0, 0.5, 2.0]), gravity=np.array([9.81, 1.6, 3.7]))
POINT_MASSES = np.array([0.5, 1.0, 3.0])


def arm_energies():
    """Kinetic and potential energy of the two-link arm from its geometry (params pytree)."""

    def com(q, p):
        c1 = p["lc1"] * jnp.array([jnp.cos(q[0]), jnp.sin(q[0])])
        c2 = p["l1"] * jnp.array([jnp.cos(q[0]), jnp.sin(q[0])]) + p["lc2"] * jnp.array(
            [jnp.cos(q[0] + q[1]), jnp.sin(q[0] + q[1])])
        return c1, c2

    def kinetic(q, v, p):
        (c1, c2), (d1, d2) = jax.jvp(lambda x: com(x, p), (q,), (v,))
        return 0.5 * p["m1"] * d1 @ d1 + 0.5 * p["m2"] * d2 @ d2 + 0.5 * p["I1"] * v[0] ** 2 + 0.5 * p["I2"] * (v[0] + v[1]) ** 2

    def potential(q, p):
        c1, c2 = com(q, p)
        return p["g"] * (p["m1"] * c1[1] + p["m2"] * c2[1])  # gravity along -y

    params = {k: ARM_PARAMS[k] for k in ("m1", "m2", "l1", "lc1", "lc2", "I1", "I2")}
    params["g"] = ARM_PARAMS["gravity"]
    return kinetic, potential, params


def model_pairs():
    """(name, library model, from_lagrangian model), both with per-agent parameters."""
    kin, pot, params = arm_energies()
    arm = npc.models.TwoLinkArm(**ARM_PARAMS)
    arm_l = npc.models.from_lagrangian(kin, pot, 2, params=params, per_agent=True)
    pend = npc.models.Pendulum(**PEND_PARAMS)
    pp = {"m": PEND_PARAMS["mass"], "l": PEND_PARAMS["length"], "g": PEND_PARAMS["gravity"]}
    pend_l = npc.models.from_lagrangian(lambda q, v, p: 0.5 * p["m"] * p["l"] ** 2 * v @ v,
                                        lambda q, p: -p["m"] * p["g"] * p["l"] * jnp.cos(q[0]), 1, params=pp, per_agent=True)
    pm = npc.models.PointMass(mass=POINT_MASSES, dim=3)
    pm_l = npc.models.from_lagrangian(lambda q, v, p: 0.5 * p["m"] * v @ v, None, 3, params={"m": POINT_MASSES},
                                      per_agent=True)
    return [("arm", arm, arm_l), ("pendulum", pend, pend_l), ("point_mass", pm, pm_l)]


LIB_KEYS = ("M", "C", "Cw", "Cbasis", "g", "h", "hp", "hm", "Mdot", "ID", "FD")  # one compile per library model
LAG_KEYS = ("M", "Cbasis", "Cw", "g")  # autodiff models compile slowly: what the comparison needs


@functools.partial(jax.jit, static_argnames="keys")
def _evaluate(model, Q, V, W, A, keys):
    """The model terms named in ``keys`` at every agent (axis 0) and state (axis 1).

    ``Cbasis``: ``coriolis_times(q, v, e_j)`` stacked as columns, i.e. ``C(q, v)`` from the hot-path
    hook (cheaper to compile for autodiff models than the ``coriolis`` method).
    """
    model = model.broadcast_agents(N_AGENTS)

    def one(m, q, v, w, a):
        terms = dict(
            M=lambda: m.mass(q), C=lambda: m.coriolis(q, v), Cw=lambda: m.coriolis_times(q, v, w),
            Cbasis=lambda: jax.vmap(lambda e: m.coriolis_times(q, v, e), out_axes=1)(jnp.eye(m.dim, dtype=q.dtype)),
            g=lambda: m.gravity(q), h=lambda: m.coriolis_times(q, v, v),
            hp=lambda: m.coriolis_times(q, v + w, v + w), hm=lambda: m.coriolis_times(q, v - w, v - w),
            Mdot=lambda: jax.jvp(m.mass, (q,), (v,))[1], ID=lambda: m.inverse_dynamics(q, v, a, w),
            FD=lambda: m.forward_dynamics(q, v, a))
        return {k: terms[k]() for k in keys}

    over_states = jax.vmap(one, in_axes=(None, 0, 0, 0, 0))
    return jax.vmap(over_states, in_axes=(model.agent_axes(), None, None, None, None))(model, Q, V, W, A)


def states(n):
    Q = RNG.uniform(-np.pi, np.pi, (N_STATES, n))
    V, W, A = (RNG.uniform(-2, 2, (N_STATES, n)) for _ in range(3))
    return Q, V, W, A


@pytest.mark.parametrize("name", ["arm", "pendulum", "point_mass"])
def test_library_equals_from_lagrangian(name):
    """M, C(q, v) (as columns C e_j), C(q, v) w and g of the library model equal those of
    ``from_lagrangian`` of the same energies at 120 random states for each of 3 agents, and the
    library's own ``coriolis`` matrix equals the columns."""
    _, lib, lag = next(p for p in model_pairs() if p[0] == name)
    assert lib.dim == lag.dim
    Q, V, W, A = states(lib.dim)
    a, b = _evaluate(lib, Q, V, W, A, LIB_KEYS), _evaluate(lag, Q, V, W, A, LAG_KEYS)
    for key in LAG_KEYS:
        x, y = np.asarray(a[key]), np.asarray(b[key])
        assert x.shape[:2] == (N_AGENTS, N_STATES)
        np.testing.assert_allclose(x, y, rtol=1e-12, atol=1e-12 * max(1.0, np.abs(y).max()), err_msg=f"{name}.{key}")
    np.testing.assert_allclose(np.asarray(a["C"]), np.asarray(b["Cbasis"]), rtol=1e-12, atol=1e-12)


def test_two_link_arm_closed_forms():
    """TwoLinkArm vs Spong's formulas written in numpy (M, Christoffel C from dM/dq, g), per agent;
    inverse dynamics ``M a + C w + g`` and forward dynamics ``M^-1 (tau - C v - g)``."""
    arm = npc.models.TwoLinkArm(**ARM_PARAMS)
    ref = SpongArms(N_AGENTS, **ARM_PARAMS)
    Q, V, W, A = states(2)
    out = {k: np.asarray(x) for k, x in _evaluate(arm, Q, V, W, A, LIB_KEYS).items()}
    for s in range(N_STATES):
        q, v, w, a = (np.broadcast_to(x[s], (N_AGENTS, 2)) for x in (Q, V, W, A))
        M, C, g = ref.M(q), ref.C(q, v), ref.g_vec(q)
        np.testing.assert_allclose(out["M"][:, s], M, rtol=1e-13, atol=1e-14)
        np.testing.assert_allclose(out["C"][:, s], C, rtol=1e-13, atol=1e-14)
        np.testing.assert_allclose(out["Cw"][:, s], np.einsum("nij,nj->ni", C, w), rtol=1e-13, atol=1e-13)
        np.testing.assert_allclose(out["g"][:, s], g, rtol=1e-13, atol=1e-13)
        np.testing.assert_allclose(out["ID"][:, s], np.einsum("nij,nj->ni", M, a) + np.einsum("nij,nj->ni", C, w) + g,
                                   rtol=1e-12, atol=1e-12)
        fd = np.linalg.solve(M, (a - np.einsum("nij,nj->ni", C, v) - g)[..., None])[..., 0]
        np.testing.assert_allclose(out["FD"][:, s], fd, rtol=1e-11, atol=1e-11)


def test_computed_torque_dynamics_is_torque_then_forward_dynamics():
    """``computed_torque_dynamics``: ``tau = M a_r + C w + g + f`` and ``a = M^-1 (tau + f_passive - C v - g)``
    against Spong's formulas in numpy (TwoLinkArm) and with a passive force (a damped pendulum
    from a Lagrangian)."""
    arm = npc.models.TwoLinkArm(**{k: v[0] if np.ndim(v) else v for k, v in ARM_PARAMS.items()})
    ref = SpongArms(1, **{k: np.atleast_1d(v)[:1] for k, v in ARM_PARAMS.items()})
    rng = np.random.default_rng(5)
    for _ in range(3):
        q, v, ar, w, f = (rng.uniform(-1, 1, 2) for _ in range(5))
        tau, a = jax.jit(lambda *x: arm.computed_torque_dynamics(*x))(q, v, ar, w, f)
        M, C, g = ref.M(q[None])[0], ref.C(q[None], v[None])[0], ref.g_vec(q[None])[0]
        tau_ref = M @ ar + C @ w + g + f
        np.testing.assert_allclose(np.asarray(tau), tau_ref, rtol=1e-13, atol=1e-13)
        np.testing.assert_allclose(np.asarray(a), np.linalg.solve(M, tau_ref - C @ v - g), rtol=1e-12, atol=1e-12)

    class Damped(npc.models.Pendulum):
        def passive(self, q, v):
            return -0.7 * v

    pen = Damped(mass=1.3, length=0.8)
    q, v, ar, w, f = (np.array([x]) for x in (0.4, -1.1, 0.3, 0.9, -0.2))
    tau, a = pen.computed_torque_dynamics(q, v, ar, w, f)
    m = 1.3 * 0.8**2  # M = m l^2, C = 0, g = m g l sin q
    tau_ref = m * ar + 1.3 * 9.81 * 0.8 * np.sin(q) + f
    np.testing.assert_allclose(np.asarray(tau), tau_ref, rtol=1e-14)
    np.testing.assert_allclose(np.asarray(a), (tau_ref - 0.7 * v - 1.3 * 9.81 * 0.8 * np.sin(q)) / m, rtol=1e-13)

    # PointMass's own closed form (no m I matrix, no solve): tau = m a_r + f, a = a_r + f / m
    pm = npc.models.PointMass(mass=2.5, dim=3)
    q, v, ar, w, f = (rng.uniform(-1, 1, 3) for _ in range(5))
    tau, a = pm.computed_torque_dynamics(q, v, ar, w, f)
    np.testing.assert_allclose(np.asarray(tau), 2.5 * ar + f, rtol=1e-15)
    np.testing.assert_allclose(np.asarray(a), np.asarray(pm.forward_dynamics(q, v, tau)), rtol=1e-14, atol=1e-15)
    np.testing.assert_allclose(np.asarray(a), ar + f / 2.5, rtol=1e-14, atol=1e-15)


def test_pendulum_and_point_mass_closed_forms():
    """Pendulum ``M = m l^2``, ``C = 0``, ``g = m g l sin q`` (q = 0 hangs down); PointMass ``m I``."""
    pend = npc.models.Pendulum(**PEND_PARAMS)
    Q, V, W, A = states(1)
    out = {k: np.asarray(x) for k, x in _evaluate(pend, Q, V, W, A, LIB_KEYS).items()}
    m, l, g = (PEND_PARAMS[k][:, None] for k in ("mass", "length", "gravity"))
    np.testing.assert_allclose(out["M"][..., 0, 0], np.broadcast_to(m * l**2, (N_AGENTS, N_STATES)), rtol=1e-14)
    np.testing.assert_allclose(out["g"][..., 0], m * g * l * np.sin(Q[None, :, 0]), rtol=1e-13, atol=1e-13)
    assert np.all(out["C"] == 0)
    np.testing.assert_allclose(out["FD"][..., 0], (A[None, :, 0] - m * g * l * np.sin(Q[None, :, 0])) / (m * l**2),
                               rtol=1e-12, atol=1e-12)
    pm = npc.models.PointMass(mass=POINT_MASSES, dim=3)
    Q, V, W, A = states(3)
    out = {k: np.asarray(x) for k, x in _evaluate(pm, Q, V, W, A, LIB_KEYS).items()}
    np.testing.assert_allclose(out["M"], np.broadcast_to(POINT_MASSES[:, None, None, None] * np.eye(3), out["M"].shape),
                               rtol=1e-15)
    np.testing.assert_allclose(out["FD"], A[None] / POINT_MASSES[:, None, None], rtol=1e-14)
    assert np.all(out["g"] == 0) and np.all(out["Cw"] == 0)


@pytest.mark.parametrize("name", ["arm", "pendulum"])
def test_christoffel_properties(name):
    """docs/THEORY.md#agent-model-and-the-christoffel-c: ``Mdot - 2C`` is skew, ``C(q,v)w`` is symmetric in (v, w) and equals
    ``1/4 [h(q,v+w) - h(q,v-w)]`` with ``h = C(q,v)v``; ``C`` equals the numpy Christoffel form of
    autodiff ``dM/dq`` (library models; the autodiff models equal them, test above)."""
    model = next(p for p in model_pairs() if p[0] == name)[1]
    Q, V, W, A = states(model.dim)
    o = {k: np.asarray(x) for k, x in _evaluate(model, Q, V, W, A, LIB_KEYS).items()}
    Nm = o["Mdot"] - 2 * o["C"]
    scale = max(1.0, np.abs(o["Mdot"]).max())
    assert np.abs(Nm + np.swapaxes(Nm, -1, -2)).max() <= 1e-13 * scale
    np.testing.assert_allclose(o["Cw"], 0.25 * (o["hp"] - o["hm"]), rtol=1e-12, atol=1e-12 * scale)
    np.testing.assert_allclose(o["h"], np.einsum("...ij,...j->...i", o["C"], V[None]), rtol=1e-12, atol=1e-13)
    # symmetry in (v, w): C(q, v) w == C(q, w) v
    Cwv = np.asarray(_evaluate(model, Q, W, V, A, LIB_KEYS)["Cw"])
    np.testing.assert_allclose(o["Cw"], Cwv, rtol=1e-12, atol=1e-12 * scale)
    # Christoffel symbols from dM/dq by autodiff, contracted in numpy
    m0 = model.agent(1)
    dM = np.asarray(jax.vmap(jax.jacfwd(m0.mass))(jnp.asarray(Q)))  # (S, i, j, k)
    C_ref = christoffel_C(np.moveaxis(dM, -1, 1), V)
    np.testing.assert_allclose(o["C"][1], C_ref, rtol=1e-12, atol=1e-12 * scale)


def test_gravity_is_gradient_of_potential():
    """``g(q) = dP/dq`` for the library models' ``potential_energy`` (P written in the docstrings)."""
    Q = jnp.asarray(RNG.uniform(-np.pi, np.pi, (20, 2)))
    for model in (npc.models.TwoLinkArm(**ARM_PARAMS).agent(2), npc.models.Pendulum(**PEND_PARAMS).agent(0)):
        q = Q[:, : model.dim]
        g = jax.vmap(model.gravity)(q)
        dP = jax.vmap(jax.grad(lambda x: jnp.sum(model.potential_energy(x))))(q)
        np.testing.assert_allclose(np.asarray(g), np.asarray(dP), rtol=1e-13, atol=1e-13)
    arm = npc.models.TwoLinkArm(**ARM_PARAMS).agent(2)
    p = {k: float(np.broadcast_to(v, (3,))[2]) for k, v in ARM_PARAMS.items()}
    q = np.asarray(Q[0])
    y1, y2 = p["lc1"] * np.sin(q[0]), p["l1"] * np.sin(q[0]) + p["lc2"] * np.sin(q[0] + q[1])
    np.testing.assert_allclose(float(arm.potential_energy(Q[0])), p["gravity"] * (p["m1"] * y1 + p["m2"] * y2), rtol=1e-13)


class BadCoriolisArm(npc.models.TwoLinkArm):
    """Same ``C(q, v) v`` as Spong's arm but ``C`` not in Christoffel form: ``Mdot - 2C`` not skew."""

    def coriolis(self, q, v):
        h = -self.m2 * self.l1 * self.lc2 * jnp.sin(q[1])
        return jnp.stack([jnp.stack([2 * h * v[1], h * v[1]]), jnp.stack([-h * v[0], jnp.zeros_like(h)])])

    def coriolis_times(self, q, v, w):
        return self.coriolis(q, v) @ w


class AsymmetricMassArm(npc.models.TwoLinkArm):
    """A mass matrix with ``M12 != M21``."""

    def mass(self, q):
        return super().mass(q) + jnp.array([[0.0, 0.3], [0.0, 0.0]])


def test_check_model_accepts_good_models():
    """check_model passes (ok, residuals at round-off) for the library and autodiff models.

    (check_model compiles on every call, so a selection of agents is checked.)"""
    pairs = {name: (lib, lag) for name, lib, lag in model_pairs()}
    # (the autodiff arm is left out: its compile is slow, and it equals the library arm, test above)
    picks = [(pairs["arm"][0], 0), (pairs["arm"][0], 2), (pairs["pendulum"][0], 2), (pairs["pendulum"][1], 0),
             (pairs["point_mass"][0], 1), (pairs["point_mass"][1], 2), (npc.models.TwoLinkArm(), None)]
    for model, i in picks:
        r = npc.models.check_model(model, agent=i, num_samples=16)
        assert r.ok and r.min_eigenvalue > 0
        assert r.max_asymmetry <= 1e-14 and r.max_skew_residual <= 1e-12 and r.max_coriolis_mismatch <= 1e-12


def test_check_model_refuses_broken_models():
    """A non-Christoffel C, an indefinite M and an asymmetric M each make check_model raise."""
    good, bad = npc.models.TwoLinkArm(), BadCoriolisArm()
    q, v = jnp.array([0.3, -1.1]), jnp.array([0.7, 0.4])
    np.testing.assert_allclose(np.asarray(bad.coriolis(q, v) @ v), np.asarray(good.coriolis(q, v) @ v), rtol=1e-14)
    with pytest.raises(ValueError, match="skew"):
        npc.models.check_model(bad, num_samples=16)
    rep = npc.models.check_model(bad, num_samples=16, raise_on_failure=False)
    assert not rep.ok and rep.max_skew_residual > 0.1
    indefinite = npc.models.from_lagrangian(lambda q, v: 0.5 * (v[0] ** 2 - 0.2 * v[1] ** 2), None, 2)
    with pytest.raises(ValueError, match="positive definite"):
        npc.models.check_model(indefinite, num_samples=16)
    with pytest.raises(ValueError, match="symmetric"):
        npc.models.check_model(AsymmetricMassArm(), num_samples=16)
