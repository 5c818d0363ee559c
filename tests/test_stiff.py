"""Stiff arms: ``method="kvaerno5"`` (implicit) against a tight Radau solve, and check_dt's
batched-JVP Jacobian against the dense one.

A ring of two-link arms whose second link (the "wrist") is very light under a stiff gain: the
closed loop's fastest linearized rate is ~1e4 1/s, RK4's step limit ~2e-4 s. Reference:
``scipy.integrate.solve_ivp(method="Radau", rtol=atol=1e-12)`` of the independent numpy
network of tests/_reference.py (Spong's formulas, dense matrices).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.integrate import solve_ivp

import netpbc as npc
from netpbc.simulation import prepare_state
from netpbc.stability import _flat_field, _jacobian, max_stable_dt
from _reference import NumpyNetwork, SpongArms, sinusoid

N = 3
ARM = dict(m1=1.2, m2=np.array([0.004, 0.006, 0.005]), l1=1.0, l2=0.3, lc1=0.5, lc2=0.15, I1=0.08,
           I2=np.array([2e-5, 3e-5, 2.5e-5]), gravity=9.81)
GAINS = dict(Pi=3.5, Delta=1.0, K=4.0)
REF = dict(amplitude=0.3, omega=1.0, phase=0.0, offset=0.2)


def stiff_case():
    net = npc.Network(npc.Graph.ring(N), npc.models.TwoLinkArm(**ARM), npc.controllers.SlotineLiSync(**GAINS),
                      npc.reference.Sinusoid(**REF))
    rng = np.random.default_rng(3)
    q0 = 0.2 + rng.uniform(-0.4, 0.4, (N, 2))
    v0 = rng.uniform(-0.3, 0.3, (N, 2))
    return net, q0, v0


@pytest.mark.slow
def test_check_dt_sees_the_stiff_wrist_and_its_jacobian_is_the_dense_one():
    net, q0, v0 = stiff_case()
    x0, _ = prepare_state(net, q0, v0, None)
    limit, rate = max_stable_dt(net, x0)
    assert rate > 5e3 and limit < 5e-4, (rate, limit)
    x = jax.tree_util.tree_map(lambda a: a[..., :1], x0)
    f, z0 = _flat_field(net, x, jnp.asarray(0.3))
    np.testing.assert_allclose(np.asarray(_jacobian(net, x, jnp.asarray(0.3))), np.asarray(jax.jacfwd(f)(z0)),
                               rtol=1e-12, atol=1e-9)


@pytest.mark.slow
def test_kvaerno5_matches_radau_on_a_stiff_ring():
    """Kvaerno5 at rtol = atol = 1e-8 with outputs every 0.05 s over 0.3 s (far beyond RK4's step
    limit) agrees with Radau (1e-12) to 1e-6 in q and v."""
    net, q0, v0 = stiff_case()
    x0, _ = prepare_state(net, q0, v0, None)
    limit, _ = max_stable_dt(net, x0)
    h = 0.05
    assert h > 100 * limit
    tr = npc.simulate(net, q0, v0, dt=h, num_steps=6, save_every=1, method=npc.steppers.Kvaerno5(rtol=1e-8, atol=1e-8))
    assert bool(tr.ok)
    npn = NumpyNetwork("slotine_li_sync", SpongArms(N, **ARM), net.graph.edges, GAINS,
                       lambda t: sinusoid(t, *REF.values(), 2))
    ts = np.arange(7) * h
    ref = solve_ivp(npn.rhs, (0.0, ts[-1]), np.concatenate([q0.ravel(), v0.ravel()]), method="Radau", t_eval=ts,
                    rtol=1e-12, atol=1e-12)
    Z = np.concatenate([np.asarray(tr.q).reshape(7, -1), np.asarray(tr.v).reshape(7, -1)], axis=1)
    np.testing.assert_allclose(Z, ref.y.T, rtol=0, atol=1e-6)


@pytest.mark.slow
def test_check_dt_on_a_ring_of_six_mjcf_arms():
    """max_stable_dt of six examples/three_link_arm.xml arms (state size 36) finishes (one batched
    JVP of the field, eigenvalues on the host) and its fastest rate equals that of a central
    finite-difference Jacobian of the jitted vector field."""
    from pathlib import Path

    from netpbc.network import State
    from netpbc.stability import _equilibrium, closed_loop_eigenvalues

    model = npc.models.from_mjcf(Path(__file__).resolve().parent.parent / "examples" / "three_link_arm.xml")
    net = npc.Network(npc.Graph.ring(6), model, npc.controllers.SlotineLiSync(Pi=3.5, Delta=1.0, K=12.0), 0.2)
    rng = np.random.default_rng(0)
    q0 = rng.uniform(-0.5, 0.5, (6, 3))
    x0, _ = prepare_state(net, q0, 0 * q0, None)
    limit, rate = max_stable_dt(net, x0)
    assert np.isfinite(limit) and limit > 0
    x = _equilibrium(net, x0)
    lam = closed_loop_eigenvalues(net, x)
    f = jax.jit(lambda z: jnp.concatenate([a.ravel() for a in jax.tree_util.tree_leaves(
        net.vector_field(0.0, State(z[:18].reshape(6, 3, 1), z[18:].reshape(6, 3, 1), None))[0])]))
    z0 = np.concatenate([np.asarray(x.q).ravel(), np.asarray(x.v).ravel()])
    h = 1e-6
    J = np.stack([(np.asarray(f(z0 + h * e)) - np.asarray(f(z0 - h * e))) / (2 * h) for e in np.eye(36)], axis=1)
    np.testing.assert_allclose(np.sort(np.abs(lam)), np.sort(np.abs(np.linalg.eigvals(J))), rtol=1e-5)
