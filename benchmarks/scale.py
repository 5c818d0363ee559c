"""Scale: one trajectory of Proposition 1 on rings and random sparse graphs of 10^3 to 10^6 agents
(issue 6, item 4).

Each run is one trajectory (batch of one) of the paper's law (artificial springs, Pi = 3.5,
K = 12, K_zeta = 5, unit point masses, q_d = 0.36) for ``--steps`` RK4 steps of dt = 1e-3
(``--big-steps`` at N >= 10^6),
float64, on

* a ring of N agents (E = N), and
* a random sparse graph of mean degree 4 (E = 2N): the ring plus N distinct random chords drawn
  with numpy (seed 0; no self-loops, no repeated pairs). ``npc.Graph.random_connected`` is
  O(N^2) and would take hours at 10^6, so the edges are built here and handed to ``npc.Graph``.

Every (graph, N, implementation) runs in a **fresh subprocess**, which reports its peak resident
memory (``resource.getrusage(RUSAGE_SELF).ru_maxrss``: the JAX runtime, compilation and the
run) and the same figure just before the first ``simulate`` (after importing and building:
the baseline), the graph construction time (``npc.Graph(N, edges)``, timed separately), the
first call (compilation included) and the best of up to 3 timed calls (``check_dt="off"``; the
states are saved only at the start and the end). Cost = wall / (N x steps), in ns per
agent-step.

For contrast, a dense incidence matrix: the same RK4 written in the script with ``B`` as a
``jnp`` (N x E) float64 array (``B^T s`` and ``B grad P`` as matrix-vector products), run up to
the largest N whose matrix fits in ``--dense-max-gb`` (it needs 8 N E bytes); at large N it runs
fewer steps (``--dense-budget``) and the per-step cost is extrapolated (the table says so).

Targets: <= 40 ns per agent-step at N = 10^6, per-agent cost within 2x from 10^3 to 10^6,
peak memory <= 1 GB at N = 10^6. Writes its table between ``<!-- scale:start -->`` and
``<!-- scale:end -->`` of benchmarks/RESULTS.md.

    python benchmarks/scale.py                      # N = 1e3 .. 1e6, ring and random (~4 min)
    python benchmarks/scale.py --quick              # N = 1e3, 1e4, 100 steps
    python benchmarks/scale.py --sizes 1000,1000000 --kinds ring --steps 500
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

import _bench as bench

DT = 1e-3
TARGET_NS, TARGET_SPREAD, TARGET_GB = 40.0, 2.0, 1.0


def edges_for(kind: str, N: int, seed: int = 0):
    """``(E, 2)`` int64 edges: a ring, or a ring plus N random chords (mean degree 4)."""
    import numpy as np

    i = np.arange(N, dtype=np.int64)
    ring = np.stack([i, (i + 1) % N], axis=1)
    if kind == "ring":
        return ring
    rng = np.random.default_rng(seed)
    key = lambda e: np.minimum(e[:, 0], e[:, 1]) * N + np.maximum(e[:, 0], e[:, 1])  # noqa: E731
    taken = key(ring)
    chords = np.zeros((0, 2), np.int64)
    while chords.shape[0] < N:
        m = int(1.2 * (N - chords.shape[0])) + 16
        c = rng.integers(0, N, size=(m, 2), dtype=np.int64)
        c = c[c[:, 0] != c[:, 1]]
        c = np.concatenate([chords, c])
        k = key(c)
        _, first = np.unique(k, return_index=True)
        first.sort()
        c, k = c[first], k[first]
        c = c[~np.isin(k, taken)]
        chords = c[:N]
    return np.concatenate([ring, chords])


# ---------------------------------------------------------------------- the dense contrast
def dense_rollout(Bm, steps: int, p):
    """RK4 of Prop. 1 for point masses with a dense incidence matrix ``Bm (N, E)``; one sample."""
    import jax
    import jax.numpy as jnp

    Pi, K, Kz, m, qd, dt = (p[k] for k in ("Pi", "K", "K_zeta", "m", "qd", "dt"))

    def f(x):
        q, v, z = x
        qt = q - qd
        s = v + Pi * qt
        gP = Kz * z
        BgP = Bm @ gP
        a = (-(m * Pi) * v - K * s - Pi * qt - BgP) / m
        return v, a, jnp.einsum("ne,n->e", Bm, s) - gP

    def step(x, _):
        tm = jax.tree_util.tree_map
        k1 = f(x)
        k2 = f(tm(lambda a, k: a + 0.5 * dt * k, x, k1))
        k3 = f(tm(lambda a, k: a + 0.5 * dt * k, x, k2))
        k4 = f(tm(lambda a, k: a + dt * k, x, k3))
        return tm(lambda a, b, c, d, e: a + dt / 6 * (b + 2 * c + 2 * d + e), x, k1, k2, k3, k4), None

    @jax.jit
    def run(x):
        return jax.lax.scan(step, x, None, length=steps)[0]

    return run


def child(kind: str, N: int, steps: int, impl: str, repeats: int, dense_budget: float) -> dict:
    bench.enable_x64()
    import jax.numpy as jnp
    import numpy as np

    import netpbc as npc

    out = {"kind": kind, "N": N, "impl": impl, "steps": steps}
    t0 = time.perf_counter()
    e = edges_for(kind, N)
    out["edges_s"] = time.perf_counter() - t0
    out["E"] = int(e.shape[0])
    t0 = time.perf_counter()
    g = npc.Graph(N, e)
    out["graph_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    net = npc.Network(g, npc.models.PointMass(1.0), npc.controllers.ArtificialSpring(Pi=3.5, K=12.0, K_zeta=5.0), 0.36)
    out["network_s"] = time.perf_counter() - t0
    rng = np.random.default_rng(1)
    q0, v0 = rng.uniform(-1, 1, (N, 1)), rng.uniform(-0.5, 0.5, (N, 1))
    out["rss_base_mb"] = bench.rss_mb()
    if impl == "netpbc":
        fn = lambda: npc.simulate(net, q0, v0, steps * DT, DT, save_every=steps, check_dt="off").q  # noqa: E731
        run_steps = steps
    else:
        E = out["E"]
        Bm = np.zeros((N, E))
        Bm[e[:, 0], np.arange(E)] = -1.0
        Bm[e[:, 1], np.arange(E)] = 1.0
        Bj = jnp.asarray(Bm)
        del Bm
        x0 = (jnp.asarray(q0[:, 0]), jnp.asarray(v0[:, 0]), jnp.zeros(E))
        p = dict(Pi=3.5, K=12.0, K_zeta=5.0, m=1.0, qd=0.36, dt=DT)
        probe = dense_rollout(Bj, 2, p)
        probe(x0)[0].block_until_ready()
        _, w2, _ = bench.timed(lambda: probe(x0)[0])
        run_steps = int(max(2, min(steps, dense_budget / max(w2 / 2, 1e-9))))
        run = dense_rollout(Bj, run_steps, p)
        fn = lambda: run(x0)[0]  # noqa: E731
        if N <= 2000:  # the contrast computes the same trajectory
            ref = npc.simulate(net, q0, v0, run_steps * DT, DT, save_every=run_steps, check_dt="off").q
            out["max_diff_vs_netpbc"] = float(np.abs(np.asarray(fn()) - np.asarray(ref)[-1, :, 0]).max())
    _, first, _ = bench.timed(fn)
    out["first_s"] = first
    # repeats until 20 s are spent (at least one timed call): one call at N = 10^6 (a minute)
    _, wall, cpu, reps = bench.best_of(fn, k=repeats, budget_s=20.0)
    out.update(run_steps=run_steps, wall_s=wall, cpu_ratio=cpu / wall, reps=reps,
               ns_per_agent_step=wall / (N * run_steps) * 1e9, rss_peak_mb=bench.rss_mb())
    return out


def profile_child(kind: str, N: int) -> dict:
    """What one sparse RK4 step costs at ``N``: XLA's ``cost_analysis()`` and kernel count of the
    compiled ``netpbc.simulation.rk4_step``, its measured time (20 calls), and the machine's
    streaming bandwidth (``a + b`` on 2^24-element float64 arrays)."""
    bench.enable_x64()
    import re

    import jax
    import jax.numpy as jnp
    import numpy as np

    import netpbc as npc
    from netpbc.simulation import prepare_state, rk4_step

    net = npc.Network(npc.Graph(N, edges_for(kind, N)), npc.models.PointMass(1.0),
                      npc.controllers.ArtificialSpring(Pi=3.5, K=12.0, K_zeta=5.0), 0.36)
    rng = np.random.default_rng(1)
    x0, _ = prepare_state(net, rng.uniform(-1, 1, (N, 1)), rng.uniform(-0.5, 0.5, (N, 1)), None)
    step = jax.jit(lambda x: rk4_step(net, 0.0, x, DT)[0])
    comp = step.lower(x0).compile()
    cost = comp.cost_analysis()
    cost = cost[0] if isinstance(cost, (list, tuple)) else cost
    hlo = comp.as_text()
    entry = hlo[hlo.find("ENTRY"):]
    kernels = len(re.findall(r"= \S+ fusion\(", entry)) + len(re.findall(r"= \S+ (?:scatter|gather)\(", entry))
    x = step(x0)
    jax.block_until_ready(x)
    t = []
    for _ in range(20):
        t0 = time.perf_counter()
        x = step(x)
        jax.block_until_ready(x)
        t.append(time.perf_counter() - t0)
    a, b = jnp.ones(2**24), jnp.full(2**24, 2.0)
    add = jax.jit(lambda a, b: a + b)
    add(a, b).block_until_ready()
    bw = []
    for _ in range(5):
        t0 = time.perf_counter()
        add(a, b).block_until_ready()
        bw.append(3 * 8 * 2**24 / (time.perf_counter() - t0) / 1e9)
    return {"kind": kind, "N": N, "E": net.num_edges, "flop_per_agent": float(cost.get("flops", 0)) / N,
            "bytes_per_agent": float(cost.get("bytes accessed", 0)) / N, "kernels": kernels,
            "scatters": len(re.findall(r"= \S+ scatter\(", hlo)), "gathers": len(re.findall(r"= \S+ gather\(", hlo)),
            "ns_per_agent_step": min(t) / N * 1e9, "bandwidth_gbs": max(bw)}


def run_child(kind, N, steps, impl, repeats, dense_budget) -> dict:
    cmd = [sys.executable, os.path.abspath(__file__), "--child", f"{kind},{N},{steps},{impl},{repeats},{dense_budget}"]
    t0 = time.perf_counter()
    p = subprocess.run(cmd, capture_output=True, text=True)
    if p.returncode != 0:
        return {"kind": kind, "N": N, "impl": impl, "failed": (p.stderr.strip().splitlines() or ["?"])[-1][:160],
                "process_s": time.perf_counter() - t0}
    r = json.loads(p.stdout.strip().splitlines()[-1])
    r["process_s"] = time.perf_counter() - t0
    return r


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sizes", default="1000,10000,100000,1000000")
    ap.add_argument("--kinds", default="ring,random")
    ap.add_argument("--steps", type=int, default=1000)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--big-steps", type=int, default=100, help="steps at N >= 10^6 (default 100: one call of 1000 steps "
                    "on the random graph takes 4 min here; the per-step cost is constant along the scan; 0: --steps)")
    ap.add_argument("--dense-max-gb", type=float, default=1.0, help="largest dense incidence matrix to build (GB)")
    ap.add_argument("--dense-budget", type=float, default=3.0, help="seconds of dense steps per run (fewer steps at large N)")
    ap.add_argument("--no-dense", action="store_true")
    ap.add_argument("--no-profile", action="store_true", help="skip the one-step profiles at the two largest N")
    bench.add_output_args(ap, child=True)
    args = ap.parse_args(argv)
    if args.child:
        kind, N, steps, impl, reps, budget = args.child.split(",")
        if impl == "profile":
            print(json.dumps(profile_child(kind, int(N))))
        else:
            print(json.dumps(child(kind, int(N), int(steps), impl, int(reps), float(budget))))
        return 0
    if args.quick:
        args.sizes, args.steps, args.repeats, args.dense_budget, args.dense_max_gb = "1000,10000", 100, 1, 1.0, 0.1
    sizes = [int(float(s)) for s in args.sizes.split(",")]
    kinds = [k.strip() for k in args.kinds.split(",")]
    t_start = time.perf_counter()
    log = lambda s: print(s, flush=True)  # noqa: E731
    log(bench.machine())
    res = []
    for kind in kinds:
        for N in sizes:
            steps = args.steps if N < 10**6 or not args.big_steps else args.big_steps
            r = run_child(kind, N, steps, "netpbc", args.repeats if N < 10**6 else 1, args.dense_budget)
            res.append(r)
            log(f"  {kind} N={N:>8} netpbc: " + (r.get("failed") or f"{r['ns_per_agent_step']:.1f} ns/agent-step, "
                f"peak {r['rss_peak_mb']:.0f} MiB (base {r['rss_base_mb']:.0f}), graph {r['graph_s']:.2f} s, "
                f"first {r['first_s']:.1f} s, best {r['wall_s']:.2f} s"))
        if not args.no_dense:
            for N in sizes:
                E = N if kind == "ring" else 2 * N
                gb = 8.0 * N * E / 1e9
                if gb > args.dense_max_gb:
                    res.append({"kind": kind, "N": N, "impl": "dense", "skipped": f"B needs {gb:,.0f} GB"})
                    continue
                r = run_child(kind, N, args.steps, "dense", 1 if N > 2000 else args.repeats, args.dense_budget)
                res.append(r)
                log(f"  {kind} N={N:>8} dense: " + (r.get("failed") or f"{r['ns_per_agent_step']:.1f} ns/agent-step "
                    f"({r['run_steps']} steps), peak {r['rss_peak_mb']:.0f} MiB"))
    profiles = []
    if not args.no_profile:
        for kind in kinds:
            for N in sorted({sizes[-1], sizes[-2] if len(sizes) > 1 else sizes[-1]}):
                r = run_child(kind, N, 0, "profile", 0, 0.0)
                profiles.append(r)
                log(f"  profile {kind} N={N}: " + (r.get("failed") or
                    f"{r['kernels']} kernels ({r['scatters']} scatters, {r['gathers']} gathers), "
                    f"{r['bytes_per_agent']:.0f} B and {r['flop_per_agent']:.0f} flop per agent-step, "
                    f"{r['ns_per_agent_step']:.1f} ns per agent-step, bandwidth {r['bandwidth_gbs']:.1f} GB/s"))
    summary = summarise(res, sizes, kinds)
    md = markdown(args, res, summary, sizes, kinds, time.perf_counter() - t_start, profiles)
    print(md)
    bench.save_json("scale" + (".quick" if args.quick else ""), {"machine": bench.machine_dict(), "runs": res, "headline": summary,
                                                              "profiles": profiles, "quick": args.quick})
    if not args.no_write and (args.write or not args.quick):
        bench.write_section("scale", md)
        print(f"wrote {bench.RESULTS}")
    return 0


def summarise(res, sizes, kinds):
    out = {}
    for kind in kinds:
        rs = {r["N"]: r for r in res if r["kind"] == kind and r["impl"] == "netpbc" and "ns_per_agent_step" in r}
        if not rs:
            continue
        big = max(rs)
        ns = [r["ns_per_agent_step"] for r in rs.values()]
        out[kind] = {"largest_N": big, "ns_at_largest": rs[big]["ns_per_agent_step"], "spread": max(ns) / min(ns),
                     "peak_gb_at_largest": rs[big]["rss_peak_mb"] / 1024, "graph_s_at_largest": rs[big]["graph_s"],
                     "sizes": sorted(rs)}
    return out


def markdown(args, res, summary, sizes, kinds, seconds, profiles=()):
    rows = []
    for r in res:
        if r.get("skipped") or r.get("failed"):
            rows.append([r["kind"], f"{r['N']:,}", r["impl"], "-", "-", "-", "-", "-", "-", "-", r.get("skipped") or r.get("failed")])
            continue
        steps_note = "" if r["run_steps"] == r["steps"] else f" ({r['run_steps']} steps, extrapolated)"
        rows.append([r["kind"], f"{r['N']:,}", r["impl"] + steps_note, f"{r['E']:,}", f"**{r['ns_per_agent_step']:.1f}**",
                     bench.fmt(r["wall_s"]), f"{r['cpu_ratio']:.2f}", f"{r['rss_peak_mb']:,.0f}", f"{r['rss_base_mb']:,.0f}",
                     f"{r['graph_s']:.2f}", f"first call {r['first_s']:.1f} s" + (f"; diff vs netpbc {r['max_diff_vs_netpbc']:.1e}"
                                                                                 if "max_diff_vs_netpbc" in r else "")])
    lines = [
        "## Scale: one trajectory, 10^3 to 10^6 agents (`benchmarks/scale.py`)",
        "",
        f"`python benchmarks/scale.py{' --quick' if args.quick else ''}` on {bench.machine()}; the script took {seconds:.0f} s.",
        "",
        f"Prop. 1 (artificial springs), unit point masses, one trajectory, {args.steps} RK4 steps of dt = {DT:g}"
        + (f" ({args.big_steps} at N >= 10^6, one timed call after the compiling one: the per-step cost is constant "
           "along the scan)" if args.big_steps else "") + ", saved at "
        "the start and the end; ring (E = N) and ring + N random chords (mean degree 4, E = 2N, numpy, seed 0). Each "
        "row is a fresh process: peak RSS is `ru_maxrss` (JAX runtime + compilation + run), base is the same just before "
        "the first `simulate` (after importing and building). `npc.Graph(N, edges)` is timed separately (graph column). "
        "Times are the best of up to 3 calls after a first (compiling) call. dense: the same RK4 with a jnp (N x E) "
        "incidence matrix, written in the script, for contrast.",
        "",
        bench.table(["graph", "N", "implementation", "E", "ns per agent-step", "wall (s)", "CPU/wall", "peak RSS (MiB)",
                     "base RSS (MiB)", "npc.Graph (s)", "notes"], rows, "lrlrrrrrrrl"),
        "",
    ]
    for kind, s in summary.items():
        if s["largest_N"] < 10**6:
            lines.append(f"{kind}: largest N run {s['largest_N']:,} (targets are stated at 10^6: not evaluated).")
            continue
        lines.append(
            f"{kind}: {s['ns_at_largest']:.1f} ns per agent-step at N = 10^6 (target <= {TARGET_NS:g}: "
            f"{bench.verdict(s['ns_at_largest'] <= TARGET_NS)}); per-agent cost spread (max/min over N = "
            f"{', '.join(f'{n:,}' for n in s['sizes'])}) {s['spread']:.2f}x (target <= {TARGET_SPREAD:g}x: "
            f"{bench.verdict(s['spread'] <= TARGET_SPREAD)}); peak memory {s['peak_gb_at_largest']:.2f} GiB (target <= "
            f"{TARGET_GB:g} GB: {bench.verdict(s['peak_gb_at_largest'] * 1.073741824 <= TARGET_GB)}); `npc.Graph` "
            f"{s['graph_s_at_largest']:.2f} s.")
    good = [p for p in profiles if "kernels" in p]
    if good:
        lines += ["", "Profile of one sparse RK4 step (`jax.jit(netpbc.simulation.rk4_step)` alone, XLA `cost_analysis()` of "
                  "the compiled step, best of 20 calls; streaming bandwidth: `a + b` on two 2^24-element float64 arrays):", "",
                  bench.table(["graph", "N", "kernels (scatter, gather ops in them)", "bytes per agent-step", "flop per agent-step",
                               "ns per agent-step", "bandwidth (GB/s)", "bytes / bandwidth (ns per agent-step)"],
                              [[p["kind"], f"{p['N']:,}", f"{p['kernels']} ({p['scatters']}, {p['gathers']})",
                                f"{p['bytes_per_agent']:.0f}", f"{p['flop_per_agent']:.0f}", f"{p['ns_per_agent_step']:.1f}",
                                f"{p['bandwidth_gbs']:.1f}", f"{p['bytes_per_agent'] / p['bandwidth_gbs']:.1f}"] for p in good],
                              "lrrrrrrr"), "",
                  "What limits it: one step is a chain of small kernels (the scatters of `B grad P` break XLA's loop "
                  "fusion in every RK4 stage) that move several hundred bytes per agent-step for a few dozen flop. "
                  + " ".join(f"{p['kind']}, N = {p['N']:,}: {p['ns_per_agent_step']:.0f} ns measured against "
                             f"{p['bytes_per_agent'] / p['bandwidth_gbs']:.0f} ns for its bytes at streaming bandwidth "
                             f"({p['ns_per_agent_step'] / (p['bytes_per_agent'] / p['bandwidth_gbs']):.2f}x)." for p in good)
                  + " Where the ratio is well below 1 the state and stage arrays are served from the caches; once they "
                  "no longer fit (N = 10^6: tens of MB per array) the step moves towards the bytes / bandwidth figure: "
                  "memory traffic, not arithmetic, sets the cost. The random graph's gathers and scatters hit random "
                  "addresses (about one cache miss per edge endpoint), which is why its per-agent cost grows with N and "
                  "the ring's hardly does. Under 40 ns at 10^6 needs fewer passes over memory per step (gather-only "
                  "incidence lists so that one fused kernel computes a stage; a locality-preserving agent order for "
                  "random graphs), not faster arithmetic."]
    return "\n".join(lines)


if __name__ == "__main__":
    raise SystemExit(main())
