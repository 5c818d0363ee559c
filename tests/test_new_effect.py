"""An effect of one's own, in one file (docs/EXTENDING.md, "A new effect"): a constant torque
disturbance ``d`` added to what the law asks, as a :class:`netpbc.effects.Effect` subclass with
one method (``torque``). ``simulate`` (every stepper that evaluates the vector field), the
fused computed-torque pass and the trajectory's ``tau`` pick it up; nothing else changes.

Reference: Cor. 1 on point masses written here in numpy (``m v' = tau + d``, ``tau = m v_r' - K s``,
``v_r = -A q~``) by ``solve_ivp(DOP853, rtol=atol=1e-12)``, and its closed-form equilibrium
``s = d / K``, ``q~ = A^{-1} d / K`` (``M s' = -K s + d``, ``q~' = -A q~ + s``).
"""

from __future__ import annotations

from typing import Any, ClassVar

import jax.numpy as jnp
import numpy as np
import pytest
from scipy.integrate import solve_ivp

import netpbc as npc
from _reference import incidence
from netpbc.effects import Effect

N, QD, PI, DELTA, K = 4, 0.3, 2.0, 1.0, 6.0
M = np.array([1.0, 2.0, 1.0, 2.0])
D = np.array([0.5, -0.2, 0.0, 0.8])  # N m per agent


class TorqueDisturbance(Effect):
    """A constant disturbance ``d`` (N m or N; scalar or ``(N,)``) added to the applied torque."""

    acts_on_torque: ClassVar[bool] = True
    d: Any = 0.0

    def torque(self, t, q, v, tau):
        d = jnp.asarray(self.d, tau.dtype)
        return tau + (d if d.ndim == 0 else d.reshape(d.shape + (1,) * (tau.ndim - d.ndim)))


def network(effects=()):
    return npc.Network(npc.Graph.ring(N), npc.models.PointMass(M), npc.controllers.SlotineLiSync(Pi=PI, Delta=DELTA, K=K),
                       npc.reference.Constant(QD), effects=effects)


@pytest.mark.slow
def test_a_new_effect_is_one_class():
    Bm = incidence(N, npc.Graph.ring(N).edges)
    A = PI * np.eye(N) + DELTA * Bm @ Bm.T
    rng = np.random.default_rng(3)
    q0, v0 = rng.uniform(-1, 1, N), rng.uniform(-0.5, 0.5, N)

    def rhs(_, x):
        q, v = x[:N], x[N:]
        s = v + A @ (q - QD)
        tau = M * (-A @ v) - K * s
        return np.concatenate([v, (tau + D) / M])

    net = network((TorqueDisturbance(D),))
    tr = npc.simulate(net, q0[:, None], v0[:, None], t_final=6.0, dt=1e-3, save_every=100)
    sol = solve_ivp(rhs, (0.0, 6.0), np.concatenate([q0, v0]), method="DOP853", rtol=1e-12, atol=1e-12,
                    t_eval=np.asarray(tr.t))
    np.testing.assert_allclose(np.asarray(tr.q)[:, :, 0], sol.y[:N].T, rtol=0, atol=1e-9)
    # what the plant receives is reported: the law's torque plus d
    law = npc.simulate(network(), np.asarray(tr.q)[-1], np.asarray(tr.v)[-1], num_steps=1, dt=1e-3)
    np.testing.assert_allclose(np.asarray(tr.tau)[-1, :, 0], np.asarray(law.tau)[0, :, 0] + D, rtol=0, atol=1e-12)
    # the closed-form equilibrium, reached by t = 6 s up to the slowest mode, exp(-Pi t) = 6e-6
    qt = np.linalg.solve(A, D / K)
    np.testing.assert_allclose(np.asarray(tr.q)[-1, :, 0] - QD, qt, rtol=0, atol=3e-5)
    assert np.abs(qt).max() > 1e-2  # the offset is real, not the nominal loop's zero
    # the certificate claims no theorem under an effect it does not know (no rate; S checked instead)
    cert = npc.certify(net, npc.simulate(net, q0[:, None], v0[:, None], t_final=2.0, dt=1e-3, save_every=10))
    assert not bool(np.any(cert.covered)) and np.all(np.isnan(cert.beta_tight))
    assert any("TorqueDisturbance" in n for n in cert.notes)
    # an adaptive stepper runs it too (the field is the one place it acts)
    ad = npc.simulate(net, q0[:, None], v0[:, None], t_final=6.0, dt=1e-3, save_every=100, method="tsit5")
    np.testing.assert_allclose(np.asarray(ad.q)[:, :, 0], sol.y[:N].T, rtol=0, atol=1e-8)


def test_a_zero_disturbance_is_the_nominal_loop():
    q0 = np.linspace(-0.5, 0.5, N)[:, None]
    a = npc.simulate(network((TorqueDisturbance(0.0),)), q0, None, t_final=1.0, dt=1e-3, save_every=50)
    b = npc.simulate(network(), q0, None, t_final=1.0, dt=1e-3, save_every=50, method=npc.steppers.RK4())
    for f in ("q", "v", "tau", "storage"):
        np.testing.assert_allclose(np.asarray(getattr(a, f)), np.asarray(getattr(b, f)), rtol=0, atol=1e-13, err_msg=f)
