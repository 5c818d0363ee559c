"""Issue 14: tuning that finds a real optimum.

* every law's tuning cost depends on every gain it tunes (Cor. 1 through its cascade storage,
  checked against a dense numpy evaluation), and the tuned gains track held-out initial conditions
  at least as well as the paper's gains over 5x the training horizon, for the four paper laws and
  ``PassiveOutputSync``;
* ``TuneResult.at_bound`` against the bounds; ``tune`` refuses a cost without a minimiser and
  warns where the minimum is the box;
* the tuning figure.

Small problems (the paper's ring of six point masses, 4 + 4 initial conditions, 100 RK4 steps);
one module-scoped tuning run per law, shared by the tests.
"""

from __future__ import annotations

import warnings
from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pytest

import netpbc as npc
import tuning
from netpbc.controllers import LAWS
from netpbc.models import PointMass
from netpbc.scenario import load as load_scenario

ROOT = Path(__file__).resolve().parent.parent
SC = load_scenario(ROOT / "examples" / "paper_section5.toml")
SHAPE = dict(t_final=0.5, dt=5e-3)
NO_REFINE = tuning.Rollout(refine=False)
Q0, V0 = SC.initial_state(num=4, seed=11)
QH, VH = SC.initial_state(num=4, seed=1011)
QD = 0.36
OLD_WEIGHT = 1e-3  # the effort weight these tests were written for (tune's default before issue 26)
LAW_NAMES = ["arcak", "artificial_spring", "slotine_li_sync", "backstepping_sync", "passive_output_sync"]


def network(law: str) -> npc.Network:
    if law in SC.laws:
        return SC.network(law)
    return SC.network("slotine_li_sync").replace(controller=LAWS[law]())


@pytest.fixture(scope="module")
def tuned():
    """``{law: (net, TuneResult)}``, tuned lazily (each law compiles its own rollout)."""
    cache = {}

    def get(law):
        if law not in cache:
            net = network(law)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", tuning.IntegrationAccuracyWarning)
                res = tuning.tune(net, Q0, V0, **SHAPE, steps=20, progress=False, rollout=NO_REFINE, heldout=(QH, VH),
                                  effort_weight=OLD_WEIGHT)
            cache[law] = (net, res)
        return cache[law]

    return get


def tracking_errors(law: str, net: npc.Network, horizon: float):
    """``(mean_b (1/T) int |e|^2 dt, max_b |(e, e')(T)|)`` on the held-out batch, ``e`` the law's goal:
    ``q - q_d`` (tracking laws) or the disagreement ``q - mean_i q`` (Arcak's law synchronises
    velocities and relative positions, not absolute ones)."""
    traj = npc.simulate(net, QH, VH, dt=SHAPE["dt"], t_final=horizon, check_dt="off")
    q, v = np.asarray(traj.q), np.asarray(traj.v)
    if law == "arcak":
        e, ev = q - q.mean(-2, keepdims=True), v
    else:
        e, ev = q - QD, v
    sq = (e**2).sum((-2, -1))
    t = np.asarray(traj.t)
    integral = np.trapezoid(sq, t, axis=-1) / horizon
    final = np.sqrt((e[:, -1] ** 2 + ev[:, -1] ** 2).sum((-2, -1)))
    return float(integral.mean()), float(final.max())


@pytest.mark.parametrize("law", LAW_NAMES)
@pytest.mark.slow
def test_cost_depends_on_every_gain_and_tuned_gains_track_heldout_over_5x_horizon(law, tuned):
    net, res = tuned(law)
    # the storage objective alone (no effort term) moves with every tunable gain
    J, g = tuning.cost_and_grad(net, Q0, V0, **SHAPE, effort_weight=0.0, tau0=res.tau0)
    for k in net.controller.tunable_gains:
        assert abs(float(np.sum(g[k]))) > 1e-3 * J, (law, k, g[k], J)
    assert res.heldout_final_cost < res.heldout_initial_cost
    horizon = 5 * SHAPE["t_final"]
    paper_int, paper_fin = tracking_errors(law, net, horizon)
    tuned_int, tuned_fin = tracking_errors(law, res.network, horizon)
    print(f"\n{law}: tuned {res!r}; held-out over {horizon} s: mean int|e|^2/T {paper_int:.4g} -> {tuned_int:.4g}, "
          f"max |e(T)| {paper_fin:.3g} -> {tuned_fin:.3g}")
    assert tuned_int <= paper_int
    assert tuned_fin <= max(paper_fin, 1e-10)


