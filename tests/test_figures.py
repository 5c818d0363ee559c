"""The figures: one panel per law and dof, the sample shown named and drawn, the storage bounds
on top of S, the round-off band, gain sets grouped in the sweep figure, units on every axis;
q_d dashed on top, distinct agent colours (a colour bar beyond 10), the transient cropped, the
torque figure, the tuning figure's linear gain panels with their bounds.

Matplotlib object inspection (axes, lines, labels, data), no pixel comparison.
"""

from pathlib import Path

import equinox as eqx
import matplotlib
import numpy as np
import pandas as pd
import pytest

matplotlib.use("Agg")

import netpbc as npc  # noqa: E402
from netpbc import plotting  # noqa: E402
from netpbc.sweep_cli import gain_columns, plot_sweep  # noqa: E402

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"


@pytest.fixture(scope="module")
def runs():
    """Two laws on 3 planar point masses (n = 2 dofs), a batch of 3 samples, 0.3 s."""
    g = npc.Graph.path(3)
    m = npc.models.PointMass(mass=1.0, dim=2)
    ref = npc.reference.Constant(np.array([0.3, -0.2]))
    rng = np.random.default_rng(0)
    q0, v0 = rng.uniform(-1, 1, (3, 3, 2)), rng.uniform(-0.5, 0.5, (3, 3, 2))
    out = {}
    for c in (npc.controllers.ArtificialSpring(Pi=3.5, K=12.0, K_zeta=5.0, zeta_d=0.0),
              npc.controllers.SlotineLiSync(Pi=3.5, Delta=1.0, K=12.0)):
        net = npc.Network(graph=g, model=m, controller=c, reference=ref)
        traj = npc.simulate(net, q0, v0, t_final=0.3, dt=1e-3, save_every=10)
        out[plotting.law_title(net)] = (net, traj, npc.certify(net, traj))
    return out


def _visible(fig):
    return [ax for ax in fig.axes if ax.get_visible()]


@pytest.mark.slow
def test_positions_one_panel_per_law_and_dof_of_the_named_sample(runs):
    fig = plotting.plot_positions(runs, sample=1)
    axes = _visible(fig)
    assert len(axes) == 2 * 2  # 2 dofs x 2 laws
    assert "sample 1 of 3" in fig._suptitle.get_text() and "all 2 dofs" in fig._suptitle.get_text()
    titles = [ax.get_title() for ax in axes if ax.get_title()]
    assert set(titles) == set(runs)  # the laws head the columns
    for ax in axes:
        assert ax.get_ylabel().endswith("[m]") and "dof" in ax.get_ylabel()
    for ax in fig.axes[-2:]:
        assert ax.get_xlabel() == "time $t$ [s]"
    # rows are dofs, columns laws: panel (dof d, law k) draws q[sample 1, :, i, d] of agent i
    for k, (net, traj, _) in enumerate(runs.values()):
        for d in range(2):
            ax = fig.axes[d * 2 + k]
            agents = [ln for ln in ax.get_lines() if ln.get_label().startswith("$q_{") and "d" not in ln.get_label()]
            assert len(agents) == 3
            for i, ln in enumerate(agents):
                np.testing.assert_array_equal(ln.get_ydata(), np.asarray(traj.q)[1, :, i, d])
            qd = [ln for ln in ax.get_lines() if ln.get_label() == "$q_d$"][0]
            assert np.allclose(qd.get_ydata(), [0.3, -0.2][d])
    plotting._plt().close(fig)


def test_positions_dof_selection_and_bad_arguments(runs):
    fig = plotting.plot_positions(runs, dofs=[1], units="rad")
    axes = _visible(fig)
    assert len(axes) == 2 and all("dof 2" in ax.get_title() for ax in axes)  # index 1, numbered from 1
    assert all(ax.get_ylabel().endswith("[rad]") for ax in axes)
    assert "sample 0 of 3" in fig._suptitle.get_text() and "dofs 2 of 2" in fig._suptitle.get_text()
    plotting._plt().close(fig)
    with pytest.raises(ValueError, match=r"dofs = \[2\].*n = 2"):
        plotting.plot_positions(runs, dofs=[2])
    with pytest.raises(ValueError, match=r"sample = 3.*0\.\.2"):
        plotting.plot_positions(runs, sample=3)
    with pytest.raises(ValueError, match="--dofs"):
        plotting.parse_dofs("0,x")
    assert plotting.parse_dofs("0, 2") == [0, 2] and plotting.select_dofs(3) == [0, 1, 2]


