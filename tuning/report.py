"""The end of a :func:`tuning.tune` run: the history, the held-out and robust reports, the dt/4
check and the one-paragraph message, assembled into a :class:`~tuning.TuneResult`."""

from __future__ import annotations

import math
import warnings

import jax.numpy as jnp
import numpy as np

from . import robust as _robust
from .objectives import _forward
from .result import VANISH_RATIO, BoundWarning, History, IntegrationAccuracyWarning, TuneResult, bound_flags, \
    describe_bounds


def history_of(rows, params) -> History:
    """The :class:`History` of the loop's rows (``{"step", "cost", "grad_norm", "accepted", "scale", "gains"}``)."""
    return History(
        step=np.array([r["step"] for r in rows], dtype=np.int64),
        cost=np.array([r["cost"] for r in rows], dtype=np.float64),
        grad_norm=np.array([r["grad_norm"] for r in rows], dtype=np.float64),
        accepted=np.array([r["accepted"] for r in rows], dtype=bool),
        scale=np.array([r["scale"] for r in rows], dtype=np.float64),
        gains={k: np.stack([np.asarray(r["gains"][k]) for r in rows]) for k in params},
    )


def finish(st, *, net, params, initial_gains, box, vg, q0, v0, zeta0, heldout, dt, num_steps, save_every, objective,
           tau0_arr, w_arr, minibatch, robust, rob, rob_h, rollout, warm, warmup, resumed_from, max_failures, options,
           tau0, torque_limit=None, limit=None) -> TuneResult:
    """The :class:`~tuning.TuneResult` of the loop's final state ``st``.

    ``vg(gains, q0, v0, zeta0, robust)`` is the run's compiled ``value_and_grad``; ``heldout`` the
    flattened ``(q0, v0)`` held-out batch or None; ``robust`` the :class:`~tuning.Robust` options
    (``rob``, ``rob_h``: the compiled cost's draws arguments of the training and held-out draws);
    ``torque_limit`` the :class:`~tuning.TorqueLimit` or None, ``limit`` its ``(N, n)`` limit (the
    torque report, :func:`torque_report`);
    ``rollout`` the :class:`~tuning.Rollout` options (the dt/4 check); the rest is the problem as
    :func:`tuning.tune` validated it. Warns (:class:`IntegrationAccuracyWarning`, ``RuntimeWarning``,
    :class:`BoundWarning`) when the dt/4 check fails, the run stopped on non-finite steps, or a
    gain vanished.
    """
    dtype = q0.dtype
    B = int(q0.shape[0])
    hist = history_of(st.rows, params)
    best_row = int(np.flatnonzero(hist.step == st.best_step)[0])
    gains_best = {k: hist.gains[k][best_row] for k in params}
    initial_cost, final_cost = float(hist.cost[0]), float(hist.cost[best_row])
    if st.starts is not None:  # row 0 is the design's best point; the initial cost is the starting gains' (point 0)
        initial_cost = float(st.starts["cost"][0])
    if warm is not None and minibatch is None:  # row 0 is the warm-up's result: the network's own cost on t_final
        initial_cost = float(vg(initial_gains)[0])
    if minibatch is not None:  # the history holds minibatch costs: evaluate both on the full batch
        initial_cost, final_cost = float(vg(initial_gains)[0]), float(vg(gains_best)[0])
    tuned = net.replace(**{k: jnp.asarray(v) for k, v in gains_best.items()})

    def forward(nw, qa, va, za, dt_, steps_):
        return _forward(nw, qa, va, za, jnp.asarray(dt_, dtype), tau0_arr, w_arr, num_steps=steps_,
                        save_every=save_every, objective=objective)

    h_init = h_final = None
    report = None
    h_stats = {}  # the held-out torque stats where a forward rollout gave them
    hq0, hv0 = (None, None) if heldout is None else heldout
    if robust is not None:
        risk, alpha, draws = robust.risk, robust.alpha, robust.draws

        def per_draw(gains_, qa, va, za, r):
            _, _, aux = vg(gains_, qa, va, za, robust=r)
            return np.asarray(aux[3], dtype=float)

        k = rob["k_risk"]
        report = {"risk": risk, "alpha": float(alpha) if risk == "cvar" else None, "draws": _robust.num_draws(draws),
                  "k": k, "train": {"initial": per_draw(initial_gains, q0, v0, zeta0, rob).tolist(),
                                    "final": per_draw(gains_best, q0, v0, zeta0, rob).tolist()}, "heldout": None}
        if rob_h is not None:
            qa, va, za = (hq0, hv0, None) if heldout is not None else (q0, v0, zeta0)
            Ji, Jf = per_draw(initial_gains, qa, va, za, rob_h), per_draw(gains_best, qa, va, za, rob_h)
            kh = rob_h["k_risk"]
            report["heldout"] = {"draws": int(Ji.shape[0]), "k": kh, "initial": Ji.tolist(), "final": Jf.tolist(),
                                 "initial_risk": _robust.risk_of(Ji, kh), "final_risk": _robust.risk_of(Jf, kh),
                                 "initial_conditions": "heldout" if heldout is not None else "training"}
    if heldout is not None and robust is not None:  # the held-out initial conditions, over the training draws
        h_init, h_final = float(vg(initial_gains, hq0, hv0, None)[0]), float(vg(gains_best, hq0, hv0, None)[0])
    elif heldout is not None:
        if hq0.shape[0] == (B if minibatch is None else minibatch) and minibatch is None:
            h_init, h_final = float(vg(initial_gains, hq0, hv0, None)[0]), float(vg(gains_best, hq0, hv0, None)[0])
        else:
            h_init, h_stats["initial"] = _forward_cost(forward(net, hq0, hv0, None, dt, num_steps), torque_limit, limit)
            h_final, h_stats["final"] = _forward_cost(forward(tuned, hq0, hv0, None, dt, num_steps), torque_limit, limit)

    torque = torque_report(vg, initial_gains, gains_best, q0, v0, zeta0, heldout, h_stats, torque_limit, limit)
    refinement = refinement_ok = None
    if rollout.refine:
        refinement = {}
        for label, nw, Jdt in (("initial", net, initial_cost), ("final", tuned, final_cost)):
            J4 = float(forward(nw, q0, v0, zeta0, float(dt) / 4, 4 * num_steps).cost)
            rel = abs(Jdt - J4) / abs(J4) if J4 != 0 else abs(Jdt - J4)
            refinement[label] = {"cost_dt": Jdt, "cost_dt4": J4, "rel_diff": rel}
        refinement_ok = all(math.isfinite(r["rel_diff"]) and r["rel_diff"] < rollout.refine_rtol for r in refinement.values())

    stop_reason = st.stop_reason
    parts = [f"{stop_reason} after {len(hist) - 1} steps ({hist.rejected} rejected)"]
    if resumed_from is not None:
        parts[0] += f", resumed from step {resumed_from}"
    parts.append(f"training cost {initial_cost:.6g} -> {final_cost:.6g} (x{final_cost / initial_cost:.3f}, best at step {st.best_step})")
    if report is not None:
        parts[-1] += f" ({_robust.describe(robust.risk, robust.alpha, report['draws'], report['k'])})"
    if warm is not None:
        parts.append(f"after a warm-up of {warm.num_steps} steps on t_final = {float(warmup.horizon):g} s (cost there "
                     f"{warm.initial_cost:.6g} -> {warm.final_cost:.6g})")
    if st.starts is not None:
        sc = np.asarray(st.starts["cost"])
        parts.append(f"started from design point {st.starts['best']} of {sc.size} (cost {sc[st.starts['best']]:.6g}; "
                     f"{int(np.sum(~np.isfinite(sc)))} non-finite)")
    if h_init is not None:
        parts.append(f"held-out cost {h_init:.6g} -> {h_final:.6g} (x{h_final / h_init:.3f})")
    if report is not None and report["heldout"] is not None:
        hd = report["heldout"]
        parts.append(f"on {hd['draws']} held-out model draws ({hd['initial_conditions']} initial conditions): "
                     f"{robust.risk} {hd['initial_risk']:.6g} -> {hd['final_risk']:.6g} (x{hd['final_risk'] / hd['initial_risk']:.3f})")
    parts.append(describe_torque(torque))
    if stop_reason == "non-finite":
        parts.append(f"stopped: {max_failures} consecutive steps gave a non-finite cost or gradient (step size now "
                     f"x{st.scale:g}); the best gains so far are returned. Tighten bounds or lower the learning rate")
    flags_best = bound_flags(gains_best, box, initial=initial_gains)
    on_bound = describe_bounds(flags_best)
    if on_bound:
        parts.append(f"on a bound: {on_bound} (the cost still decreases there: the box, not the cost, set "
                     "these gains; see result.at_bound)")
    vanished = [k for k in params if np.any((flags_best[k] == "lower") & (np.broadcast_to(box[k][0], np.shape(flags_best[k])) <= 0))]
    if vanished:
        parts.append(f"{vanished} fell below {VANISH_RATIO:g} of the start with no lower bound: the cost decreases as they "
                     "vanish, so it has no minimiser along them (a degenerate objective, e.g. one whose metric the gains "
                     "weigh: objective='storage_own'); give them a lower bound (bounds=) or change the objective")
    if refinement is not None:
        worst = max(r["rel_diff"] for r in refinement.values())
        if refinement_ok:
            parts.append(f"dt/4 check passed (max relative cost difference {worst:.2g} < {rollout.refine_rtol:g})")
        else:
            parts.append(f"dt/4 check FAILED: re-simulated with dt/4 the cost moves by {worst:.2g} (>= {rollout.refine_rtol:g}); "
                         "the tuned cost is not resolved by this dt: use a smaller dt or tighter bounds")
    message = "tune: " + "; ".join(parts) + "."
    if refinement_ok is False:
        warnings.warn(message, IntegrationAccuracyWarning, stacklevel=3)
    if stop_reason == "non-finite":
        warnings.warn(message, RuntimeWarning, stacklevel=3)
    if vanished:
        warnings.warn(message, BoundWarning, stacklevel=3)
    return TuneResult(
        network=tuned, gains=gains_best, initial_gains=initial_gains, history=hist, initial_cost=initial_cost,
        final_cost=final_cost, heldout_initial_cost=h_init, heldout_final_cost=h_final, refinement=refinement,
        refinement_ok=refinement_ok, tau0=tau0, bounds=box, stop_reason=stop_reason, message=message,
        options=options, robust=report, torque=torque, warmup=warm, starts=None if st.starts is None else {
            "cost": np.asarray(st.starts["cost"]), "best": int(st.starts["best"]),
            "gains": {k: np.asarray(v) for k, v in st.starts["gains"].items()}},
    )


