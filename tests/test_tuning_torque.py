"""Tuning under torque (issue 26, item 4): the peak / RMS torque a TuneResult reports, the torque
limit the tuner respects (tuning.TorqueLimit), the penalty's gradient, and the refusals.

One small problem shape (Prop. 1 on the paper's six point masses, 4 samples, 100 RK4 steps) so
that the runs share their compiled rollouts: the limit-free run, the limited run and the penalty's
gradient check use two programs (penalty off / on), the saturated run a third.
"""

from __future__ import annotations

import inspect
from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pytest

import netpbc as npc
import tuning
from netpbc.effects import Saturation, find
from netpbc.scenario import ScenarioError
from netpbc.scenario import load as load_scenario
from tuning import Rollout, TorqueLimit, tune

ROOT = Path(__file__).resolve().parent.parent
SC = load_scenario(ROOT / "examples" / "paper_section5.toml")
NET = SC.network("artificial_spring")
SHAPE = dict(t_final=0.5, dt=5e-3)
Q0, V0 = SC.initial_state(num=4, seed=3)
QH, VH = SC.initial_state(num=4, seed=1003)
# a small effort weight: limit-free tuning then buys its decay with torque (the default is larger, see below)
RUN = dict(SHAPE, params=("Pi", "K"), effort_weight=1e-3, steps=10, progress=False, heldout=(QH, VH),
           rollout=Rollout(refine=False))


def _stats(net, q0, v0):
    """Independent of tuning: peak |tau| and the RMS torque (trapezoid rule in time; mean over samples,
    agents and dofs) of a plain ``netpbc.simulate``."""
    tr = npc.simulate(net, q0, v0, **SHAPE, check_dt="off")
    tau, t = np.asarray(tr.tau), np.asarray(tr.t)
    ms = np.trapezoid(tau**2, t, axis=1) / (t[-1] - t[0])  # (B, N, n)
    return float(np.abs(tau).max()), float(np.sqrt(ms.mean())), np.abs(tau).max(axis=(0, 1))


@pytest.fixture(scope="module")
def runs():
    free = tune(NET, Q0, V0, **RUN)
    limited = tune(NET, Q0, V0, **RUN, torque_limit=TorqueLimit(ratio=1.2))
    return free, limited


@pytest.mark.slow
def test_reported_torque_equals_simulate_and_survives_save_load(runs, tmp_path):
    free, limited = runs
    for res in (free, limited):
        for where, (q0, v0) in (("train", (Q0, V0)), ("heldout", (QH, VH))):
            for label, net in (("initial", NET), ("final", res.network)):
                peak, rms, entries = _stats(net, q0, v0)
                e = res.torque[where][label]
                np.testing.assert_allclose([e["peak"], e["rms"]], [peak, rms], rtol=1e-9)
                np.testing.assert_allclose(e["peak_entries"], entries, rtol=1e-9)
    assert free.peak_torque == (free.torque["train"]["initial"]["peak"], free.torque["train"]["final"]["peak"])
    assert "peak torque" in free.message and "torque limit" in limited.message
    back = tuning.load(limited.save(tmp_path / "t.npz", scenario=SC))
    assert back.torque == limited.torque and back.torque_limit_holds == limited.torque_limit_holds


@pytest.mark.slow
def test_the_limit_holds_where_limit_free_tuning_breaks_it(runs):
    free, limited = runs
    p0 = free.peak_torque[0]
    limit = np.asarray(limited.torque["limit"]["limit"])
    np.testing.assert_allclose(limit, 1.2 * p0, rtol=1e-12)  # ratio x the starting peak, per agent and dof
    assert free.peak_torque[1] > 1.2 * p0 and free.torque_limit_holds is None  # the free run breaks it
    assert limited.torque_limit_holds and limited.torque["holds"] == {"train": True, "heldout": True}
    assert limited.peak_torque[1] <= 1.2 * p0 and _stats(limited.network, Q0, V0)[0] <= 1.2 * p0
    assert limited.final_cost < limited.initial_cost  # and it still tuned


