"""Publication-ready figures of trajectories and certificates (matplotlib, no global state).

Each function takes ``{label: (network, trajectory[, certificate])}`` or single objects, draws
into a new figure, and returns it; :func:`save` writes PNG (and PDF on request).
"""

from __future__ import annotations

from pathlib import Path
from typing import Mapping

import numpy as np



def _plt():
    import matplotlib

    if matplotlib.get_backend().lower() not in ("agg", "pdf", "svg") and not _interactive():
        matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _interactive() -> bool:
    try:
        from IPython import get_ipython

        return get_ipython() is not None
    except Exception:  # noqa: BLE001
        return False


def _grid(k: int):
    cols = 1 if k == 1 else 2
    rows = int(np.ceil(k / cols))
    return rows, cols


def law_title(net) -> str:
    """The paper's name for the network's law (its ``title``, else its class name)."""
    return type(net.controller).title or type(net.controller).__name__


def _first(traj, x):
    """The first sample of a batched field."""
    a = np.asarray(x)
    for _ in range(len(traj.batch_shape)):
        a = a[0]
    return a


def plot_agent_positions(ax, traj, dof: int = 0, lw: float = 1.3) -> np.ndarray:
    """Draw ``q_i(t)`` of every agent (first sample of a batch, dof ``dof``) on ``ax``, one
    viridis colour per agent (legend labels up to 10 agents); returns ``t (T,)`` (s)."""
    t = np.asarray(traj.t)
    q = _first(traj, traj.q)[:, :, dof]
    cmap = _plt().get_cmap("viridis")
    N = q.shape[1]
    for i in range(N):
        ax.plot(t, q[:, i], color=cmap(i / max(N - 1, 1)), lw=lw, label=f"$q_{{{i + 1}}}$" if N <= 10 else None)
    return t


def plot_positions(runs: Mapping, dof: int = 0, units: str = "rad or m", reference: bool = True):
    """``q_i(t)`` for every agent, one panel per law (first sample of a batch).

    Args:
        runs: ``{label: (net, traj, ...)}``.
        dof: which degree of freedom to draw.
        units: position units for the y label.
        reference: overlay ``q_d(t)``.
    """
    plt = _plt()
    rows, cols = _grid(len(runs))
    fig, axes = plt.subplots(rows, cols, figsize=(5.2 * cols, 3.2 * rows), sharex=True, squeeze=False, constrained_layout=True)
    for ax, (label, (net, traj, *_)) in zip(axes.flat, runs.items()):
        t = plot_agent_positions(ax, traj, dof, lw=1.3)
        if reference:
            import jax.numpy as jnp

            qd = np.asarray([np.asarray(net.reference.derivatives(jnp.asarray(tt), net.dim)[0])[dof] for tt in t[:: max(1, len(t) // 400)]])
            ax.plot(t[:: max(1, len(t) // 400)], qd, "k--", lw=1.0, label="$q_d$")
        ax.set_title(law_title(net) if label is None else f"{label}")
        ax.set_ylabel(f"position $q_i$ [{units}]")
        ax.grid(alpha=0.3)
    for ax in axes[-1]:
        ax.set_xlabel("time $t$ [s]")
    for ax in list(axes.flat)[len(runs):]:
        ax.set_visible(False)
    handles, labels = axes.flat[0].get_legend_handles_labels()
    if handles:
        fig.legend(handles, labels, loc="outside right center", fontsize=9)
    fig.suptitle("Positions $q_i(t)$, $i = 1..N$")
    return fig


def plot_storage(runs: Mapping):
    """``S(t)`` on a log axis with ``S(0) e^{-beta t}`` (paper) and ``S(0) e^{-beta* t}`` (tight).

    Args:
        runs: ``{label: (net, traj, certificate)}``.
    """
    plt = _plt()
    rows, cols = _grid(len(runs))
    fig, axes = plt.subplots(rows, cols, figsize=(5.2 * cols, 3.2 * rows), sharex=True, squeeze=False, constrained_layout=True)
    for ax, (label, (net, traj, cert)) in zip(axes.flat, runs.items()):
        t = np.asarray(traj.t)
        S = _first(traj, traj.storage)
        S0 = S[0]
        floor = S0 * 1e-28
        shown = np.where(S > floor, S, np.nan)  # below ~1e-28 S(0) is float64 round-off, not signal
        ax.semilogy(t, shown, color="C0", lw=1.8, label="$S(t)$ (simulated)")
        bp, bt = float(np.ravel(cert.beta_paper)[0]), float(np.ravel(cert.beta_tight)[0])
        if np.isfinite(bp):
            ax.semilogy(t, S0 * np.exp(-bp * t), "C3--", lw=1.2, label=rf"$S(0)e^{{-\beta t}}$, $\beta$ = {bp:.3g}/s (paper)")
        if np.isfinite(bt):
            ax.semilogy(t, S0 * np.exp(-bt * t), "C2:", lw=1.6, label=rf"$S(0)e^{{-\beta^* t}}$, $\beta^*$ = {bt:.3g}/s (tight)")
        ax.set_ylim(max(floor, np.nanmin(shown) * 0.3), S0 * 3)
        ax.set_title(law_title(net) if label is None else f"{label}")
        ax.set_ylabel("storage $S(t)$ (energy units)")
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=8, loc="lower left")
    for ax in axes[-1]:
        ax.set_xlabel("time $t$ [s]")
    for ax in list(axes.flat)[len(runs):]:
        ax.set_visible(False)
    fig.suptitle("Storage function and the certified exponential bounds")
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
