"""Shared by the sweep benchmarks: write a Markdown table into benchmarks/RESULTS.md.

The file may hold sections of other benchmarks; the sweep's lives between
``<!-- sweep:start -->`` and ``<!-- sweep:end -->`` and holds one sub-block per script
(``<!-- sweep:memory:start -->`` ... and ``<!-- sweep:cores:start -->`` ...), so each script
replaces only its own block and leaves everything else as it was.
"""

from __future__ import annotations

import re
import time
from pathlib import Path

RESULTS = Path(__file__).with_name("RESULTS.md")
START, END = "<!-- sweep:start -->", "<!-- sweep:end -->"
ORDER = ("memory", "cores")


def machine() -> str:
    import _bench

    return f"{_bench.cores()} cores ({_bench.cpu_model()}), load average {_bench.load()} at {time.strftime('%Y-%m-%d %H:%M')}"


def write_block(name: str, markdown: str, path: Path = RESULTS) -> Path:
    """Replace the ``name`` block of the sweep section of ``path`` (creating what is missing)."""
    text = path.read_text() if path.exists() else "# Benchmark results\n"
    block = f"<!-- sweep:{name}:start -->\n{markdown.strip()}\n<!-- sweep:{name}:end -->"
    if START not in text or END not in text:
        section = f"{START}\n## Monte Carlo sweeps (`netpbc.sweep`)\n\n{block}\n{END}"
        text = text.rstrip("\n") + "\n\n" + section + "\n"
    else:
        head, rest = text.split(START, 1)
        body, tail = rest.split(END, 1)
        pattern = re.compile(rf"<!-- sweep:{name}:start -->.*?<!-- sweep:{name}:end -->", re.S)
        if pattern.search(body):
            body = pattern.sub(lambda _: block, body)
        else:
            blocks = {n: re.search(rf"<!-- sweep:{n}:start -->.*?<!-- sweep:{n}:end -->", body, re.S) for n in ORDER}
            if name == ORDER[0] and blocks.get(ORDER[1]):
                i = blocks[ORDER[1]].start()
                body = body[:i] + block + "\n\n" + body[i:]
            else:
                body = body.rstrip("\n") + "\n\n" + block + "\n"
        text = head + START + body + END + tail
    path.write_text(text)
    return path
