"""Shared by the issue-6 benchmarks (monte_carlo, kernel, scale, gradients, mjx_cost, run_all).

* :func:`machine` / :func:`machine_dict`: CPU model, cores, load average, versions, date.
* :func:`timed` / :func:`best_of`: wall and CPU seconds of a call that blocks until done
  (``block_until_ready`` on JAX outputs); CPU / wall is the number of cores a method kept busy.
* :func:`write_section`: replace the ``<!-- NAME:start -->`` ... ``<!-- NAME:end -->`` block of
  ``benchmarks/RESULTS.md`` (append it, or put the headline first, when missing); every other
  section is left as it was.
* :func:`save_json` / :func:`load_json`: each script's headline figures in
  ``benchmarks/_results/NAME.json`` (read by ``run_all.py`` for the headline table).
* :func:`netpbc_features`: what this checkout's ``netpbc.simulate`` accepts (methods, ``workers``,
  ``rtol``/``atol``, a switch for the general sparse path). The lead engineer adds integrators
  to the core while these scripts are written; the scripts ask the library rather than assume.
"""

from __future__ import annotations

import inspect
import json
import os
import platform
import re
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
RESULTS = HERE / "RESULTS.md"
JSON_DIR = HERE / "_results"
for p in (str(ROOT), str(ROOT / "tests")):
    if p not in sys.path:
        sys.path.insert(0, p)  # run from a source checkout without installing; tests/_reference.py

# ---------------------------------------------------------------------- the machine


def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover
        return os.cpu_count() or 1


def load() -> str:
    return ", ".join(f"{x:.1f}" for x in os.getloadavg()) if hasattr(os, "getloadavg") else "n/a"


def versions() -> dict[str, str]:
    out = {"python": platform.python_version()}
    for mod in ("jax", "jaxlib", "numpy", "scipy", "diffrax", "control", "mujoco"):
        try:
            m = __import__(mod)
            out[mod] = getattr(m, "__version__", "?")
        except Exception:  # noqa: BLE001
            pass
    return out


def machine_dict() -> dict:
    return {"cpu": cpu_model(), "cores": cores(), "load": load(), "date": time.strftime("%Y-%m-%d %H:%M"),
            "versions": versions(), "platform": platform.platform()}


def machine() -> str:
    v = versions()
    vs = ", ".join(f"{k} {v[k]}" for k in ("jax", "numpy", "scipy", "diffrax", "control", "mujoco") if k in v)
    return (f"{cores()} cores ({cpu_model()}), load average {load()} (1, 5, 15 min) at "
            f"{time.strftime('%Y-%m-%d %H:%M')}; {vs}; float64")


# ---------------------------------------------------------------------- timing


def block(x):
    """Wait for every JAX array in ``x`` (a pytree); numpy and None pass through."""
    try:
        import jax

        for leaf in jax.tree_util.tree_leaves(x):
            if hasattr(leaf, "block_until_ready"):
                leaf.block_until_ready()
    except ImportError:  # pragma: no cover
        pass
    return x


def timed(fn, *args, **kwargs):
    """``(result, wall_s, cpu_s)`` of one call (JAX outputs waited for)."""
    c0, t0 = time.process_time(), time.perf_counter()
    out = block(fn(*args, **kwargs))
    return out, time.perf_counter() - t0, time.process_time() - c0


def best_of(fn, k: int = 3, budget_s: float = 20.0, min_reps: int = 1):
    """Call ``fn()`` up to ``k`` times (fewer once ``budget_s`` is spent, at least ``min_reps``);
    returns ``(result of the fastest call, best wall s, its CPU s, number of calls)``."""
    best = None
    spent, reps = 0.0, 0
    while reps < max(1, min_reps) or (reps < k and spent < budget_s):
        out, wall, cpu = timed(fn)
        reps += 1
        spent += wall
        if best is None or wall < best[1]:
            best = (out, wall, cpu)
    return best[0], best[1], best[2], reps


# ---------------------------------------------------------------------- RESULTS.md

HEADLINE = "headline"


