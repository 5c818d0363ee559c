"""Issue 25 items 1-2: a ring of six 7-joint arms at inertia-scaled gains, cold and warm.

A ring of six iiwa14-like arms (``rigid_body.iiwa14()``, the Menagerie link inertials) under
Cor. 1 (or ``--law backstepping_sync``) with ``K = netpbc.gains.InertiaScaled(12)``, RK4 at
``dt = 1e-3`` for 5 s (5,000 steps, saved every 10): in one fresh process, side by side,

* ``check_dt`` cold and warm (:func:`netpbc.stability.max_stable_dt`, what ``simulate`` runs):
  closed form at the equilibrium for inertia-scaled gains; with ``--compare`` also the constant
  ``K = 12`` (the field's Jacobian), which refuses ``dt = 1e-3``;
* ``simulate`` first and second call (``check_dt="off"``, so the first call is the rollout's compile
  and run alone);
* ``certify`` cold and warm.

Budgets (issue 25 item 2, a quiet 2-core machine): first ``simulate`` <= 10 s, ``check_dt`` cold
<= 2 s, ``certify`` cold <= 3 s. Where the cold times go is read from ``jax_log_compiles``
(tracing, lowering and XLA compile seconds per jitted function) and the lowered HLO text size.
Writes the block ``<!-- inertia_scaled:start -->`` ... ``<!-- inertia_scaled:end -->`` at the end
of benchmarks/RESULTS.md and ``benchmarks/_results/inertia_scaled.json``.

    python benchmarks/inertia_scaled.py             # about 1-2 minutes on 2 cores
    python benchmarks/inertia_scaled.py --compare   # also K = 12's check_dt (its Jacobian compile)
"""

from __future__ import annotations

import argparse
import logging
import re
import sys
import time
from collections import defaultdict
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _bench as bench  # noqa: E402

BUDGET = {"simulate_first": 10.0, "check_dt_cold": 2.0, "certify_cold": 3.0}
_LOG = re.compile(r"Finished (tracing(?: \+ transforming)?|jaxpr to MLIR module conversion|XLA compilation) (?:of )?"
                  r"(?:jit\()?([\w<>.-]+)\)? (?:for \w+ )?in ([0-9.e-]+) sec")


class CompileLog(logging.Handler):
    """Sums ``jax_log_compiles``' seconds per (phase, function) while a stage runs."""

    def __init__(self):
        super().__init__()
        self.rows = defaultdict(float)

    def emit(self, record):
        m = _LOG.search(record.getMessage())
        if m:
            phase = {"tracing": "trace", "tracing + transforming": "trace", "jaxpr to MLIR module conversion": "lower",
                     "XLA compilation": "xla"}[m.group(1)]
            self.rows[(phase, m.group(2))] += float(m.group(3))

    def take(self) -> dict:
        out, self.rows = dict(self.rows), defaultdict(float)
        return out


IR_DIR: Path | None = None  # jax_dump_ir_to: the lowered StableHLO of every compile, one file each


def ir_sizes() -> dict:
    """``{file: bytes}`` of the dumped (lowered, unoptimised) modules seen so far."""
    if IR_DIR is None:
        return {}
    return {p.name: p.stat().st_size for p in IR_DIR.glob("*.mlir")}


def stage(name, fn, log, out):
    seen = ir_sizes()
    t = time.perf_counter()
    res = fn()
    out[name] = {"s": time.perf_counter() - t, "compiles": log.take()}
    new = {k: v for k, v in ir_sizes().items() if k not in seen}
    if new:
        big = max(new, key=new.get)
        out[name]["hlo"] = (re.sub(r"^jax_ir\d+_(jit_)?|(_compile)?\.mlir$", "", big), new[big], sum(new.values()))
    return res


def compile_summary(compiles: dict, top: int = 3) -> str:
    xla = sorted(((s, f) for (p, f), s in compiles.items() if p == "xla"), reverse=True)[:top]
    trace = sum(s for (p, _), s in compiles.items() if p == "trace")
    lower = sum(s for (p, _), s in compiles.items() if p == "lower")
    parts = [f"trace {trace:.2f} s", f"lower {lower:.2f} s"] + [f"XLA `{f}` {s:.2f} s" for s, f in xla]
    return ", ".join(parts) if compiles else "no compile"


