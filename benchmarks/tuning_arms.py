"""Issue 25 item 3: tuning a ring of six iiwa14-like arms, first step and step cost.

A ring of six iiwa14-like arms (``rigid_body.iiwa14()``, the Menagerie link inertials) under
Cor. 1 with inertia-scaled damping ``K = InertiaScaled(12)`` (``Pi = 2``, ``Delta = 1``),
``Sinusoid(0.5, 1)``, RK4 at ``dt = 1e-3`` over a 1 s horizon (1,000 steps), four training
initial conditions, the default tuner (iRprop-, forward-mode gradient for its three scalar gains,
the storage cost), ``--steps`` steps, in a fresh process without the compilation cache. Reported:
the time to the first step's end (model given; tracing, compiling and running the gradient
program, the effort normaliser's reference rollout), the median time of the later steps, and
the compile log's largest entries. Budgets: first step <= 60 s, then <= 5 s a step.

    python benchmarks/tuning_arms.py            # about 2 minutes on 2 cores
"""

from __future__ import annotations

import argparse
import logging
import re
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _bench as bench  # noqa: E402

BUDGET = {"first": 60.0, "step": 5.0}
_LOG = re.compile(r"Finished (tracing|XLA compilation) (?:of )?(?:jit\()?([\w<>.-]+)\)? (?:for \w+ )?in ([0-9.e-]+) sec")


class _Collect(logging.Handler):
    def __init__(self):
        super().__init__()
        self.rows = []

    def emit(self, record):
        m = _LOG.search(record.getMessage())
        if m:
            self.rows.append((m.group(1), m.group(2), float(m.group(3))))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--steps", type=int, default=5)
    ap.add_argument("--no-write", action="store_true")
    args = ap.parse_args()
    import warnings

    import jax

    jax.config.update("jax_enable_x64", True)
    import numpy as np

    import netpbc as npc
    import rigid_body as rb
    import tuning

    warnings.simplefilter("ignore")
    log = _Collect()
    logging.getLogger("jax").addHandler(log)
    logging.getLogger("jax").setLevel(logging.DEBUG)
    jax.config.update("jax_log_compiles", True)
    model = npc.models.from_mjcf(rb.iiwa14(), warn_constraints=False)
    net = npc.Network(npc.Graph.ring(6), model,
                      npc.controllers.SlotineLiSync(Pi=2.0, Delta=1.0, K=npc.gains.InertiaScaled(12.0)),
                      npc.reference.Sinusoid(0.5, 1.0))
    q0 = np.random.default_rng(0).uniform(-0.3, 0.3, (4, 6, 7))
    marks = []
    t0 = time.perf_counter()
    res = tuning.tune(net, q0, np.zeros_like(q0), t_final=1.0, dt=1e-3, steps=args.steps, progress=False,
                      rollout=tuning.Rollout(refine=False),
                      optimizer=tuning.Optimizer(callback=lambda row: marks.append(time.perf_counter() - t0)))
    total = time.perf_counter() - t0
    first = marks[0]
    later = float(np.median(np.diff(marks))) if len(marks) > 1 else float("nan")
    big = sorted(log.rows, key=lambda r: -r[2])[:4]
    where = ", ".join(f"{'trace' if k == 'tracing' else 'XLA'} `{name}` {sec:.1f} s" for k, name, sec in big)
    rows = [["first step (trace, compile, run)", bench.fmt(first), f"<= {BUDGET['first']:g}", bench.verdict(first <= BUDGET["first"])],
            ["later steps (median)", bench.fmt(later), f"<= {BUDGET['step']:g}", bench.verdict(later <= BUDGET["step"])]]
    md = "\n".join([
        "## Tuning a ring of six iiwa14-like arms (issue 25 item 3)",
        "",
        f"`python benchmarks/tuning_arms.py`: {bench.machine()}.",
        "",
        f"Cor. 1, `K = InertiaScaled(12)`, `Pi = 2`, `Delta = 1`, `Sinusoid(0.5, 1)`, RK4 dt = 1e-3, 1 s horizon, "
        f"B = 4, the default tuner (iRprop-, forward-mode gradient of three scalar gains), {args.steps} steps, "
        f"fresh process, no compilation cache; {total:.1f} s in all; {str(res).splitlines()[0]}",
        "",
        bench.table(["stage", "seconds", "budget", ""], rows, align="lrrl"),
        "",
        f"Largest compile-log entries: {where}. The rest of the first step is lowering to StableHLO and two runs "
        "of the gradient program (the effort normaliser's reference gains, then the starting gains).",
    ])
    print(md)
    if not args.no_write:
        bench.write_section("tuning_arms", md)


if __name__ == "__main__":
    main()