def test_storage_bounds_drawn_dashed_on_top_with_tolerance_and_roundoff_band(runs):
    # sample 2 with its storage pushed to round-off after t = 0.15 s: the band must show
    name = next(iter(runs))
    net, traj, cert = runs[name]
    S = np.asarray(traj.storage).copy()
    S[2, 16:] = S[2, 0] * 1e-24
    fake = eqx.tree_at(lambda t: t.storage, traj, S)
    fig = plotting.plot_storage({name: (net, fake, cert), "other": runs[list(runs)[1]]}, sample=2)
    axes = _visible(fig)
    assert len(axes) == 2 and "sample 2 of 3" in fig._suptitle.get_text()
    for ax in axes:
        assert ax.get_ylabel() == "storage $S(t)$ [J]" and ax.get_yscale() == "log"
    ax = axes[0]
    lines = {ln.get_label(): ln for ln in ax.get_lines()}
    S_line = lines["$S(t)$ (simulated)"]
    shown = np.asarray(S_line.get_ydata(), float)
    np.testing.assert_array_equal(shown, S[2])  # sample 2, above the display clip
    bounds = [ln for lab, ln in lines.items() if "beta" in lab]
    assert len(bounds) == 2  # paper and tight
    for ln in bounds:
        assert ln.get_linestyle() == "--" and ln.get_zorder() > S_line.get_zorder()
        assert ln.get_color() != S_line.get_color()
    tight = next(ln for lab, ln in lines.items() if "tight" in lab)
    t = np.asarray(traj.t)
    np.testing.assert_allclose(tight.get_ydata(), S[2, 0] * np.exp(-float(cert.beta_tight[2]) * t), rtol=1e-14)
    tol = next(ln for lab, ln in lines.items() if lab.startswith("tolerance"))
    assert np.allclose(tol.get_ydata(), cert.rtol * S[2, 0])
    band = [p for p in ax.patches if p.get_label().startswith("round-off")]
    assert len(band) == 1
    lo, hi = band[0].get_y(), band[0].get_y() + band[0].get_height()  # axhspan: a Rectangle in data y
    assert lo == pytest.approx(ax.get_ylim()[0], rel=1e-12)
    assert hi == pytest.approx(S[2, 0] * plotting.ROUNDOFF_FLOOR[True], rel=1e-12)
    # the untouched law's S never reaches round-off: no band there
    assert not [p for p in axes[1].patches if p.get_label().startswith("round-off")]
    plotting._plt().close(fig)


def test_units_of_models():
    assert plotting.dof_units(npc.models.PointMass(dim=3)) == ["m"] * 3
    assert plotting.dof_units(npc.models.TwoLinkArm()) == ["rad", "rad"]
    arm = npc.models.from_mjcf(str(EXAMPLES / "two_link_arm.xml"))
    assert plotting.dof_units(arm) == ["rad", "rad"]
    assert plotting.torque_unit("rad") == "N m" and plotting.torque_unit("m") == "N"
    assert plotting.effort_unit(["rad", "rad"]) == "(N m)$^2$ s" and plotting.effort_unit(["m"]) == "N$^2$ s"


