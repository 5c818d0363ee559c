"""The result of :func:`tuning.tune`: :class:`History`, :class:`TuneResult` (which saves itself), :func:`load`.

A result is written through :mod:`netpbc.io`'s primitives (:func:`netpbc.io.write_npz`: one
``.npz`` of plain arrays with a JSON header, never a pickle; :func:`netpbc.io.load` reads it)::

    tuning/history/{step,cost,grad_norm,accepted,scale}, tuning/history/gains/<gain>
    tuning/gains/<gain>, tuning/initial_gains/<gain>, tuning/bounds_low/<gain>, tuning/bounds_high/<gain>
    tuning/starts/{cost,best}, tuning/starts/gains/<gain>      (with a start design)
    tuning/warmup/...                                          (the warm-up's result, the same layout)

and the header's ``"tuning"`` entry holds the costs, options, messages, the robust report and the torque
report (``"torque"``: peak and RMS torque before and after, the limit and whether it holds; JSON).
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from netpbc import io
from netpbc.network import Network

class IntegrationAccuracyWarning(UserWarning):
    """The cost changed by more than ``refine_rtol`` when re-simulated with ``dt/4``."""


class BoundWarning(UserWarning):
    """The cost has no minimiser inside the box (``effort_weight=0``): the tuned gains are the box's corner."""



BOUND_RTOL = 1e-3  #: a gain within this relative distance of a bound counts as on it (``TuneResult.at_bound``)
#: a gain without a lower bound that ends below this fraction of its start counts as on its lower bound, 0
VANISH_RATIO = 1e-3


def bound_flags(gains: dict, box: dict, rtol: float = BOUND_RTOL, initial: dict | None = None) -> dict[str, np.ndarray]:
    """``{gain: array of "lower" / "upper" / ""}`` (the gain's shape): which entries lie on their bound.

    An entry is on a bound when ``|log g - log bound| <= rtol`` (the parametrisation of
    :mod:`tuning.bounds` reaches a bound only asymptotically, so "on" means within ``rtol``).
    With ``initial`` (the starting gains), an entry without a lower bound (``low = 0``: positivity
    only) that ended below :data:`VANISH_RATIO` times its start is on its lower bound, 0: the cost
    fell as the gain vanished.
    """
    out = {}
    for k, g in gains.items():
        g = np.asarray(g, dtype=float)
        lo, hi = (np.broadcast_to(np.asarray(b, dtype=float), g.shape) for b in box[k])
        with np.errstate(divide="ignore", invalid="ignore"):
            at_lo = (lo > 0) & np.isfinite(lo) & (np.abs(np.log(g) - np.log(lo)) <= rtol)
            if initial is not None:
                g0 = np.broadcast_to(np.asarray(initial[k], dtype=float), g.shape)
                at_lo = at_lo | ((lo <= 0) & (g < VANISH_RATIO * g0))
            at_hi = np.isfinite(hi) & (np.abs(np.log(g) - np.log(hi)) <= rtol)
        flags = np.full(g.shape, "", dtype="<U5")
        flags[at_lo] = "lower"
        flags[at_hi] = "upper"
        out[k] = flags
    return out


def describe_bounds(flags: dict[str, np.ndarray]) -> str:
    """``"K (upper), K_zeta (upper)"``, or ``""`` when no gain is on a bound (per-agent gains: how many entries)."""
    parts = []
    for k, f in flags.items():
        for side in ("lower", "upper"):
            m = int(np.sum(f == side))
            if m:
                parts.append(f"{k} ({side}{'' if f.size == 1 else f', {m} of {f.size} entries'})")
    return ", ".join(parts)


def check_minimiser(objective, effort_weight: float, box: dict, params) -> None:
    """Refuse (ValueError) or warn (:class:`BoundWarning`) where the cost has no minimiser.

    With ``effort_weight = 0`` a built-in objective (``"storage"``, ``"tracking"``) only rewards
    faster decay, which larger gains give: the cost decreases towards the gains' upper bounds.
    With an infinite upper bound there is no minimiser at all (refused); with finite ones the
    result is the box's corner, set by the step-size rule, not by the cost (warned).
    """
    if effort_weight > 0 or callable(objective):
        return
    open_ = [k for k in params if not np.all(np.isfinite(np.asarray(box[k][1], dtype=float)))]
    if open_:
        raise ValueError(
            f"effort_weight = 0 with objective = {objective!r} and no upper bound on {open_}: the cost only rewards "
            "faster decay, which larger gains always give, so it has no minimiser (the gains would grow without "
            "limit). Use effort_weight > 0 (e.g. 1e-3) or give every tuned gain a finite upper bound (bounds=...)."
        )
    warnings.warn(
        f"effort_weight = 0 with objective = {objective!r}: the cost only rewards faster decay, so its minimum over the "
        "box is at the gains' upper bounds (the step-size rule), not at a minimiser of the cost. Use effort_weight > 0 "
        "(e.g. 1e-3) for an optimum that trades decay against torque.", BoundWarning, stacklevel=3)