def test_cor1_cascade_storage_against_dense_numpy():
    """``SlotineLiSync.tuning_storage`` = 1/2 q~^T A q~ + c 1/2 s^T M s, ``c = 1/min K``, ``A`` from the
    dense incidence matrix, ``s = v - q_d' + A q~``; zero at the equilibrium; ``storage`` unchanged."""
    rng = np.random.default_rng(0)
    N, n = 6, 1
    Pi, Delta, K = rng.uniform(1, 4, N), rng.uniform(0.5, 2, N), rng.uniform(5, 15, N)
    masses = rng.uniform(0.5, 2.0, N)
    graph = SC.graph
    net = npc.Network(graph, PointMass(mass=masses, dim=n), LAWS["slotine_li_sync"](Pi=Pi, Delta=Delta, K=K), QD)
    q, v = rng.normal(size=(3, N, n)), rng.normal(size=(3, N, n))
    B = np.asarray(graph.incidence())
    A = np.diag(Pi) + B @ np.diag(Delta) @ B.T
    qt = q[..., 0] - QD
    s = v[..., 0] + qt @ A.T
    c = 1.0 / K.min()
    V_ref = 0.5 * np.einsum("bi,ij,bj->b", qt, A, qt) + c * 0.5 * (masses * s**2).sum(-1)
    S_ref = 0.5 * (masses * s**2).sum(-1)
    x = lambda a: np.moveaxis(a, 0, -1)  # noqa: E731  (B, N, n) -> (N, n, B)
    ctrl = net.controller
    V = np.asarray(ctrl.tuning_storage(net, 0.0, x(q), x(v), None))
    S = np.asarray(ctrl.storage(net, 0.0, x(q), x(v), None))
    np.testing.assert_allclose(V, V_ref, rtol=1e-13)
    np.testing.assert_allclose(S, S_ref, rtol=1e-13)
    eq = ctrl.equilibrium(net, 0.0)
    assert float(ctrl.tuning_storage(net, 0.0, eq.q, eq.v, None)[0]) == 0.0
    # Prop. 2 keeps its own storage (37), which already holds q~; Cor. 1 with passive output feedback
    # uses the cascade storage, Prop. 2's with backstepping=True
    for law, kw, expect in (("backstepping_sync", {}, "storage"), ("passive_output_sync", {}, "cascade"),
                            ("passive_output_sync", {"backstepping": True}, "storage")):
        c2 = LAWS[law](Pi=Pi, Delta=Delta, K=K, **kw)
        n2 = net.replace(controller=c2)
        got = np.asarray(c2.tuning_storage(n2, 0.0, x(q), x(v), None))
        want = V_ref if expect == "cascade" else np.asarray(c2.storage(n2, 0.0, x(q), x(v), None))
        np.testing.assert_allclose(got, want, rtol=1e-13)
        assert c2.has_own_tuning_storage() == (law == "passive_output_sync")


def test_at_bound_and_message(tuned):
    """Prop. 1's K and K_zeta end on the step-size rule's upper bound on this problem; ``at_bound``
    says so per gain (independently: within 0.1% of the bound), and so do the message and the CLI report."""
    from tuning.cli import gain_report

    net, res = tuned("artificial_spring")
    flags = res.at_bound
    assert set(flags) == set(res.gains)
    seen_upper = False
    for k, g in res.gains.items():
        lo, hi = res.bounds[k]
        upper = np.isclose(g, hi, rtol=1e-3, atol=0)
        lower = (np.asarray(lo) > 0) & np.isclose(g, lo, rtol=1e-3, atol=0)
        np.testing.assert_array_equal(flags[k] == "upper", upper)
        np.testing.assert_array_equal(flags[k] == "lower", lower)
        np.testing.assert_array_equal(flags[k] == "", ~(upper | lower))
        seen_upper |= bool(np.any(upper))
    assert seen_upper, res.gains  # this problem's optimum is on the box: the test is about reporting it
    names = [k for k, f in flags.items() if np.any(f == "upper")]
    for k in names:
        assert f"{k} (upper)" in res.message
    report = gain_report(res)
    assert report.count("ON ITS UPPER BOUND") == len(names)


