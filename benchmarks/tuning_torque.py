"""Tuning under torque (issue 26, item 4): the trade-off between the tuned cost and the peak torque.

The problem is ``netpbc paper``'s closing run (:mod:`tuning.paper`: Prop. 1 on the six point
masses of the paper's Section 5, tuning ``Pi`` and ``K`` for 30 steps from the paper's gains,
64 training and 64 held-out initial conditions, horizon 1.5 s, ``dt = 2.5 ms``). Two sweeps, each
point one ``tune`` run:

* over ``effort_weight`` (no torque limit): how the torque-effort term alone trades decay for torque;
* over the torque limit (``TorqueLimit(ratio=r)``: ``r`` times the paper gains' peak torque, the
  default penalty) at ``effort_weight = 1e-3``, the old default, where limit-free tuning raises the
  peak 4-5x.

For each run: the peak ``|tau|`` (N) on the held-out set before and after, the held-out storage
objective ``(1/T) int S/S(0) dt`` of the tuned gains (no effort term, so the points of different
weights compare), and the tuned gains. Writes ``docs/tuning_torque.png`` (objective against
peak torque, both sweeps), the ``tuning_torque`` block of ``benchmarks/RESULTS.md`` and
``benchmarks/_results/tuning_torque.json``.

    python benchmarks/tuning_torque.py            # about 5 min on 2 cores
    python benchmarks/tuning_torque.py --no-write  # print only
"""

from __future__ import annotations

import argparse
import subprocess
import time

import _bench  # noqa: F401  (sys.path: the source checkout)
import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402

from netpbc.paper import default_scenario  # noqa: E402
from netpbc.scenario import load  # noqa: E402
from tuning import DEFAULT_EFFORT_WEIGHT, TorqueLimit, tune  # noqa: E402
from tuning.objectives import evaluate  # noqa: E402
from tuning.paper import PAPER_PARAMS, PAPER_RUN, PAPER_TORQUE_RATIO  # noqa: E402

WEIGHTS = (1e-3, 3e-3, 1e-2, 1.5e-2, 2e-2, 3e-2, 0.1)
RATIOS = (1.0, 1.2, 1.5, 2.0, 3.0)
LIMIT_WEIGHT = 1e-3
FIGURE = _bench.ROOT / "docs" / "tuning_torque.png"  # shown in docs/TUNING.md (the site serves docs/)


def one(net, q0, v0, qh, vh, steps, effort_weight, torque_limit=None) -> dict:
    t = time.perf_counter()
    r = tune(net, q0, v0, params=PAPER_PARAMS["artificial_spring"], t_final=PAPER_RUN["t_final"], dt=PAPER_RUN["dt"],
             effort_weight=effort_weight, steps=steps, progress=False, heldout=(qh, vh), torque_limit=torque_limit)
    wall = time.perf_counter() - t
    obj = float(evaluate(r.network, qh, vh, t_final=PAPER_RUN["t_final"], dt=PAPER_RUN["dt"], effort_weight=0.0,
                         tau0=r.tau0, check_dt="off").objective)
    h = r.torque["heldout"]
    lim = r.torque["limit"]
    return {"effort_weight": effort_weight, "limit": None if lim is None else float(np.min(lim["limit"])),
            "ratio": None if lim is None else lim["ratio"], "holds": r.torque_limit_holds,
            "peak_before": h["initial"]["peak"], "peak_after": h["final"]["peak"],
            "rms_before": h["initial"]["rms"], "rms_after": h["final"]["rms"],
            "train_peak_before": r.peak_torque[0], "train_peak_after": r.peak_torque[1],
            "objective": obj, "gains": {k: float(np.mean(v)) for k, v in r.gains.items()}, "wall_s": wall}