def hlo_summary(entry: dict) -> str:
    if "hlo" not in entry:
        return ""
    name, size, total = entry["hlo"]
    return f"`{name}` {size / 1e3:,.0f} kB (all {total / 1e3:,.0f} kB)"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--law", default="slotine_li_sync", choices=["slotine_li_sync", "backstepping_sync"])
    ap.add_argument("--k", type=float, default=12.0)
    ap.add_argument("--t-final", type=float, default=5.0)
    ap.add_argument("--compare", action="store_true", help="also time K = 12's check_dt (Jacobian)")
    ap.add_argument("--no-write", action="store_true", help="print only")
    args = ap.parse_args()

    t_import = time.perf_counter()
    bench.enable_x64()
    import jax
    import numpy as np

    import netpbc as npc
    import rigid_body as rb
    from netpbc.simulation import prepare_state
    from netpbc.stability import max_stable_dt

    import_s = time.perf_counter() - t_import
    jax.config.update("jax_log_compiles", True)
    import tempfile

    global IR_DIR
    try:
        IR_DIR = Path(tempfile.mkdtemp(prefix="inertia_scaled_ir_"))
        jax.config.update("jax_dump_ir_to", str(IR_DIR))
    except Exception:  # an older JAX without the option: no HLO sizes
        IR_DIR = None
    log = CompileLog()
    for name in ("jax._src.dispatch", "jax._src.interpreters.pxla", "jax._src.pjit", "jax"):
        lg = logging.getLogger(name)
        lg.addHandler(log)
        lg.propagate = False
    load_before = bench.load()

    model = npc.models.from_mjcf(rb.iiwa14(), warn_constraints=False)
    N, n = 6, model.dim
    law = npc.controllers.law_class(args.law)
    net = npc.Network(npc.Graph.ring(N), model, law(Pi=3.5, Delta=1.0, K=npc.gains.InertiaScaled(args.k)), 0.2)
    rng = np.random.default_rng(0)
    q0 = 0.2 + rng.uniform(-0.3, 0.3, (N, n))
    v0 = rng.uniform(-0.2, 0.2, (N, n))
    x0, _ = prepare_state(net, q0, v0, None)
    dt, steps = 1e-3, int(round(args.t_final / 1e-3))
    out: dict = {}

    lim = stage("check_dt_cold", lambda: max_stable_dt(net, x0), log, out)
    stage("check_dt_warm", lambda: max_stable_dt(net, x0), log, out)
    out["check_dt_limit_s"], out["check_dt_rate"] = lim
    if args.compare:
        stiff = net.replace(controller=law(Pi=3.5, Delta=1.0, K=args.k))
        lim_K = stage("check_dt_cold_K", lambda: max_stable_dt(stiff, x0), log, out)
        stage("check_dt_warm_K", lambda: max_stable_dt(stiff, x0), log, out)
        out["check_dt_limit_K_s"], out["check_dt_rate_K"] = lim_K

    def run():
        tr = npc.simulate(net, q0, v0, dt=dt, num_steps=steps, save_every=10, check_dt="off")
        jax.block_until_ready(tr.q)
        return tr

    tr = stage("simulate_first", run, log, out)
    stage("simulate_second", run, log, out)
    cert = stage("certify_cold", lambda: npc.certify(net, tr), log, out)
    stage("certify_warm", lambda: npc.certify(net, tr), log, out)
    out["ok"] = bool(np.all(np.asarray(tr.ok)))
    out["holds"] = bool(np.all(cert.holds))
    out["beta_tight"] = float(np.min(cert.beta_tight))
    out["measured_rate"] = float(np.min(cert.measured_rate))
    out["load_before"], out["load_after"] = load_before, bench.load()
    out["import_s"] = import_s

    rows = []
    for key, label in [("check_dt_cold", "`check_dt` cold (closed form)"), ("check_dt_warm", "`check_dt` warm"),
                       ("check_dt_cold_K", "`check_dt` cold, K = 12 (Jacobian)"), ("check_dt_warm_K", "`check_dt` warm, K = 12"),
                       ("simulate_first", "`simulate` first call"), ("simulate_second", "`simulate` second call"),
                       ("certify_cold", "`certify` cold"), ("certify_warm", "`certify` warm")]:
        if key not in out:
            continue
        b = BUDGET.get(key)
        rows.append([label, f"{out[key]['s']:.2f}", f"<= {b:g}" if b else "", bench.verdict(out[key]["s"] <= b) if b else "",
                     compile_summary(out[key]["compiles"]), hlo_summary(out[key])])
    md = (f"### Inertia-scaled gains: a ring of six iiwa14-like arms, {law.title}, `K = InertiaScaled({args.k:g})`, "
          f"RK4, dt = 1e-3, {args.t_final:g} s ({steps} steps)\n\n{bench.machine()}; load average before "
          f"{load_before}, after {out['load_after']}.\n\n"
          + bench.table(["stage", "seconds", "budget", "", "where the time goes (jax_log_compiles)",
                                 "largest lowered module (StableHLO text)"], rows)
          + f"\n\n`check_dt`: fastest linearized rate {out['check_dt_rate']:.4g} 1/s, largest stable dt "
          f"{out['check_dt_limit_s']:.3g} s (dt = 1e-3 passes)"
          + (f"; constant K = {args.k:g}: rate {out['check_dt_rate_K']:.4g} 1/s, largest stable dt "
             f"{out['check_dt_limit_K_s']:.3g} s (dt = 1e-3 refused)" if args.compare else "")
          + f". Rollout finished: {out['ok']}; certificate holds: {out['holds']}, beta_tight = "
          f"{out['beta_tight']:.4g} 1/s (2k), measured rate {out['measured_rate']:.4g} 1/s.\n")
    print(md)
    bench.save_json("inertia_scaled", {k: (v if not isinstance(v, dict) else {"s": v["s"], "hlo": v.get("hlo")})
                                       for k, v in out.items()})
    if not args.no_write:
        bench.write_section("inertia_scaled", md)


if __name__ == "__main__":
    main()
