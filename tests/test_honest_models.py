"""Issue 24, items 5 and 7: models declare their passive forces honestly; Cor. 1 and Prop. 2 on
any graph with ``A = Pi + B Delta B^T > 0``.

References are independent of netpbc: ``scipy.integrate.solve_ivp`` (DOP853, tight tolerances)
of the closed loop written out by hand, closed-form storage decay, and ``scipy.linalg.expm`` of
the linear point-mass closed loop assembled in numpy (:func:`_reference.point_mass_closed_loop`).
"""

from __future__ import annotations

import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.integrate import solve_ivp

import netpbc as npc
from netpbc import controllers as C
from netpbc import linear
from _reference import expm_trajectory, incidence, point_mass_closed_loop

DT, SAVE = 1e-3, 50
C_TANH, V0_TANH = 2.0, 0.05  # the damper: -2 tanh(v / 0.05), slope 40 at v = 0


def point_mass_with(name, passive, **declarations):
    """A ``PointMass`` subclass whose body defines ``passive(q, v)`` and the given declarations."""
    return type(name, (npc.models.PointMass,), {"passive": lambda self, q, v: passive(v), **declarations})


# a nonlinear (monotone) damper: not linear, no proven extra damping
TanhDamped = point_mass_with("TanhDamped", lambda v: -C_TANH * jnp.tanh(v / V0_TANH))
# a linear damper -c v declared as such (credit c), not declared affine
LinearDamped = point_mass_with("LinearDamped", lambda v: -0.7 * v, passive_linear_damper=True)
# the same linear damper, declared affine by the class that defines it
LinearDampedAffine = point_mass_with("LinearDampedAffine", lambda v: -0.7 * v, is_linear=True)


class MixedDamper(npc.models.PointMass):
    """``-c_min v - 2 tanh(v / 0.05)``: incrementally passive with the stated constant ``c_min``."""

    def passive(self, q, v):
        return -0.5 * v - C_TANH * jnp.tanh(v / V0_TANH)

    def incremental_damping(self, q):
        return 0.5 * jnp.eye(self.dim, dtype=q.dtype)


def ring(N):
    return npc.Graph.ring(N)


def by_hand(A, K, masses, qd, passive, q0, v0, t, backstepping=False):
    """solve_ivp of ``m v' = tau + f_p(v)`` with Cor. 1's (Prop. 2's) torque written out for point
    masses: ``tau = m v_r' - K s - f_p(v_r) (- A q~)``, ``v_r = -A q~``, constant ``q_d``."""
    N = len(masses)

    def rhs(_, x):
        q, v = x[:N], x[N:]
        qt = q - qd
        vr = -A @ qt
        s = v - vr
        tau = masses * (-A @ v) - K * s - passive(vr)
        if backstepping:
            tau = tau - A @ qt
        return np.concatenate([v, (tau + passive(v)) / masses])

    sol = solve_ivp(rhs, (0.0, t[-1]), np.concatenate([q0, v0]), method="DOP853", t_eval=t, rtol=1e-12, atol=1e-12)
    return sol.y[:N].T, sol.y[N:].T


# ---------------------------------------------------------------------- item 5: declarations
def test_declarations_are_not_inherited_past_an_override():
    pm = npc.models.PointMass()
    assert pm.affine_dynamics() and not pm.has_passive_forces()
    assert not TanhDamped().affine_dynamics()  # overrides passive: is_linear does not carry over
    assert not LinearDamped().affine_dynamics() and LinearDamped().declares("passive_linear_damper")
    assert LinearDampedAffine().affine_dynamics()

    class Heavier(npc.models.PointMass):
        def mass(self, q):
            return 2.0 * self.m * jnp.eye(self.dim, dtype=q.dtype)

    class StillLinear(LinearDamped):  # inherits the passive it declared: the declaration holds
        pass

    class Overrides(LinearDamped):  # a new passive without a restated declaration: no credit
        def passive(self, q, v):
            return -0.7 * v**3

    assert not Heavier().affine_dynamics()
    assert StillLinear().declares("passive_linear_damper")
    assert not Overrides().declares("passive_linear_damper")
    q = jnp.zeros(1)
    np.testing.assert_array_equal(np.asarray(Overrides().damping_matrix(q)), 0.0)
    np.testing.assert_array_equal(np.asarray(TanhDamped().damping_matrix(q)), 0.0)  # not the slope 40
    assert float(LinearDamped().damping_matrix(q)[0, 0]) == pytest.approx(0.7, rel=1e-15)
    assert float(MixedDamper().damping_matrix(q)[0, 0]) == 0.5
    with pytest.raises(ValueError, match="unknown declaration"):
        pm.declares("is_linaer")