def test_bound_flags_lower_and_per_agent():
    g = {"K": np.array([1.0, 2.0, 5.0]), "Pi": np.asarray(3.0)}
    box = {"K": (np.array([1.0, 0.5, 0.0]), np.array([10.0, 10.0, 5.0])), "Pi": (np.asarray(0.0), np.asarray(np.inf))}
    f = tuning.result.bound_flags(g, box)
    assert list(f["K"]) == ["lower", "", "upper"] and str(f["Pi"]) == ""
    assert tuning.result.describe_bounds(f) == "K (lower, 1 of 3 entries), K (upper, 1 of 3 entries)"


def test_no_minimiser_refused_before_tracing_and_box_minimum_warned(tuned):
    net, res = tuned("artificial_spring")  # compiled on this shape already
    before = tuning.trace_count(), npc.trace_count()
    with pytest.raises(ValueError, match=r"effort_weight = 0 .* no minimiser"):
        tuning.tune(net, Q0, V0, **SHAPE, effort_weight=0.0, bounds={"K": (None, np.inf)}, steps=5, progress=False)
    assert (tuning.trace_count(), npc.trace_count()) == before
    with pytest.warns(tuning.BoundWarning, match="upper bounds"):
        r = tuning.tune(net, Q0, V0, **SHAPE, effort_weight=0.0, steps=0, progress=False, rollout=NO_REFINE)
    assert r.num_steps == 0
    with warnings.catch_warnings():  # a positive weight or a user objective: no warning
        warnings.simplefilter("error", tuning.BoundWarning)
        tuning.tune(net, Q0, V0, **SHAPE, steps=0, progress=False, rollout=NO_REFINE)


@pytest.mark.slow
def test_tuning_figure(tuned, tmp_path):
    """tuning.png: S/S(0) on a log axis before and after, torques with units, gains against bounds."""
    from tuning.plotting import plot_tuning

    net, res = tuned("artificial_spring")
    kw = dict(dt=SHAPE["dt"], t_final=SHAPE["t_final"], check_dt="off")
    before, after = npc.simulate(net, QH, VH, **kw), npc.simulate(res.network, QH, VH, **kw)
    fig = plot_tuning(res, before, after, units="m", torque_units="N", initial_network=net)
    titles = {ax.get_title(): ax for ax in fig.axes}
    decay = titles["storage decay (held-out samples)"]
    assert decay.get_yscale() == "log" and decay.get_ylabel() == "$S(t)/S(0)$"
    lines = [ln for ln in decay.get_lines() if ln.get_label().endswith("(median, range)")]
    assert len(lines) == 2
    # the decay the storage objective integrates: S weighed by the reference gains (tuning.objectives.metric_network)
    ref = tuning.objectives.reference_network(res.network)
    batch_last = lambda a, i: None if a is None else jnp.moveaxis(jnp.asarray(a)[:, i], 0, -1)  # noqa: E731
    S = np.stack([np.asarray(ref.controller.storage(ref, after.t[i], batch_last(after.q, i), batch_last(after.v, i),
                                                    batch_last(after.zeta, i))) for i in range(len(after.t))], 1)
    np.testing.assert_allclose(lines[1].get_ydata(), np.median(S / S[:, :1], 0), rtol=1e-12)
    assert not np.allclose(S, np.asarray(after.storage))  # (not the tuned gains' own S)
    assert titles["torques (held-out samples)"].get_ylabel().endswith("[N]")
    gains_axes = [ax for ax in fig.axes if ax.get_ylabel().split(" [")[0] in res.gains]  # a linear panel per gain
    assert [t.get_text() for ax in gains_axes for t in ax.get_xticklabels()] == list(res.gains)
    fig.savefig(tmp_path / "tuning.png", dpi=60)
    assert (tmp_path / "tuning.png").stat().st_size > 5_000


