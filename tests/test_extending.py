"""The fifth law of docs/EXTENDING.md (:class:`PassiveOutputSync`, Cor. 1 / Prop. 2 with the
paper's passive output feedback ``u = -Gamma tanh(s)``) through every layer that uses the law
interface: simulate against an independent solve_ivp reference, certify, tune, sweep.

Reference: the closed loop written here in numpy from the law's definition on point masses
(``m v' = tau``, ``tau = m v_r' - K s - Gamma tanh(s) [- A q~]``), integrated by
``solve_ivp(DOP853, rtol=atol=1e-12)``.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.integrate import solve_ivp

import netpbc as npc
import tuning
from _reference import incidence
from netpbc.controllers import EXPONENTIAL, PassiveOutputSync

N, QD = 4, 0.3
M = np.array([1.0, 2.0, 1.0, 2.0])
GAINS = dict(Pi=3.0, Delta=1.0, K=np.array([4.0, 8.0, 4.0, 8.0]), Gamma=3.0)


def net_of(backstepping=False, **over):
    return npc.Network(npc.Graph.ring(N), npc.models.PointMass(M), PassiveOutputSync(**{**GAINS, **over},
                       backstepping=backstepping), npc.reference.Constant(QD))


def reference(backstepping, q0, v0, t):
    Bm = incidence(N, npc.Graph.ring(N).edges)
    A = GAINS["Pi"] * np.eye(N) + GAINS["Delta"] * Bm @ Bm.T

    def rhs(_, x):
        q, v = x[:N], x[N:]
        qt = q - QD
        s = v + A @ qt
        tau = M * (-A @ v) - GAINS["K"] * s - GAINS["Gamma"] * np.tanh(s) - (A @ qt if backstepping else 0.0)
        return np.concatenate([v, tau / M])

    return solve_ivp(rhs, (0, t[-1]), np.concatenate([q0, v0]), method="DOP853", t_eval=t, rtol=1e-12, atol=1e-12).y


@pytest.mark.parametrize("backstepping", [False, True])
def test_fifth_law_simulates_and_certifies(backstepping):
    net = net_of(backstepping)
    rng = np.random.default_rng(0)
    q0, v0 = QD + rng.uniform(-1, 1, N), rng.uniform(-1, 1, N)
    traj = npc.simulate(net, q0[:, None], v0[:, None], dt=1e-3, num_steps=2000, save_every=100)
    y = reference(backstepping, q0, v0, np.asarray(traj.t))
    np.testing.assert_allclose(np.asarray(traj.q)[..., 0], y[:N].T, atol=1e-10)
    np.testing.assert_allclose(np.asarray(traj.v)[..., 0], y[N:].T, atol=1e-9)
    cert = npc.certify(net, traj)
    assert cert.guarantee == EXPONENTIAL and cert.holds, cert.summary()
    # the parent laws' tight rates: min_i 2 K_i / m_i = 8 (Cor. 1); min(2 lambda_min(A) = 6, 8) (Prop. 2)
    assert float(cert.beta_tight) == pytest.approx(6.0 if backstepping else 8.0, rel=1e-12)
    assert cert.rate_residual <= 1e-10  # the closed form -s^T K s - s^T Gamma tanh(s) [- |A q~|^2]


@pytest.mark.slow
def test_fifth_law_tunes_and_sweeps():
    net = net_of(backstepping=True)
    rng = np.random.default_rng(1)
    q0, v0 = QD + rng.uniform(-1, 1, (4, N, 1)), rng.uniform(-0.5, 0.5, (4, N, 1))
    res = tuning.tune(net, q0, v0, params=("Pi", "Gamma"), t_final=1.0, dt=1e-2, steps=3, progress=False,
                      rollout=tuning.Rollout(refine=False))
    assert res.final_cost <= res.initial_cost and set(res.gains) == {"Pi", "Gamma"}
    assert res.tau0 > 0  # from PassiveOutputSync.reference_gains
    samples = npc.sampling.product(npc.sampling.grid(Gamma=[1.0, 4.0]), npc.sampling.initial_conditions(net, num=3, seed=2))
    df = npc.sweep(net, samples, t_final=1.0, dt=1e-3, num_workers=1)
    assert len(df) == 6 and bool(df.certificate_holds.all())
    np.testing.assert_allclose(df.beta_tight, 6.0, rtol=1e-12)


def test_fifth_law_from_a_scenario_file_and_the_cli(tmp_path, capsys):
    """The registry maps ``[laws.passive_output_sync]`` (gains and the ``backstepping`` option) to the
    class; ``netpbc certify`` certifies it."""
    from netpbc import cli, scenario

    path = tmp_path / "fifth.toml"
    path.write_text(
        'title = "fifth law"\n[graph]\nkind = "ring"\nnum_agents = 4\n'
        '[model]\nkind = "point_mass"\nmass = [1.0, 2.0, 1.0, 2.0]\ndim = 1\n'
        '[reference]\nkind = "constant"\nvalue = 0.3\n'
        '[laws.passive_output_sync]\nPi = 3.0\nDelta = 1.0\nK = [4.0, 8.0, 4.0, 8.0]\nGamma = 3.0\nbackstepping = true\n'
        '[simulation]\nt_final = 1.0\ndt = 1e-3\nsave_every = 50\n'
        '[initial]\nseed = 0\nq_range = [-1.0, 1.0]\nv_range = [-0.5, 0.5]\n'
    )
    sc = scenario.load(path)
    law = sc.laws["passive_output_sync"]
    assert isinstance(law, PassiveOutputSync) and law.backstepping and float(law.Gamma) == 3.0
    cli.main(["certify", str(path)])
    assert "1/1 certificates hold" in capsys.readouterr().out
