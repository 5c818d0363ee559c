"""Publication-ready figures of trajectories and certificates (matplotlib, no global state).

Each function takes ``{label: (network, trajectory[, certificate])}`` or single objects, draws
into a new figure, and returns it; :func:`save` writes PNG (and PDF on request).
"""

from __future__ import annotations

from pathlib import Path
from typing import Mapping

import numpy as np

from .figure_base import (  # noqa: F401 (re-exported: the figures' public helpers)
    MAX_LEGEND_AGENTS,
    _interactive,
    _plt,
    _sample,
    agent_colorbar,
    agent_colors,
    check_sample,
    dof_units,
    law_title,
    num_samples,
    reference_path,
    sample_label,
    torque_unit,
)


def _grid(k: int):
    cols = 1 if k == 1 else 2
    rows = int(np.ceil(k / cols))
    return rows, cols


def _first(traj, x):
    """The first sample of a batched field."""
    return _sample(traj, x, 0)


# ---------------------------------------------------------------------- samples, dofs, units
def select_dofs(n: int, dofs=None) -> list[int]:
    """The dofs a figure draws: ``None`` is every dof ``0..n-1``; else a list of distinct indices
    (a ValueError names the argument, the bad value and the range)."""
    if dofs is None:
        return list(range(n))
    if isinstance(dofs, (int, np.integer)):
        dofs = [int(dofs)]
    out = []
    for d in dofs:
        if isinstance(d, bool) or not isinstance(d, (int, np.integer)) or not 0 <= int(d) < n:
            raise ValueError(f"dofs = {list(dofs)!r}: {d!r} is not a dof of this model (it has n = {n}: 0..{n - 1}); "
                             f"pass --dofs 0,1 / dofs=[0, 1] with indices in that range.")
        if int(d) not in out:
            out.append(int(d))
    if not out:
        raise ValueError(f"dofs = {list(dofs)!r}: name at least one dof in 0..{n - 1}.")
    return out


def parse_dofs(text: str | None) -> list[int] | None:
    """``"0,2"`` -> ``[0, 2]`` (``--dofs``); None stays None (every dof)."""
    if text is None:
        return None
    try:
        return [int(s) for s in str(text).split(",") if s.strip()]
    except ValueError:
        raise ValueError(f"--dofs {text!r}: expected comma-separated dof indices such as 0,2") from None


def effort_unit(units) -> str:
    """Unit of ``int |tau|^2 dt`` over dofs with position ``units``: ``(N m)^2 s``, ``N^2 s`` or both."""
    tu = {torque_unit(u) for u in units}
    if tu == {"N m"}:
        return "(N m)$^2$ s"
    if tu == {"N"}:
        return "N$^2$ s"
    return "(N m)$^2$ s or N$^2$ s"


#: what each built-in law's gain multiplies: a rate (1/s), torque per velocity, per position, or a torque
_GAIN_KIND = {"Pi": "rate", "Delta": "rate", "K_zeta": "rate", "K": "damping", "K_z": "stiffness", "Gamma": "torque"}


def gain_unit(name: str, model) -> str:
    """SI unit of a built-in law's gain ``name`` for an agent ``model`` (the laws' docstrings):
    ``Pi``, ``Delta``, ``K_zeta``: ``1/s``; ``K``: ``N m s/rad`` (hinges) or ``N s/m`` (slides);
    ``K_z``: ``N m/rad`` or ``N/m``; ``Gamma``: ``N m`` or ``N``; ``""`` for a gain it does not know."""
    kind = _GAIN_KIND.get(name)
    if kind is None:
        return ""
    if kind == "rate":
        return "1/s"
    units = set(dof_units(model))
    per = {"damping": {"rad": "N m s/rad", "m": "N s/m"}, "stiffness": {"rad": "N m/rad", "m": "N/m"},
           "torque": {"rad": "N m", "m": "N"}}[kind]
    return " or ".join(per[u] for u in ("rad", "m") if u in units) or " or ".join(per.values())