# ---------------------------------------------------------------------- robust tuning (item 3)
@pytest.mark.slow
def test_robust_cost_gradient_risk_and_heldout_draws(tuned, tmp_path):
    """Model draws (per-agent masses +-30% plus a payload up to 0.5 kg): the CVaR cost is the mean of
    the worst ceil(alpha D) per-draw costs, each the nominal cost of that draw's network; its gradient
    equals central differences; tuning on it lowers the risk on held-out draws; a checkpoint of other
    draws is refused."""
    net, res = tuned("artificial_spring")
    N = net.num_agents
    dr = tuning.sample_models(net.model, N, 4, seed=0, scale={"m": 0.3}, add={"m": (0.0, 0.5)})
    m = np.asarray(dr.m)
    assert m.shape == (4, N) and m.min() >= 0.7 and m.max() <= 1.3 + 0.5 and np.ptp(m) > 0.1
    kw = dict(**SHAPE, tau0=res.tau0, draws=dr, risk="cvar", alpha=0.5)
    J, g = tuning.cost_and_grad(net, Q0, V0, **kw)
    per_draw = [tuning.cost_and_grad(net.replace(model=PointMass(mass=m[d])), Q0, V0, **SHAPE, tau0=res.tau0)[0]
                for d in range(4)]
    assert J == pytest.approx(np.mean(np.sort(per_draw)[-2:]), rel=1e-12)
    h = 1e-5
    for k, gk in g.items():
        up, dn = (tuning.cost_and_grad(net.replace(**{k: net.controller.gains[k] * np.exp(s * h)}), Q0, V0, **kw)[0]
                  for s in (1, -1))
        fd = (up - dn) / (2 * h)
        assert float(gk) == pytest.approx(fd, rel=1e-6, abs=1e-9 * J), (k, gk, fd)
    drh = tuning.sample_models(net.model, N, 4, seed=1, scale={"m": 0.3}, add={"m": (0.0, 0.5)})
    ck = tmp_path / "robust.ckpt.npz"
    r = tuning.tune(net, Q0, V0, **SHAPE, steps=8, progress=False, rollout=NO_REFINE, heldout=(QH, VH),
                    robust=tuning.Robust(dr, risk="cvar", alpha=0.5, heldout_draws=drh), checkpoint=ck)
    hd = r.robust["heldout"]
    print("\nrobust:", r.message)
    assert r.robust["risk"] == "cvar" and r.robust["k"] == 2 and len(r.robust["train"]["final"]) == 4
    assert hd["final_risk"] < hd["initial_risk"] and hd["initial_conditions"] == "heldout"
    assert hd["initial_risk"] == pytest.approx(np.mean(np.sort(hd["initial"])[-2:]), rel=1e-12)
    assert "CVaR_0.5 over 4 model draws" in r.message and "held-out model draws" in r.message
    assert r.final_cost == pytest.approx(np.mean(np.sort(r.robust["train"]["final"])[-2:]), rel=1e-12)
    with pytest.raises(ValueError, match="different problem"):
        tuning.tune(net, Q0, V0, **SHAPE, steps=8, progress=False, rollout=NO_REFINE,
                    robust=tuning.Robust(drh, risk="cvar", alpha=0.5), checkpoint=ck)
    with pytest.raises(ValueError, match="risk = 'median'"):
        tuning.cost_and_grad(net, Q0, V0, **SHAPE, draws=dr, risk="median")
    with pytest.raises(ValueError, match="alpha"):
        tuning.cost_and_grad(net, Q0, V0, **SHAPE, draws=dr, risk="cvar", alpha=0.0)
    with pytest.raises(ValueError, match="no parameter 'mass'"):
        tuning.sample_models(net.model, N, 4, scale={"mass": 0.1})


# ---------------------------------------------------------------------- nonlinear agents (item 4)
ARM_SHAPE = dict(t_final=0.1, dt=1e-3)  # the default bounds need dt <~ 1e-3 for K = 12 on these light wrists


def _fd_log_gains(net, q0, v0, kw, h=1e-4, rtol=1e-6):
    """The tuning cost's gradient w.r.t. the log-gains against central differences (h = 1e-4:
    truncation ~1e-8 relative)."""
    J, g = tuning.cost_and_grad(net, q0, v0, **kw)
    for k, gk in g.items():
        up, dn = (tuning.cost_and_grad(net.replace(**{k: net.controller.gains[k] * np.exp(s * h)}), q0, v0, **kw)[0]
                  for s in (1, -1))
        fd = (up - dn) / (2 * h)
        assert float(gk) == pytest.approx(fd, rel=rtol, abs=1e-8 * J), (k, float(gk), fd)
    return J, g


@pytest.mark.slow
def test_two_link_arm_ring_gradient_and_tuning():
    """A ring of six unequal two-link arms (Spong's closed form, examples/arms_ring.toml) under Cor. 1,
    whose cascade storage goes through M(q): the gradient equals central differences at the file's
    gains and at gains x1.5, and a few tuning steps lower the cost."""
    sc = load_scenario(ROOT / "examples" / "arms_ring.toml")
    net = sc.network("slotine_li_sync")
    q0, v0 = sc.initial_state(num=2, seed=5)
    kw = dict(**ARM_SHAPE, effort_weight=0.05, tau0=10.0)
    for factor in (1.0, 1.5):
        _fd_log_gains(net.replace(**{k: factor * v for k, v in net.controller.gains.items()}), q0, v0, kw)
    r = tuning.tune(net, q0, v0, t_final=kw["t_final"], dt=kw["dt"], effort_weight=kw["effort_weight"], steps=4,
                    progress=False, rollout=tuning.Rollout(tau0=kw["tau0"], refine=False))
    assert r.final_cost < r.initial_cost


