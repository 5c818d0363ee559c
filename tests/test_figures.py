"""The figures: one panel per law and dof, the sample shown named and drawn, the storage bounds
on top of S, the round-off band, gain sets grouped in the sweep figure, units on every axis.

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
    assert len(axes) == 2 and all("dof 1" in ax.get_title() for ax in axes)
    assert all(ax.get_ylabel().endswith("[rad]") for ax in axes)
    assert "sample 0 of 3" in fig._suptitle.get_text() and "dofs 1 of 2" in fig._suptitle.get_text()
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
