"""The notebooks run top to bottom on a fresh kernel, and are committed with outputs cleared.

The kernels run with ``NETPBC_NOTEBOOK_FAST=1``: each notebook reads it and takes fewer samples,
optimiser steps and shorter horizons (every cell, figure and comparison still runs; the docs build
runs the full ones). They share this worker's compilation cache (tests/conftest.py).
"""

import json
import os
from pathlib import Path

import jax
import pytest
from conftest import FAST_COMPILE

NOTEBOOKS = sorted((Path(__file__).resolve().parent.parent / "notebooks").glob("*.ipynb"))


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.name)
def test_committed_without_outputs(path):
    nb = json.loads(path.read_text())
    dirty = [i for i, c in enumerate(nb["cells"]) if c["cell_type"] == "code" and (c.get("outputs") or c.get("execution_count"))]
    assert not dirty, f"{path.name}: cells {dirty} carry outputs; clear them before committing"


@pytest.mark.slow
@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.name)
def test_runs_top_to_bottom(path, monkeypatch):
    nbformat = pytest.importorskip("nbformat")
    monkeypatch.delenv("MPLBACKEND", raising=False)  # the kernel uses its inline backend, as in Jupyter
    monkeypatch.setenv("NETPBC_NOTEBOOK_FAST", "1")
    # the kernel runs as a user's would, XLA's optimisations on (conftest.py's FAST_COMPILE off): with the
    # flags a notebook's compiles were faster and its long rollouts slower, about even in all
    flags = os.environ.get("XLA_FLAGS", "").replace(FAST_COMPILE, "").strip()
    if flags:
        monkeypatch.setenv("XLA_FLAGS", flags)
    else:
        monkeypatch.delenv("XLA_FLAGS", raising=False)
    if jax.config.jax_compilation_cache_dir:  # the worker's own cache: a kernel runs while its worker waits
        monkeypatch.setenv("NETPBC_CACHE_DIR", jax.config.jax_compilation_cache_dir)
    else:  # the suite's cache is off: so is the notebook's (never the user's ~/.cache from a test)
        monkeypatch.setenv("NETPBC_COMPILATION_CACHE", "0")
    from nbclient import NotebookClient

    nb = nbformat.read(path, as_version=4)
    client = NotebookClient(nb, timeout=300, kernel_name="python3", resources={"metadata": {"path": str(path.parent)}})
    client.execute()  # raises CellExecutionError (with the traceback) on the first failing cell
    errors = [o for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", []) if o.get("output_type") == "error"]
    assert not errors
    images = sum(1 for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", []) if "image/png" in o.get("data", {}))
    assert images >= 1, f"{path.name} drew no figure"