def test_tanh_damper_trajectory_matches_solve_ivp_and_certificate_excludes_its_damping():
    """The issue's case: Cor. 1, ring of 4 unit masses, K = 2, ``-2 tanh(v/0.05)``. The default
    method is not the affine fast path; the trajectory equals solve_ivp's; the certificate's rate is
    ``2 K / m = 4`` (no credit for the slope at v = 0: it said 84) and the measured decay exceeds it."""
    K = 2.0
    net = npc.Network(ring(4), TanhDamped(), C.SlotineLiSync(Pi=3.5, Delta=1.0, K=K), npc.reference.Constant(0.3))
    assert not linear.is_affine(net)
    rng = np.random.default_rng(0)
    q0, v0 = rng.uniform(-1, 1, 4), rng.uniform(-1, 1, 4)
    traj = npc.simulate(net, q0[:, None], v0[:, None], t_final=2.0, dt=DT, save_every=SAVE)
    t = np.asarray(traj.t)
    B = incidence(4, ring(4).edges)
    A = 3.5 * np.eye(4) + B @ B.T
    passive = lambda v: -C_TANH * np.tanh(v / V0_TANH)  # noqa: E731
    q_ref, v_ref = by_hand(A, K, np.ones(4), 0.3, passive, q0, v0, t)
    np.testing.assert_allclose(np.asarray(traj.q)[..., 0], q_ref, atol=1e-8)
    np.testing.assert_allclose(np.asarray(traj.v)[..., 0], v_ref, atol=1e-8)
    cert = npc.certify(net, traj)
    assert float(cert.beta_tight) == pytest.approx(2 * K / 1.0, rel=1e-12)
    assert cert.holds, cert.summary()
    assert float(cert.measured_rate) >= float(cert.beta_tight)


def test_prop2_tanh_damper_certifies_without_damping_credit():
    """Prop. 2 with per-agent masses: ``beta* = 2 min{lmin(A), min_i K_i / m_i}`` without the damper."""
    masses, K = np.array([1.0, 2.0, 1.5]), np.array([6.0, 5.0, 9.0])
    net = npc.Network(ring(3), TanhDamped(masses), C.BacksteppingSync(Pi=2.0, Delta=1.0, K=K), npc.reference.Constant(-0.2))
    rng = np.random.default_rng(1)
    q0, v0 = rng.uniform(-1, 1, 3), rng.uniform(-1, 1, 3)
    traj = npc.simulate(net, q0[:, None], v0[:, None], t_final=2.0, dt=DT, save_every=SAVE)
    B = incidence(3, ring(3).edges)
    A = 2.0 * np.eye(3) + B @ B.T
    q_ref, _ = by_hand(A, K, masses, -0.2, lambda v: -C_TANH * np.tanh(v / V0_TANH), q0, v0, np.asarray(traj.t),
                       backstepping=True)
    np.testing.assert_allclose(np.asarray(traj.q)[..., 0], q_ref, atol=1e-8)
    cert = npc.certify(net, traj)
    expect = 2 * min(np.linalg.eigvalsh(A)[0], np.min(K / masses))
    assert float(cert.beta_tight) == pytest.approx(expect, rel=1e-12)
    assert cert.holds, cert.summary()
    assert float(cert.measured_rate) >= float(cert.beta_tight)


