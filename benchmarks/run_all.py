"""Run every issue-6 benchmark, then write the headline table at the top of benchmarks/RESULTS.md.

Runs, one after the other (never two at once: they time the machine), ``monte_carlo.py`` (the
four laws, then ``--laws arms``), ``kernel.py``, ``scale.py``, ``gradients.py`` and ``mjx_cost.py``; each writes its own section of
RESULTS.md and its figures to ``benchmarks/_results/NAME.json``. The tuning comparison
(``tuning_vs_cmaes.py``) is not rerun unless ``--with-tuning``: its section of RESULTS.md is read
as it stands. Then the headline (one line per target of issue 6: measured value, target,
met/missed) goes between ``<!-- headline:start -->`` and ``<!-- headline:end -->`` at the top of
RESULTS.md, and a Markdown snippet (headline + machine) for README.md is printed.

    python benchmarks/run_all.py                 # everything, default sizes (~25 min on 2 cores)
    python benchmarks/run_all.py --quick         # smoke run of every script (RESULTS.md untouched)
    python benchmarks/run_all.py --headline-only # rebuild the headline from the last results
    python benchmarks/run_all.py --only kernel,scale
"""

from __future__ import annotations

import argparse
import os
import re
import subprocess
import sys
import time

import _bench as bench

SCRIPTS = ("monte_carlo", "monte_carlo_arms", "kernel", "scale", "gradients", "mjx_cost")
ARGS = {"monte_carlo_arms": ("monte_carlo", ["--laws", "arms"])}  # result name -> (script, arguments)


def run(name: str, quick: bool, extra: list[str]) -> dict:
    script, args = ARGS.get(name, (name, []))
    cmd = [sys.executable, str(bench.HERE / f"{script}.py")] + (["--quick"] if quick else []) + args + extra
    print(f"\n##### {' '.join(cmd[1:])}", flush=True)
    t0 = time.perf_counter()
    p = subprocess.run(cmd)
    return {"name": name, "rc": p.returncode, "seconds": time.perf_counter() - t0}


def tuning_lines() -> list[dict]:
    """The tuner-vs-CMA-ES results, read from its section of RESULTS.md."""
    text = bench.RESULTS.read_text() if bench.RESULTS.exists() else ""
    m = re.search(r"<!-- tuning:start -->(.*?)<!-- tuning:end -->", text, re.S)
    if not m:
        return []
    out = []
    for prob, frac, verdict in re.findall(r"Result \(([\w-]+)\):.*?, ([0-9.]+) of CMA-ES's: target <= 1/5 \*\*(\w+)\*\*", m.group(1)):
        out.append({"problem": prob, "fraction": float(frac), "met": verdict == "met"})
    return out


def headline_rows() -> tuple[list[list[str]], list[str]]:
    rows, notes = [], []

    def add(item, what, value, target, ok, where):
        rows.append([item, what, value, target, bench.verdict(ok), where])

    parts = [bench.load_json(n) for n in ("monte_carlo", "monte_carlo_arms")]
    parts = [p["headline"] for p in parts if p]
    if parts:
        h = {"winners": {}}
        for key in ("vs_scipy", "vs_diffrax"):
            vals = {c: v for p in parts if key in p for c, v in p[key]["all"].items()}
            if vals:
                where = min(vals, key=vals.get)
                h[key] = {"min": vals[where], "where": where, "all": vals}
        for p in parts:
            h["winners"].update(p.get("winners", {}))
        for key, label, tgt in (("vs_scipy", "netpbc vs `solve_ivp` loop, equal accuracy", 200), ("vs_diffrax", "netpbc vs diffrax (best variant), equal accuracy", 1.5)):
            if key in h:
                allv = ", ".join(f"{c} {v:,.1f}x" for c, v in h[key]["all"].items())
                add("2", label, f"{h[key]['min']:,.1f}x (worst: {h[key]['where']})", f">= {tgt:g}x", h[key]["min"] >= tgt,
                    f"monte_carlo ({allv})")
        winners = ", ".join(f"{c}: {w.split('=')[-1] if w else '-'}" for c, w in h.get("winners", {}).items())
        notes.append(f"Monte Carlo winners (netpbc method): {winners}.")
    k = bench.load_json("kernel")
    if k:
        h = k["headline"]
        add("3", "fixed-step RK4 throughput / compute bound", f"{100 * h['fraction']:.1f} % ({h['label'].split('(')[0].strip()})",
            ">= 25 %", h["fraction"] >= 0.25, f"kernel ({h['traj_per_s']:,.0f} traj/s; bound {k['bound_traj_per_s']:,.0f})")
        if h.get("sparse_fraction") is not None:
            add("3", "... the general sparse path alone", f"{100 * h['sparse_fraction']:.1f} %", ">= 25 %",
                h["sparse_fraction"] >= 0.25, "kernel")
    s = bench.load_json("scale")
    if s:
        for kind, v in s["headline"].items():
            if v["largest_N"] < 10**6:
                continue
            add("4", f"ns per agent-step at N = 10^6 ({kind})", f"{v['ns_at_largest']:.1f} ns", "<= 40 ns", v["ns_at_largest"] <= 40, "scale")
            add("4", f"per-agent cost spread 10^3 .. 10^6 ({kind})", f"{v['spread']:.2f}x", "<= 2x", v["spread"] <= 2, "scale")
            gb = v["peak_gb_at_largest"] * 1.073741824
            add("4", f"peak memory at N = 10^6 ({kind})", f"{gb:.2f} GB", "<= 1 GB", gb <= 1.0, "scale")
    g = bench.load_json("gradients")
    if g:
        h = g["headline"]
        add("5", "gradient time / forward time (10 000 steps, 1 000 samples)", f"{h['time_ratio']:.2f}x (save_every {h['save_every']})",
            "<= 8x", h["time_ratio"] <= 8, "gradients")
        if h.get("mem_ratio") is not None:
            add("5", "gradient extra memory / forward extra memory (RSS)", f"{h['mem_ratio']:.2f}x (save_every {h['save_every']})",
                "<= 8x", h["mem_ratio"] <= 8, f"gradients (XLA temporaries {h['xla_temp_ratio']:.2f}x)")
        if h.get("xla_total_ratio") is not None:
            add("5", "gradient extra memory / forward extra memory (XLA temporaries + outputs)",
                f"{h['xla_total_ratio']:.2f}x (save_every {h['save_every']})", "<= 8x", h["xla_total_ratio"] <= 8,
                f"gradients (temporaries alone {h['xla_temp_ratio']:.2f}x)")
    for t in tuning_lines():
        add("6", f"tuner reaches CMA-ES's best held-out cost ({t['problem']})", f"{t['fraction']:.2f} of CMA-ES's rollouts",
            "<= 1/5", t["met"], "tuning (not rerun)")
    m = bench.load_json("mjx_cost")
    if m:
        parts = [f"{lbl}: {v['ns_per_agent_step']:,.0f} ns/agent-step, compile {v['compile_s']:.0f} s"
                 + (f" ({v['ratio']:.1f}x)" if v.get("ratio") else "") for lbl, v in m["headline"].items()]
        rows.append(["7", "MJCF / MJX cost (no target)", "see mjx_cost", "-", "-", "; ".join(parts)])
    return rows, notes