# ---------------------------------------------------------------------- results
@dataclass
class History:
    """Per-step record of a run (row 0: the initial gains).

    Attributes:
        step: ``(S,)`` step index (0 = initial evaluation).
        cost: ``(S,)`` training cost of the evaluated gains (NaN/inf for a rejected step).
        grad_norm: ``(S,)`` norm of the gradient w.r.t. the unconstrained parameters.
        accepted: ``(S,)`` the step was applied (False: non-finite cost or gradient, rejected).
        scale: ``(S,)`` step-size factor in force after the step (halved at each rejection).
        gains: ``{name: (S, *shape)}`` the evaluated gains (for a rejected step: the proposal).
    """

    step: np.ndarray
    cost: np.ndarray
    grad_norm: np.ndarray
    accepted: np.ndarray
    scale: np.ndarray
    gains: dict[str, np.ndarray]

    def __len__(self) -> int:
        return int(self.step.shape[0])

    def __getitem__(self, i: int) -> dict[str, Any]:
        """One step as a dict: ``{"step", "cost", "grad_norm", "accepted", "scale", "gains"}``."""
        return {"step": int(self.step[i]), "cost": float(self.cost[i]), "grad_norm": float(self.grad_norm[i]),
                "accepted": bool(self.accepted[i]), "scale": float(self.scale[i]),
                "gains": {k: v[i] for k, v in self.gains.items()}}

    @property
    def rejected(self) -> int:
        """Number of rejected steps."""
        return int(np.sum(~self.accepted))

    def as_dict(self) -> dict[str, np.ndarray]:
        """Flat ``{column: array}`` (gains as ``gain:<name>``), e.g. for ``pandas.DataFrame``."""
        out = {"step": self.step, "cost": self.cost, "grad_norm": self.grad_norm, "accepted": self.accepted, "scale": self.scale}
        for k, v in self.gains.items():
            out[f"gain:{k}"] = v if v.ndim == 1 else list(v)
        return out

    def __repr__(self) -> str:
        return f"History({len(self)} rows, {self.rejected} rejected, cost {self.cost[0]:.6g} -> {np.nanmin(np.where(self.accepted, self.cost, np.nan)):.6g})"