@pytest.mark.parametrize("model", [LinearDamped(), LinearDampedAffine()], ids=["declared_damper", "declared_affine"])
def test_linear_damper_keeps_its_credit_at_the_closed_form_rate(model):
    """A declared linear damper ``-c v`` under Cor. 1: ``m s' = -(K + c) s`` exactly, so
    ``S_s = S_s(0) exp(-2 (K + c) t / m)``: certified rate and measured decay both equal it."""
    K, c = 2.0, 0.7
    net = npc.Network(ring(4), model, C.SlotineLiSync(K=K), npc.reference.Constant(0.3))
    assert linear.is_affine(net) == model.affine_dynamics()
    rng = np.random.default_rng(2)
    traj = npc.simulate(net, rng.uniform(-1, 1, (4, 1)), rng.uniform(-1, 1, (4, 1)), t_final=1.0, dt=DT, save_every=SAVE)
    cert = npc.certify(net, traj)
    assert float(cert.beta_tight) == pytest.approx(2 * (K + c), rel=1e-12)
    assert cert.holds, cert.summary()
    S = np.asarray(traj.storage)[:, 0] if np.ndim(traj.storage) == 2 else np.asarray(traj.storage)
    t = np.asarray(traj.t)
    np.testing.assert_allclose(S, S[0] * np.exp(-2 * (K + c) * t), rtol=1e-9)


def test_declared_affine_damper_matches_expm():
    """``is_linear`` restated with a linear damper takes the affine path, and the trajectory is
    the exact one: Cor. 1 with the damper compensated at ``v_r`` is Cor. 1 with ``K + c``."""
    K, c = 2.0, 0.7
    net = npc.Network(ring(4), LinearDampedAffine(), C.SlotineLiSync(K=K), npc.reference.Constant(0.3))
    rng = np.random.default_rng(3)
    q0, v0 = rng.uniform(-1, 1, (4, 1)), rng.uniform(-1, 1, (4, 1))
    traj = npc.simulate(net, q0, v0, t_final=1.0, dt=DT, save_every=100)
    F, L = point_mass_closed_loop("slotine_li_sync", 4, ring(4).edges, 1, np.ones(4), dict(Pi=3.5, Delta=1.0, K=K + c))
    X = expm_trajectory(F, L, np.concatenate([q0.ravel(), v0.ravel()]), L.reference_vector(0.3, 0.0, 0.0), 100 * DT,
                        len(np.asarray(traj.t)))
    np.testing.assert_allclose(np.asarray(traj.q)[..., 0], X[:, :4], atol=1e-9)


def test_stated_incremental_damping_is_credited_and_holds():
    """``-0.5 v - 2 tanh(v/0.05)`` with its stated constant 0.5: rate ``2 (K + 0.5) / m``; holds."""
    K = 2.0
    net = npc.Network(ring(4), MixedDamper(), C.SlotineLiSync(K=K), npc.reference.Constant(0.3))
    assert not linear.is_affine(net)
    rng = np.random.default_rng(4)
    q0, v0 = rng.uniform(-1, 1, 4), rng.uniform(-1, 1, 4)
    traj = npc.simulate(net, q0[:, None], v0[:, None], t_final=2.0, dt=DT, save_every=SAVE)
    B = incidence(4, ring(4).edges)
    passive = lambda v: -0.5 * v - C_TANH * np.tanh(v / V0_TANH)  # noqa: E731
    q_ref, _ = by_hand(3.5 * np.eye(4) + B @ B.T, K, np.ones(4), 0.3, passive, q0, v0, np.asarray(traj.t))
    np.testing.assert_allclose(np.asarray(traj.q)[..., 0], q_ref, atol=1e-8)
    cert = npc.certify(net, traj)
    assert float(cert.beta_tight) == pytest.approx(2 * (K + 0.5), rel=1e-12)
    assert cert.holds, cert.summary()
    assert float(cert.measured_rate) >= float(cert.beta_tight)


# ---------------------------------------------------------------------- item 7: connectivity
TWO_RINGS = npc.Graph(7, [(0, 1), (1, 2), (2, 0), (3, 4), (4, 5), (5, 6), (6, 3)])
MASSES = np.array([1.0, 2.0, 0.5, 1.5, 1.0, 3.0, 0.8])