@pytest.mark.slow
def test_saturation_in_the_loop_clips_by_construction():
    limit = 40.0
    res = tune(NET, Q0, V0, **dict(RUN, steps=3), torque_limit=TorqueLimit(limit, mode="saturate"))
    sat = find(res.network.effects, Saturation)
    assert sat is not None and np.allclose(np.asarray(sat.high), limit)
    assert res.torque_limit_holds and res.peak_torque[1] <= limit
    peak, rms, _ = _stats(res.network, Q0, V0)  # the tuned network carries the clip
    np.testing.assert_allclose([res.torque["train"]["final"]["peak"], res.torque["train"]["final"]["rms"]],
                               [peak, rms], rtol=1e-9)


def test_penalty_gradient_against_central_differences(runs):
    """The penalty (the cost with a threshold minus the cost without: the same compiled program) and its
    gradient in the gains, against central differences of the penalty in float64."""
    from tuning.compiled import _value_and_grad

    f64 = jnp.float64  # the loop's dtypes (no weak types: the run's compiled program is reused)
    dt, one, zero = jnp.asarray(SHAPE["dt"], f64), jnp.asarray(1.0, f64), jnp.asarray(0.0, f64)
    peak = runs[0].peak_torque[0]
    kw = dict(num_steps=100, save_every=1, objective="storage", forward=True)
    thr = jnp.full((NET.num_agents, NET.dim), 0.5 * peak, f64)  # active over part of the rollout

    def pen(g):
        g = {k: jnp.asarray(v, f64) for k, v in g.items()}
        on = _value_and_grad(g, NET, Q0, V0, None, dt, one, zero, **kw, torque={"threshold": thr, "weight": one})
        off = _value_and_grad(g, NET, Q0, V0, None, dt, one, zero, **kw,
                              torque={"threshold": jnp.full_like(thr, jnp.inf), "weight": one})
        return float(on[0] - off[0]), {k: float(on[1][k] - off[1][k]) for k in g}

    g0 = {"Pi": 3.1, "K": 14.0}
    P, grad = pen(g0)
    assert P > 0
    for k, h in (("Pi", 1e-4), ("K", 1e-3)):
        fd = (pen({**g0, k: g0[k] + h})[0] - pen({**g0, k: g0[k] - h})[0]) / (2 * h)
        assert abs(grad[k] - fd) <= 1e-6 * abs(fd) + 1e-10, (k, grad[k], fd)


@pytest.mark.parametrize("bad, match", [
    (-1.0, "torque_limit must be a positive finite number"),
    (np.inf, "torque_limit must be a positive finite number"),
    ("50", "torque_limit must be a positive finite number"),
    (np.ones((3, 2)), r"torque_limit has shape \(3, 2\); expected a scalar, \(n,\) = \(1,\)"),
    (TorqueLimit(ratio=1.5, mode="penalty"), None),
])
def test_bad_torque_limits_are_refused_before_tracing(bad, match):
    if match is None:  # a good one, for contrast: the constructor accepts it
        assert bad.ratio == 1.5 and bad.penalised and not bad.saturated
        return
    n = tuning.trace_count()
    with pytest.raises(ValueError, match=match):
        tune(NET, Q0, V0, **SHAPE, steps=1, progress=False, torque_limit=bad)
    assert tuning.trace_count() == n


