"""``netpbc rerun FILE``: re-simulate a saved result from the scenario it embeds and compare.

::

    netpbc rerun netpbc-paper/results.npz
    netpbc rerun out/trajectory.npz --law artificial_spring

Reads a ``.npz`` written by :mod:`netpbc.io` (``netpbc simulate``, ``netpbc paper``), rebuilds
the scenario from the embedded TOML, simulates each saved law (or ``--law``) from the saved
initial state with the saved settings, and prints the largest difference of every array. Exits
with status 0 when every array agrees to ``--rtol`` (default 1e-12, relative to the array's
largest magnitude), else 1.
"""

from __future__ import annotations

import numpy as np

FIELDS = ("q", "v", "tau", "storage", "zeta", "xi")  # xi: the law's agent state (theta_hat)


def register(subparsers, add_common) -> None:
    """Add the ``rerun`` subcommand to the ``netpbc`` parser."""
    p = subparsers.add_parser(
        "rerun", help="re-simulate a saved result (.npz of netpbc.io) from its embedded scenario and compare",
        description="Re-simulate a saved result from the scenario it embeds, from the saved initial state with the "
                    "saved settings, and print the largest difference of each array (exit 1 above --rtol).")
    p.add_argument("file", help="a result file written by netpbc simulate / netpbc paper / netpbc.io.save")
    p.add_argument("--law", default=None, help="one saved law (default: every saved law)")
    p.add_argument("--rtol", type=float, default=1e-12,
                   help="allowed difference relative to each array's largest magnitude (default 1e-12)")
    p.add_argument("--quiet", action="store_true", help="print only the one-line summary")
    from .cli import add_cache_flag

    add_cache_flag(p)
    p.set_defaults(func=run)


def run(args) -> str:
    """The ``rerun`` subcommand; returns the one-line summary (raises SystemExit(1) on a mismatch)."""
    from . import io

    if not args.rtol >= 0:
        raise ValueError(f"--rtol {args.rtol}: expected a number >= 0, e.g. --rtol 1e-12")
    res = io.load(args.file)
    if not res.trajectories:
        raise ValueError(f"{args.file} holds no trajectory (a {res.kind} result); rerun works on netpbc simulate / "
                         "netpbc paper results")
    if res.scenario is None:
        raise ValueError(f"{args.file} embeds no scenario; save it with netpbc.io.save(..., scenario=sc)")
    laws = [args.law] if args.law else list(res.trajectories)
    worst = 0.0
    for law in laws:
        saved, again = res.trajectories.get(law), None
        if saved is None:
            raise ValueError(f"--law {law!r}: {args.file} holds {list(res.trajectories)}")
        again = res.rerun(law)
        for f in FIELDS:
            a = getattr(saved, f)
            if a is None:
                continue
            a, b = np.asarray(a), np.asarray(getattr(again, f))
            err = float(np.max(np.abs(a - b)) / max(float(np.max(np.abs(a))), np.finfo(float).tiny)) if a.size else 0.0
            worst = max(worst, err)
            if not args.quiet:
                print(f"{law}/{f}: max |rerun - saved| / max |saved| = {err:.3g}")
    ok = worst <= args.rtol
    line = (f"rerun: {len(laws)} law(s) from the embedded scenario: largest relative difference {worst:.3g} "
            f"({'reproduced' if ok else 'NOT reproduced'} to rtol {args.rtol:g})")
    if not ok:
        print(line)
        raise SystemExit(1)
    return line
