"""How fast the ``netpbc`` command answers ``--help`` (issue 15, item 2): target under 1 s.

Each command runs in a fresh ``python`` process (as a user types it), best and median of
``--repeats`` runs, wall time from process start to exit:

* ``python -m netpbc --help`` and ``python -m netpbc SUB --help`` for every subcommand
  (``paper``, ``simulate``, ``certify``, ``tune``, ``sweep``): the lazy start, no JAX import;
* for comparison, in the same run: ``python -c pass`` (the interpreter alone),
  ``python -c "import jax"`` and ``python -c "import netpbc"`` (the whole library, what every
  ``--help`` cost before the lazy start).

tests/test_cli.py checks that no ``--help`` imports JAX; this script only times them.

    python benchmarks/cli_startup.py            # about 30 s
    python benchmarks/cli_startup.py --quick    # 2 repeats, RESULTS.md untouched
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import time

import _bench as bench

SUBCOMMANDS = ("paper", "simulate", "certify", "tune", "sweep")
TARGET_S = 1.0


def wall(argv: list[str], repeats: int) -> list[float]:
    env = {**os.environ, "PYTHONPATH": str(bench.ROOT)}
    out = []
    for _ in range(repeats):
        t = time.perf_counter()
        r = subprocess.run([sys.executable, *argv], capture_output=True, text=True, env=env, cwd=bench.ROOT)
        out.append(time.perf_counter() - t)
        if r.returncode != 0:
            raise SystemExit(f"{argv} failed: {r.stderr[-1000:]}")
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeats", type=int, default=7)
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
    summary = {"worst_help_median_s": worst[0], "worst_help": worst[1], "target_s": TARGET_S,
               "import_netpbc_median_s": data['python -c "import netpbc" (the whole library)']["median_s"],
               "cases": data, "machine": bench.machine_dict()}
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
    ])
    if not args.no_write and (not args.quick or args.write):
        bench.write_section("cli_startup", md)
        bench.save_json("cli_startup", summary)
        print(f"wrote {bench.RESULTS}")
    else:
        print(md)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
