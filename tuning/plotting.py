"""The tuning figure: what changed. Cost per step, the gains against their bounds, ``S/S(0)``
before and after (log axis), positions and torques before and after on held-out samples."""

from __future__ import annotations

import numpy as np

from netpbc.plotting import _plt, crop_time, dof_units, law_title, plot_agent_positions, plot_reference, torque_unit


def _decay(net, traj, metric: str = "reference") -> np.ndarray:
    """``S(t)/S(0)`` per sample ``(B, T)`` of the law's tuning storage in ``metric``'s gains (what the
    storage objective integrates: :func:`tuning.objectives.tuning_storage`)."""
    from .objectives import tuning_storage

    S = np.asarray(tuning_storage(net, traj, metric), dtype=float).reshape(-1, np.shape(traj.t)[0])
    with np.errstate(divide="ignore", invalid="ignore"):
        return S / S[:, :1]


def _entries(result, k):
    """Gain ``k``'s tuned, initial, lower and upper values, flattened ``(m,)`` each, and its bound flags."""
    shape = np.shape(result.gains[k])
    flat = lambda x: np.broadcast_to(np.asarray(x, dtype=float), shape).reshape(-1)  # noqa: E731
    lo, hi = (flat(b) for b in result.bounds[k])
    return flat(result.gains[k]), flat(result.initial_gains[k]), lo, hi, np.asarray(result.at_bound[k]).reshape(-1)


def plot_gains_vs_bounds(ax, result, model=None) -> list:
    """Each tuned gain (entry) before (open) and after (filled) against its box ``[low, high]``, on
    linear axes: one sub-panel per gain (its own scale and SI unit, :func:`netpbc.plotting.gain_unit`)
    in ``ax``'s cell, the box a grey bar, its bounds black lines (a lower bound of 0 drawn at 0; an
    infinite bound not drawn); entries that ended on a bound (:attr:`TuneResult.at_bound`) in red,
    and the legend names "tuned, on a bound" only when one is. Returns the sub-panels' axes.

    Args:
        ax: the axes whose place the panels take (removed; it needs a subplot spec when several
            gains are tuned, as ``plt.subplots`` axes have).
        result: a :class:`tuning.TuneResult`.
        model: the agent model for the units (default ``result.network.model``).
    """
    from matplotlib.lines import Line2D

    from netpbc.plotting import gain_unit

    model = result.network.model if model is None else model
    names = list(result.gains)
    if len(names) > 1:
        spec = ax.get_subplotspec()
        if spec is None:
            raise ValueError("plot_gains_vs_bounds(ax, ...): ax needs a subplot spec (plt.subplots / fig.add_subplot) "
                             "to hold one panel per gain.")
        fig = ax.figure
        ax.remove()
        gs = spec.subgridspec(1, len(names), wspace=0.08)
        axs = [fig.add_subplot(gs[0, j]) for j in range(len(names))]
    else:
        axs = [ax]
    for k, a in zip(names, axs):
        g, g0, lo, hi, f = _entries(result, k)
        x = np.arange(g.size)
        vals = np.concatenate([g, g0, lo[np.isfinite(lo)], hi[np.isfinite(hi)]])
        top = np.where(np.isfinite(hi), hi, vals.max() * 1.25)
        bottom = np.where(np.isfinite(lo), lo, min(0.0, vals.min()))
        for xi, b, tp in zip(x, bottom, top):
            a.plot([xi, xi], [b, tp], color="0.8", lw=8, solid_capstyle="butt", zorder=1)
        for side, v in (("lower", lo), ("upper", hi)):
            for xi, y in zip(x[np.isfinite(v)], v[np.isfinite(v)]):
                a.plot([xi - 0.3, xi + 0.3], [y, y], "k-", lw=1.4, zorder=2, label="bounds", gid=f"{side} bound")
        a.plot(x, g0, "o", mfc="none", mec="C0", ms=7, zorder=3, ls="none", label="initial")
        on = f != ""
        a.plot(x[~on], g[~on], "o", color="C2", ms=6, zorder=4, ls="none", label="tuned")
        if on.any():
            a.plot(x[on], g[on], "o", color="C3", ms=6, zorder=4, ls="none", label="tuned, on a bound")
            for xi, y, side in zip(x[on], g[on], f[on]):
                a.annotate(side, (xi, y), textcoords="offset points", xytext=(5, 4), fontsize=7, color="C3")
        a.set_yscale("linear")
        span = float(top.max() - bottom.min()) or 1.0
        a.set_ylim(float(bottom.min()) - 0.05 * span, float(top.max()) + 0.05 * span)
        a.set_xticks(x, [k] if g.size == 1 else [f"{k}[{i + 1}]" for i in x], rotation=45 if g.size > 6 else 0, fontsize=8)
        a.set_xlim(-0.7, g.size - 0.3)
        unit = gain_unit(k, model)
        a.set_ylabel(f"{k} [{unit}]" if unit else k, fontsize=9, labelpad=1)
        a.tick_params(axis="y", labelsize=8, pad=1)
        a.grid(alpha=0.3, axis="y")
    axs[0].set_title("gains against their bounds (linear axes)", loc="left")
    seen = {}
    for a in axs:
        for h, lab in zip(*a.get_legend_handles_labels()):
            seen.setdefault(lab, h)
    order = [o for o in ("initial", "tuned", "tuned, on a bound", "bounds") if o in seen]
    for a in axs:
        a.set_xlabel(" ", fontsize=14)  # the room the legend takes below the panels
    leg = axs[0].legend([seen[o] for o in order] + [Line2D([], [], color="0.8", lw=8)], order + ["box"], fontsize=7,
                        loc="upper left", bbox_to_anchor=(0.0, -0.09), ncol=len(order) + 1, frameon=False,
                        handlelength=1.5, columnspacing=1.0)
    leg.set_in_layout(False)
    return axs