def write_section(name: str, markdown: str, path: Path = RESULTS) -> Path:
    """Replace the block between ``<!-- name:start -->`` and ``<!-- name:end -->`` of ``path``.

    A missing block is appended at the end, except the headline, which goes right after the
    file's title. Nothing outside the block changes.
    """
    start, end = f"<!-- {name}:start -->", f"<!-- {name}:end -->"
    text = path.read_text() if path.exists() else "# Benchmark results\n"
    blk = f"{start}\n{markdown.strip()}\n{end}"
    pattern = re.compile(re.escape(start) + r".*?" + re.escape(end), re.S)
    if pattern.search(text):
        text = pattern.sub(lambda _: blk, text, count=1)
    elif name == HEADLINE:
        lines = text.split("\n", 1)
        if lines[0].startswith("# "):
            text = lines[0] + "\n\n" + blk + "\n" + (lines[1] if len(lines) > 1 else "")
        else:
            text = blk + "\n\n" + text
    else:
        text = text.rstrip("\n") + "\n\n" + blk + "\n"
    path.write_text(text)
    return path


def save_json(name: str, data: dict) -> Path:
    JSON_DIR.mkdir(exist_ok=True)
    p = JSON_DIR / f"{name}.json"
    p.write_text(json.dumps(data, indent=1, default=float))
    return p


def load_json(name: str) -> dict | None:
    p = JSON_DIR / f"{name}.json"
    return json.loads(p.read_text()) if p.exists() else None


# ---------------------------------------------------------------------- command line


def add_output_args(ap, quick_help: str = "smoke run: small sizes, seconds", child: bool = False) -> None:
    """``--quick``, ``--no-write``, ``--write`` (and the hidden ``--child`` of scripts that time
    fresh subprocesses): the flags every issue-6 script shares."""
    import argparse

    ap.add_argument("--quick", action="store_true", help=quick_help)
    ap.add_argument("--no-write", action="store_true", help="print only; leave RESULTS.md alone")
    ap.add_argument("--write", action="store_true", help="with --quick: write RESULTS.md anyway")
    if child:
        ap.add_argument("--child", help=argparse.SUPPRESS)


# ---------------------------------------------------------------------- formatting


def fmt(x, digits: int = 3) -> str:
    if x is None:
        return "-"
    try:
        x = float(x)
    except (TypeError, ValueError):
        return str(x)
    if x != x:
        return "nan"
    if x == 0:
        return "0"
    a = abs(x)
    if a >= 1e5 or a < 1e-3:
        return f"{x:.{max(1, digits - 1)}e}"
    if a >= 100:
        return f"{x:,.0f}"
    return f"{x:.{digits}g}"


def table(header: list[str], rows: list[list], align: str | None = None) -> str:
    align = align or ("l" + "r" * (len(header) - 1))
    sep = ["---:" if a == "r" else "---" for a in align]
    out = ["| " + " | ".join(header) + " |", "| " + " | ".join(sep) + " |"]
    out += ["| " + " | ".join(str(c) for c in r) + " |" for r in rows]
    return "\n".join(out)


def verdict(ok: bool | None) -> str:
    return "-" if ok is None else ("met" if ok else "**MISSED**")


# ---------------------------------------------------------------------- the library's API


def enable_x64() -> None:
    import jax

    jax.config.update("jax_enable_x64", True)


KNOWN_METHODS = ("rk4", "exact", "tsit5", "dopri5", "dopri8")
ADAPTIVE = ("tsit5", "dopri5", "dopri8")


