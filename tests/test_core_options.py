"""Options of the pure core that users reach for after the defaults (issue 12's remainder):

* one symmetric positive definite matrix gain shared by every agent, ``(1, n, n)``: the same
  rollout (to round-off) and the same tight rate as the matrix tiled per agent ``(N, n, n)``;
* matrix gains sampled in a sweep, each sample's metrics equal to ``simulate`` + ``certify`` of
  that sample's network;
* the sweep's ``stepper=``: the transition-matrix stepper reproduces RK4 to round-off, and a
  different stepper is a different problem for a resumed store;
* a scenario with two tables of one law kind and different options keeps both.
"""

from __future__ import annotations

import textwrap

import numpy as np
import pytest

import netpbc as npc
from netpbc import sampling
from netpbc.steppers import TransitionMatrix

C = npc.controllers
N, n = 3, 2
T, DT = 0.5, 1e-2


def spd(rng, lo, hi):
    Q, _ = np.linalg.qr(rng.normal(size=(n, n)))
    return Q @ np.diag(rng.uniform(lo, hi, n)) @ Q.T


RNG = np.random.default_rng(3)
K1 = spd(RNG, 4.0, 9.0)
PI1 = spd(RNG, 1.0, 3.0)
MASS = np.array([1.0, 2.0, 1.5])


def net_with(**gains):
    return npc.Network(npc.Graph.ring(N), npc.models.PointMass(MASS, dim=n), C.SlotineLiSync(**gains),
                       npc.reference.Constant(np.array([0.2, -0.1])))


@pytest.mark.slow
def test_shared_matrix_gain_equals_the_tiled_one():
    shared = net_with(Pi=PI1[None], K=K1[None], Delta=0.7)
    tiled = net_with(Pi=np.tile(PI1, (N, 1, 1)), K=np.tile(K1, (N, 1, 1)), Delta=0.7)
    q0 = RNG.uniform(-1, 1, (4, N, n))
    v0 = RNG.uniform(-1, 1, (4, N, n))
    a = npc.simulate(shared, q0, v0, dt=DT, t_final=T, save_every=5, method=npc.steppers.RK4())
    b = npc.simulate(tiled, q0, v0, dt=DT, t_final=T, save_every=5, method=npc.steppers.RK4())
    np.testing.assert_allclose(np.asarray(a.q), np.asarray(b.q), rtol=0, atol=1e-14)
    np.testing.assert_allclose(np.asarray(a.tau), np.asarray(b.tau), rtol=0, atol=1e-12)
    ca, cb = npc.certify(shared, a), npc.certify(tiled, b)
    # tight rate of Cor. 1: 2 min_i lambda_min(K) / m_i, here with one shared K
    want = 2 * np.linalg.eigvalsh(K1)[0] / MASS.max()
    assert ca.all_hold and float(ca.beta_tight.min()) == pytest.approx(want, rel=1e-12)
    np.testing.assert_allclose(ca.beta_tight, cb.beta_tight, rtol=1e-14)


def test_bare_square_matrix_gain_is_refused_with_the_fix():
    with pytest.raises(ValueError, match=r"K has shape \(2, 2\).*\(1, n, n\): pass K=G\[None\]"):
        net_with(K=K1)
    with pytest.raises(ValueError, match=r"not symmetric"):
        C.SlotineLiSync(K=(K1 + np.array([[0, 0.3], [0, 0]]))[None])


NET = net_with(Pi=1.5, K=6.0, Delta=0.7)


@pytest.mark.slow
def test_sweep_samples_matrix_gains_like_simulate_and_certify():
    Ks = np.stack([np.tile(spd(RNG, 3.0, 8.0), (N, 1, 1)) for _ in range(2)])  # (S, N, n, n)
    ics = sampling.initial_conditions(NET, num=2, q_range=(-1, 1), v_range=(-0.5, 0.5), seed=1)
    samples = sampling.join(sampling.from_arrays(K=Ks), ics)
    df = npc.sweep(NET, samples, t_final=T, dt=DT, progress=False, metrics=["final_error", "beta_tight",
                                                                            "certificate_holds"])
    assert "K[0,1,0]" in df.columns and len(df) == 2
    for i in range(2):
        net = NET.replace(K=Ks[i])
        traj = npc.simulate(net, samples.values["q0"][i], samples.values["v0"][i], dt=DT, t_final=T, save_every=1,
                            method=npc.steppers.RK4())
        cert = npc.certify(net, traj)
        err = np.abs(np.asarray(traj.q)[-1] - np.array([0.2, -0.1])).max()
        assert df["final_error"].iloc[i] == pytest.approx(err, rel=1e-10)
        assert df["beta_tight"].iloc[i] == pytest.approx(float(cert.beta_tight), rel=1e-12)
        assert bool(df["certificate_holds"].iloc[i]) == bool(cert.holds)
    bad = Ks.copy()
    bad[1, 2] = np.diag([1.0, -1.0])
    with pytest.raises(ValueError, match=r"samples\['K'\]\[5\] is not positive definite"):
        npc.sweep(NET, sampling.join(sampling.from_arrays(K=bad), ics), t_final=T, dt=DT, progress=False)


def test_sweep_stepper_transition_matrix_equals_rk4_and_changes_the_problem(tmp_path):
    ics = sampling.initial_conditions(NET, num=4, q_range=(-1, 1), v_range=(-0.5, 0.5), seed=2)
    cols = ["final_error", "effort", "storage_ratio", "beta_tight"]
    rk4 = npc.sweep(NET, ics, t_final=T, dt=DT, progress=False, metrics=cols, out=tmp_path / "a")
    tm = npc.sweep(NET, ics, t_final=T, dt=DT, progress=False, metrics=cols, stepper=TransitionMatrix())
    for c in cols:
        np.testing.assert_allclose(tm[c].to_numpy(), rk4[c].to_numpy(), rtol=1e-10)
    with pytest.raises(ValueError, match="different sweep"):
        npc.sweep(NET, ics, t_final=T, dt=DT, progress=False, metrics=cols, out=tmp_path / "a",
                  stepper=TransitionMatrix())
    with pytest.raises(ValueError, match="stepper must be a netpbc.steppers.Stepper"):
        npc.sweep(NET, ics, t_final=T, dt=DT, progress=False, stepper="rk4")


def test_scenario_keeps_two_tables_of_one_kind_with_their_options(tmp_path):
    f = tmp_path / "two.toml"
    f.write_text(textwrap.dedent("""
        [graph]
        kind = "ring"
        num_agents = 4
        [model]
        kind = "point_mass"
        mass = 1.0
        [reference]
        kind = "constant"
        value = 0.3
        [laws.cor1_tanh]
        kind = "passive_output_sync"
        Pi = 3.5
        Delta = 1.0
        K = 12.0
        Gamma = 2.0
        [laws.prop2_tanh]
        kind = "passive_output_sync"
        Pi = 3.5
        Delta = 1.0
        K = 12.0
        Gamma = 2.0
        backstepping = true
    """))
    from netpbc.scenario import load

    sc = load(f)
    assert list(sc.laws) == ["cor1_tanh", "prop2_tanh"]
    assert sc.network("cor1_tanh").controller.backstepping is False
    assert sc.network("prop2_tanh").controller.backstepping is True