# ---------------------------------------------------------------------- torque
def torque_entry(peak, ms) -> dict:
    """``{"peak", "rms", "peak_entries"}`` of :func:`tuning.objectives.torque_stats`' ``(peak, ms)``
    (``(N, n)`` each, or ``(D, N, n)`` over model draws: the largest peak, the mean square)."""
    peak, ms = np.asarray(peak, dtype=float), np.asarray(ms, dtype=float)
    if peak.ndim == 3:
        peak, ms = peak.max(0), ms.mean(0)
    return {"peak": float(np.max(peak)), "rms": float(np.sqrt(np.mean(ms))), "peak_entries": peak.tolist()}


def _forward_cost(ev, torque_limit, limit) -> tuple[float, dict]:
    """A forward :class:`~tuning.objectives.Evaluation`'s cost (with the torque penalty where the
    tuned cost has it) and its torque entry."""
    from .objectives import torque_penalty, torque_stats

    tr = ev.trajectory
    J = float(ev.cost)
    if torque_limit is not None and torque_limit.penalised:
        thr = jnp.asarray((1.0 - float(torque_limit.margin)) * limit, tr.tau.dtype)
        J += float(torque_limit.weight) * float(jnp.sum(torque_penalty(tr.tau, tr.t, thr)))
    return J, torque_entry(*torque_stats(tr.tau, tr.t))


