"""The worker side of :class:`netpbc.executors.ProcessPool` (imported in fresh processes).

This module imports no JAX at import time: :func:`init` sets the worker's XLA flags (one
thread per worker: the pool's processes are the parallelism) and JAX's precision first, then
the tasks import JAX and netpbc; the parent's compilation-cache setting (directory or off) is
applied too, so a worker loads what the parent's process compiled and stores what it compiles
(:mod:`netpbc.compile_cache`). A worker keeps its compiled rollouts between tasks. It sits
below :mod:`netpbc.executors` and imports netpbc only inside the task it runs.
"""

from __future__ import annotations

import os

SINGLE_THREAD_FLAGS = "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"
#: the :class:`~netpbc.simulation.Trajectory` fields a share returns (joined by ``netpbc.executors``)
FIELDS = ("t", "dt", "q", "v", "zeta", "tau", "storage", "status", "failure_time", "monitors", "xi")


def init(x64: bool, single_thread: bool, cache: tuple | None = None) -> None:
    """Worker initialiser: XLA flags before JAX starts, then ``jax_enable_x64`` and the persistent
    compilation cache (``cache``: :func:`netpbc.compile_cache.current_setting` of the parent: its
    directory, or None: off) as the parent's."""
    if single_thread:
        os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " " + SINGLE_THREAD_FLAGS).strip()
    import jax

    from .compile_cache import apply_setting

    jax.config.update("jax_enable_x64", bool(x64))
    apply_setting(cache)


def settings() -> dict:
    """The worker's JAX settings that :func:`init` sets (for the tests): ``x64``, ``cache_dir``."""
    import jax

    return {"x64": bool(jax.config.read("jax_enable_x64")), "cache_dir": jax.config.jax_compilation_cache_dir,
            "min_compile_time": float(jax.config.jax_persistent_cache_min_compile_time_secs)}


def simulate_share(net, q0, v0, z, args, kwargs) -> dict:
    """:func:`netpbc.simulate` of one share of the batch (every core busy: sub-batches); the
    trajectory's fields as numpy arrays."""
    import numpy as np

    from .parallel import Execution
    from .simulation import simulate_with

    traj = simulate_with(Execution(cores_busy=True), net, q0, v0, *args, zeta0=z, **kwargs)
    as_np = lambda a: None if a is None else (  # noqa: E731
        {k: np.asarray(v) for k, v in a.items()} if isinstance(a, dict) else np.asarray(a))
    return {k: as_np(getattr(traj, k)) for k in FIELDS}


def ping() -> int:
    """The worker's process id (starts a worker and waits until it has JAX loaded)."""
    import jax  # noqa: F401

    return os.getpid()
