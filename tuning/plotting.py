"""The tuning figure: what changed. Cost per step, the gains against their bounds, ``S/S(0)``
before and after (log axis), positions and torques before and after on held-out samples."""

from __future__ import annotations

import numpy as np

from netpbc.plotting import _plt, law_title, plot_agent_positions


def _decay(net, traj, metric: str = "reference") -> np.ndarray:
    """``S(t)/S(0)`` per sample ``(B, T)`` of the law's tuning storage in ``metric``'s gains (what the
    storage objective integrates: :func:`tuning.objectives.tuning_storage`)."""
    from .objectives import tuning_storage

    S = np.asarray(tuning_storage(net, traj, metric), dtype=float).reshape(-1, np.shape(traj.t)[0])
    with np.errstate(divide="ignore", invalid="ignore"):
        return S / S[:, :1]


def plot_gains_vs_bounds(ax, result) -> None:
    """Each tuned gain (entry) before (open) and after (filled) against its box ``[low, high]`` (log axis);
    entries that ended on a bound in red (:attr:`TuneResult.at_bound`)."""
    flags = result.at_bound
    x, labels = 0, []
    for k, g in result.gains.items():
        g = np.asarray(g, dtype=float).reshape(-1)
        g0 = np.broadcast_to(np.asarray(result.initial_gains[k], dtype=float), np.shape(result.gains[k])).reshape(-1)
        lo, hi = (np.broadcast_to(np.asarray(b, dtype=float), np.shape(result.gains[k])).reshape(-1) for b in result.bounds[k])
        f = flags[k].reshape(-1)
        for j in range(g.size):
            top = hi[j] if np.isfinite(hi[j]) else max(g[j], g0[j]) * 10
            bottom = lo[j] if lo[j] > 0 else min(g[j], g0[j]) / 10
            ax.plot([x, x], [bottom, top], color="0.75", lw=6, solid_capstyle="butt", zorder=1)
            if np.isfinite(hi[j]):
                ax.plot([x - 0.3, x + 0.3], [hi[j]] * 2, "k-", lw=1.2, zorder=2)
            if lo[j] > 0:
                ax.plot([x - 0.3, x + 0.3], [lo[j]] * 2, "k-", lw=1.2, zorder=2)
            ax.plot(x, g0[j], "o", mfc="none", mec="C0", ms=6, zorder=3)
            on = bool(f[j])
            ax.plot(x, g[j], "o", color="C3" if on else "C2", ms=6, zorder=4)
            if on:
                ax.annotate(f[j], (x, g[j]), textcoords="offset points", xytext=(5, 4), fontsize=7, color="C3")
            labels.append(k if g.size == 1 else f"{k}[{j}]")
            x += 1
    ax.set_yscale("log")
    ax.set_xticks(range(len(labels)), labels, rotation=45 if len(labels) > 6 else 0, fontsize=8)
    ax.set_xlim(-0.7, len(labels) - 0.3)
    ax.plot([], [], "o", mfc="none", mec="C0", label="initial")
    ax.plot([], [], "o", color="C2", label="tuned")
    ax.plot([], [], "o", color="C3", label="tuned, on a bound")
    ax.plot([], [], "-", color="0.75", lw=6, label="box (bars: bounds)")
    ax.set_ylabel("gain value")
    ax.set_title("gains against their bounds")
    ax.grid(alpha=0.3, which="both", axis="y")
    ax.legend(fontsize=7)