def test_sweep_figure_rows_per_law_colours_per_gain_set():
    rng = np.random.default_rng(1)
    rows = []
    for law in ("artificial_spring", "backstepping_sync"):
        for Pi in (1.0, 3.5):
            for K in (4.0, 12.0, 36.0):
                for _ in range(20):
                    b = 2 * min(Pi, K)
                    rows.append({"law": law, "Pi": Pi, "K": K, "q0[0,0]": rng.uniform(), "status": "ok",
                                 "settling_time": 3.0 / b + rng.uniform(0, 0.1), "effort": K * rng.uniform(1, 2),
                                 "beta_tight": b, "measured_rate": b * rng.uniform(1, 1.2), "certificate_holds": True})
    df = pd.DataFrame(rows)
    df["law"] = pd.Categorical(df["law"], categories=["artificial_spring", "backstepping_sync"])
    assert gain_columns(df) == ["Pi", "K"]
    fig = plot_sweep(df, title="t", law_titles={"artificial_spring": "Prop. 1"}, effort_unit="N$^2$ s")
    axes = _visible(fig)
    assert len(axes) == 2 * 3
    assert axes[0].get_title().startswith("Prop. 1: settling time") and axes[3].get_title().startswith("backstepping_sync")
    assert "20 samples x 6 gain sets x 2 laws" in fig._suptitle.get_text()
    legend = fig.legends[0]
    assert [t.get_text() for t in legend.get_texts()] == [f"Pi={p:.3g}, K={k:.3g}" for p in (1.0, 3.5) for k in (4, 12, 36)]
    # each settling-time histogram of a row holds one gain set's 20 samples
    for r in range(2):
        hist = [p for p in axes[3 * r].patches]
        assert len(hist) == 6
    for ax in axes:
        assert "[" in ax.get_xlabel() and ax.get_ylabel()
    assert axes[1].get_xlabel().endswith("[N$^2$ s]") and axes[2].get_ylabel().endswith("[1/s]")
    assert "holds 120, fails 0" in axes[2].get_title()
    plotting._plt().close(fig)
    # without gain columns: one histogram per row
    one = df[(df["Pi"] == 1.0) & (df["K"] == 4.0)].drop(columns=["Pi", "K"])
    fig = plot_sweep(one)
    assert not fig.legends and len([p for p in fig.axes[0].patches]) == 1
    plotting._plt().close(fig)


# ---------------------------------------------------------------------- synthetic trajectories
def _fake(net, t, q, tau=None):
    """A :class:`netpbc.Trajectory` with the given ``t (T,)``, ``q (..., T, N, n)`` (``v`` its
    finite difference): the figures read only these fields."""
    q = np.asarray(q, dtype=float)
    v = np.gradient(q, t, axis=-3)
    batch = q.shape[:-3]
    return npc.Trajectory(t=np.asarray(t), q=q, v=v, zeta=None, tau=np.zeros_like(q) if tau is None else tau,
                          storage=np.ones(q.shape[:-2]), status=np.zeros(batch, int), failure_time=np.full(batch, np.inf),
                          dt=np.asarray(t[1] - t[0]))


def _decaying(N, n=1, model=None, horizon=10.0):
    """``q_i(t) = q_d + c_i e^{-t}``: the error is within 1 % of its start from ``t = ln 100 = 4.6 s``."""
    model = npc.models.PointMass(dim=n) if model is None else model
    net = npc.Network(graph=npc.Graph.ring(N), model=model, controller=npc.controllers.SlotineLiSync(),
                      reference=npc.reference.Constant(0.36))
    t = np.linspace(0.0, horizon, 501)
    c = np.linspace(-1.0, 1.0, N * n).reshape(N, n) + 0.05
    q = 0.36 + c[None] * np.exp(-t)[:, None, None]
    return net, _fake(net, t, q, tau=-5.0 * (q - 0.36))