@dataclass
class TuneResult:
    """What :func:`tune` returns.

    Attributes:
        network: the network with the tuned gains (the best accepted iterate).
        gains: ``{name: array}`` tuned gains.
        initial_gains: ``{name: array}`` the starting gains.
        history: the per-step :class:`History`.
        initial_cost: training cost (the mean over ``q0, v0``) at the initial gains.
        final_cost: the same at the tuned gains.
        heldout_initial_cost: the initial cost on ``heldout`` (None without it).
        heldout_final_cost: the final cost on ``heldout`` (None without it).
        refinement: ``{"initial": {...}, "final": {...}}`` with ``cost_dt``, ``cost_dt4`` and
            ``rel_diff = |J(dt) - J(dt/4)| / |J(dt/4)|``, or None when skipped.
        refinement_ok: every ``rel_diff < refine_rtol`` (None when skipped).
        tau0: the torque normaliser used.
        bounds: ``{name: (low, high)}`` arrays in force.
        at_bound: ``{name: array of "lower" / "upper" / ""}`` (the gain's shape): which tuned
            entries ended on their bound (within ``BOUND_RTOL`` relative), a property.
        stop_reason: ``"completed"``, ``"non-finite"`` (too many rejections), ``"callback"``.
        message: a one-paragraph summary (also ``str(result)``).
        options: the problem's options (horizon, dt, objective, weight, ...).
        robust: with ``draws``: ``{"risk", "alpha", "draws", "k", "train": {"initial", "final"}
            (per-draw costs), "heldout": {"draws", "initial", "final", "initial_risk", "final_risk",
            "initial_conditions"} or None}``; None without draws.
        starts: with ``tune(starts=S > 1)``: ``{"cost": (S,), "gains": {name: (S, *shape)},
            "best": int}``, the design's costs and gains (point 0: the starting gains) and the
            point the optimiser started from (``history`` row 0); None otherwise.
        torque: the torque before and after tuning, over the run's horizon and ``dt``:
            ``{"train": {"initial": e, "final": e}, "heldout": {"initial": e, "final": e} or None,
            "limit": {"limit": (N, n), "mode", "weight", "margin"} or None, "holds": {"train": bool,
            "heldout": bool or None} or None}``, each ``e`` = ``{"peak": max |tau| (N m or N),
            "rms": RMS torque over samples, time, agents and dofs, "peak_entries": (N, n) max |tau|
            per agent and dof}``; ``holds``: every tuned ``peak_entries <= limit``. None in files
            written before it was reported.
        warmup: with ``tune(warmup_steps > 0)``: the warm-up run's own :class:`TuneResult` (on
            ``warmup_horizon``; its ``starts`` hold the design); ``history`` row 0 is its best
            gains on ``t_final``. None otherwise.
    """

    network: Network
    gains: dict[str, np.ndarray]
    initial_gains: dict[str, np.ndarray]
    history: History
    initial_cost: float
    final_cost: float
    heldout_initial_cost: float | None
    heldout_final_cost: float | None
    refinement: dict | None
    refinement_ok: bool | None
    tau0: float
    bounds: dict[str, tuple[np.ndarray, np.ndarray]]
    stop_reason: str
    message: str
    options: dict = field(default_factory=dict)
    robust: dict | None = None
    starts: dict | None = None
    warmup: "TuneResult | None" = None
    torque: dict | None = None

    @property
    def at_bound(self) -> dict[str, np.ndarray]:
        """``{gain: array of "lower" / "upper" / ""}``: which tuned gains (entries) ended on a bound of the box.

        A gain on its upper bound sits where the step-size rule (or ``bounds=``) put the wall, not
        at a minimum of the cost: the cost still decreases there (docs/TUNING.md, "On a bound")."""
        return bound_flags(self.gains, self.bounds, initial=self.initial_gains)

    @property
    def ratio(self) -> float:
        """``final_cost / initial_cost`` on the training batch."""
        return self.final_cost / self.initial_cost

    @property
    def heldout_ratio(self) -> float | None:
        """``heldout_final_cost / heldout_initial_cost`` (None without a held-out batch)."""
        if self.heldout_initial_cost is None:
            return None
        return self.heldout_final_cost / self.heldout_initial_cost

    @property
    def peak_torque(self) -> tuple[float, float] | None:
        """``(before, after)``: the peak ``|tau|`` (N m or N) on the training set (None: not reported)."""
        if self.torque is None:
            return None
        tr = self.torque["train"]
        return tr["initial"]["peak"], tr["final"]["peak"]

    @property
    def torque_ratio(self) -> float | None:
        """Tuned over initial peak torque on the training set (None: not reported)."""
        p = self.peak_torque
        return None if p is None else p[1] / p[0]

    @property
    def torque_limit_holds(self) -> bool | None:
        """The tuned peak torque stays within ``torque_limit`` on the training and (if any) held-out
        sets; None without a limit."""
        holds = None if self.torque is None else self.torque.get("holds")
        if holds is None:
            return None
        return bool(holds["train"]) and holds["heldout"] is not False

    @property
    def num_steps(self) -> int:
        """Steps attempted (accepted + rejected)."""
        return len(self.history) - 1

    def __str__(self) -> str:
        return self.message

    def __repr__(self) -> str:
        g = ", ".join(f"{k}={_fmt_gain(v)}" for k, v in self.gains.items())
        return f"TuneResult({g}; cost {self.initial_cost:.6g} -> {self.final_cost:.6g}, {self.stop_reason})"

    def save(self, path: str | Path, scenario=None, law: str | None = None) -> Path:
        """Write the result to ``path`` (``.npz`` of plain arrays with a JSON header through
        :func:`netpbc.io.write_npz`, layout in the module docstring; never a pickle): gains,
        history, costs, options, the warm-up's result, and, with ``scenario`` (a :class:`~netpbc.scenario.Scenario` or its file), the scenario text, so that
        :func:`load` rebuilds the tuned network from it (``law``: its name in the file)."""
        sc = io.as_scenario(scenario)
        if law is None and sc is not None:
            found = [k for k, c in sc.laws.items() if type(c) is type(self.network.controller)]
            law = found[0] if found else None
        header = {"kind": "tuning", "scenario": io.scenario_header(sc), "laws": {law or "tuned": io.law_header(self.network)},
                  "tuning": _meta(self, law), "units": io.units(self.network.model)}
        return io.write_npz(Path(path), header, _arrays(self))


