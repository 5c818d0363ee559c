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
    return _sample(traj, x, 0)


# ---------------------------------------------------------------------- samples, dofs, units
def num_samples(traj) -> int:
    """Number of samples in a trajectory (1 for an unbatched run)."""
    return int(np.prod(traj.batch_shape)) if traj.batch_shape else 1


def check_sample(traj, sample: int) -> int:
    """``sample`` as a flat index into the batch of ``traj`` (a trajectory, or the number of samples);
    a ValueError names the argument, the value and the range."""
    B = int(traj) if isinstance(traj, (int, np.integer)) else num_samples(traj)
    if isinstance(sample, bool) or not isinstance(sample, (int, np.integer)) or not -B <= int(sample) < B:
        raise ValueError(f"sample = {sample!r}: expected an integer in 0..{B - 1} (the trajectory has {B} "
                         f"sample{'s' if B != 1 else ''}); pass --sample K / sample=K with K in that range.")
    return int(sample) % B


def _sample(traj, x, sample: int = 0):
    """Sample ``sample`` (flat index over the batch axes) of a batched field ``(..., *rest)``."""
    a = np.asarray(x)
    nb = len(traj.batch_shape)
    if nb == 0:
        return a
    return a.reshape((-1,) + a.shape[nb:])[check_sample(traj, sample)]


def sample_label(traj, sample: int = 0) -> str:
    """``"sample k of B"`` (``"single run"`` for an unbatched trajectory): what a figure shows."""
    B = num_samples(traj)
    return "single run" if not traj.batch_shape else f"sample {check_sample(traj, sample)} of {B}"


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


def dof_units(model) -> list[str]:
    """Position unit of each dof of an agent model: ``"m"`` (point masses, MJCF slides) or ``"rad"``
    (pendulums, arms, MJCF hinges); ``"rad or m"`` where the model does not say."""
    n = int(model.dim)
    name = type(model).__name__
    if name == "PointMass":
        return ["m"] * n
    if name in ("Pendulum", "TwoLinkArm"):
        return ["rad"] * n
    tree = getattr(model, "tree", None)
    hinge = getattr(tree, "hinge", None)
    if hinge is not None and len(hinge) == n:
        return ["rad" if h else "m" for h in hinge]
    mx = getattr(getattr(model, "mjx_model", None), "model", None)
    jt = getattr(mx, "jnt_type", None)
    if jt is not None and len(jt) == n:  # mjtJoint: 2 slide, 3 hinge
        return ["m" if int(t) == 2 else "rad" for t in np.asarray(jt)]
    return ["rad or m"] * n


def torque_unit(position_unit: str) -> str:
    """``"N m"`` for a rotational dof, ``"N"`` for a translational one."""
    return {"rad": "N m", "m": "N"}.get(position_unit, "N m or N")


def effort_unit(units) -> str:
    """Unit of ``int |tau|^2 dt`` over dofs with position ``units``: ``(N m)^2 s``, ``N^2 s`` or both."""
    tu = {torque_unit(u) for u in units}
    if tu == {"N m"}:
        return "(N m)$^2$ s"
    if tu == {"N"}:
        return "N$^2$ s"
    return "(N m)$^2$ s or N$^2$ s"


def _dof_name(net, d: int) -> str:
    names = getattr(net.model, "joint_names", ())
    return f"dof {d}" + (f" ({names[d]})" if len(names) > d and not str(names[d]).startswith("#") else "")


def plot_agent_positions(ax, traj, dof: int = 0, lw: float = 1.3, sample: int = 0) -> np.ndarray:
    """Draw ``q_i(t)`` of every agent (sample ``sample`` of a batch, dof ``dof``) on ``ax``, one
    viridis colour per agent (legend labels up to 10 agents); returns ``t (T,)`` (s)."""
    t = np.asarray(traj.t)
    q = _sample(traj, traj.q, sample)[:, :, dof]
    cmap = _plt().get_cmap("viridis")
    N = q.shape[1]
    for i in range(N):
        ax.plot(t, q[:, i], color=cmap(i / max(N - 1, 1)), lw=lw, label=f"$q_{{{i + 1}}}$" if N <= 10 else None)
    return t


def plot_positions(runs: Mapping, dof: int | None = None, units: str | None = None, reference: bool = True,
                   sample: int = 0, dofs=None):
    """``q_i(t)`` for every agent: one panel per law and per dof, of one sample of the batch.

    With one dof, the laws share a grid of two columns; with several, a row per dof and a column
    per law. The title names the sample shown (``sample k of B``).

    Args:
        runs: ``{label: (net, traj, ...)}`` (every trajectory with the same batch).
        dof: draw this dof only (shorthand for ``dofs=[dof]``).
        units: position unit for every y label (default: per dof from the model, :func:`dof_units`).
        reference: overlay ``q_d(t)``.
        sample: which sample of a batch to draw (flat index over the batch axes).
        dofs: which dofs to draw (default: all ``0..n-1``).
    """
    plt = _plt()
    net0, traj0 = next(iter(runs.values()))[:2]
    n = int(net0.dim)
    chosen = select_dofs(n, dof if dofs is None and dof is not None else dofs)
    what = sample_label(traj0, sample)
    unit = dof_units(net0.model) if units is None else [units] * n
    L, D = len(runs), len(chosen)
    if D == 1:
        rows, cols = _grid(L)
        cells = [(k, 0) for k in range(L)]
    else:
        rows, cols = D, L
        cells = [(k, j) for j in range(D) for k in range(L)]
    fig, axes = plt.subplots(rows, cols, figsize=(5.2 * cols, (3.2 if D == 1 else 2.5) * rows), sharex=True,
                             squeeze=False, constrained_layout=True)
    items = list(runs.items())
    flat = list(axes.flat)
    for ax, (k, j) in zip(flat, cells):
        label, (net, traj, *_) = items[k]
        d = chosen[j]
        t = plot_agent_positions(ax, traj, d, lw=1.3, sample=sample)
        if reference:
            import jax.numpy as jnp

            tt = t[:: max(1, len(t) // 400)]
            qd = np.asarray([np.asarray(net.reference.derivatives(jnp.asarray(x), net.dim)[0])[d] for x in tt])
            ax.plot(tt, qd, "k--", lw=1.0, label="$q_d$")
        name = law_title(net) if label is None else f"{label}"
        if D == 1:
            ax.set_title(name if n == 1 else f"{name}, {_dof_name(net, d)}")
        elif j == 0:
            ax.set_title(name, fontsize=10)
        ax.set_ylabel(f"$q_i$ [{unit[d]}]" if n == 1 else f"{_dof_name(net, d)}: $q_i$ [{unit[d]}]",
                      fontsize=9 if D > 1 else None)
        ax.grid(alpha=0.3)
    for ax in axes[-1]:
        ax.set_xlabel("time $t$ [s]")
    for ax in flat[len(cells):]:
        ax.set_visible(False)
    handles, labels = flat[0].get_legend_handles_labels()
    if handles:
        fig.legend(handles, labels, loc="outside right center", fontsize=9)
    shown = "" if n == 1 else (f"; all {n} dofs" if D == n else f"; dofs {', '.join(map(str, chosen))} of {n}")
    fig.suptitle(f"Positions $q_i(t)$, $i = 1..N${chr(10) if cols == 1 else ' '}({what}{shown})")
    return fig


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