def test_ten_agents_distinct_colours_qd_dashed_on_top_and_transient_cropped():
    net, traj = _decaying(10)
    fig = plotting.plot_positions({"law": (net, traj)})
    ax = _visible(fig)[0]
    agents = [ln for ln in ax.get_lines() if ln.get_label().startswith("$q_{") and ln.get_label() != "$q_d$"]
    assert [ln.get_label() for ln in agents] == [f"$q_{{{i}}}$" for i in range(1, 11)]  # numbered from 1
    assert len({matplotlib.colors.to_hex(ln.get_color()) for ln in agents}) == 10
    qd = next(ln for ln in ax.get_lines() if ln.get_label() == "$q_d$")
    assert qd.get_zorder() > max(ln.get_zorder() for ln in agents) and qd.get_linestyle() == "--"
    np.testing.assert_allclose(qd.get_ydata(), 0.36)
    assert ax.get_ylabel() == "$q_i$ [m]" and ax.get_xlabel() == "time $t$ [s]"
    # the transient: the error is within 1 % of its start after ln(100) s; the axis ends a margin later
    lo, hi = ax.get_xlim()
    assert lo == 0.0 and np.log(100) <= hi < 10.0
    assert hi == pytest.approx(plotting.crop_time(net, traj), rel=1e-12)
    assert plotting.settling_time(net, traj) == pytest.approx(np.log(100), abs=0.03)
    tail = [t.get_text() for t in ax.texts if "not shown" in t.get_text()]
    assert len(tail) == 1 and "m" in tail[0]
    plotting._plt().close(fig)
    for t_max, end in ((None, 10.0), (3.0, 3.0)):
        fig = plotting.plot_positions({"law": (net, traj)}, t_max=t_max)
        assert _visible(fig)[0].get_xlim()[1] == pytest.approx(end)
        plotting._plt().close(fig)
    with pytest.raises(ValueError, match="t_max = 'full'"):
        plotting.plot_positions({"law": (net, traj)}, t_max="full")


def test_more_than_ten_agents_get_a_colour_bar():
    net, traj = _decaying(12)
    fig = plotting.plot_positions({"law": (net, traj)})
    ax = _visible(fig)[0]
    cbars = [a for a in fig.axes if a.get_ylabel().startswith("agent")]
    assert len(cbars) == 1 and "1..12" in cbars[0].get_ylabel()
    assert not [ln for ln in ax.get_lines() if ln.get_label().startswith("$q_{") and ln.get_label() != "$q_d$"]
    assert len({matplotlib.colors.to_hex(ln.get_color()) for ln in ax.get_lines()}) == 13  # 12 agents and q_d
    plotting._plt().close(fig)


def test_torque_figure_units_peak_and_limit(runs):
    net, traj, _ = next(iter(runs.values()))
    fig = plotting.plot_torques(net, traj, sample=2, limit=20.0)
    axes = _visible(fig)
    assert len(axes) == 2  # the 2 dofs
    for d, ax in enumerate(axes):
        assert ax.get_ylabel() == f"dof {d + 1}: $\\tau_i$ [N]"
        agents = [ln for ln in ax.get_lines() if ln.get_label().startswith("$\\tau_{")]
        for i, ln in enumerate(agents):
            np.testing.assert_array_equal(ln.get_ydata(), np.asarray(traj.tau)[2, :, i, d])
        peak = np.abs(np.asarray(traj.tau)[2, :, :, d]).max()
        assert f"peak $|\\tau_i|$ = {peak:.3g} N" in ax.get_title()
        lim = [ln for ln in ax.get_lines() if ln.get_linestyle() == ":"]
        assert sorted(float(ln.get_ydata()[0]) for ln in lim) == [-20.0, 20.0]
    plotting._plt().close(fig)
    # joints: N m, and the same figure from a {label: (net, traj)} mapping
    arm, tr = _decaying(2, 2, npc.models.TwoLinkArm())
    fig = plotting.plot_torques({"arm": (arm, tr)})
    assert all(ax.get_ylabel().endswith("[N m]") for ax in _visible(fig))
    plotting._plt().close(fig)
    with pytest.raises(ValueError, match="plot_torques"):
        plotting.plot_torques(net)


def test_gain_units():
    pm, arm = npc.models.PointMass(), npc.models.TwoLinkArm()
    assert plotting.gain_unit("Pi", arm) == "1/s" and plotting.gain_unit("Delta", pm) == "1/s"
    assert plotting.gain_unit("K", pm) == "N s/m" and plotting.gain_unit("K", arm) == "N m s/rad"
    assert plotting.gain_unit("K_z", pm) == "N/m" and plotting.gain_unit("Gamma", arm) == "N m"
    assert plotting.gain_unit("my_gain", pm) == ""