def load(path: str | Path, net: Network | None = None) -> TuneResult:
    """Read a :class:`TuneResult` written by :meth:`TuneResult.save` (never unpickles).

    Args:
        path: the file.
        net: a network of the same structure; the tuned gains are put into it. Needed when the
            file embeds no scenario (a result saved without ``scenario=``).

    Raises:
        ValueError: the file is not a tuning result (:class:`netpbc.io.ResultFormatError`; an
            older file with a pickled network is refused, with the fix), or it embeds no
            scenario and ``net`` is missing.
    """
    saved = io.load(path)
    if saved.kind != "tuning":
        raise io.ResultFormatError(f"{path} is a {saved.kind} result, not a tuning result; checkpoints are resumed by "
                                   "tune(checkpoint=...).")
    if net is None and not saved.header.get("scenario"):
        raise ValueError(f"{path} embeds no scenario to rebuild the network from; pass load(path, net=<network>) "
                         "(or save with TuneResult.save(path, scenario=...)).")
    net = saved.network() if net is None else net
    return _from_file(saved.header["tuning"], saved.arrays, "tuning/", net)


def _fmt_gain(v) -> str:
    a = np.asarray(v)
    return f"{float(a):.4g}" if a.size == 1 else f"<{a.shape} {a.min():.3g}..{a.max():.3g}>"


# ---------------------------------------------------------------------- the file layout
def _arrays(result, pre: str = "tuning/") -> dict[str, np.ndarray]:
    """The arrays of a :class:`TuneResult` under ``pre`` (its warm-up's under ``pre + "warmup/"``)."""
    h = result.history
    arrays = {f"{pre}history/step": h.step, f"{pre}history/cost": h.cost, f"{pre}history/grad_norm": h.grad_norm,
              f"{pre}history/accepted": h.accepted, f"{pre}history/scale": h.scale}
    for k, v in h.gains.items():
        arrays[f"{pre}history/gains/{k}"] = v
    for k in result.gains:
        arrays[f"{pre}gains/{k}"] = np.asarray(result.gains[k])
        arrays[f"{pre}initial_gains/{k}"] = np.asarray(result.initial_gains[k])
        arrays[f"{pre}bounds_low/{k}"] = np.asarray(result.bounds[k][0])
        arrays[f"{pre}bounds_high/{k}"] = np.asarray(result.bounds[k][1])
    starts = getattr(result, "starts", None)
    if starts is not None:
        arrays[f"{pre}starts/cost"] = np.asarray(starts["cost"])
        arrays[f"{pre}starts/best"] = np.asarray(starts["best"])
        for k, v in starts["gains"].items():
            arrays[f"{pre}starts/gains/{k}"] = np.asarray(v)
    if getattr(result, "warmup", None) is not None:
        arrays.update(_arrays(result.warmup, pre + "warmup/"))
    return arrays


def _meta(result, law) -> dict:
    meta = {"initial_cost": result.initial_cost, "final_cost": result.final_cost,
            "heldout_initial_cost": result.heldout_initial_cost, "heldout_final_cost": result.heldout_final_cost,
            "refinement": result.refinement, "refinement_ok": result.refinement_ok, "tau0": result.tau0,
            "stop_reason": result.stop_reason, "message": result.message, "options": result.options,
            "gain_names": list(result.gains), "law": law, "robust": getattr(result, "robust", None),
            "torque": getattr(result, "torque", None)}
    if getattr(result, "warmup", None) is not None:
        meta["warmup"] = _meta(result.warmup, law)
    return meta


def _from_file(meta: dict, a: dict, pre: str, net):
    """The :class:`TuneResult` stored under ``pre`` (:func:`_arrays`), ``net`` given the tuned gains."""
    names = meta["gain_names"]
    gains = {k: a[f"{pre}gains/{k}"] for k in names}
    hist = History(a[f"{pre}history/step"], a[f"{pre}history/cost"], a[f"{pre}history/grad_norm"],
                   a[f"{pre}history/accepted"], a[f"{pre}history/scale"], {k: a[f"{pre}history/gains/{k}"] for k in names})
    starts = None
    if f"{pre}starts/cost" in a:
        starts = {"cost": a[f"{pre}starts/cost"], "best": int(a[f"{pre}starts/best"]),
                  "gains": {k: a[f"{pre}starts/gains/{k}"] for k in names}}
    warmup = _from_file(meta["warmup"], a, pre + "warmup/", net) if "warmup" in meta else None
    return TuneResult(
        network=net.replace(**gains), gains=gains, initial_gains={k: a[f"{pre}initial_gains/{k}"] for k in names},
        history=hist, initial_cost=meta["initial_cost"], final_cost=meta["final_cost"],
        heldout_initial_cost=meta["heldout_initial_cost"], heldout_final_cost=meta["heldout_final_cost"],
        refinement=meta["refinement"], refinement_ok=meta["refinement_ok"], tau0=meta["tau0"],
        bounds={k: (a[f"{pre}bounds_low/{k}"], a[f"{pre}bounds_high/{k}"]) for k in names},
        stop_reason=meta["stop_reason"], message=meta["message"], options=meta["options"],
        robust=meta.get("robust"), starts=starts, warmup=warmup, torque=meta.get("torque"),
    )