def plot_tuning(result, before=None, after=None, dof: int = 0, units: str = "rad or m", title: str | None = None,
                torque_units: str = "N or N m", initial_network=None):
    """The tuning figure.

    Top row: training cost per step (log axis; rejected steps marked), the gains against their
    bounds (:func:`plot_gains_vs_bounds`), and ``S(t)/S(0)`` of the law's tuning storage before
    and after (log axis; median and range over the held-out samples). Bottom row (when the
    trajectories are given): ``q_i(t)`` of the first held-out sample before and after, and
    ``|tau(t)|`` (RMS over agents and dofs; median and range over the samples) before and after.

    Args:
        result: a :class:`tuning.TuneResult`.
        before, after: batched trajectories ``(B, T, ...)`` of the initial and the tuned network
            (held-out initial conditions), or None.
        dof: which degree of freedom to draw.
        units: position units for the y label.
        title: figure title (default: the law and the tuned gains).
        torque_units: torque units for the y label (``"N"`` for point masses, ``"N m"`` for joints).
        initial_network: the network with the initial gains (for ``S/S(0)`` of ``before``;
            default ``result.network`` with ``result.initial_gains``).
    """
    plt = _plt()
    trajs = before is not None and after is not None
    fig, axes = plt.subplots(2 if trajs else 1, 3 if trajs else 2, figsize=(15, 7.0 if trajs else 3.6), squeeze=False,
                             constrained_layout=True)
    h = result.history
    ok = h.accepted
    ax = axes[0, 0]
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
    plot_gains_vs_bounds(axes[0, 1], result)
    if trajs:
        from .objectives import STORAGE_METRIC

        metric = STORAGE_METRIC.get(result.options.get("objective"), "reference")  # the cost's own (a callable's: reference)
        net0 = initial_network if initial_network is not None else result.network.replace(
            **{k: np.asarray(v) for k, v in result.initial_gains.items()})
        ax = axes[0, 2]
        t = np.asarray(before.t)
        for label, nw, tr, c in (("initial gains", net0, before, "C0"), ("tuned gains", result.network, after, "C2")):
            r = _decay(nw, tr, metric)
            med = np.nanmedian(r, 0)
            ax.fill_between(t, np.nanmin(r, 0), np.nanmax(r, 0), color=c, alpha=0.2, lw=0)
            ax.semilogy(t, med, color=c, lw=1.5, label=f"{label} (median, range)")
        ax.set_yscale("log")
        lo = ax.get_ylim()[0]
        ax.set_ylim(max(lo, 1e-16), 2.0)
        ax.set_xlabel("time $t$ [s]")
        ax.set_ylabel("$S(t)/S(0)$")
        ax.set_title("storage decay (held-out samples)")
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=8)
        ylim = None
        for ax, label, tr in ((axes[1, 0], "initial gains", before), (axes[1, 1], "tuned gains", after)):
            plot_agent_positions(ax, tr, dof, lw=1.2)
            ax.set_title(f"positions, {label} (held-out sample)")
            ax.set_xlabel("time $t$ [s]")
            ax.set_ylabel(f"$q_i$ [{units}]")
            ax.grid(alpha=0.3)
            lo, hi = ax.get_ylim()
            ylim = (min(lo, ylim[0]), max(hi, ylim[1])) if ylim else (lo, hi)
        for ax in axes[1, :2]:
            ax.set_ylim(*ylim)
        axes[1, 1].legend(fontsize=8, loc="upper right")
        ax = axes[1, 2]
        for label, tr, c in (("initial gains", before, "C0"), ("tuned gains", after, "C2")):
            tau = np.asarray(tr.tau, dtype=float)
            rms = np.sqrt(np.mean(tau.reshape(tau.shape[0], tau.shape[1], -1) ** 2, -1))  # (B, T)
            ax.fill_between(t, rms.min(0), rms.max(0), color=c, alpha=0.2, lw=0)
            ax.plot(t, np.median(rms, 0), color=c, lw=1.5, label=f"{label} (median, range)")
        ax.set_xlabel("time $t$ [s]")
        ax.set_ylabel(f"RMS torque $|\\tau|$ [{torque_units}]")
        ax.set_title("torques (held-out samples)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    gains = ", ".join(f"{k}={float(np.mean(v)):.3g}" for k, v in result.gains.items())
    fig.suptitle(title or f"{law_title(result.network)}: tuned {gains}")
    return fig
