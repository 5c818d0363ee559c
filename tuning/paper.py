"""The closing line of ``netpbc paper``: a short tuning run of the paper's Prop. 1 law."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from netpbc.scenario import Scenario


PAPER_RUN = {"t_final": 1.5, "dt": 2.5e-3, "batch": 64, "heldout": 64}
#: the closing run's torque limit, in times the starting gains' peak torque (``TorqueLimit(ratio=...)``, a
#: penalty): the tuned gains may not buy speed with torque peaks above 1.5x the paper's (docs/TUNING.md, "Torque")
PAPER_TORQUE_RATIO = 1.5
#: Prop. 1's gains the closing run tunes. ``K_zeta`` stays at the file's value: it is the edge filter's
#: bandwidth (``zeta' = B^T s - K_zeta zeta``; as ``K_zeta -> inf`` the coupling tends to the fixed
#: ``u = -B B^T s``), and along it the cost has no interior minimum for any effort weight (it runs to the
#: RK4 bound for ``effort_weight <= 0.03``, to 0 at 0.1), so tuning it only moves it onto the box
#: (docs/TUNING.md, "On a bound"). With ``Pi, K`` the optimum is interior (tests/test_tuning.py).
PAPER_PARAMS = {"artificial_spring": ("Pi", "K")}


def paper_tuning_line(sc: Scenario, out: str | Path = ".", steps: int = 30, quiet: bool = False, pdf: bool = False,
                      torque_limit: Any = None) -> dict[str, Any]:
    """Tune the scenario's ``artificial_spring`` law (else its first law) for ``steps`` steps, from its gains
    (Prop. 1: ``Pi`` and ``K``, :data:`PAPER_PARAMS`; another law: all its gains).

    Training and held-out batches of 64 seeded initial conditions each (the scenario's ranges),
    horizon 1.5 s, ``dt = 2.5e-3``, the default optimiser and ``effort_weight``, under a torque limit of
    :data:`PAPER_TORQUE_RATIO` times the starting peak torque (the scenario's ``[tuning]`` table
    overrides any of these; ``torque_limit`` (N m or N), ``netpbc paper --torque-limit``, the ratio). Prints one line (held-out cost before -> after, ratio,
    certificate) unless ``quiet``, and writes ``tuning.png`` (and the tuned scenario) to ``out``.

    Returns:
        ``{"line": str, "files": [paths], "result": TuneResult}`` (plus ``"certificate"``).
    """
    from .run import run

    table = sc.raw.get("tuning", {})
    law = table.get("law", "artificial_spring" if "artificial_spring" in sc.laws else next(iter(sc.laws)))
    short = {k: v for k, v in PAPER_RUN.items() if k not in table}
    if torque_limit is not None:
        short["torque_limit"] = torque_limit
    elif "torque_limit" not in table and "torque_ratio" not in table:
        short["torque_ratio"] = PAPER_TORQUE_RATIO
    if law in PAPER_PARAMS and "params" not in table:
        short["params"] = list(PAPER_PARAMS[law])
    res = run(sc, out=out, quiet=True, pdf=pdf, progress=False, law=law, steps=int(steps), **short)
    if not quiet:
        print(res["line"])
    return {"line": res["line"], "files": res["files"], "result": res["result"], "certificate": res["certificate"]}
