"""The Rosenbrock-W stepper (``method="rosw"``, :class:`netpbc.rosenbrock.RosenbrockW`).

References: ``scipy.linalg.expm`` of a closed loop of point masses written out by hand (order
of the fixed-step method, with the exact and with the per-agent W matrix); a tight
``solve_ivp(Radau)`` of the independent numpy network of tests/_reference.py (a ring of
two-link arms with light wrists, as in tests/test_stiff.py); central finite differences for a
gradient. One compiled rollout of the arm ring serves the accuracy, stiffness and divergence
checks (wrist masses and initial states are traced).
"""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg
from scipy.integrate import solve_ivp

import netpbc as npc
from netpbc.rollout import drive
from netpbc.rosenbrock import RosenbrockW
from netpbc.simulation import prepare_state
from _reference import NumpyNetwork, SpongArms, sinusoid
from test_stiff import ARM, GAINS, N, REF, stiff_case

H = 0.05  # output spacing (s)
BLOCKS = 6


# ---------------------------------------------------------------------- order against expm
MASS = np.array([1.0, 0.5, 2.0])
PI, DELTA, KGAIN, QD = 3.5, 1.0, 12.0, 0.3


def point_mass_ring():
    return npc.Network(npc.Graph.ring(3), npc.models.PointMass(MASS), npc.controllers.SlotineLiSync(PI, DELTA, KGAIN),
                       npc.reference.Constant(QD))


def closed_loop_by_hand():
    """Cor. 1 on point masses: ``a = -A v - M^-1 K (v + A (q - q_d))``, ``A = Pi I + Delta L``."""
    L = 2 * np.eye(3) - np.roll(np.eye(3), 1, 0) - np.roll(np.eye(3), -1, 0)
    A = PI * np.eye(3) + DELTA * L
    MK = np.diag(KGAIN / MASS)
    J = np.block([[np.zeros((3, 3)), np.eye(3)], [-MK @ A, -A - MK]])
    c = np.concatenate([np.zeros(3), MK @ A @ np.full(3, QD)])
    return J, c


@pytest.mark.parametrize("jacobian", ["network", "agent"])
def test_fixed_step_order_three_against_expm(jacobian):
    """ROS34PW2 with fixed steps: the error at t = 0.4 s against expm falls by 2^3 when the step
    halves, with the exact Jacobian and with the per-agent one (W != J: the W property)."""
    net = point_mass_ring()
    q0 = np.array([[0.5], [-0.2], [0.1]])
    v0 = np.array([[0.0], [0.3], [-0.4]])
    J, c = closed_loop_by_hand()
    aug = np.zeros((7, 7))
    aug[:6, :6], aug[:6, 6] = J, c
    z = scipy.linalg.expm(0.4 * aug) @ np.concatenate([q0.ravel(), v0.ravel(), [1.0]])
    errs = []
    for dt in (0.02, 0.01):
        tr = npc.simulate(net, q0, v0, dt=dt, num_steps=int(round(0.4 / dt)), save_every=int(round(0.4 / dt)),
                          method=RosenbrockW(adaptive=False, jacobian=jacobian))
        errs.append(np.abs(np.concatenate([np.asarray(tr.q[-1]).ravel(), np.asarray(tr.v[-1]).ravel()]) - z[:6]).max())
    assert 6.0 < errs[0] / errs[1] < 10.0, errs
    assert errs[1] < 1e-4


# ---------------------------------------------------------------------- the stiff arm ring
@partial(jax.jit, static_argnames="num_blocks")
def _run(stepper, net, x0, num_blocks):
    """Saved states at ``k H``, final status and the steps taken (``aux``)."""
    obs = lambda acc, k, t, x, tau, status: (acc, x)  # noqa: E731
    _, _, status, _, _, xs, aux = drive(stepper, net, x0, jnp.asarray(0.0), jnp.asarray(H), num_blocks, 1, obs,
                                        need_tau=False, with_aux=True)
    return xs, status, aux[1]


def lighter(net, factor):
    """The ring with wrist masses and inertias scaled by ``factor`` (traced: same program)."""
    m = net.model
    return net.replace(model=npc.models.TwoLinkArm(**{**ARM, "m2": ARM["m2"] * factor, "I2": ARM["I2"] * factor}))


@pytest.fixture(scope="module")
def ring():
    net, q0, v0 = stiff_case()
    qb = np.stack([q0, q0 + 0.05])
    vb = np.stack([v0, v0])
    return net, qb, vb