def figure(rows_w, rows_l, base_obj, base_peak):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8.0, 5.0), constrained_layout=True)
    x = [r["peak_after"] for r in rows_w]
    y = [r["objective"] for r in rows_w]
    ax.plot(x, y, "o-", color="C0", label="over effort_weight (no limit)")
    for r in rows_w:
        bold = r["effort_weight"] == DEFAULT_EFFORT_WEIGHT
        ax.annotate(f"w = {r['effort_weight']:g}" + (" (default)" if bold else ""), (r["peak_after"], r["objective"]),
                    textcoords="offset points", xytext=(6, 4), fontsize=8, color="C0",
                    fontweight="bold" if bold else "normal")
    x = [r["peak_after"] for r in rows_l]
    y = [r["objective"] for r in rows_l]
    ax.plot(x, y, "s--", color="C2", label=f"over the torque limit (effort_weight = {LIMIT_WEIGHT:g})")
    for r in rows_l:
        ax.annotate(f"limit {r['ratio']:g}x = {r['limit']:.0f} N", (r["peak_after"], r["objective"]),
                    textcoords="offset points", xytext=(-8, -4), fontsize=8, color="C2", ha="right", va="top")
    ax.plot([base_peak], [base_obj], "k*", ms=12, zorder=5, label="the paper's gains (untuned)")
    ax.axvline(1.5 * base_peak, color="C3", ls=":", lw=1.0, label="1.5x the untuned peak")
    ax.set_xlabel("peak torque $\\max |\\tau_{ik}(t)|$ on the held-out set [N]")
    ax.set_ylabel("held-out storage objective $(1/T)\\int_0^T S/S(0)\\,dt$ [1]")
    ax.set_title("Tuning Prop. 1 on the paper's example (Pi, K; 30 steps): decay against peak torque")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="upper right")
    fig.savefig(FIGURE, dpi=130)
    return FIGURE


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=30, help="optimiser steps per run (default 30, the paper job's)")
    ap.add_argument("--no-write", action="store_true", help="print only; write neither RESULTS.md nor the figure")
    ap.add_argument("--figure-only", action="store_true", help="redraw the figure from _results/tuning_torque.json")
    args = ap.parse_args(argv)
    if args.figure_only:
        d = _bench.load_json("tuning_torque")
        print("wrote", figure(d["weights"], d["limits"], d["untuned_objective"], d["untuned_peak"]))
        return 0
    start = time.strftime("%Y-%m-%d %H:%M")
    up0 = subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip()
    sc = load(default_scenario())
    net = sc.network("artificial_spring")
    seed = int(sc.initial.get("seed", 0))
    q0, v0 = sc.initial_state(num=PAPER_RUN["batch"], seed=seed)
    qh, vh = sc.initial_state(num=PAPER_RUN["heldout"], seed=seed + 1000)
    rows_w = []
    for w in WEIGHTS:
        rows_w.append(one(net, q0, v0, qh, vh, args.steps, w))
        print(rows_w[-1], flush=True)
    rows_l = []
    for ratio in RATIOS:
        rows_l.append(one(net, q0, v0, qh, vh, args.steps, LIMIT_WEIGHT, TorqueLimit(ratio=ratio)))
        print(rows_l[-1], flush=True)
    paper = one(net, q0, v0, qh, vh, args.steps, DEFAULT_EFFORT_WEIGHT, TorqueLimit(ratio=PAPER_TORQUE_RATIO))
    print(paper, flush=True)
    base_obj = float(evaluate(net, qh, vh, t_final=PAPER_RUN["t_final"], dt=PAPER_RUN["dt"], effort_weight=0.0,
                              check_dt="off").objective)
    base_peak = rows_w[0]["peak_before"]
    up1 = subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip()

    def row(r, what):
        g = ", ".join(f"{k} = {v:.3g}" for k, v in r["gains"].items())
        holds = "-" if r["holds"] is None else ("holds" if r["holds"] else "EXCEEDED")
        return (f"| {what} | {r['peak_before']:.1f} -> {r['peak_after']:.1f} (x{r['peak_after'] / r['peak_before']:.2f}) | "
                f"{r['rms_before']:.2f} -> {r['rms_after']:.2f} | {r['objective']:.4f} | {holds} | {g} |")

    lines = [
        f"Tuning under torque (`python benchmarks/tuning_torque.py`, {start}): `netpbc paper`'s closing run (Prop. 1 "
        f"on the six point masses of Section 5; Pi, K; {args.steps} steps; 64 training + 64 held-out initial "
        "conditions; 1.5 s, dt = 2.5 ms). Peak |tau| and RMS torque (N) on the held-out set before -> after; the "
        "held-out storage objective (1/T) int S/S(0) dt of the tuned gains (no effort term; untuned "
        f"{base_obj:.4f}).",
        f"`uptime` before: `{up0}`; after: `{up1}`. {_bench.machine()}.",
        "",
        "| run | peak torque (N) | RMS torque (N) | objective | limit | tuned gains |",
        "|---|---|---|---|---|---|",
    ]
    for r in rows_w:
        lines.append(row(r, f"effort_weight = {r['effort_weight']:g}"
                            + (" (the default)" if r["effort_weight"] == DEFAULT_EFFORT_WEIGHT else "")))
    for r in rows_l:
        lines.append(row(r, f"effort_weight = {LIMIT_WEIGHT:g}, limit {r['ratio']:g}x = {r['limit']:.1f} N"))
    lines.append(row(paper, f"the paper job (`netpbc paper`): effort_weight = {DEFAULT_EFFORT_WEIGHT:g}, limit "
                            f"{PAPER_TORQUE_RATIO:g}x = {paper['limit']:.1f} N"))
    ratio_default = next(r for r in rows_w if r["effort_weight"] == DEFAULT_EFFORT_WEIGHT)
    lines += ["", f"The default effort_weight = {DEFAULT_EFFORT_WEIGHT:g}: the tuned peak torque is "
              f"x{ratio_default['peak_after'] / ratio_default['peak_before']:.2f} the untuned one (target <= 1.5x); "
              f"the old default 1e-3 gave x{rows_w[0]['peak_after'] / rows_w[0]['peak_before']:.2f}. "
              f"Figure: `docs/tuning_torque.png`. Each run {min(r['wall_s'] for r in rows_w + rows_l):.0f}-"
              f"{max(r['wall_s'] for r in rows_w + rows_l):.0f} s (the first compiles)."]
    text = "\n".join(lines)
    print(text)
    if not args.no_write:
        print("wrote", figure(rows_w, rows_l, base_obj, base_peak))
        _bench.write_section("tuning_torque", text)
        _bench.save_json("tuning_torque", {"weights": rows_w, "limits": rows_l, "paper": paper,
                                           "untuned_objective": base_obj, "untuned_peak": base_peak})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
