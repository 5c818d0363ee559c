"""How fast the ``netpbc`` command answers: ``--help`` (issue 15, item 2; target under 1 s), a bad
scenario file (issue 26, item 2; target under 1.5 s) and a second run against the first with the
compilation cache (issue 26, item 1; target: the second at most 40 % of the first).

Each command runs in a fresh ``python`` process (as a user types it), best and median of
``--repeats`` runs, wall time from process start to exit:

* ``python -m netpbc --help`` and ``python -m netpbc SUB --help`` for every subcommand
  (``paper``, ``simulate``, ``certify``, ``tune``, ``sweep``): the lazy start, no JAX import;
* for comparison, in the same run: ``python -c pass`` (the interpreter alone),
  ``python -c "import jax"`` and ``python -c "import netpbc"`` (the whole library, what every
  ``--help`` cost before the lazy start).

Errors: ``netpbc certify FILE`` for a missing file, a TOML syntax error, an unknown key and a
wrong type (exit status 2; checked before JAX is imported).

Compilation cache: ``netpbc paper --tune-steps 2`` (and ``--mjcf``: ``netpbc certify
examples/mjcf_ring.toml``) twice in fresh processes with an empty ``NETPBC_CACHE_DIR``, then once
more with ``--no-compilation-cache``; the second run's wall time over the first's.

tests/test_cli.py checks that no ``--help`` and no bad file imports JAX; this script only times them.

    python benchmarks/cli_startup.py            # a few minutes (the paper twice)
    python benchmarks/cli_startup.py --mjcf     # also certify examples/mjcf_ring.toml twice (minutes more)
    python benchmarks/cli_startup.py --quick    # 2 repeats, RESULTS.md untouched
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import _bench as bench

SUBCOMMANDS = ("paper", "simulate", "certify", "tune", "sweep")
TARGET_S = 1.0
ERROR_TARGET_S = 1.5
CACHE_TARGET = 0.40


def wall(argv: list[str], repeats: int, status: int = 0, env: dict | None = None) -> list[float]:
    env = {**os.environ, "PYTHONPATH": str(bench.ROOT), **(env or {})}
    out = []
    for _ in range(repeats):
        t = time.perf_counter()
        r = subprocess.run([sys.executable, *argv], capture_output=True, text=True, env=env, cwd=bench.ROOT)
        out.append(time.perf_counter() - t)
        if r.returncode != status:
            raise SystemExit(f"{argv} exited {r.returncode}, not {status}: {r.stderr[-1000:]}")
    return out


def bad_files(folder: Path) -> list[tuple[str, Path]]:
    """The broken scenario files of the error rows."""
    text = (bench.ROOT / "examples" / "paper_section5.toml").read_text()
    cases = [("missing file", None), ("TOML syntax error", text + "\n[broken\n"),
             ("unknown key", text.replace("num_agents = 6", "num_agentz = 6")),
             ("wrong type", text.replace("Pi = 3.5", 'Pi = "3.5"', 1))]
    out = []
    for i, (label, body) in enumerate(cases):
        p = folder / f"bad{i}.toml"
        if body is not None:
            p.write_text(body)
        out.append((label, p))
    return out


def cache_rows(folder: Path, mjcf: bool) -> tuple[list[list], dict]:
    """First and second run (fresh processes, one empty cache directory) and a run without the cache."""
    cases = [("netpbc paper --tune-steps 2", ["paper", "--tune-steps", "2", "--quiet"])]
    if mjcf:
        cases.append(("netpbc certify examples/mjcf_ring.toml", ["certify", "examples/mjcf_ring.toml", "--quiet"]))
    rows, data = [], {}
    for k, (label, argv) in enumerate(cases):
        env = {"NETPBC_CACHE_DIR": str(folder / f"cache{k}")}
        argv = ["-m", "netpbc", *argv, "--out", str(folder / f"out{k}")]
        first, second = (wall(argv, 1, env=env)[0] for _ in range(2))
        off = wall([*argv, "--no-compilation-cache"], 1, env=env)[0]
        entries = sum(1 for p in (folder / f"cache{k}").iterdir() if p.name.endswith("-cache"))
        ratio = second / first
        data[label] = {"first_s": first, "second_s": second, "no_cache_s": off, "ratio": ratio, "entries": entries}
        rows.append([f"`{label}`", f"{first:.1f}", f"{second:.1f}", f"{off:.1f}", f"{100 * ratio:.0f} %",
                     str(entries), bench.verdict(ratio <= CACHE_TARGET)])
        print(f"{label:50s} first {first:.1f} s  second {second:.1f} s  no cache {off:.1f} s  "
              f"second/first {100 * ratio:.0f} %  ({entries} programs cached)", flush=True)
    return rows, data


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--mjcf", action="store_true", help="also time certify examples/mjcf_ring.toml twice")
    ap.add_argument("--no-cache-rows", action="store_true", help="skip the compilation-cache rows")
    bench.add_output_args(ap, "2 repeats")
    args = ap.parse_args(argv)
    k = 2 if args.quick else args.repeats
    cases = [("netpbc --help", ["-m", "netpbc", "--help"])]
    cases += [(f"netpbc {s} --help", ["-m", "netpbc", s, "--help"]) for s in SUBCOMMANDS]
    peers = [("python -c pass", ["-c", "pass"]), ('python -c "import jax"', ["-c", "import jax"]),
             ('python -c "import netpbc" (the whole library)', ["-c", "import netpbc"])]
    rows, data = [], {}
    for label, cmd in cases + peers:
        ts = wall(cmd, k)
        data[label] = {"best_s": min(ts), "median_s": statistics.median(ts)}
        is_help = label.startswith("netpbc")
        rows.append([f"`{label}`", f"{min(ts):.2f}", f"{statistics.median(ts):.2f}",
                     bench.verdict(statistics.median(ts) < TARGET_S) if is_help else "-"])
        print(f"{label:50s} best {min(ts):.3f} s  median {statistics.median(ts):.3f} s", flush=True)
    worst = max((v["median_s"], lbl) for lbl, v in data.items() if lbl.startswith("netpbc"))
    tmp = Path(tempfile.mkdtemp(prefix="netpbc-cli-bench-"))
    err_rows, errors = [], {}
    for label, path in bad_files(tmp):
        ts = wall(["-m", "netpbc", "certify", str(path)], k, status=2)
        errors[label] = {"best_s": min(ts), "median_s": statistics.median(ts)}
        err_rows.append([f"`netpbc certify` on a {label}", f"{min(ts):.2f}", f"{statistics.median(ts):.2f}",
                         bench.verdict(statistics.median(ts) < ERROR_TARGET_S)])
        print(f"error: {label:43s} best {min(ts):.3f} s  median {statistics.median(ts):.3f} s", flush=True)
    c_rows, cache = ([], {}) if args.no_cache_rows else cache_rows(tmp, args.mjcf)
    summary = {"worst_help_median_s": worst[0], "worst_help": worst[1], "target_s": TARGET_S,
               "import_netpbc_median_s": data['python -c "import netpbc" (the whole library)']["median_s"],
               "cases": data, "errors": errors, "error_target_s": ERROR_TARGET_S,
               "worst_error_median_s": max(v["median_s"] for v in errors.values()),
               "cache": cache, "cache_target": CACHE_TARGET, "machine": bench.machine_dict()}
    md = "\n".join([
        "## CLI start-up: `--help` (`benchmarks/cli_startup.py`)",
        "",
        f"Fresh `python` process per run, wall time to exit, best and median of {k}. {bench.machine()}",
        "",
        bench.table(["command", "best (s)", "median (s)", f"< {TARGET_S:g} s"], rows, "lrrl"),
        "",
        "`--help` imports neither JAX nor the laws (`netpbc/__init__.py` defers them while the `netpbc` command "
        "starts; `tests/test_cli.py` checks the imported modules). The last three rows are the peers: the "
        "interpreter alone, JAX alone, and the whole library, which every `--help` imported before.",
        "",
        f"**A bad scenario file** (exit status 2 and a one-line message; best and median of {k}): the file, "
        "its TOML, tables, keys and types are checked before JAX is imported (`netpbc/scenario_check.py`).",
        "",
        bench.table(["command", "best (s)", "median (s)", f"< {ERROR_TARGET_S:g} s"], err_rows, "lrrl"),
    ] + ([
        "",
        "**Compilation cache**: the same command twice in fresh processes with one empty `NETPBC_CACHE_DIR` "
        "(the second loads the programs the first compiled), then with `--no-compilation-cache`; one run each. "
        "The cache saves XLA's compilation only: the second run still traces every program in Python and "
        "draws and writes its figures (a cProfile of a second `netpbc paper --tune-steps 2`: about 10 s of "
        "tracing and 13 s of matplotlib's `savefig`, no compilation).",
        "",
        bench.table(["command", "first (s)", "second (s)", "no cache (s)", "second / first", "programs cached",
                     f"<= {100 * CACHE_TARGET:.0f} %"], c_rows, "lrrrrrl"),
    ] if c_rows else []))
    if not args.no_write and (not args.quick or args.write):
        bench.write_section("cli_startup", md)
        bench.save_json("cli_startup", summary)
        print(f"wrote {bench.RESULTS}")
    else:
        print(md)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