def test_torque_limit_options_and_the_default_effort_weight(tmp_path):
    with pytest.raises(ValueError, match="mode must be one of"):
        TorqueLimit(10.0, mode="clip")
    with pytest.raises(ValueError, match="needs mode='penalty'"):
        TorqueLimit(ratio=1.5, mode="saturate")
    with pytest.raises(ValueError, match="margin must be in"):
        TorqueLimit(10.0, margin=1.0)
    with pytest.raises(ValueError, match="pass limit= .* or ratio="):
        TorqueLimit()
    np.testing.assert_array_equal(TorqueLimit([1.0]).resolve(6, 1), np.ones((6, 1)))
    # one default, written out where the JAX-free scenario layer needs it
    from tuning import run

    assert tuning.DEFAULT_EFFORT_WEIGHT == run.DEFAULTS["effort_weight"] == \
        inspect.signature(tune).parameters["effort_weight"].default == \
        inspect.signature(tuning.cost).parameters["effort_weight"].default
    # [tuning] torque_limit / torque_ratio, validated without a rollout
    p = tmp_path / "s.toml"
    p.write_text((ROOT / "examples" / "paper_section5.toml").read_text() + "\n[tuning]\ntorque_limit = -3.0\n")
    with pytest.raises(ScenarioError, match=r"\[tuning\].torque_limit = -3.0: a torque limit must be a positive"):
        run.options(load_scenario(p))
    assert run.options(load_scenario(p), torque_limit=20.0)["torque_limit"] == 20.0


def test_cli_torque_limit_reaches_tune(monkeypatch, tmp_path):
    """`netpbc tune --torque-limit` and the paper job (`paper_tuning_line(torque_limit=)`, what `netpbc paper
    --torque-limit` calls) hand the limit to the tuning run (stubbed: the runs above test tune)."""
    import tuning.run
    from netpbc.cli import main

    seen = {}

    class Stop(BaseException):
        pass

    def fake_run(sc, **kw):
        seen.update(tuning.run.options(sc, **{k: v for k, v in kw.items() if k not in ("out", "quiet", "pdf",
                                                                                         "progress")}))
        raise Stop

    monkeypatch.setattr(tuning.run, "run", fake_run)
    with pytest.raises(Stop):
        main(["tune", str(ROOT / "examples" / "paper_section5.toml"), "--torque-limit", "75", "--out", str(tmp_path)])
    assert seen["torque_limit"] == 75.0 and seen["torque_ratio"] is None
    seen.clear()
    from tuning.paper import PAPER_TORQUE_RATIO, paper_tuning_line

    with pytest.raises(Stop):
        paper_tuning_line(SC, out=tmp_path, quiet=True)  # the paper job's default: a limit of 1.5x the start's peak
    assert seen["torque_ratio"] == PAPER_TORQUE_RATIO == 1.5 and seen["torque_limit"] is None
    seen.clear()
    with pytest.raises(Stop):
        paper_tuning_line(SC, out=tmp_path, quiet=True, torque_limit=90.0)
    assert seen["torque_limit"] == 90.0 and seen["torque_ratio"] is None


@pytest.mark.slow
def test_tune_compiles_one_gradient_program_for_a_new_problem():
    """The effort normaliser's reference rollout and the optimiser's steps share one compiled
    ``value_and_grad`` program (an omitted keyword used to be a second jit cache entry: the whole
    rollout's gradient compiled twice, about 35 s each on a ring of 7-joint arms). A shape no
    other test uses, inertia-scaled damping (its gain a pytree of its own)."""
    arm = npc.models.TwoLinkArm(m1=np.array([1.0, 1.2, 0.9]))
    net = npc.Network(npc.Graph.ring(3), arm, npc.controllers.SlotineLiSync(Pi=2.0, Delta=1.0, K=npc.gains.InertiaScaled(6.0)),
                      npc.reference.Sinusoid(0.4, 1.0))
    q0 = np.random.default_rng(3).uniform(-0.3, 0.3, (3, 3, 2))
    n = tuning.trace_count()
    res = tune(net, q0, np.zeros_like(q0), t_final=0.037, dt=1e-3, steps=3, progress=False,
               rollout=tuning.Rollout(refine=False))
    assert res.num_steps == 3 and np.isfinite(res.final_cost)
    assert tuning.trace_count() == n + 1