def _dof_name(net, d: int) -> str:
    """``"dof 1 (shoulder)"``: dof ``d`` (0-based index) numbered from 1, with its joint name."""
    names = getattr(net.model, "joint_names", ())
    return f"dof {d + 1}" + (f" ({names[d]})" if len(names) > d and not str(names[d]).startswith("#") else "")


# ---------------------------------------------------------------------- colours, reference, crop
def settling_time(net, traj, sample: int = 0, tol: float = 0.01) -> float:
    """When sample ``sample`` settles (s): the last saved time at which the error ``q_i - q_d`` of
    some agent and dof is farther than ``tol`` times its initial distance from its final value
    (tracking laws: from 0; Arcak's law: from the offset it keeps). ``t[-1]`` when it never settles."""
    t = np.asarray(traj.t)
    e = _sample(traj, traj.q, sample) - reference_path(net, t)[:, None, :]  # (T, N, n)
    d = np.abs(e - e[-1]).max(axis=(1, 2))
    if not np.all(np.isfinite(d)) or d[0] == 0:
        return float(t[-1])
    out = np.nonzero(d > tol * d[0])[0]
    return float(t[min(out[-1] + 1, len(t) - 1)]) if out.size else float(t[0])


def crop_time(net, traj, sample: int = 0, t_max="auto", margin: float = 0.3) -> float:
    """The x limit of a time panel (s): ``t_max`` when a number, the whole horizon for None, and
    for ``"auto"`` the transient: :func:`settling_time` plus ``margin`` of it (at most the horizon)."""
    t = np.asarray(traj.t)
    if t_max is None:
        return float(t[-1])
    if isinstance(t_max, str):
        if t_max != "auto":
            raise ValueError(f"t_max = {t_max!r}: expected 'auto' (the transient), None (the whole horizon) or a time in s.")
        ts = settling_time(net, traj, sample)
        return float(min(t[-1], max(ts * (1 + margin), t[-1] * 0.05)))
    t_max = float(t_max)
    if not t_max > t[0]:
        raise ValueError(f"t_max = {t_max!r}: expected a time after the first saved time {float(t[0]):g} s.")
    return min(t_max, float(t[-1]))


def _summarize_tail(ax, net, traj, sample: int, d: int, t_end: float, unit: str) -> None:
    """Write on ``ax`` what the cropped part holds: the largest ``|q_i - q_d|`` after ``t_end``."""
    t = np.asarray(traj.t)
    if t_end >= t[-1]:
        return
    keep = t > t_end
    e = _sample(traj, traj.q, sample)[keep, :, d] - reference_path(net, t[keep])[:, None, d]
    ax.text(0.98, 0.03, f"$t$ = {t_end:.3g}..{t[-1]:.3g} s (not shown):\nmax $|q_i - q_d|$ = {np.abs(e).max():.2g} {unit}",
            transform=ax.transAxes, ha="right", va="bottom", fontsize=7, color="0.3",
            bbox=dict(boxstyle="round", fc="white", ec="0.8", alpha=0.85))


def plot_agent_positions(ax, traj, dof: int = 0, lw: float = 1.3, sample: int = 0) -> np.ndarray:
    """Draw ``q_i(t)`` of every agent (sample ``sample`` of a batch, dof ``dof``, 0-based) on
    ``ax``: :func:`agent_colors` (legend labels ``q_1..q_N`` up to 10 agents), zorder 2; returns
    ``t (T,)`` (s)."""
    return _plot_agents(ax, traj, traj.q, dof, lw, sample, "q")


def _plot_agents(ax, traj, x, dof, lw, sample, sym) -> np.ndarray:
    t = np.asarray(traj.t)
    y = _sample(traj, x, sample)[:, :, dof]
    N = y.shape[1]
    for i, c in enumerate(agent_colors(N)):
        ax.plot(t, y[:, i], color=c, lw=lw, zorder=2,
                label=f"${sym}_{{{i + 1}}}$" if N <= MAX_LEGEND_AGENTS else None)
    return t


