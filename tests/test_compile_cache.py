"""JAX's persistent compilation cache (netpbc.compile_cache, issue 26 item 1): a second process
loads what the first compiled and computes the same numbers; NETPBC_COMPILATION_CACHE=0 writes nothing."""

import os
import subprocess
import sys
from pathlib import Path

import pytest

from netpbc.compile_cache import cache_entries, default_dir, enable_compilation_cache

REPO = Path(__file__).resolve().parent.parent

SCRIPT = """
import jax
jax.config.update("jax_enable_x64", True)
import numpy as np
from netpbc.compile_cache import enable_compilation_cache
print("cache:", enable_compilation_cache())
import netpbc as npc
net = npc.Network(npc.Graph.ring(3), npc.models.PointMass(1.0), npc.controllers.ArtificialSpring(),
                  npc.reference.Constant(0.2))
traj = npc.simulate(net, np.array([[0.1], [-0.3], [0.5]]), None, t_final=0.05, dt=1e-3, save_every=10)
print("q:", [repr(float(x)) for x in np.asarray(traj.q).ravel()])
"""


def _run(env):
    r = subprocess.run([sys.executable, "-c", SCRIPT], capture_output=True, text=True, timeout=600,
                       env={**os.environ, "PYTHONPATH": str(REPO), **env})
    assert r.returncode == 0, r.stderr[-3000:]
    return dict(line.split(": ", 1) for line in r.stdout.splitlines() if ": " in line)


@pytest.mark.slow
def test_second_process_loads_the_first_ones_programs(tmp_path):
    cache = tmp_path / "cache"
    first = _run({"NETPBC_CACHE_DIR": str(cache)})
    assert first["cache"] == str(cache)
    n = cache_entries(cache)
    assert n > 0  # compiled programs on disk
    second = _run({"NETPBC_CACHE_DIR": str(cache)})
    assert second["q"] == first["q"]  # the same numbers, digit for digit
    assert cache_entries(cache) == n  # every program was found: nothing compiled (and written) again


@pytest.mark.slow
def test_the_environment_variable_turns_it_off(tmp_path):
    cache = tmp_path / "cache"
    out = _run({"NETPBC_CACHE_DIR": str(cache), "NETPBC_COMPILATION_CACHE": "0"})
    assert out["cache"] == "None"
    assert not cache.exists() and cache_entries(cache) == 0


def test_default_directory_and_arguments(tmp_path, monkeypatch):
    monkeypatch.delenv("NETPBC_CACHE_DIR", raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert default_dir() == tmp_path / "xdg" / "netpbc" / "jax"
    monkeypatch.delenv("XDG_CACHE_HOME")
    assert default_dir() == Path.home() / ".cache" / "netpbc" / "jax"
    monkeypatch.setenv("NETPBC_CACHE_DIR", str(tmp_path / "mine"))
    assert default_dir() == tmp_path / "mine"
    with pytest.raises(ValueError, match=r"min_compile_time_secs must be a number >= 0 \(s\), got -1"):
        enable_compilation_cache(tmp_path, min_compile_time_secs=-1)
    with pytest.raises(ValueError, match="min_entry_size_bytes must be an integer >= 0, got 1.5"):
        enable_compilation_cache(tmp_path, min_entry_size_bytes=1.5)
    monkeypatch.setenv("NETPBC_COMPILATION_CACHE", "off")
    assert enable_compilation_cache(tmp_path / "x") is None and not (tmp_path / "x").exists()