def torque_report(vg, initial_gains, gains_best, q0, v0, zeta0, heldout, h_stats, torque_limit, limit) -> dict:
    """``result.torque``: peak and RMS torque before and after tuning, and whether the limit holds.

    ``{"train": {"initial": e, "final": e}, "heldout": {...} or None, "limit": TorqueLimit.header
    or None, "holds": {"train": bool, "heldout": bool or None} or None}``, each ``e`` a
    :func:`torque_entry` over the set's samples and the run's horizon (``vg``: the run's compiled
    rollout; ``h_stats``: held-out entries already computed by a forward rollout).
    """
    def entry(g, qa=q0, va=v0, za=zeta0):
        return torque_entry(*vg(g, qa, va, za)[2][4])

    out = {"train": {"initial": entry(initial_gains), "final": entry(gains_best)}, "heldout": None, "limit": None,
           "holds": None}
    if heldout is not None:
        hq0, hv0 = heldout
        out["heldout"] = {k: h_stats[k] if k in h_stats else entry(g, hq0, hv0, None)
                          for k, g in (("initial", initial_gains), ("final", gains_best))}
    if torque_limit is not None:
        N, n = np.shape(limit)
        out["limit"] = torque_limit.header(N, n)

        def holds(e):
            return bool(np.all(np.asarray(e["final"]["peak_entries"]) <= limit))

        out["holds"] = {"train": holds(out["train"]), "heldout": None if heldout is None else holds(out["heldout"])}
    return out


def _fmt_limit(limit) -> str:
    a = np.asarray(limit, dtype=float)
    return f"{a.min():.4g}" if np.all(a == a.flat[0]) else f"{a.min():.4g}..{a.max():.4g}"


def describe_torque(torque: dict) -> str:
    """The message's torque clause: peak and RMS before -> after, and the limit's verdict."""
    tr = torque["train"]
    p0, p1 = tr["initial"]["peak"], tr["final"]["peak"]
    text = (f"peak torque {p0:.4g} -> {p1:.4g} (x{p1 / p0:.2f}), RMS {tr['initial']['rms']:.4g} -> "
            f"{tr['final']['rms']:.4g} (training)")
    h = torque.get("heldout")
    if h is not None:
        text += f", {h['initial']['peak']:.4g} -> {h['final']['peak']:.4g} peak on held-out"
    if torque.get("limit") is not None:
        lim = torque["limit"]
        verdict = {True: "holds", False: "EXCEEDED", None: "-"}
        holds = torque["holds"]
        text += (f"; torque limit {_fmt_limit(lim['limit'])} ({lim['mode']}): {verdict[holds['train']]} on training"
                 + ("" if holds["heldout"] is None else f", {verdict[holds['heldout']]} on held-out"))
    return text