def plot_reference(ax, net, t, dof: int = 0) -> None:
    """``q_d(t)`` of dof ``dof`` dashed black on top of the agents' curves (zorder 3)."""
    tt = np.asarray(t)[:: max(1, len(t) // 400)]
    ax.plot(tt, reference_path(net, tt)[:, dof], color="k", ls=(0, (5, 3)), lw=1.4, zorder=3, label="$q_d$")


def _dofs_shown(n, chosen) -> str:
    if n == 1:
        return ""
    return f"; all {n} dofs" if len(chosen) == n else f"; dofs {', '.join(str(d + 1) for d in chosen)} of {n}"


def _time_panels(runs: Mapping, chosen: list[int], sample: int, draw, what: str) -> object:
    """A panel per law and dof (one dof: the laws on a grid of two columns; several: a row per dof,
    a column per law); ``draw(ax, label, net, traj, d, j)`` fills a panel, here the time labels,
    grid, agents' legend (or colour bar beyond 10 agents) and the title ``what`` are added."""
    plt = _plt()
    net0, traj0 = next(iter(runs.values()))[:2]
    n, L, D = int(net0.dim), len(runs), len(chosen)
    if D == 1:
        rows, cols = _grid(L)
        cells = [(k, 0) for k in range(L)]
    else:
        rows, cols = D, L
        cells = [(k, j) for j in range(D) for k in range(L)]
    fig, axes = plt.subplots(rows, cols, figsize=(5.2 * cols, (3.2 if D == 1 else 2.5) * rows),
                             squeeze=False, constrained_layout=True)
    items, flat = list(runs.items()), list(axes.flat)
    for ax, (k, j) in zip(flat, cells):
        label, (net, traj, *_) = items[k]
        draw(ax, law_title(net) if label is None else f"{label}", net, traj, chosen[j], j)
        ax.grid(alpha=0.3)
        if D == 1 or j == D - 1 or rows == 1:
            ax.set_xlabel("time $t$ [s]")
    for ax in flat[len(cells):]:
        ax.set_visible(False)
    N = int(np.shape(traj0.q)[-2])
    handles, labels = flat[0].get_legend_handles_labels()
    if handles:
        fig.legend(handles, labels, loc="outside right center", fontsize=9)
    agent_colorbar(fig, N)
    fig.suptitle(f"{what}, $i = 1..{N}${chr(10) if cols == 1 else ' '}({sample_label(traj0, sample)}{_dofs_shown(n, chosen)})")
    return fig


def plot_positions(runs: Mapping, dof: int | None = None, units: str | None = None, reference: bool = True,
                   sample: int = 0, dofs=None, t_max="auto"):
    """``q_i(t)`` for every agent: one panel per law and per dof, of one sample of the batch.

    With one dof, the laws share a grid of two columns; with several, a row per dof and a column
    per law. The title names the sample shown (``sample k of B``); agents and dofs are numbered
    from 1 in the labels (``q_1``, ``dof 1``). Up to 10 agents get distinct colours and a legend,
    more a colour map and a colour bar. ``q_d`` is dashed black on top of the curves.

    Args:
        runs: ``{label: (net, traj, ...)}`` (every trajectory with the same batch).
        dof: draw this dof only (0-based index; shorthand for ``dofs=[dof]``).
        units: position unit for every y label (default: per dof from the model, :func:`dof_units`).
        reference: overlay ``q_d(t)``.
        sample: which sample of a batch to draw (flat index over the batch axes).
        dofs: which dofs to draw (0-based indices as in ``q[..., d]``; default: all ``0..n-1``).
        t_max: the time axis' end (s), per law: ``"auto"`` crops to the transient
            (:func:`crop_time`; what is left out is summarized in the panel), None shows the whole
            horizon, a number ends there.
    """
    net0, traj0 = next(iter(runs.values()))[:2]
    n = int(net0.dim)
    chosen = select_dofs(n, dof if dofs is None and dof is not None else dofs)
    check_sample(traj0, sample)
    unit = dof_units(net0.model) if units is None else [units] * n
    D = len(chosen)

    def draw(ax, name, net, traj, d, j):
        t = plot_agent_positions(ax, traj, d, lw=1.3, sample=sample)
        if reference:
            plot_reference(ax, net, t, d)
        t_end = crop_time(net, traj, sample, t_max)
        ax.set_xlim(float(t[0]), t_end)
        _summarize_tail(ax, net, traj, sample, d, t_end, unit[d])
        if D == 1:
            ax.set_title(name if n == 1 else f"{name}, {_dof_name(net, d)}")
        elif j == 0:
            ax.set_title(name, fontsize=10)
        ax.set_ylabel(f"$q_i$ [{unit[d]}]" if n == 1 else f"{_dof_name(net, d)}: $q_i$ [{unit[d]}]",
                      fontsize=9 if D > 1 else None)

    return _time_panels(runs, chosen, sample, draw, "Positions $q_i(t)$")


def plot_torques(runs, traj=None, sample: int = 0, dofs=None, t_max="auto", limit=None):
    """``tau_i(t)`` of every agent: one panel per law and per dof (the layout of
    :func:`plot_positions`), in the dofs' torque units (N m for hinges, N for slides).

    Each panel's title gives the peak ``max_i |tau_i|`` over the whole horizon; a torque
    ``limit`` (same units) is drawn as dotted lines at ``+-limit``.

    Args:
        runs: a network with ``traj`` (``plot_torques(net, traj)``), or ``{label: (net, traj, ...)}``.
        traj: the trajectory when ``runs`` is one network.
        sample: which sample of a batch to draw (flat index over the batch axes).
        dofs: which dofs to draw (0-based indices; default: all).
        t_max: the time axis' end, as in :func:`plot_positions`.
        limit: optional torque limit to draw (scalar, in the dof's torque unit).
    """
    if not isinstance(runs, Mapping):
        if traj is None:
            raise ValueError("plot_torques(net, traj): pass the trajectory with the network, or a {label: (net, traj)} mapping.")
        runs = {None: (runs, traj)}
    net0, traj0 = next(iter(runs.values()))[:2]
    n = int(net0.dim)
    chosen = select_dofs(n, dofs)
    check_sample(traj0, sample)
    unit = [torque_unit(u) for u in dof_units(net0.model)]
    D = len(chosen)

    def draw(ax, name, net, tr, d, j):
        t = _plot_agents(ax, tr, tr.tau, d, 1.2, sample, "\\tau")
        ax.axhline(0.0, color="0.6", lw=0.8, zorder=1)
        if limit is not None:
            for s in (1, -1):
                ax.axhline(s * float(limit), color="C3", ls=":", lw=1.2, zorder=3,
                           label=f"limit $\\pm${float(limit):g} {unit[d]}" if s > 0 else None)
        ax.set_xlim(float(t[0]), crop_time(net, tr, sample, t_max))
        peak = float(np.nanmax(np.abs(_sample(tr, tr.tau, sample)[:, :, d])))
        head = name if n == 1 else f"{name}, {_dof_name(net, d)}"
        ax.set_title(f"{head}\npeak $|\\tau_i|$ = {peak:.3g} {unit[d]}", fontsize=10 if D > 1 else None)
        ax.set_ylabel(f"$\\tau_i$ [{unit[d]}]" if n == 1 else f"{_dof_name(net, d)}: $\\tau_i$ [{unit[d]}]",
                      fontsize=9 if D > 1 else None)

    return _time_panels(runs, chosen, sample, draw, "Torques $\\tau_i(t)$")


ROUNDOFF_FLOOR = {True: 1e-20, False: 1e-8}  #: ``S/S(0)`` below this is round-off (float64, float32)


def _sci(x: float) -> str:
    """``1e-06`` -> ``10^{-6}`` (mathtext)."""
    m, e = f"{x:.0e}".split("e")
    return f"10^{{{int(e)}}}" if m == "1" else f"{m}\\cdot 10^{{{int(e)}}}"


def plot_storage(runs: Mapping, sample: int = 0):
    """``S(t)`` on a log axis with the certified bounds ``S(0) e^{-beta t}`` (paper) and
    ``S(0) e^{-beta* t}`` (tight), one panel per law, for one sample of the batch.

    The bounds are dashed, drawn on top of ``S`` (so a tight bound that ``S`` meets stays
    visible). The shaded band below ``ROUNDOFF_FLOOR S(0)`` (``1e-20`` in float64, ``1e-8`` in
    float32, the floor :func:`netpbc.certify` fits its measured rate above) is round-off and
    integration error: ``S`` flattening there is not a violation. The dotted line at
    ``rtol S(0)`` is the certificate's tolerance: points below it are not tested.

    Args:
        runs: ``{label: (net, traj, certificate)}``.
        sample: which sample of a batch to draw (flat index over the batch axes).
    """
    plt = _plt()
    rows, cols = _grid(len(runs))
    fig, axes = plt.subplots(rows, cols, figsize=(5.2 * cols, 3.2 * rows), sharex=True, squeeze=False, constrained_layout=True)
    what = None
    for ax, (label, (net, traj, cert)) in zip(axes.flat, runs.items()):
        what = sample_label(traj, sample)
        t = np.asarray(traj.t)
        S = _sample(traj, traj.storage, sample)
        S0 = S[0]
        f64 = S.dtype == np.float64
        floor = S0 * ROUNDOFF_FLOOR[f64]
        clip = S0 * (1e-28 if f64 else 1e-12)  # far below the band: only round-off lives there
        shown = np.where(S > clip, S, np.nan)
        ax.semilogy(t, shown, color="C0", lw=2.2, label="$S(t)$ (simulated)", zorder=2)
        bp = float(np.ravel(cert.beta_paper)[check_sample(traj, sample)])
        bt = float(np.ravel(cert.beta_tight)[check_sample(traj, sample)])
        if np.isfinite(bp):
            ax.semilogy(t, S0 * np.exp(-bp * t), color="C3", ls=(0, (6, 3)), lw=1.3, zorder=3,
                        label=rf"$S(0)e^{{-\beta t}}$, $\beta$ = {bp:.3g}/s (paper)")
        if np.isfinite(bt):
            ax.semilogy(t, S0 * np.exp(-bt * t), color="C1", ls=(0, (3, 2)), lw=1.6, zorder=4,
                        label=rf"$S(0)e^{{-\beta^* t}}$, $\beta^*$ = {bt:.3g}/s (tight)")
        lo = max(clip, np.nanmin(shown) * 0.3) if np.any(np.isfinite(shown)) else clip
        lo = min(lo, cert.rtol * S0 * 0.3)
        ax.set_ylim(lo, S0 * 3)
        if floor > lo:  # the band only where S reaches it
            ax.axhspan(lo, floor, color="0.45", alpha=0.2, lw=0, zorder=1,
                       label=f"round-off: $S < {_sci(ROUNDOFF_FLOOR[f64])}\\,S(0)$")
        ax.axhline(cert.rtol * S0, color="0.4", ls=":", lw=1.0, zorder=1,
                   label=f"tolerance rtol $S(0)$, rtol = ${_sci(cert.rtol)}$")
        ax.set_title(law_title(net) if label is None else f"{label}")
        ax.set_ylabel("storage $S(t)$ [J]")
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=7, loc="best")
    for ax in axes[-1]:
        ax.set_xlabel("time $t$ [s]")
    for ax in list(axes.flat)[len(runs):]:
        ax.set_visible(False)
    fig.suptitle(f"Storage $S(t)$ and the certified bounds{chr(10) if cols == 1 else ' '}({what})")
    return fig


def save(fig, path: str | Path, pdf: bool = False, dpi: int = 150) -> list[Path]:
    """Write ``fig`` to ``path`` (PNG) and, with ``pdf=True``, a vector PDF beside it; close it."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=dpi)
    out = [path]
    if pdf:
        fig.savefig(path.with_suffix(".pdf"))
        out.append(path.with_suffix(".pdf"))
    _plt().close(fig)
    return out


def animate(net, traj, path: str | Path, sample: int = 0, **options) -> Path:
    """Write an animation of the network moving (GIF, or MP4 where ffmpeg is installed): see
    :func:`netpbc.animation.animate` for the drawings and ``options``."""
    from .animation import animate as _animate

    return _animate(net, traj, path, sample=sample, **options)
