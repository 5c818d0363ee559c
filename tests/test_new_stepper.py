"""A stepper of one's own, in one file (docs/EXTENDING.md, "A new stepper"): Heun's method
(the explicit trapezoid, order 2) as a :class:`netpbc.steppers.FixedStep` subclass, run by
``simulate`` like the built-in ones, with what it declares (its stability region is not RK4's,
it runs field effects but not carried ones) read by the callers, never its class.

Reference: ``solve_ivp(DOP853, rtol=atol=1e-12)`` of the closed loop written here in numpy
(point masses under Prop. 2, ``m v' = tau``); Heun's global error must fall 4x per halving of dt.
"""

from __future__ import annotations

from typing import ClassVar

import jax
import numpy as np
import pytest
from scipy.integrate import solve_ivp

import netpbc as npc
from _reference import incidence
from netpbc.steppers import FixedStep

N, QD, PI, DELTA, K = 4, 0.3, 2.0, 1.0, 6.0
M = np.array([1.0, 2.0, 1.0, 2.0])


class Heun(FixedStep):
    """Heun's method: ``x + dt/2 (f(t, x) + f(t + dt, x + dt f(t, x)))``; ``tau`` of stage 1."""

    rk4_region: ClassVar[bool] = False  # its own stability region: simulate's check_dt does not apply

    def step(self, net, aux, t, x, dt):
        k1, tau = net.vector_field(t, x)
        k2, _ = net.vector_field(t + dt, jax.tree_util.tree_map(lambda a, b: a + dt * b, x, k1))
        return jax.tree_util.tree_map(lambda a, b, c: a + 0.5 * dt * (b + c), x, k1, k2), tau


def network(effects=()):
    return npc.Network(npc.Graph.ring(N), npc.models.PointMass(M), npc.controllers.BacksteppingSync(Pi=PI, Delta=DELTA, K=K),
                       npc.reference.Constant(QD), effects=effects)


def reference(q0, v0, t):
    """Prop. 2 on point masses in numpy: ``tau = m v_r' - K s - A q~``, ``v_r = -A q~``."""
    Bm = incidence(N, npc.Graph.ring(N).edges)
    A = PI * np.eye(N) + DELTA * Bm @ Bm.T

    def rhs(_, x):
        q, v = x[:N], x[N:]
        qt = q - QD
        s = v + A @ qt
        tau = M * (-A @ v) - K * s - A @ qt
        return np.concatenate([v, tau / M])

    sol = solve_ivp(rhs, (0.0, t[-1]), np.concatenate([q0, v0]), method="DOP853", rtol=1e-12, atol=1e-12, t_eval=t)
    return sol.y[:N].T


def test_a_new_stepper_is_one_class():
    rng = np.random.default_rng(0)
    q0, v0 = rng.uniform(-1, 1, (2, N, 1)), rng.uniform(-0.5, 0.5, (2, N, 1))
    net = network()
    errs = []
    for dt in (1e-2, 5e-3):
        tr = npc.simulate(net, q0, v0, t_final=1.0, dt=dt, save_every=int(round(0.1 / dt)), method=Heun())
        assert np.all(np.asarray(tr.status) == 0)
        ref = np.stack([reference(q0[b, :, 0], v0[b, :, 0], np.asarray(tr.t)) for b in range(2)])
        errs.append(np.abs(np.asarray(tr.q)[..., 0] - ref).max())
    assert errs[0] < 1e-3, errs
    assert 3.5 < errs[0] / errs[1] < 4.5, errs  # second order: the error falls 4x per halving of dt
    # RK4 on the same grid is far more accurate: Heun is really the stepper that ran
    rk4 = npc.simulate(net, q0, v0, t_final=1.0, dt=5e-3, save_every=20, method=npc.steppers.RK4())
    ref = np.stack([reference(q0[b, :, 0], v0[b, :, 0], np.asarray(rk4.t)) for b in range(2)])
    assert np.abs(np.asarray(rk4.q)[..., 0] - ref).max() < errs[1] / 100


def test_the_callers_ask_the_new_stepper_what_it_runs():
    q0 = np.linspace(-0.5, 0.5, N)[:, None]
    # check_dt is RK4's region: skipped for Heun (a dt far beyond RK4's limit is not refused up front)
    with pytest.raises(ValueError, match="stability region"):
        npc.simulate(network(), q0, None, t_final=1.0, dt=0.5, method=npc.steppers.RK4())
    npc.simulate(network(), q0, None, t_final=1.0, dt=0.5, method=Heun())
    # field effects run on it (the saturated loop equals RK4's to the order of the method) ...
    sat = network((npc.effects.Saturation(0.5),))
    a = npc.simulate(sat, q0, None, t_final=1.0, dt=1e-3, save_every=100, method=Heun())
    b = npc.simulate(sat, q0, None, t_final=1.0, dt=1e-3, save_every=100, method=npc.steppers.RK4())
    assert np.abs(np.asarray(a.tau)).max() <= 0.5 + 1e-12
    np.testing.assert_allclose(np.asarray(a.q), np.asarray(b.q), rtol=0, atol=1e-5)
    # ... a carried effect (a delay buffer) is refused, naming the stepper
    with pytest.raises(ValueError, match="Heun cannot carry it"):
        npc.simulate(network((npc.effects.Delay(0.01),)), q0, None, t_final=0.1, dt=1e-3, method=Heun())


@pytest.mark.slow
def test_gradients_flow_through_the_new_stepper():
    q0 = np.linspace(-0.5, 0.5, N)[:, None]

    def cost(k):
        tr = npc.simulate(network().replace(K=k), q0, None, num_steps=50, dt=1e-2, save_every=50, method=Heun())
        return tr.storage[-1]

    g = float(jax.grad(cost)(K))
    fd = (float(cost(K + 1e-5)) - float(cost(K - 1e-5))) / 2e-5
    np.testing.assert_allclose(g, fd, rtol=1e-6)
