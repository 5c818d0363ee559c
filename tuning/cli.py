"""``netpbc tune SCENARIO``: tune one law of a scenario file (registered by :func:`register`)."""

from __future__ import annotations

import argparse

from netpbc.cli import nonnegative_float, positive_float, positive_int

from . import run as _run  # noqa: F401  (declares the [tuning] table's keys for every subcommand)


def register(subparsers, add_common) -> None:
    """Add the ``tune`` subcommand to ``netpbc``'s parser (called by :func:`netpbc.cli.build_parser`)."""
    p = subparsers.add_parser(
        "tune",
        help="tune a law's gains by gradient descent through the rollout; writes the tuned scenario and tuning.png",
        description=(
            "Tune one law of SCENARIO: minimise the normalised storage decay (or tracking error) plus a torque "
            "effort over a batch of sampled initial conditions, keeping every gain positive and inside the "
            "RK4-safe bounds; report the cost on a held-out batch, re-simulate with dt/4 and certify the tuned "
            "network. Defaults come from the scenario's [tuning] table, then from built-ins (see docs/TUNING.md)."
        ),
    )
    p.add_argument("scenario", help="scenario TOML file")
    p.add_argument("--law", default=None, help="the law to tune (default: [tuning].law, else artificial_spring, else the first)")
    p.add_argument("--params", default=None, help="comma-separated gains to tune, e.g. Pi,K,K_zeta (default: all of the law's)")
    p.add_argument("--steps", type=positive_int, default=None, help="optimiser steps (default 100)")
    p.add_argument("--checkpoint", default=None, metavar="PATH", help="checkpoint file: resumed when it exists (relative to --out)")
    p.add_argument("--objective", choices=("storage", "tracking", "storage_own"), default=None,
                   help="cost (default storage: S/S(0) weighed by the reference gains; storage_own: by the tuned ones)")
    p.add_argument("--effort-weight", type=nonnegative_float, default=None, help="weight of the normalised torque effort (default 0.02)")
    p.add_argument("--t-final", type=positive_float, default=None, help="horizon of the tuning rollouts in s (default 2.0)")
    p.add_argument("--dt", type=positive_float, default=None, help="RK4 step of the tuning rollouts in s (default 2e-3)")
    p.add_argument("--batch", type=positive_int, default=None, help="training initial conditions (default 64)")
    p.add_argument("--heldout", type=positive_int, default=None, help="held-out initial conditions (default 64)")
    p.add_argument("--torque-limit", type=positive_float, default=None, metavar="TAU",
                   help="tune under this torque limit |tau| <= TAU, N m or N (a penalty in the cost; default: none)")
    p.add_argument("--torque-ratio", type=positive_float, default=None, metavar="R",
                   help="tune under a torque limit of R times the starting gains' peak torque (default: none)")
    p.add_argument("--lr", type=positive_float, default=None, help="initial step of the default optimiser (iRprop-), in log-gain (default 0.2)")
    p.add_argument("--optimizer", choices=("irprop", "lbfgs"), default=None, help="optimiser (default irprop; lbfgs: fewer rollouts on many gains)")
    p.add_argument("--starts", type=positive_int, default=None, help="evaluate a start design of this many gain sets first (default 1: none)")
    p.add_argument("--warmup-horizon", type=positive_float, default=None, help="with --warmup-steps: tune on this shorter horizon first (s)")
    p.add_argument("--warmup-steps", type=positive_int, default=None, help="steps of the short-horizon warm-up (default 0: none)")
    p.add_argument("--warmup-batch", type=positive_int, default=None, help="with --warmup-steps: the warm-up on this many of the training initial conditions (default: all)")
    add_common(p)
    p.set_defaults(func=_tune)


def _tune(args: argparse.Namespace) -> str:
    from netpbc.scenario import load

    from .run import run

    sc = load(args.scenario)
    params = [s.strip() for s in args.params.split(",") if s.strip()] if args.params else None
    res = run(
        sc, out=args.out, quiet=args.quiet, pdf=args.pdf, law=args.law, params=params, steps=args.steps,
        checkpoint=args.checkpoint, objective=args.objective, effort_weight=args.effort_weight, t_final=args.t_final,
        dt=args.dt, batch=args.batch, heldout=args.heldout, learning_rate=args.lr, seed=args.seed,
        optimizer=args.optimizer, starts=args.starts, warmup_horizon=args.warmup_horizon, warmup_steps=args.warmup_steps,
        warmup_batch=args.warmup_batch, torque_limit=args.torque_limit, torque_ratio=args.torque_ratio,
    )
    if not args.quiet:
        print(res["result"].message)
        print(gain_report(res["result"]))
        print(res["certificate"].summary())
        print("wrote " + ", ".join(str(f) for f in res["files"]))
    return res["line"]


def gain_report(result) -> str:
    """One line per tuned gain: initial -> tuned value, its box, and whether it ended on a bound."""
    import numpy as np

    lines = ["gains (initial -> tuned, box [low, high]):"]
    for k, g in result.gains.items():
        f = result.at_bound[k]
        lo, hi = (np.asarray(b, dtype=float) for b in result.bounds[k])
        g, g0 = np.asarray(g, dtype=float), np.asarray(result.initial_gains[k], dtype=float)
        if g.size == 1:
            where = f"ON ITS {str(f).upper()} BOUND" if str(f) else "interior"
            lines.append(f"  {k}: {float(g0):.4g} -> {float(g):.4g}  [{float(lo.min()):.4g}, {float(hi.max()):.4g}]  {where}")
        else:
            n_lo, n_hi = int(np.sum(f == "lower")), int(np.sum(f == "upper"))
            lines.append(f"  {k}: {g.size} entries {g.min():.4g}..{g.max():.4g}  [{lo.min():.4g}, {hi.max():.4g}]  "
                         f"{n_lo} on the lower bound, {n_hi} on the upper bound")
    return "\n".join(lines)