def headline_markdown() -> str:
    rows, notes = headline_rows()
    machines = {n: (bench.load_json(n) or {}).get("machine") for n in SCRIPTS}
    mach = next((v for v in machines.values() if v), bench.machine_dict())
    v = mach.get("versions", {})
    when = sorted({m["date"] for m in machines.values() if m})
    lines = [
        "## Headline: issue 6 targets",
        "",
        f"Measured on {mach['cores']} cores ({mach['cpu']}), jax {v.get('jax', '?')}, numpy {v.get('numpy', '?')}, "
        f"scipy {v.get('scipy', '?')}, diffrax {v.get('diffrax', '?')}, float64; runs {when[0] if when else '?'} to "
        f"{when[-1] if when else '?'} (load averages are in each section). Every ratio compares methods timed in the same run.",
        "",
        bench.table(["item", "target", "measured", "target value", "verdict", "source / detail"], rows, "llllll"),
        "",
    ] + notes
    missed = [r for r in rows if "MISSED" in r[4]]
    if missed:
        lines += ["", "Missed targets are analysed in their sections below (what limits them, from the profiles)."]
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="smoke-run every script with --quick (RESULTS.md untouched)")
    ap.add_argument("--only", default="", help="comma list of scripts to run")
    ap.add_argument("--with-tuning", action="store_true", help="rerun tuning_vs_cmaes.py too (~3 min)")
    ap.add_argument("--headline-only", action="store_true")
    args = ap.parse_args(argv)
    names = [n for n in (args.only.split(",") if args.only else SCRIPTS) if n]
    runs = []
    if not args.headline_only:
        for n in names:
            runs.append(run(n, args.quick, []))
        if args.with_tuning and not args.quick:
            runs.append(run("tuning_vs_cmaes", False, []))
        print("\n" + "\n".join(f"{r['name']}: rc {r['rc']}, {r['seconds']:.0f} s" for r in runs))
    if args.quick:
        bad = [r for r in runs if r["rc"]]
        return 1 if bad else 0
    md = headline_markdown()
    bench.write_section(bench.HEADLINE, md)
    print(f"\nwrote the headline into {bench.RESULTS}\n")
    print("----- README snippet -----")
    print(md.replace("## Headline: issue 6 targets", "### Benchmarks (issue 6)").replace(
        "Missed targets are analysed in their sections below", "Missed targets are analysed in benchmarks/RESULTS.md") +
        "\n\nDetails, peers and profiles: [benchmarks/RESULTS.md](benchmarks/RESULTS.md); rerun with "
        "`python benchmarks/run_all.py`.")
    return 0 if all(r["rc"] == 0 for r in runs) else 1


if __name__ == "__main__":
    raise SystemExit(main())
