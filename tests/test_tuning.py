"""tuning/: objectives, positive bounded parametrisation, step rejection, dt/4 check, checkpoints,
gradients against finite differences, and the paper's example (issue 4).

Compilation dominates the run time here (about 12 s per compiled value_and_grad rollout on a
2-core machine), so the tests share problem shapes. The tuner tests run on the shape of
``netpbc paper``'s closing run (64 initial conditions, 600 RK4 steps; only ``dt`` changes, and it
is traced); the gradient checks of Prop. 1 and Prop. 2 live inside the two paper-example tests,
which compile those rollouts anyway; Cor. 1 and Arcak's law are checked on a small shape.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

import netpbc as npc
import tuning
from netpbc.controllers import LAWS
from netpbc.scenario import ScenarioError
from netpbc.scenario import load as load_scenario
from tuning import Bounds, Checkpoint, Multistart, Optimizer, Rollout, Warmup, cost, load, tune
from tuning.bounds import default_upper, fastest_rate_estimate, gain_to_theta, theta_to_gain, theta_to_gain_np

ROOT = Path(__file__).resolve().parent.parent
PAPER = ROOT / "examples" / "paper_section5.toml"
SC = load_scenario(PAPER)

# the small shape (Cor. 1 / Arcak gradients, objectives, argument errors): 100 steps, 4 samples
SMALL = dict(t_final=0.5, dt=5e-3)
Q0, V0 = SC.initial_state(num=4, seed=3)
# the paper run's shape (tuning.paper.PAPER_RUN): 600 steps of 2.5 ms, 64 training samples
PAPER_SHAPE = dict(t_final=1.5, dt=2.5e-3)
QP, VP = SC.initial_state(num=64, seed=0)
QH, VH = SC.initial_state(num=64, seed=1000)


def paper(**kw):
    return dict(PAPER_SHAPE, progress=False, **kw)


# Test order matters for the wall time: pytest-xdist hands the first tests out round robin, so the
# two paper-example tests (each compiles its law's rollouts) start on different workers, and the
# other Prop. 1 tests, which reuse the same compiled rollouts, follow the first.

# ---------------------------------------------------------------------- helpers: gradient checks
def _interrupted_run(net, q0, v0, step, optimizer=None, **kw):
    """``tune(..., optimizer=Optimizer(callback=...))`` stopped by Ctrl-C once step ``step`` is done (its
    checkpoint is left behind)."""
    def interrupt(info):
        if info["step"] == step:
            raise KeyboardInterrupt

    opt = optimizer if isinstance(optimizer, Optimizer) else Optimizer(optimizer)
    with pytest.raises(KeyboardInterrupt):
        tune(net, q0, v0, optimizer=dataclasses.replace(opt, callback=interrupt), **kw)


def _random_log_gains(net, rng, k=10):
    base = {name: np.log(np.asarray(v, dtype=float)) for name, v in net.controller.gains.items()}
    return [{name: b + rng.uniform(-0.7, 0.7, np.shape(b)) for name, b in base.items()} for _ in range(k)]


def _fd_check(fn, log_gains, h=1e-4, rtol=1e-6):
    """``fn(log_gains) -> (J, {name: dJ/dlog g})``: the AD gradient against central differences
    (truncation ~ h^2/6 |J'''| ~ 1e-8 relative; round-off ~ 1e-16 |J| / h)."""
    J, g = fn(log_gains)
    worst = 0.0
    for name, lg in log_gains.items():
        for idx in np.ndindex(np.shape(lg)):
            def at(delta):
                shifted = dict(log_gains)
                arr = np.array(lg, dtype=float, copy=True)
                arr[idx] += delta
                shifted[name] = arr
                return fn(shifted)[0]

            fd = (at(h) - at(-h)) / (2 * h)
            ad = float(np.asarray(g[name])[idx])
            scale = max(abs(fd), 1e-8 * abs(J))
            worst = max(worst, abs(ad - fd) / scale)
            assert abs(ad - fd) <= rtol * scale, f"d/dlog {name}{idx}: AD {ad!r} vs FD {fd!r} (J = {J!r})"
    return worst


def check_gradients_and_shrinking(net, q0, v0, shape, sets=10, seed=0):
    """jax.grad of the cost (tune's compiled value_and_grad) equals central finite differences on
    the log-gains to 1e-6 relative at ``sets`` random gain sets, with one compilation for all;
    and on the paper's example, gains x 0.1 cost more than the paper's gains."""
    rng = np.random.default_rng(seed)

    def fn(lg):
        n2 = net.replace(**{k: np.exp(v) for k, v in lg.items()})
        return tuning.cost_and_grad(n2, q0, v0, **shape, effort_weight=0.05, tau0=10.0)

    gain_sets = _random_log_gains(net, rng, sets)
    fn(gain_sets[0])
    traces, core = tuning.trace_count(), npc.trace_count()
    worst = max(_fd_check(fn, lg) for lg in gain_sets)
    assert tuning.trace_count() == traces and npc.trace_count() == core  # gains traced: no recompilation
    print(f"\n{type(net.controller).__name__}: max relative |AD - FD| over {sets} gain sets = {worst:.2e}")
    paper_gains = {k: np.asarray(v) for k, v in net.controller.gains.items()}
    J_paper, _ = tuning.cost_and_grad(net, q0, v0, **shape)
    J_small, _ = tuning.cost_and_grad(net.replace(**{k: 0.1 * v for k, v in paper_gains.items()}), q0, v0, **shape)
    assert J_small > J_paper, (J_small, J_paper)


# ---------------------------------------------------------------------- tests
@pytest.mark.slow
def test_paper_example_artificial_spring_improves_on_heldout_and_certifies(tmp_path):
    """netpbc paper's closing run: Pi, K of Prop. 1 from the paper's gains (K_zeta, the edge filter's
    bandwidth, has no interior optimum: docs/TUNING.md), 64 training and 64 held-out initial
    conditions; the held-out cost drops and the tuned network is certified; the optimum is interior
    (strictly inside the box, gradient ~ 0, positive central-difference curvature along each gain,
    so the minimum along each lies within 5% of the tuned value after 20 steps); then Prop. 1's gradients against
    finite differences on the same compiled rollout."""
    from tuning.paper import PAPER_PARAMS, PAPER_RUN, paper_tuning_line

    assert {k: PAPER_RUN[k] for k in PAPER_SHAPE} == PAPER_SHAPE  # the tests here share its rollout
    out = paper_tuning_line(SC, out=tmp_path, steps=20, quiet=True)
    res = out["result"]
    print("\nartificial_spring:", out["line"])
    assert set(res.gains) == set(PAPER_PARAMS["artificial_spring"]) == {"Pi", "K"}
    assert all(not f.any() for f in res.at_bound.values()) and "on a bound" not in out["line"]
    J0, g0 = tuning.cost_and_grad(SC.network("artificial_spring"), QP, VP, params=("Pi", "K"), tau0=res.tau0,
                                  **PAPER_SHAPE)
    J, g = tuning.cost_and_grad(res.network, QP, VP, params=("Pi", "K"), tau0=res.tau0, **PAPER_SHAPE)
    assert J == pytest.approx(res.final_cost, rel=1e-12)
    h = 0.05
    for k in ("Pi", "K"):
        lo, hi = (float(b) for b in res.bounds[k])
        assert 2 * lo < float(res.gains[k]) < hi / 1.1, (k, res.gains[k], lo, hi)  # inside the box, not on it
        # stationary (20 steps; the paper's gains start near this default weight's optimum, issue 26)
        assert abs(float(g[k])) < 0.25 * abs(float(g0[k])), (k, g[k], g0[k])
        Jp, Jm = (tuning.cost_and_grad(res.network.replace(**{k: res.gains[k] * math.exp(s * h)}), QP, VP,
                                       params=("Pi", "K"), tau0=res.tau0, **PAPER_SHAPE)[0] for s in (1, -1))
        curv = (Jp + Jm - 2 * J) / h**2  # d2J / dlog g^2 > 0: a minimum, not a flat direction
        print(f"{k}: dJ/dlog g {float(g[k]):.2e} (start {float(g0[k]):.2e}), d2J/dlog g2 {curv:.3e}, Newton step {float(g[k]) / curv:.2e}")
        assert curv > 0 and abs(float(g[k]) / curv) < 0.05, (k, curv, g[k])
    assert res.heldout_ratio < 1.0 and res.torque_ratio <= 1.5, out["line"]  # the default weight: no 5x torque peak
    assert out["certificate"].all_hold and "certificate holds (64/64)" in out["line"]
    assert res.refinement_ok
    assert (tmp_path / "tuning.png").stat().st_size > 10_000
    assert any(str(f).endswith("paper_section5_tuned.toml") for f in out["files"])
    check_gradients_and_shrinking(SC.network("artificial_spring"), QP, VP, PAPER_SHAPE, seed=1)


@pytest.mark.slow
def test_paper_example_backstepping_via_cli(tmp_path, capsys):
    """`netpbc tune` on the paper's scenario: Pi, Delta, K of Prop. 2; writes the tuned scenario,
    tuning.png and the result; the held-out cost drops and the certificate holds; then Prop. 2's
    gradients against finite differences on the same compiled rollout."""
    from netpbc.cli import main

    argv = ["tune", str(PAPER), "--law", "backstepping_sync", "--steps", "20", "--out", str(tmp_path),
            "--quiet", "--t-final", str(PAPER_SHAPE["t_final"]), "--dt", str(PAPER_SHAPE["dt"]), "--optimizer", "lbfgs",
            "--effort-weight", "1e-3"]  # the weight before issue 26's default: a decay worth 20 % to tune for
    assert main(argv) == 0
    line = capsys.readouterr().out.strip().splitlines()[-1]
    print("\nbackstepping_sync:", line)
    assert "certificate holds (64/64)" in line and "dt/4 check passed" in line
    res = load(tmp_path / "tuning.npz")
    assert set(res.gains) == {"Pi", "Delta", "K"} and res.heldout_ratio < 0.8
    assert res.options["optimizer"].startswith("default(lbfgs")  # --optimizer reached tune
    tuned = load_scenario(tmp_path / "paper_section5_tuned.toml")
    for k, v in res.gains.items():
        assert float(getattr(tuned.laws["backstepping_sync"], k)) == pytest.approx(float(v), rel=1e-12)
    assert float(tuned.laws["artificial_spring"].Pi) == 3.5  # the other laws are untouched
    assert (tmp_path / "tuning.png").exists()
    assert main(["tune", str(PAPER), "--law", "nope", "--out", str(tmp_path), "--quiet"]) == 2
    assert main(["tune", str(PAPER), "--warmup-steps", "3", "--out", str(tmp_path), "--quiet"]) == 2
    assert "needs warmup_horizon" in capsys.readouterr().err
    opts = tuning.run.options(SC, optimizer="lbfgs", starts=4, warmup_horizon=0.1, warmup_steps=2, warmup_batch=8)
    assert (opts["optimizer"], opts["starts"], opts["warmup_horizon"], opts["warmup_steps"], opts["warmup_batch"]) == (
        "lbfgs", 4, 0.1, 2, 8)
    with pytest.raises(ScenarioError, match="--optimizer = 'adam'"):
        tuning.run.options(SC, optimizer="adam")
    check_gradients_and_shrinking(SC.network("backstepping_sync"), QP, VP, PAPER_SHAPE, seed=3)


@pytest.mark.slow
def test_tune_result_api_no_recompile_save_load_and_dt4_check(tmp_path):
    net = SC.network("artificial_spring")
    res = tune(net, QP, VP, steps=6, **paper(heldout=(QH, VH)))
    assert isinstance(res, tuning.TuneResult)
    assert set(res.gains) == {"Pi", "K", "K_zeta"} and res.stop_reason == "completed"
    assert len(res.history) == 7 and res.history[0]["step"] == 0 and set(res.history[3]) >= {"cost", "grad_norm", "gains"}
    assert res.final_cost < res.initial_cost and res.final_cost == float(np.min(res.history.cost))
    assert res.heldout_ratio < 1
    # initial/final costs are what tuning.cost says (same tau0 rule, same rollout)
    assert math.isclose(float(cost(net, QP, VP, **PAPER_SHAPE)), res.initial_cost, rel_tol=1e-12)
    assert math.isclose(float(cost(res.network, QP, VP, **PAPER_SHAPE)), res.final_cost, rel_tol=1e-12)
    assert math.isclose(res.tau0, float(tuning.effort_scale(net, QP, VP, **PAPER_SHAPE)), rel_tol=1e-12)
    # the dt/4 check ran and passed
    assert res.refinement_ok is True and res.refinement["final"]["rel_diff"] < 1e-2
    assert "dt/4 check passed" in res.message
    # new gain values and a second run reuse the compiled rollouts
    traces, core = tuning.trace_count(), npc.trace_count()
    res2 = tune(net.replace(Pi=2.0, K=9.0), QP, VP, steps=2, **paper())
    assert tuning.trace_count() == traces and npc.trace_count() == core
    assert res2.initial_gains["Pi"] == 2.0
    # save / load
    back = load(res.save(tmp_path / "res.npz", scenario=SC, law="artificial_spring"))  # the scenario rebuilds the network
    for k in res.gains:
        assert np.array_equal(back.gains[k], res.gains[k])
        assert np.array_equal(np.asarray(back.network.controller.gains[k]), np.asarray(res.network.controller.gains[k]))
    assert np.array_equal(back.history.cost, res.history.cost) and back.message == res.message
    # at dt = 0.05 s (the same 600 steps, so the same compiled rollout) the cost is not resolved:
    # the result says so and tune warns
    with pytest.warns(tuning.IntegrationAccuracyWarning, match="dt/4 check FAILED"):
        res = tune(net, QP, VP, t_final=30.0, dt=0.05, steps=1, bounds=(None, np.inf), progress=False)
    assert res.refinement_ok is False and res.refinement["initial"]["rel_diff"] >= 0.01
    assert "dt/4 check FAILED" in res.message


@pytest.mark.slow
def test_lbfgs_minimises_a_quadratic_exactly_one_evaluation_per_step():
    """tuning.optim.lbfgs driven as tune drives it (update(grad, state, x, value=J) at every evaluated
    point, the move applied whatever it is): on an ill-conditioned quadratic it reaches the closed-form
    minimiser A^-1 b, with the cost never above the anchor's by more than Armijo allows."""
    rng = np.random.default_rng(0)
    Q, _ = np.linalg.qr(rng.normal(size=(6, 6)))
    A = Q @ np.diag([1e-2, 0.1, 0.5, 1.0, 3.0, 10.0]) @ Q.T
    b = A @ rng.uniform(-2.0, 2.0, 6)  # a minimiser within a few log-gain units (steps are capped at 1)
    x_star = np.linalg.solve(A, b)

    def f(x):
        return 0.5 * x @ A @ x - b @ x, A @ x - b

    opt = tuning.optim.lbfgs(learning_rate=0.2)
    x = {"x": jnp.zeros(6)}
    state = opt.init(x)
    best = np.inf
    for _ in range(60):
        J, g = f(np.asarray(x["x"]))
        best = min(best, J)
        u, state = opt.update({"x": jnp.asarray(g)}, state, x, value=J)
        x = {"x": x["x"] + u["x"]}
    assert np.allclose(np.asarray(state.anchor_x), x_star, rtol=0, atol=1e-8)
    assert best == pytest.approx(-0.5 * b @ x_star, rel=1e-12)


@pytest.mark.slow
def test_tune_lbfgs_bounds_checkpoint_resume_and_progress(tmp_path):
    """tune(optimizer="lbfgs") on the paper run's problem: the cost drops (below iRprop-'s after the
    same 8 steps to 0.5%: both near the interior minimum), every iterate inside its box, and an
    interrupted run resumes bit-identically."""
    net = SC.network("artificial_spring")
    kw = paper(steps=8, rollout=Rollout(refine=False), optimizer="lbfgs", effort_weight=1e-3)  # (issue 26's old default)
    ref = tune(net, QP, VP, **kw)
    rprop = tune(net, QP, VP, **dict(kw, optimizer=None))
    assert ref.final_cost < 0.7 * ref.initial_cost, (ref.initial_cost, ref.final_cost)
    assert abs(ref.final_cost - rprop.final_cost) < 5e-3 * rprop.final_cost, (ref.final_cost, rprop.final_cost)
    assert ref.options["optimizer"] == "default(lbfgs, learning_rate=0.2)"
    for k, (lo, hi) in ref.bounds.items():
        assert np.all(ref.history.gains[k] > lo) and np.all(ref.history.gains[k] <= hi)
    path = tmp_path / "lbfgs.ckpt.npz"

    _interrupted_run(net, QP, VP, 5, checkpoint=Checkpoint(path, every=2), **kw)
    res = tune(net, QP, VP, checkpoint=path, **kw)
    assert res.options["resumed_from"] == 5
    assert np.array_equal(res.history.cost, ref.history.cost)
    for k in ref.gains:
        assert np.array_equal(res.gains[k], ref.gains[k])


def test_grad_matches_finite_differences_slotine_li():
    check_gradients_and_shrinking(SC.network("slotine_li_sync"), Q0, V0, SMALL, seed=2)


@pytest.mark.slow
def test_forward_and_reverse_mode_gradients_agree_and_auto_picks_by_size():
    """grad_mode: forward mode (jax.jacfwd, what "auto" uses for <= 4 scalar gains: cheaper to
    compile) and reverse mode give the same gradient to round-off; per-agent gains (6 x 3) go to
    reverse mode under "auto"; an unknown mode is refused before any rollout."""
    from tuning.compiled import use_forward

    net = SC.network("slotine_li_sync")
    kw = dict(SMALL, effort_weight=0.05, tau0=10.0)
    Jf, gf = tuning.cost_and_grad(net, Q0, V0, **kw, grad_mode="forward")
    Jr, gr = tuning.cost_and_grad(net, Q0, V0, **kw, grad_mode="reverse")
    assert Jf == pytest.approx(Jr, rel=1e-14)
    for k in gr:
        np.testing.assert_allclose(gf[k], gr[k], rtol=1e-11, atol=1e-14 * Jr, err_msg=k)
    gains = net.controller.gains
    assert use_forward("auto", gains)
    assert not use_forward("auto", {k: np.full(6, float(np.mean(v))) for k, v in gains.items()})
    with pytest.raises(ValueError, match="grad_mode must be one of"):
        tune(net, Q0, V0, **SMALL, optimizer=Optimizer(grad_mode="adjoint"), progress=False)


@pytest.mark.slow
def test_start_design_costs_match_plain_rollouts_and_a_run_resumes_bit_identically(tmp_path):
    """tune(multistart=Multistart(S)): the design (point 0 the network's gains, the rest inside [g0/R, g0 R] and the
    box) costs what tuning.cost gives each point alone, the optimiser starts from the cheapest
    (history row 0), the initial cost stays the network's, and an interrupted run resumes
    bit-identically with its design."""
    net = SC.network("slotine_li_sync")
    kw = dict(SMALL, effort_weight=0.05, rollout=Rollout(tau0=10.0, refine=False), progress=False, optimizer="lbfgs",
              multistart=Multistart(6, start_range=5.0), steps=3)
    ref = tune(net, Q0, V0, **kw)
    d, b = ref.starts, ref.starts["best"]
    assert d["cost"].shape == (6,) and b == int(np.argmin(d["cost"])) and b > 0
    for k, g0 in ref.initial_gains.items():
        lo, hi = ref.bounds[k]
        assert np.array_equal(d["gains"][k][0], g0)
        assert np.all(d["gains"][k] >= g0 / 5.0 * (1 - 1e-12)) and np.all(d["gains"][k] <= g0 * 5.0 * (1 + 1e-12))
        assert np.all(d["gains"][k] > lo) and np.all(d["gains"][k] < hi)
        assert np.array_equal(ref.history.gains[k][0], d["gains"][k][b])
    for j in (0, b):
        alone = float(cost(net.replace(**{k: v[j] for k, v in d["gains"].items()}), Q0, V0, **SMALL, effort_weight=0.05,
                           tau0=10.0))
        assert d["cost"][j] == pytest.approx(alone, rel=1e-12), j
    assert ref.initial_cost == d["cost"][0] and ref.history.cost[0] == pytest.approx(d["cost"][b], rel=1e-12)
    assert ref.final_cost <= d["cost"][b] and f"design point {b} of 6" in ref.message
    assert set(ref.at_bound) == set(ref.gains)
    path = tmp_path / "starts.ckpt.npz"

    _interrupted_run(net, Q0, V0, 1, checkpoint=Checkpoint(path, every=1), **kw)
    res = tune(net, Q0, V0, checkpoint=path, **kw)
    assert res.options["resumed_from"] == 1 and res.options["starts"] == 6
    assert np.array_equal(res.history.cost, ref.history.cost) and np.array_equal(res.starts["cost"], d["cost"])
    back = load(res.save(tmp_path / "starts.npz", scenario=SC.path), net=net)  # the design saved with the result
    assert np.array_equal(back.starts["cost"], d["cost"]) and back.starts["best"] == b and back.warmup is None
    assert all(np.array_equal(back.starts["gains"][k], d["gains"][k]) for k in d["gains"])
    with pytest.raises(ValueError, match="different problem: the options"):
        tune(net, Q0, V0, checkpoint=path, **dict(kw, multistart=Multistart(5, start_range=5.0)))


@pytest.mark.slow
def test_warmup_on_a_shorter_horizon_then_the_full_one_and_resume(tmp_path):
    """tune(warmup=Warmup(horizon, steps)): the warm-up is a tune run on the short horizon (its row 0
    costs tuning.cost there), the main run starts from its best gains (row 0 costs tuning.cost of
    those on t_final), the initial cost stays the network's on t_final, and an interrupted run
    resumes bit-identically from its two checkpoint files; Warmup(batch=) runs the warm-up on a subset."""
    net = SC.network("slotine_li_sync")
    base = dict(SMALL, effort_weight=0.05, tau0=10.0)
    kw = dict(SMALL, effort_weight=0.05, rollout=Rollout(tau0=10.0, refine=False), progress=False, optimizer="lbfgs",
              warmup=Warmup(horizon=0.25, steps=3), steps=2)
    ref = tune(net, Q0, V0, **kw)
    warm = ref.warmup
    assert warm.options["t_final"] == 0.25 and warm.num_steps == 3 and ref.options["warmup_steps"] == 3
    assert warm.history.cost[0] == pytest.approx(float(cost(net, Q0, V0, **dict(base, t_final=0.25))), rel=1e-12)
    assert ref.initial_cost == pytest.approx(float(cost(net, Q0, V0, **base)), rel=1e-12)
    for k in ref.gains:
        assert np.array_equal(ref.history.gains[k][0], warm.gains[k])
    assert ref.history.cost[0] == pytest.approx(float(cost(warm.network, Q0, V0, **base)), rel=1e-12)
    assert warm.final_cost < warm.initial_cost and ref.final_cost <= ref.history.cost[0]
    # Warmup(batch=): the warm-up on a seeded subset of the training batch, the main run on all of it
    sub = tune(net, Q0, V0, **dict(kw, warmup=Warmup(horizon=0.25, steps=3, batch=2), steps=1))
    pick = np.sort(np.random.default_rng(0).choice(len(Q0), 2, replace=False))
    assert sub.warmup.history.cost[0] == pytest.approx(float(cost(net, Q0[pick], V0[pick], **dict(base, t_final=0.25))), rel=1e-12)
    assert sub.options["warmup_batch"] == 2 and sub.initial_cost == pytest.approx(ref.initial_cost, rel=1e-12)
    for bad, what in (({"batch": 5}, r"batch must be an integer in 1..4"),
                      ({"batch": 2, "steps": 0}, r"Warmup\(steps=...\): steps must be an integer >= 1")):
        with pytest.raises(ValueError, match=what):
            tune(net, Q0, V0, **dict(kw, warmup=Warmup(**dict(dict(horizon=0.25, steps=3), **bad))))
    path = tmp_path / "warm.ckpt.npz"

    _interrupted_run(net, Q0, V0, 1, checkpoint=Checkpoint(path, every=1), **kw)
    assert Path(str(path) + ".warmup").exists()
    res = tune(net, Q0, V0, checkpoint=path, **kw)
    assert res.options["resumed_from"] == 1 and np.array_equal(res.history.cost, ref.history.cost)
    assert np.array_equal(res.warmup.history.cost, warm.history.cost)
    back = load(ref.save(tmp_path / "warm.npz", scenario=SC.path), net=net)  # the warm-up saved with its run
    assert np.array_equal(back.warmup.history.cost, warm.history.cost) and back.warmup.options["t_final"] == 0.25
    for k in warm.gains:
        assert np.array_equal(back.warmup.gains[k], warm.gains[k])


@pytest.mark.slow
def test_bounds_respected_and_nonfinite_steps_rejected_halved_recorded_and_stopped():
    net = SC.network("artificial_spring")
    opt = optax.chain(optax.scale_by_sign(), optax.scale(-0.5))  # big steps
    res = tune(net, QP, VP, steps=8, optimizer=opt, bounds=Bounds({"K": (8.0, 14.0), "K_zeta": (1.0, None)}), **paper())
    hi = default_upper(net, PAPER_SHAPE["dt"], QP)
    g = res.history.gains
    assert np.all(g["K"] >= 8.0) and np.all(g["K"] <= 14.0)
    assert np.all(g["K_zeta"] >= 1.0) and np.all(g["K_zeta"] <= hi["K_zeta"])
    assert np.all(g["Pi"] > 0) and np.all(g["Pi"] <= hi["Pi"])
    assert np.max(g["K"]) > 13.9 or np.min(g["K"]) < 8.1  # it did push against a bound
    assert res.bounds["K"][1] == 14.0 and res.bounds["Pi"][1] == pytest.approx(hi["Pi"])
    # non-finite proposals
    opt = optax.chain(optax.scale_by_sign(), optax.scale(-8.0))  # gains x e^8: the rollout diverges
    res = tune(net, QP, VP, steps=4, optimizer=opt, bounds=(None, np.inf), **paper())
    h = res.history
    rejected = ~h.accepted
    assert rejected.sum() >= 1 and np.all(~np.isfinite(h.cost[rejected]))
    assert np.all(np.isfinite(h.cost[h.accepted]))
    # a rejected proposal is never applied: every proposal is the last accepted point plus the
    # (sign) update times the step size in force, which halves at each rejection
    last = {k: np.log(v[0]) for k, v in h.gains.items()}
    for i in range(1, len(h)):
        for k in h.gains:
            assert abs(abs(np.log(h.gains[k][i]) - last[k]) - 8.0 * h.scale[i - 1]) < 1e-9, (i, k)
        assert h.scale[i] == (h.scale[i - 1] if h.accepted[i] else 0.5 * h.scale[i - 1])
        if h.accepted[i]:
            last = {k: np.log(v[i]) for k, v in h.gains.items()}
    assert res.final_cost == np.min(h.cost[h.accepted])
    # too many consecutive failures: stop with a clear message and the best gains so far
    with pytest.warns(RuntimeWarning, match="consecutive steps gave a non-finite cost"):
        res2 = tune(net, QP, VP, steps=10, optimizer=Optimizer(opt, max_failures=1), bounds=(None, np.inf), **paper())
    assert res2.stop_reason == "non-finite" and len(res2.history) == 2
    assert all(np.array_equal(res2.gains[k], res2.initial_gains[k]) for k in res2.gains)


def test_public_cost_is_differentiable_with_traced_controller_construction():
    """jax.grad through a user function that *builds* the law from traced gains and calls
    tuning.cost (construction-time validation lets tracers through), against finite differences,
    for Arcak's law; and shrinking its gains costs more."""
    net = SC.network("arcak")
    cls = type(net.controller)

    def J(lg):
        c = cls(K=jnp.exp(lg["K"]), K_z=jnp.exp(lg["K_z"]), z_d=0.0)
        n2 = npc.Network(net.graph, net.model, c, net.reference)
        return cost(n2, Q0, V0, **SMALL, effort_weight=0.05, tau0=10.0)

    vg = jax.jit(jax.value_and_grad(J))

    def fn(lg):
        val, grad = vg({k: jnp.asarray(v) for k, v in lg.items()})
        return float(val), {k: np.asarray(v) for k, v in grad.items()}

    worst = max(_fd_check(fn, lg) for lg in _random_log_gains(net, np.random.default_rng(7)))
    print(f"\nArcakDiffusive (public route): max relative |AD - FD| = {worst:.2e}")
    paper_gains = {k: np.asarray(v) for k, v in net.controller.gains.items()}
    assert fn({k: np.log(0.1 * v) for k, v in paper_gains.items()})[0] > fn({k: np.log(v) for k, v in paper_gains.items()})[0]


def test_checkpoint_resume_is_bit_identical_and_other_problems_are_refused(tmp_path, capsys):
    net = SC.network("artificial_spring")
    kw = paper(steps=10, rollout=Rollout(refine=False))
    ref = tune(net, QP, VP, **kw)

    path = tmp_path / "run.ckpt.npz"

    _interrupted_run(net, QP, VP, 7, checkpoint=Checkpoint(path, every=5), **kw)
    assert path.exists() and not Path(str(path) + ".tmp").exists()
    assert "state saved to" in capsys.readouterr().err
    with np.load(path) as z:
        assert z["hist/step"].shape == (8,)  # steps 0..7 were saved on Ctrl-C
    res = tune(net, QP, VP, checkpoint=path, **kw)
    assert res.options["resumed_from"] == 7
    for field in ("cost", "grad_norm", "accepted", "scale", "step"):
        assert np.array_equal(getattr(res.history, field), getattr(ref.history, field), equal_nan=True), field
    for k in ref.gains:
        assert np.array_equal(res.gains[k], ref.gains[k])
        assert np.array_equal(res.history.gains[k], ref.history.gains[k])
    assert res.final_cost == ref.final_cost
    # the finished checkpoint resumes to the same result without new steps
    again = tune(net, QP, VP, checkpoint=path, **kw)
    assert np.array_equal(again.history.cost, ref.history.cost)
    # a different problem is refused, naming what changed
    with pytest.raises(ValueError, match="different problem: q0/v0/zeta0 changed"):
        tune(net, QP * 0.5, VP, checkpoint=path, **kw)
    with pytest.raises(ValueError, match="different problem: the options"):
        tune(net, QP, VP, checkpoint=path, **dict(kw, effort_weight=2e-3))
    with pytest.raises(ValueError, match="different problem: the network"):
        tune(net.replace(K=11.0), QP, VP, checkpoint=path, **kw)
    (tmp_path / "junk.npz").write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="could not be read"):
        tune(net, QP, VP, checkpoint=tmp_path / "junk.npz", **kw)


@pytest.mark.slow
def test_tracking_storage_and_callable_objectives_match_their_formulas():
    net = SC.network("backstepping_sync")
    tau0 = 7.0
    ev = tuning.objectives.evaluate(net, Q0, V0, **SMALL, objective="tracking", effort_weight=0.1, tau0=tau0)
    tr = ev.trajectory
    t, q, v, tau = (np.asarray(x) for x in (tr.t, tr.q, tr.v, tr.tau))
    assert q.shape == (4, 101, 6, 1) and np.all(np.asarray(tr.status) == 0)
    e = ((q - 0.36) ** 2).sum((-2, -1)) + (v**2).sum((-2, -1))
    T = SMALL["t_final"]
    want_obj = np.trapezoid(e, t, axis=-1).mean() / T
    want_eff = 0.1 * np.trapezoid((tau**2).sum((-2, -1)), t, axis=-1).mean() / T / tau0**2
    np.testing.assert_allclose(float(ev.objective), want_obj, rtol=1e-12)
    np.testing.assert_allclose(float(ev.effort), want_eff, rtol=1e-12)
    np.testing.assert_allclose(float(ev.cost), want_obj + want_eff, rtol=1e-12)

    # the storage objectives against dense numpy: Prop. 2's S = 1/2 q~'A q~ + 1/2 s'M s, s = v + A q~
    # (unit masses, q_d' = 0), A = Pi + B Delta B', weighed by the reference gains (Pi = 3.5, Delta = 1)
    # for "storage" and by the network's own (here other: Pi = 7, Delta = 2) for "storage_own"
    own = net.replace(Pi=7.0, Delta=2.0)
    L = np.asarray(SC.graph.incidence()) @ np.asarray(SC.graph.incidence()).T
    for objective, (Pi, Delta) in (("storage", (3.5, 1.0)), ("storage_own", (7.0, 2.0))):
        ev = tuning.objectives.evaluate(own, Q0, V0, **SMALL, objective=objective, effort_weight=0.0, tau0=tau0)
        t, qt, v = np.asarray(ev.trajectory.t), np.asarray(ev.trajectory.q)[..., 0] - 0.36, np.asarray(ev.trajectory.v)[..., 0]
        A = Pi * np.eye(6) + Delta * L
        s = v + qt @ A.T
        S = 0.5 * np.einsum("bti,ij,btj->bt", qt, A, qt) + 0.5 * (s**2).sum(-1)
        want = (np.trapezoid(S / S[:, :1], t, axis=-1) / T).mean()
        np.testing.assert_allclose(float(ev.objective), want, rtol=1e-12, err_msg=objective)

    def final_spread(traj):  # a user objective: one value per sample
        return jnp.ptp(traj.q[:, -1], axis=(-2, -1))

    Jc = float(cost(net, Q0, V0, **SMALL, objective=final_spread, effort_weight=0.0))
    np.testing.assert_allclose(Jc, np.ptp(q[:, -1], axis=(-2, -1)).mean(), rtol=1e-12)


def test_theta_map_positive_inside_bounds_and_invertible():
    rng = np.random.default_rng(0)
    jmap = jax.jit(theta_to_gain)
    for low, high in [(0.0, np.inf), (0.5, np.inf), (0.0, 40.0), (0.5, 40.0)]:
        lo, hi = np.full(50, low), np.full(50, high)
        g = np.exp(rng.uniform(np.log(max(low, 1e-2)) + 0.1, np.log(min(high, 1e2)) - 0.1, 50))
        theta = gain_to_theta(g, lo, hi)
        back, dg = theta_to_gain_np(theta, lo, hi)
        np.testing.assert_allclose(back, g, rtol=1e-12)
        # the jnp map (for users who differentiate through it) agrees with the numpy one
        np.testing.assert_allclose(np.asarray(jmap(jnp.asarray(theta), jnp.asarray(lo), jnp.asarray(hi))), g, rtol=1e-12)
        # extreme parameters stay positive, finite and inside the closed box
        ge, dge = theta_to_gain_np(np.array([-1e4, -50.0, 0.0, 50.0, 1e4]), lo[:5], hi[:5])
        assert np.all(ge > 0) and np.all(ge >= low) and np.all(ge <= high) and np.all(np.isfinite(ge))
        assert np.all(np.isfinite(dge))
        h = 1e-6
        fd = (theta_to_gain_np(theta + h, lo, hi)[0] - theta_to_gain_np(theta - h, lo, hi)[0]) / (2 * h)
        np.testing.assert_allclose(dg, fd, rtol=1e-6)


# the adaptive laws' rule bounds their non-adaptive part only: the adaptation's own rate (Gamma Y'Y) is
# not in the estimate yet (a known gap: docs/TUNING.md), so they are not held to it here
@pytest.mark.parametrize("law", [name for name, cls in LAWS.items() if not cls.has_agent_state])
def test_default_bounds_rule_bounds_the_jacobian_rate(law):
    """The rule's rate estimate bounds the closed loop's Jacobian eigenvalues (netpbc.stability),
    and on the default box dt * estimate <= margin, far inside RK4's region."""
    from netpbc.simulation import prepare_state
    from netpbc.stability import max_stable_dt

    net = SC.network(law) if law in SC.laws else npc.Network(SC.graph, SC.model, LAWS[law](), SC.reference)
    dt = 5e-3
    hi = default_upper(net, dt, Q0)
    rng = np.random.default_rng(1)
    for trial in range(4):
        u = np.ones(len(hi)) if trial == 0 else rng.uniform(0.02, 1.0, len(hi))
        g = {k: 0.999 * hi[k] * u[i] for i, k in enumerate(hi)}
        n2 = net.replace(**g)
        x0, _ = prepare_state(n2, Q0, V0, None)
        limit, rate = max_stable_dt(n2, x0)
        est = fastest_rate_estimate(n2, Q0)
        assert rate <= est * (1 + 1e-9), (g, rate, est)
        assert dt * est <= tuning.bounds.RATE_MARGIN * (1 + 1e-9)
        assert dt <= limit / 5  # "well inside": at least 5x below RK4's stability limit


def test_bounds_errors_name_the_gain_value_and_fix():
    net = SC.network("artificial_spring")
    with pytest.raises(ValueError, match=r"K = 12 starts outside its bounds \(20, 30\)"):
        tuning.resolve_bounds(net, ("K",), {"K": (20.0, 30.0)}, 5e-3)
    with pytest.raises(ValueError, match="Pi = 3.5 starts outside its bounds.*default dt rule"):
        tuning.resolve_bounds(net, ("Pi",), None, 0.2)  # the default rule at a huge dt
    with pytest.raises(ValueError, match="low must be finite and >= 0"):
        tuning.resolve_bounds(net, ("K",), (-1.0, None), 5e-3)
    with pytest.raises(ValueError, match="not tuned"):
        tuning.resolve_bounds(net, ("K",), {"Pi": (1, 2)}, 5e-3)


def test_errors_are_raised_before_tracing():
    net = SC.network("artificial_spring")
    before = tuning.trace_count()
    cases = [
        (dict(params=("Delta",)), "has no such gain; tunable gains are"),
        (dict(params=("zeta_d",)), "a set point"),
        (dict(objective="energy"), "objective = 'energy' is not available"),
        (dict(effort_weight=-1.0), "effort_weight must be finite and >= 0"),
        (dict(rollout=lambda: Rollout(tau0=0.0)), "tau0 must be a positive"),
        (dict(steps=-3), "steps must be an integer >= 0"),
        (dict(t_final=0.5, dt=0.3), "not a whole number of steps"),
        (dict(optimizer="adam"), "method must be an optax GradientTransformation"),
        (dict(optimizer=lambda: Optimizer("lbfgs", minibatch=2)), "optimizer='lbfgs' needs exact full-batch costs"),
        (dict(optimizer=lambda: Optimizer(minibatch=99)), "minibatch must be an integer in 1..4"),
        (dict(heldout=Q0), "heldout must be a pair"),
        (dict(multistart=lambda: Multistart(0)), "starts must be an integer >= 1"),
        (dict(multistart=lambda: Multistart(4, start_range=1.0)), "start_range must be a finite number > 1"),
        (dict(warmup=lambda: Warmup(None, 5)), "horizon must be a time in"),
        (dict(warmup=lambda: Warmup(0.5, 5)), "horizon must be a time in"),
        (dict(warmup=lambda: Warmup(0.0123, 5)), "not a whole number of steps"),
        (dict(warmup=lambda: Warmup(0.25, -1)), "steps must be an integer >= 1"),
        (dict(multistart=(4, 2.0)), r"multistart must be a tuning.Multistart\(...\) or None"),
    ]
    for kw, msg in cases:
        opts = dict(SMALL, progress=False)
        with pytest.raises(ValueError, match=msg):  # the option objects are built (and checked) inside
            opts.update({k: v() if callable(v) else v for k, v in kw.items()})
            tune(net, Q0, V0, **opts)
    with pytest.raises(ValueError, match=r"q0 has shape \(4, 6\); expected \(B, N, n\).*trailing axis"):
        tune(net, Q0[..., 0], V0[..., 0], **SMALL)
    q, v = Q0.copy(), V0.copy()
    q[1], v[1] = float(SC.reference.value), 0.0
    with pytest.raises(ValueError, match="sample 1 of q0/v0 starts at the equilibrium"):
        cost(net, q, v, **SMALL, tau0=1.0)
    with pytest.raises(ValueError, match="sample 1 of q0/v0 starts at the equilibrium"):
        tune(net, q, v, **SMALL)

    class NoReference(type(net.controller)):  # a law without reference gains: no reference metric
        reference_gains = {}

    with pytest.raises(ValueError, match=r"NoReference.reference_gains gives no value for .*objective='storage_own'"):
        cost(net.replace(controller=NoReference()), Q0, V0, **SMALL, tau0=1.0)
    assert tuning.trace_count() == before  # errors are raised before the compiled rollout is traced


@pytest.mark.parametrize("build, msg", [
    (lambda: Optimizer("adam"), r"Optimizer\(method=...\): method must be an optax GradientTransformation.*'adam'"),
    (lambda: Optimizer(object()), r"Optimizer\(method=...\).*got object"),
    (lambda: Optimizer(learning_rate=0.0), r"Optimizer\(learning_rate=...\): learning_rate must be a positive finite number.*got 0.0"),
    (lambda: Optimizer(minibatch=0), r"Optimizer\(minibatch=...\): minibatch must be an integer >= 1.*got 0"),
    (lambda: Optimizer(max_failures=0), r"Optimizer\(max_failures=...\): max_failures must be an integer >= 1, got 0"),
    (lambda: Optimizer(grad_mode="adjoint"), r"Optimizer\(grad_mode=...\): grad_mode must be one of .*'adjoint'"),
    (lambda: Optimizer(seed=1.5), r"Optimizer\(seed=...\): seed must be an integer, got 1.5"),
    (lambda: Optimizer(callback=3), r"Optimizer\(callback=...\): callback must be callable.*got 3"),
    (lambda: Bounds([1.0, 2.0, 3.0]), r"Bounds\(limits=...\): limits must be None, a pair.*got \[1.0, 2.0, 3.0\]"),
    (lambda: Bounds(margin=3.0), r"Bounds\(margin=...\): margin must be in \(0, 2.785\).*got 3.0"),
    (lambda: Checkpoint(""), r"Checkpoint\(path=...\): path must be a file path.*got ''"),
    (lambda: Checkpoint("c.npz", every=0), r"Checkpoint\(every=...\): every must be an integer >= 1.*got 0"),
    (lambda: Rollout(save_every=0), r"Rollout\(save_every=...\): save_every must be an integer >= 1, got 0"),
    (lambda: Rollout(tau0=-1.0), r"Rollout\(tau0=...\): tau0 must be a positive finite number.*got -1.0"),
    (lambda: Rollout(tau0=np.ones(2)), r"Rollout\(tau0=...\): tau0 must be a positive finite number"),
    (lambda: Rollout(refine="yes"), r"Rollout\(refine=...\): refine must be True or False, got 'yes'"),
    (lambda: Rollout(refine_rtol=0.0), r"Rollout\(refine_rtol=...\): refine_rtol must be a positive finite number.*got 0.0"),
    (lambda: tuning.Robust(None), r"Robust\(draws=...\): draws is None"),
    (lambda: tuning.Robust({"m": np.ones(3)}, risk="median"), r"Robust\(risk=...\): risk = 'median' is not available"),
    (lambda: tuning.Robust({"m": np.ones(3)}, risk="cvar", alpha=1.5), r"Robust\(alpha=...\): alpha = 1.5"),
    (lambda: tuning.Robust({"m": np.ones(3)}, apply_draw=1), r"Robust\(apply_draw=...\): apply_draw must be a callable"),
    (lambda: Multistart(0), r"Multistart\(starts=...\): starts must be an integer >= 1.*got 0"),
    (lambda: Multistart(True), r"Multistart\(starts=...\): starts must be an integer >= 1.*got True"),
    (lambda: Multistart(4, start_range=np.inf), r"Multistart\(start_range=...\): start_range must be a finite number > 1.*got inf"),
    (lambda: Warmup(-0.5, 3), r"Warmup\(horizon=...\): the horizon must be a time in \(0, t_final\) s, got -0.5"),
    (lambda: Warmup(0.25, 0), r"Warmup\(steps=...\): steps must be an integer >= 1 \(pass warmup=None.*got 0"),
    (lambda: Warmup(0.25, 3, batch=0), r"Warmup\(batch=...\): batch must be an integer >= 1.*got 0"),
])
def test_option_objects_reject_bad_values_when_built(build, msg):
    """Every option object of tune checks its values when built (the message names the object, the
    argument, the value and the fix), so a bad option never reaches a rollout."""
    before = tuning.trace_count()
    with pytest.raises(ValueError, match=msg):
        build()
    assert tuning.trace_count() == before


def test_tuning_table_in_scenarios(tmp_path):
    p = tmp_path / "s.toml"
    p.write_text(PAPER.read_text() + '\n[tuning]\nlaw = "backstepping_sync"\nsteps = 7\ndt = 1e-3\n')
    opts = tuning.run.options(load_scenario(p))
    assert opts["law"] == "backstepping_sync" and opts["steps"] == 7 and opts["dt"] == 1e-3 and opts["batch"] == 64
    assert tuning.run.options(load_scenario(p), steps=3)["steps"] == 3
    p.write_text(PAPER.read_text() + "\n[tuning]\nstep = 7\n")
    with pytest.raises(ScenarioError, match="tuning.step"):
        load_scenario(p)
    p.write_text(PAPER.read_text() + '\n[tuning]\nlaw = "nope"\n')
    with pytest.raises(ScenarioError, match="no such law"):
        tuning.run.options(load_scenario(p))