def netpbc_features(probe: bool = True) -> dict:
    """What ``netpbc.simulate`` of this checkout accepts.

    ``params``: its keyword names. ``methods``: those of :data:`KNOWN_METHODS` a two-agent,
    two-sample call accepts (a ``ValueError`` naming the method means "not available"; any
    other error is raised). ``workers``, ``tolerances``: keyword support. ``sparse``: the
    keyword arguments that force the general sparse (gather / segment-sum) RK4 path, or
    ``{}`` when this checkout has only that path; None when it has a faster default but no
    documented switch.
    """
    import netpbc as npc

    params = inspect.signature(npc.simulate).parameters
    src = inspect.getsource(sys.modules[npc.simulate.__module__])
    feats = {"params": sorted(params), "workers": "workers" in params,
             "tolerances": "rtol" in params and "atol" in params, "methods": ["rk4"]}
    if probe:
        net = npc.Network(npc.Graph.ring(3), npc.models.PointMass(1.0), npc.controllers.ArtificialSpring(), 0.1)
        import numpy as np

        q0 = np.zeros((2, 3, 1)) + 0.1
        for m in KNOWN_METHODS[1:]:
            kw = {"method": m, "check_dt": "off"}
            if m in ADAPTIVE and feats["tolerances"]:
                kw.update(rtol=1e-6, atol=1e-6)
            try:
                npc.simulate(net, q0, q0, t_final=0.2, dt=0.1, save_every=1, **kw)
                feats["methods"].append(m)
            except (ValueError, NotImplementedError, TypeError) as err:
                if m not in str(err) and "method" not in str(err):
                    raise
    # the general sparse path: how to force it
    if hasattr(npc.steppers, "Tsit5"):  # the layered core: a stepper object
        feats["sparse"] = {"method": npc.steppers.RK4()}
    elif "linear" in params:
        feats["sparse"] = {"linear": False}
    elif "rk4-sparse" in src:
        feats["sparse"] = {"method": "rk4-sparse"}
    elif "sparse" in params:
        feats["sparse"] = {"sparse": True}
    elif "transition" in src or "expm" in src or "exact" in feats["methods"]:
        feats["sparse"] = None  # a fast path exists but no switch was found
    else:
        feats["sparse"] = {}  # only the sparse path exists: the default is it
    return feats


def simulate_kwargs(feats: dict, *, workers=None, check_dt: str = "off") -> dict:
    kw = {"check_dt": check_dt}
    if feats.get("workers") and workers is not None:
        kw["workers"] = workers
    return kw


def section5():
    """The paper's Section 5 scenario (examples/paper_section5.toml)."""
    from netpbc.scenario import load as load_scenario

    return load_scenario(ROOT / "examples" / "paper_section5.toml")


def arm_network(law: str = "backstepping_sync"):
    """Six unequal two-link arms (examples/mjcf_ring.toml's masses, inertia scaled with mass) on a
    ring under ``law`` (Prop. 2 by default), tracking ``0.5 sin(t)`` on both joints; the
    closed-form :class:`netpbc.models.TwoLinkArm`. Returns ``(net, params)`` with the numpy
    parameters for the peers."""
    import numpy as np

    import netpbc as npc

    masses = np.array([[1.0, 1.0], [1.2, 0.9], [0.8, 1.1], [1.5, 1.0], [1.0, 0.7], [0.9, 1.3]])
    m1, m2 = masses[:, 0], masses[:, 1]
    params = dict(m1=m1, m2=m2, l1=1.0, lc1=0.5, lc2=0.5, I1=m1 / 12, I2=m2 / 12, g=9.81,
                  Pi=3.5, Delta=1.0, K=12.0, amplitude=0.5, omega=1.0)
    model = npc.models.TwoLinkArm(m1=m1, m2=m2, l1=1.0, l2=1.0, lc1=0.5, lc2=0.5, I1=m1 / 12, I2=m2 / 12, gravity=9.81)
    ctrl = {"backstepping_sync": npc.controllers.BacksteppingSync(Pi=3.5, Delta=1.0, K=12.0)}[law]
    net = npc.Network(npc.Graph.ring(6), model, ctrl, npc.reference.Sinusoid(amplitude=0.5, omega=1.0))
    return net, params


def rss_mb() -> float:
    """Peak resident set size of this process so far (MiB)."""
    import resource

    r = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return r / 1024.0 if sys.platform != "darwin" else r / 2**20


def cmaes_search(forward, x0, lo, hi, budget: int, sigma: float = 0.5, seed: int = 0, population_size=None):
    """``cmaes.CMA`` on ``forward(x) -> float`` (one rollout per point) in the box ``[lo, hi]``,
    ``budget`` points; a non-finite value is told as ``1e30``. Returns ``(xs (budget, d), fs
    (budget,))``, every evaluated point and its raw value in evaluation order."""
    import numpy as np
    from cmaes import CMA

    opt = CMA(mean=np.asarray(x0, dtype=float).copy(), sigma=sigma, bounds=np.stack([lo, hi], 1), seed=seed,
              population_size=population_size)
    xs, fs = [], []
    while len(fs) < budget:
        sols = []
        for _ in range(opt.population_size):
            x = opt.ask()
            f = forward(x)
            sols.append((x, f if np.isfinite(f) else 1e30))
            xs.append(x)
            fs.append(f)
        opt.tell(sols)
    return np.array(xs[:budget]), np.array(fs[:budget])