@pytest.mark.parametrize("law", ["slotine_li_sync", "backstepping_sync"])
def test_sync_laws_on_two_rings_track_q_d_exactly_and_certify(law):
    """Two rings (3 + 4 agents): accepted with a warning naming both components; the rollout equals
    expm of the linear closed loop; every agent reaches q_d; the certificate holds."""
    gains = dict(Pi=3.5, Delta=1.0, K=12.0)
    cls = {"slotine_li_sync": C.SlotineLiSync, "backstepping_sync": C.BacksteppingSync}[law]
    with pytest.warns(UserWarning, match=r"2 components \(\[0, 1, 2\]; \[3, 4, 5, 6\]\).*only\s+through q_d"):
        net = npc.Network(TWO_RINGS, npc.models.PointMass(MASSES), cls(**gains), npc.reference.Constant(0.4))
    rng = np.random.default_rng(5)
    q0, v0 = rng.uniform(-1, 1, (7, 1)), rng.uniform(-1, 1, (7, 1))
    traj = npc.simulate(net, q0, v0, t_final=4.0, dt=DT, save_every=100)
    F, L = point_mass_closed_loop(law, 7, TWO_RINGS.edges, 1, MASSES, gains)
    X = expm_trajectory(F, L, np.concatenate([q0.ravel(), v0.ravel()]), L.reference_vector(0.4, 0.0, 0.0), 100 * DT,
                        len(np.asarray(traj.t)))
    np.testing.assert_allclose(np.asarray(traj.q)[..., 0], X[:, :7], atol=1e-9)
    err = np.abs(X[:, :7] - 0.4).max(axis=1)
    assert err[-1] < 1e-4 * err[0]  # every agent, in both components, reaches q_d
    cert = npc.certify(net, traj)
    assert cert.holds, cert.summary()
    B = incidence(7, TWO_RINGS.edges)
    amin = np.linalg.eigvalsh(3.5 * np.eye(7) + B @ B.T)[0]
    kmin = np.min(12.0 / MASSES)
    expect = 2 * kmin if law == "slotine_li_sync" else 2 * min(amin, kmin)
    assert float(cert.beta_tight) == pytest.approx(expect, rel=1e-12)


def test_connected_graph_gives_no_warning_and_isolated_agents_are_accepted():
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        npc.Network(ring(5), npc.models.PointMass(), C.BacksteppingSync())
    with pytest.warns(UserWarning, match=r"3 components"):  # no edges at all: three Theorem-1 agents
        npc.Network(npc.Graph(3), npc.models.PointMass(), C.SlotineLiSync())


def test_arcak_on_two_rings_is_refused_naming_what_is_not_covered():
    """Arcak tracks no absolute position: on two rings its agreement is not covered (THEORY.md,
    "Connectivity"); the refusal names the components and the laws that accept any graph."""
    with pytest.raises(ValueError) as err:
        npc.Network(TWO_RINGS, npc.models.PointMass(MASSES), C.ArcakDiffusive())
    msg = str(err.value)
    assert "connected graph" in msg and "agreement" in msg and "2 components" in msg
    assert "[0, 1, 2]" in msg and "[3, 4, 5, 6]" in msg and "SlotineLiSync" in msg
    with warnings.catch_warnings():  # Prop. 1 needs no connectivity and says nothing about it
        warnings.simplefilter("error")
        npc.Network(TWO_RINGS, npc.models.PointMass(MASSES), C.ArtificialSpring())


@pytest.mark.slow
def test_mjcf_joint_dampers_are_credited_and_fluid_forces_are_not():
    """MuJoCo's ``qfrc_passive``: joint dampers are linear (credit ``diag(damping)``, equal to the
    Jacobian of the passive force, on both backends); with fluid forces the MJX passive force is not
    shown dissipative and nothing is credited."""
    from pathlib import Path

    xml = (Path(__file__).resolve().parent.parent / "examples" / "two_link_arm.xml").read_text()
    xml = xml.replace('damping="0" armature="0"', 'damping="0.8" stiffness="2" springref="0.3" armature="0"')
    q = jnp.array([0.1, 0.2])
    for backend in ("tree", "mjx"):
        model = npc.models.from_mjcf(xml, backend=backend)
        jac = -np.asarray(jax.jacfwd(lambda v: model.passive(q, v))(jnp.zeros(2)))
        np.testing.assert_allclose(np.asarray(model.damping_matrix(q)), 0.8 * np.eye(2), rtol=1e-15)
        np.testing.assert_allclose(jac, 0.8 * np.eye(2), rtol=1e-12, atol=1e-15)
    fluid = xml.replace("<option", '<option density="1.2"', 1)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        model = npc.models.from_mjcf(fluid, backend="mjx")
    np.testing.assert_array_equal(np.asarray(model.damping_matrix(q)), 0.0)
    # a subclass with a passive force of its own inherits no claim of its parent's
    assert not TanhDamped().declares("incremental_damping")