@pytest.mark.slow
def test_mjcf_arm_ring_gradient():
    """A ring of three MJCF two-link arms (examples/two_link_arm.xml, the tree backend) under Prop. 2:
    the gradient of the tuning cost equals central differences (every gain, distinct initial
    positions so that Delta acts): the suite's check of reverse mode through the MJCF tree kernel
    (jit(grad) of a rollout; tests/test_pure.py checks the other models and batch sizes). Small: the
    MJCF reverse-mode rollout is the slowest to compile."""
    from netpbc.models import from_mjcf

    sc = load_scenario(ROOT / "examples" / "mjcf_ring.toml")
    net = sc.network().replace(graph=npc.Graph.ring(3), model=from_mjcf(ROOT / "examples" / "two_link_arm.xml"))
    q0 = np.array([[[0.3, -0.2], [-0.4, 0.5], [0.1, 0.2]]])
    v0 = np.array([[[0.2, 0.0], [-0.1, 0.3], [0.0, -0.2]]])
    J, g = _fd_log_gains(net, q0, v0, dict(t_final=0.05, dt=1e-3, effort_weight=0.05, tau0=10.0))
    assert all(abs(float(v)) > 1e-6 * J for v in g.values())


@pytest.mark.slow
def test_per_agent_gains_do_not_collapse_in_the_reference_metric():
    """Per-agent gains (a Pi, K, Delta per agent, unequal masses): in the tuned gains' own metric
    (``objective="storage_own"``) the cost is minimised by shrinking some agents' Pi and Delta towards
    zero, which removes their position error from ``V`` (``V(0)`` is then their velocity error); the
    default ``"storage"`` weighs ``V`` by the reference gains, so no gain collapses and every agent
    tracks the held-out initial conditions over 5T at least as well as under the file's gains."""
    base = network("slotine_li_sync").replace(model=PointMass(mass=jnp.asarray([0.5, 0.8, 1.0, 1.3, 1.7, 2.2]), dim=1))
    net = base.replace(**{k: np.full(6, float(base.controller.gains[k])) for k in ("Pi", "K", "Delta")})
    kw = dict(SHAPE, steps=20, optimizer="lbfgs", progress=False, rollout=NO_REFINE, heldout=(QH, VH),
              effort_weight=OLD_WEIGHT)
    shrink = {}
    for objective in ("storage", "storage_own"):
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always", tuning.BoundWarning)
            res = tuning.tune(net, Q0, V0, objective=objective, **kw)
        shrink[objective] = min(float(np.min(res.gains[k] / res.initial_gains[k])) for k in res.gains)
        # a gain without a lower bound that vanished (< 1e-3 of its start) is reported on its lower bound, 0
        vanished = {k: res.gains[k] < 1e-3 * res.initial_gains[k] for k in res.gains}
        for k in res.gains:
            assert np.array_equal(res.at_bound[k] == "lower", vanished[k]), (objective, k, res.at_bound[k])
        warned = any(issubclass(w.category, tuning.BoundWarning) and "no minimiser along them" in str(w.message) for w in caught)
        assert warned == (objective == "storage_own") == any(v.any() for v in vanished.values()), (objective, res.message)
        if objective == "storage":
            traj0, traj1 = (npc.simulate(n, QH, VH, dt=SHAPE["dt"], t_final=5 * SHAPE["t_final"], check_dt="off")
                            for n in (net, res.network))
            err = [np.trapezoid(((np.asarray(tr.q) - QD) ** 2).sum(-1), np.asarray(tr.t), axis=1).mean(0) for tr in (traj0, traj1)]
            print(f"\nper-agent Cor. 1 ({res!r}): mean int |q - q_d|^2 per agent over 5T {err[0]} -> {err[1]}")
            assert np.all(err[1] <= err[0]), err
    print(f"smallest gain ratio tuned/initial: {shrink}")
    assert shrink["storage"] > np.exp(-1.0) and shrink["storage_own"] < np.exp(-3.0), shrink