def _radau(q0, v0, arm=ARM):
    npn = NumpyNetwork("slotine_li_sync", SpongArms(N, **arm), npc.Graph.ring(N).edges, GAINS,
                       lambda t: sinusoid(t, *REF.values(), 2))
    ts = np.arange(BLOCKS) * H
    ref = solve_ivp(npn.rhs, (0.0, ts[-1]), np.concatenate([q0.ravel(), v0.ravel()]), method="Radau", t_eval=ts,
                    rtol=1e-12, atol=1e-12)
    return ref.y.T


@pytest.mark.slow
def test_rosw_matches_radau_on_a_stiff_arm_ring_cost_does_not_grow_and_divergence_is_flagged(ring):
    """rtol = atol = 1e-10, outputs every 0.05 s (about 100 RK4 step limits): both samples agree
    with Radau (1e-12) to 1e-8; ten times lighter wrists (ten times the fastest rate, a tenth of
    RK4's step limit) take less than 1.5 times the steps, and agree with Radau as well; a
    divergent sample is flagged and leaves the other untouched."""
    net, qb, vb = ring
    st = RosenbrockW(1e-10, 1e-10)
    steps = []
    for factor in (1.0, 0.1):
        x0, _ = prepare_state(lighter(net, factor), qb, vb, None)
        xs, status, used = _run(st, lighter(net, factor), x0, BLOCKS - 1)
        assert list(np.asarray(status)) == [0, 0]
        arm = {**ARM, "m2": ARM["m2"] * factor, "I2": ARM["I2"] * factor}
        for b in range(2):
            Z = np.concatenate([np.asarray(xs.q[..., b]).reshape(BLOCKS - 1, -1),
                                np.asarray(xs.v[..., b]).reshape(BLOCKS - 1, -1)], axis=1)
            np.testing.assert_allclose(Z, _radau(qb[b], vb[b], arm)[:-1], rtol=0, atol=1e-8)
        steps.append(int(np.max(used)))
        if factor == 1.0:
            clean = xs
    assert steps[1] < 1.5 * steps[0], steps
    # the same compiled rollout: a sample started at 1e8 rad/s is flagged (status != 0) and the
    # other sample's states equal those of the run without it (per-sample step control)
    bad = vb.copy()
    bad[1] += 1e8
    x1, _ = prepare_state(net, qb, bad, None)
    xs, status, _ = _run(st, net, x1, BLOCKS - 1)
    status = np.asarray(status)
    assert status[0] == 0 and status[1] != 0, status
    np.testing.assert_array_equal(np.asarray(xs.q[..., 0]), np.asarray(clean.q[..., 0]))


# ---------------------------------------------------------------------- jit and grad
@pytest.mark.slow
def test_grad_through_adaptive_rosw_equals_central_differences():
    """jax.jit(jax.grad) of sum q(T)^2 w.r.t. K through the adaptive stepper (a checkpointed
    while loop inside each saved block; the shared-step variant, the other tests run per
    sample) equals central differences of the plain cost; the jitted value equals the plain one."""
    net = point_mass_ring()
    q0 = np.array([[0.5], [-0.2], [0.1]])

    def cost(K):
        tr = npc.simulate(net.replace(K=K), q0, None, dt=0.1, num_steps=3,
                          method=RosenbrockW(1e-11, 1e-11, per_sample=False))
        return jnp.sum(tr.q[-1] ** 2)

    val, g = jax.jit(jax.value_and_grad(cost))(2.0)
    np.testing.assert_allclose(float(val), float(cost(2.0)), rtol=1e-12)
    fd = (float(cost(2.0 + 1e-4)) - float(cost(2.0 - 1e-4))) / 2e-4
    np.testing.assert_allclose(float(g), fd, rtol=1e-5)
    assert abs(float(g)) > 1e-3


def test_bad_options_and_effects_are_refused():
    with pytest.raises(ValueError, match="jacobian"):
        RosenbrockW(jacobian="dense")
    with pytest.raises(ValueError, match="refresh"):
        RosenbrockW(refresh="never")
    net = point_mass_ring().replace(effects=(npc.effects.Saturation(1.0),))
    with pytest.raises(ValueError, match="rosw"):
        npc.simulate(net, np.zeros((3, 1)), None, dt=0.1, num_steps=2, method="rosw")
