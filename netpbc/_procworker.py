"""The worker side of :class:`netpbc.parallel.ProcessPool` (imported in fresh processes).

This module imports no JAX at import time: :func:`init` sets the worker's XLA flags (one
thread per worker: the pool's processes are the parallelism) and JAX's precision first, then
the tasks import JAX and netpbc. A worker keeps its compiled rollouts between tasks.
"""

from __future__ import annotations

import os

SINGLE_THREAD_FLAGS = "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"
#: the :class:`~netpbc.simulation.Trajectory` fields a share returns (joined by ``netpbc.parallel``)
FIELDS = ("t", "dt", "q", "v", "zeta", "tau", "storage", "status", "failure_time")


def init(x64: bool, single_thread: bool) -> None:
    """Worker initialiser: XLA flags before JAX starts, then ``jax_enable_x64`` as the parent's."""
    if single_thread:
        os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " " + SINGLE_THREAD_FLAGS).strip()
    import jax

    jax.config.update("jax_enable_x64", bool(x64))


def simulate_share(net, q0, v0, args, kwargs) -> dict:
    """:func:`netpbc.simulate` of one share of the batch; the trajectory's fields as numpy arrays."""
    import numpy as np

    from .simulation import simulate

    # a worker is one core of several busy ones: simulate's default sub-batches keep its working set in cache
    traj = simulate(net, q0, v0, *args, _cores_busy=True, **kwargs)
    return {k: (None if getattr(traj, k) is None else np.asarray(getattr(traj, k))) for k in FIELDS}


def ping() -> int:
    """The worker's process id (starts a worker and waits until it has JAX loaded)."""
    import jax  # noqa: F401

    return os.getpid()
