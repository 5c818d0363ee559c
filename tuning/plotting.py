"""The tuning figure: cost per step, and positions before / after tuning on a held-out sample."""

from __future__ import annotations

import numpy as np

from netpbc.plotting import _plt, law_title, plot_agent_positions


def plot_tuning(result, before=None, after=None, dof: int = 0, units: str = "rad or m", title: str | None = None):
    """Left: training cost per step (log axis; rejected steps marked). Middle / right: ``q_i(t)`` of
    the first sample of ``before`` (initial gains) and ``after`` (tuned gains), when given.

    Args:
        result: a :class:`tuning.TuneResult`.
        before, after: trajectories of the initial and the tuned network (held-out initial conditions).
        dof: which degree of freedom to draw.
        units: position units for the y label.
        title: figure title (default: the law and the tuned gains).
    """
    plt = _plt()
    panels = 1 + (before is not None) + (after is not None)
    fig, axes = plt.subplots(1, panels, figsize=(4.6 * panels, 3.4), squeeze=False, constrained_layout=True)
    axes = axes[0]
    h = result.history
    ok = h.accepted
    ax = axes[0]
    ax.semilogy(h.step[ok], h.cost[ok], "C0.-", lw=1.2, ms=3, label="accepted")
    best = np.minimum.accumulate(np.where(ok, h.cost, np.inf))
    ax.semilogy(h.step, best, "C2-", lw=1.0, alpha=0.8, label="best so far")
    if np.any(~ok):
        y = np.nanmax(h.cost[ok])
        ax.plot(h.step[~ok], np.full(np.sum(~ok), y), "rx", ms=6, label="rejected (non-finite)")
    if result.heldout_initial_cost is not None:
        ax.axhline(result.heldout_initial_cost, color="C1", ls=":", lw=1, label="held-out, initial")
        ax.axhline(result.heldout_final_cost, color="C1", ls="--", lw=1, label="held-out, tuned")
    ax.set_xlabel("optimiser step")
    ax.set_ylabel(f"cost $J$ ({result.options.get('objective', '')}) [dimensionless]")
    ax.set_title("training cost per step")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8)
    ylim = None
    for ax, (label, traj) in zip(axes[1:], [(lab, tr) for lab, tr in (("initial gains", before), ("tuned gains", after)) if tr is not None]):
        plot_agent_positions(ax, traj, dof, lw=1.2)
        ax.set_title(f"positions, {label} (held-out sample)")
        ax.set_xlabel("time $t$ [s]")
        ax.set_ylabel(f"$q_i$ [{units}]")
        ax.grid(alpha=0.3)
        lo, hi = ax.get_ylim()
        ylim = (min(lo, ylim[0]), max(hi, ylim[1])) if ylim else (lo, hi)
    for ax in axes[1:]:
        ax.set_ylim(*ylim)
    if panels > 1:
        axes[-1].legend(fontsize=8, loc="upper right")
    gains = ", ".join(f"{k}={float(np.mean(v)):.3g}" for k, v in result.gains.items())
    fig.suptitle(title or f"{law_title(result.network)}: tuned {gains}")
    return fig