def _tune_result(net, on_bound: bool):
    """A :class:`tuning.TuneResult` by hand (no optimisation): Pi in [0, 66.67], K in [0.5, inf)."""
    from tuning.result import History, TuneResult

    K = np.array([12.0, 20.0, 30.0])
    Pi = 66.67 if on_bound else 4.1
    S = 6
    cost = 0.05 - 0.003 * np.arange(S)  # a cost within one decade: a linear axis
    hist = History(step=np.arange(S), cost=cost, grad_norm=np.ones(S), accepted=np.ones(S, bool), scale=np.ones(S),
                   gains={"Pi": np.full(S, Pi), "K": np.tile(K, (S, 1))})
    return TuneResult(network=net.replace(Pi=Pi, K=K), gains={"Pi": np.asarray(Pi), "K": K},
                      initial_gains={"Pi": np.asarray(3.5), "K": np.full(3, 12.0)}, history=hist,
                      initial_cost=cost[0], final_cost=cost[-1], heldout_initial_cost=cost[0] * 1.02,
                      heldout_final_cost=cost[-1] * 1.01, refinement=None, refinement_ok=None, tau0=1.0,
                      bounds={"Pi": (np.asarray(0.0), np.asarray(66.67)), "K": (np.asarray(0.5), np.asarray(np.inf))},
                      stop_reason="completed", message="", options={"objective": "storage"})


def test_tuning_figure_gains_on_linear_axes_with_bounds_and_units():
    from tuning.plotting import plot_tuning

    net, one = _decaying(3)
    traj = _fake(net, one.t, np.stack([one.q, one.q]), np.stack([one.tau, one.tau]))  # a batch of 2
    for on_bound in (False, True):
        res = _tune_result(net, on_bound)
        fig = plot_tuning(res, traj, traj)
        cost = next(ax for ax in fig.axes if ax.get_title() == "training cost per step")
        assert cost.get_yscale() == "linear"
        fig.canvas.draw()
        lo, hi = cost.get_ylim()
        assert sum(lo <= y <= hi for y in cost.get_yticks()) >= 4  # readable ticks
        gains = {ax.get_ylabel(): ax for ax in fig.axes if ax.get_ylabel().startswith(("Pi", "K"))}
        assert set(gains) == {"Pi [1/s]", "K [N s/m]"}
        for ax in gains.values():
            assert ax.get_yscale() == "linear"
        pi = gains["Pi [1/s]"]
        lower = [ln for ln in pi.get_lines() if ln.get_gid() == "lower bound"]
        upper = [ln for ln in pi.get_lines() if ln.get_gid() == "upper bound"]
        assert len(lower) == 1 and np.all(lower[0].get_ydata() == 0.0)  # a lower bound of 0 drawn at 0
        assert len(upper) == 1 and np.all(upper[0].get_ydata() == 66.67)
        assert pi.get_ylim()[0] < 0.0 < 66.67 < pi.get_ylim()[1]
        k = gains["K [N s/m]"]
        assert not [ln for ln in k.get_lines() if ln.get_gid() == "upper bound"]  # infinite: not drawn
        assert [t.get_text() for t in k.get_xticklabels()] == ["K[1]", "K[2]", "K[3]"]
        legend = [t.get_text() for ax in fig.axes if ax.get_legend() for t in ax.get_legend().get_texts()]
        assert ("tuned, on a bound" in legend) == on_bound
        # positions: q_d dashed above the agents, in the model's unit
        pos = [ax for ax in fig.axes if ax.get_title().startswith("positions")]
        assert len(pos) == 2
        for ax in pos:
            qd = next(ln for ln in ax.get_lines() if ln.get_label() == "$q_d$")
            agents = [ln for ln in ax.get_lines() if ln is not qd]
            assert qd.get_zorder() > max(ln.get_zorder() for ln in agents)
            assert ax.get_ylabel() == "$q_i$ [m]" and ax.get_xlim()[1] < 10.0
        torque = next(ax for ax in fig.axes if ax.get_title().startswith("torques"))
        assert torque.get_ylabel().endswith("[N]")
        plotting._plt().close(fig)
