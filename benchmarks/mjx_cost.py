"""What MJCF / MuJoCo MJX costs: the same two-link-arm network, closed form against MJCF (issue 6, item 7).

Network: six unequal two-link arms on a ring under ``BacksteppingSync`` (Prop. 2: Pi = 3.5,
Delta = 1, K = 12) tracking ``0.5 sin t`` on both joints (examples/mjcf_ring.toml's masses,
inertia scaled with mass), RK4 at dt = 1e-3, float64. The agent model is, in turn,

* ``TwoLinkArm``: netpbc's closed-form Spong arm;
* ``from_mjcf(examples/two_link_arm.xml, backend="tree")``: netpbc's unrolled rigid-body code on
  the compiled MuJoCo model (the default backend for this file);
* ``from_mjcf(..., backend="mjx")``: MJX's own pipeline (``crb``/``full_m``, ``qfrc_bias``, ``C w``
  by a JVP);
* ``plant="mjx"`` (with each backend for the law): MJX steps the physics (``mjx.step`` per agent,
  the law's torque held over each step), so it differs from the RK4 plant by O(dt).

Each variant runs in a **fresh subprocess** (compilation caches do not carry over): the first
call (tracing + XLA compilation + one run) and the best of ``--repeats`` further calls; compile
time = first call - best call. Cost per agent-step = wall / (samples x agents x steps). The
trajectories are compared with the closed form's (max |q - q_TwoLinkArm| at the end).

Writes its table between ``<!-- mjx_cost:start -->`` and ``<!-- mjx_cost:end -->`` of
benchmarks/RESULTS.md.

    python benchmarks/mjx_cost.py                  # 256 samples, 1000 steps (~2 min)
    python benchmarks/mjx_cost.py --quick
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

import _bench as bench

VARIANTS = {
    "closed form `TwoLinkArm`": ("library", "model"),
    "MJCF, backend=\"tree\"": ("tree", "model"),
    "MJCF, backend=\"mjx\"": ("mjx", "model"),
    "MJCF tree law, `plant=\"mjx\"`": ("tree", "mjx"),
    "MJCF mjx law, `plant=\"mjx\"`": ("mjx", "mjx"),
}


def network(model_kind: str):
    import numpy as np

    import netpbc as npc

    net, p = bench.arm_network()
    if model_kind == "library":
        return net
    masses = np.stack([p["m1"], p["m2"]], axis=1)
    model = npc.models.from_mjcf(str(bench.ROOT / "examples" / "two_link_arm.xml"), body_mass=masses, backend=model_kind)
    return net.replace(model=model)


def child(model_kind: str, plant: str, B: int, steps: int, repeats: int, out_path: str) -> dict:
    bench.enable_x64()
    import numpy as np

    import netpbc as npc

    t0 = time.perf_counter()
    net = network(model_kind)
    build = time.perf_counter() - t0
    rng = np.random.default_rng(0)
    q0, v0 = rng.uniform(-1, 1, (B, 6, 2)), rng.uniform(-0.5, 0.5, (B, 6, 2))
    kw = {"check_dt": "off", "plant": plant}
    fn = lambda: npc.simulate(net, q0, v0, steps * 1e-3, 1e-3, save_every=steps, **kw).q  # noqa: E731
    q, first, _ = bench.timed(fn)
    _, wall, cpu, reps = bench.best_of(fn, k=repeats, budget_s=20)
    np.save(out_path, np.asarray(q)[:, -1])
    return {"model": model_kind, "plant": plant, "build_s": build, "first_s": first, "wall_s": wall, "cpu_ratio": cpu / wall,
            "reps": reps, "compile_s": first - wall, "ns_per_agent_step": wall / (B * 6 * steps) * 1e9,
            "us_per_traj_step": wall / (B * steps) * 1e6, "rss_mb": bench.rss_mb()}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--samples", type=int, default=256)
    ap.add_argument("--steps", type=int, default=1000)
    ap.add_argument("--repeats", type=int, default=3)
    bench.add_output_args(ap, child=True)
    args = ap.parse_args(argv)
    if args.child:
        mk, plant, B, steps, reps, path = args.child.split(",")
        print(json.dumps(child(mk, plant, int(B), int(steps), int(reps), path)))
        return 0
    if args.quick:
        args.samples, args.steps, args.repeats = 16, 50, 1
    import tempfile

    import numpy as np

    t_start = time.perf_counter()
    log = lambda s: print(s, flush=True)  # noqa: E731
    log(bench.machine())
    res = {}
    with tempfile.TemporaryDirectory() as tmp:
        for label, (mk, plant) in VARIANTS.items():
            path = os.path.join(tmp, f"{mk}-{plant}.npy")
            cmd = [sys.executable, os.path.abspath(__file__), "--child", f"{mk},{plant},{args.samples},{args.steps},{args.repeats},{path}"]
            p = subprocess.run(cmd, capture_output=True, text=True)
            if p.returncode != 0:
                res[label] = {"failed": (p.stderr.strip().splitlines() or ["?"])[-1][:160]}
                log(f"  {label}: failed: {res[label]['failed']}")
                continue
            r = json.loads(p.stdout.strip().splitlines()[-1])
            r["q_end"] = np.load(path)
            res[label] = r
            log(f"  {label}: {r['ns_per_agent_step']:.0f} ns/agent-step, compile {r['compile_s']:.1f} s, best {r['wall_s']:.3f} s")
    base = next(iter(res.values()))
    for r in res.values():
        if "q_end" in r and "q_end" in base:
            r["diff_vs_closed_form"] = float(np.abs(r.pop("q_end") - base["q_end"]).max()) if r is not base else 0.0
    base.pop("q_end", None)
    md = markdown(args, res, time.perf_counter() - t_start)
    print(md)
    ok = {k: v for k, v in res.items() if "ns_per_agent_step" in v}
    ref = ok.get("closed form `TwoLinkArm`")
    head = {k: {"ns_per_agent_step": v["ns_per_agent_step"], "compile_s": v["compile_s"],
                "ratio": v["ns_per_agent_step"] / ref["ns_per_agent_step"] if ref else None} for k, v in ok.items()}
    bench.save_json("mjx_cost" + (".quick" if args.quick else ""), {"machine": bench.machine_dict(), "rows": res, "headline": head, "quick": args.quick})
    if not args.no_write and (args.write or not args.quick):
        bench.write_section("mjx_cost", md)
        print(f"wrote {bench.RESULTS}")
    return 0


def markdown(args, res, seconds):
    ref = res.get("closed form `TwoLinkArm`", {})
    rows = []
    for label, r in res.items():
        if "failed" in r:
            rows.append([label] + ["-"] * 8 + [r["failed"]])
            continue
        rel = r["ns_per_agent_step"] / ref["ns_per_agent_step"] if ref.get("ns_per_agent_step") else None
        crel = r["compile_s"] / ref["compile_s"] if ref.get("compile_s") else None
        rows.append([label, f"**{r['ns_per_agent_step']:,.0f}**", "-" if rel is None else f"{rel:.1f}x",
                     f"{r['us_per_traj_step']:.2f}", bench.fmt(r["wall_s"]), f"{r['cpu_ratio']:.2f}",
                     f"**{r['compile_s']:.1f}**", "-" if crel is None else f"{crel:.1f}x", f"{r['rss_mb']:,.0f}",
                     bench.fmt(r.get("diff_vs_closed_form"))])
    lines = [
        "## What MJCF and MJX cost (`benchmarks/mjx_cost.py`)",
        "",
        f"`python benchmarks/mjx_cost.py{' --quick' if args.quick else ''}` on {bench.machine()}; the script took {seconds:.0f} s.",
        "",
        f"Six unequal two-link arms on a ring, Prop. 2, sinusoid; {args.samples} samples x {args.steps} RK4 steps of dt = 1e-3; "
        "default `workers` (all cores). Each row a fresh process; compile = first call - best call (tracing and XLA "
        "compilation); peak RSS of that process. Last column: max |q(T) - q(T) of the closed form| over samples "
        "(`plant=\"mjx\"` holds the torque over each step: O(dt)).",
        "",
        bench.table(["agent model / plant", "ns per agent-step", "vs closed form", "us per trajectory-step", "best wall (s)",
                     "CPU/wall", "compile (s)", "compile vs closed form", "peak RSS (MiB)", "max diff vs closed form"],
                    rows, "lrrrrrrrrr"),
    ]
    return "\n".join(lines)


if __name__ == "__main__":
    raise SystemExit(main())