def _cost_axis(ax, values) -> None:
    """Log axis for a cost spanning more than a decade, linear (readable ticks) otherwise."""
    v = np.asarray(values, dtype=float)
    v = v[np.isfinite(v) & (v > 0)]
    if v.size and v.max() / v.min() > 10:
        ax.set_yscale("log")
    else:
        ax.set_yscale("linear")
        ax.ticklabel_format(axis="y", style="sci", scilimits=(-3, 4), useMathText=True)


def plot_tuning(result, before=None, after=None, dof: int = 0, units: str | None = None, title: str | None = None,
                torque_units: str | None = None, initial_network=None, t_max="auto"):
    """The tuning figure.

    Top row: training cost per step (log axis when it spans more than a decade, else linear;
    rejected steps marked), the gains against their bounds on linear axes with their units
    (:func:`plot_gains_vs_bounds`), and ``S(t)/S(0)`` of the law's tuning storage before
    and after (log axis; median and range over the held-out samples). Bottom row (when the
    trajectories are given): ``q_i(t)`` of the first held-out sample before and after (``q_d``
    dashed on top; the time axis cropped to the transient of either), and
    ``|tau(t)|`` (RMS over agents and dofs; median and range over the samples) and the largest
    ``|tau_ik(t)|`` (dotted) before and after, with the run's torque limit (dashed) if it had one.

    Args:
        result: a :class:`tuning.TuneResult`.
        before, after: batched trajectories ``(B, T, ...)`` of the initial and the tuned network
            (held-out initial conditions), or None.
        dof: which degree of freedom to draw (0-based index; labelled from 1).
        units: position unit for the y label (default: the model's, :func:`netpbc.plotting.dof_units`).
        title: figure title (default: the law and the tuned gains).
        torque_units: torque unit for the y label (default: the model's, ``"N"`` for slides and
            point masses, ``"N m"`` for hinges).
        initial_network: the network with the initial gains (for ``S/S(0)`` of ``before``;
            default ``result.network`` with ``result.initial_gains``).
        t_max: the positions' time axis end, as in :func:`netpbc.plotting.plot_positions`.
    """
    model = result.network.model
    pos_units = dof_units(model)
    units = pos_units[dof] if units is None else units
    if torque_units is None:
        torque_units = " or ".join(dict.fromkeys(torque_unit(u) for u in pos_units))
    plt = _plt()
    trajs = before is not None and after is not None
    fig, axes = plt.subplots(2 if trajs else 1, 3 if trajs else 2, figsize=(15, 7.0 if trajs else 3.6), squeeze=False,
                             constrained_layout=True)
    h = result.history
    ok = h.accepted
    ax = axes[0, 0]
    ax.plot(h.step[ok], h.cost[ok], "C0.-", lw=1.2, ms=3, label="accepted")
    best = np.minimum.accumulate(np.where(ok, h.cost, np.inf))
    ax.plot(h.step, best, "C2-", lw=1.0, alpha=0.8, label="best so far")
    _cost_axis(ax, np.concatenate([h.cost[ok], [result.heldout_initial_cost or np.nan, result.heldout_final_cost or np.nan]]))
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
    plot_gains_vs_bounds(axes[0, 1], result, model)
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
        t_end = max(crop_time(nw, tr, 0, t_max) for nw, tr in ((net0, before), (result.network, after)))
        dof_name = "" if model.dim == 1 else f", dof {dof + 1}"
        for ax, label, tr in ((axes[1, 0], "initial gains", before), (axes[1, 1], "tuned gains", after)):
            plot_agent_positions(ax, tr, dof, lw=1.2)
            plot_reference(ax, result.network, tr.t, dof)
            ax.set_xlim(float(np.asarray(tr.t)[0]), t_end)
            ax.set_title(f"positions{dof_name}, {label} (held-out sample 0)")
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
            peak = float(np.nanmax(np.abs(tau)))
            ax.plot(t, np.median(rms, 0), color=c, lw=1.5, label=f"{label}: RMS over agents (median, range)")
            ax.plot(t, np.nanmax(np.abs(tau).reshape(tau.shape[0], tau.shape[1], -1), (0, 2)), color=c, lw=0.8, ls=":",
                    label=f"{label}: max $|\\tau_{{ik}}|$, peak {peak:.3g} {torque_units}")
        limit = None if getattr(result, "torque", None) is None or result.torque.get("limit") is None \
            else np.asarray(result.torque["limit"]["limit"], dtype=float)
        if limit is not None:
            ax.axhline(float(limit.min()), color="C3", ls="--", lw=1.0,
                       label=f"torque limit {limit.min():.3g} {torque_units}" + ("" if np.all(limit == limit.min())
                                                                                  else " (smallest)"))
            ax.set_ylim(0.0, max(ax.get_ylim()[1], 1.1 * float(limit.min())))  # the limit clear of the frame
        ax.set_xlim(float(t[0]), t_end)
        ax.set_xlabel("time $t$ [s]")
        ax.set_ylabel(f"torque $|\\tau|$ [{torque_units}]")
        ax.set_title("torques (held-out samples)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    gains = ", ".join(f"{k}={float(np.mean(v)):.3g}" for k, v in result.gains.items())
    fig.suptitle(title or f"{law_title(result.network)}: tuned {gains}")
    return fig
