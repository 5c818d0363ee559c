"""The one executor layer: split a batch into shares, map a pure function over them on any
:class:`concurrent.futures.Executor`, join.

Threads of this process, worker processes (:class:`ProcessPool`), a Dask cluster (a
``distributed.Client`` is run through ``client.get_executor()``) or an executor of the user's own
all go through :func:`map_shares`; the worker count is decided once, by :func:`worker_count`.
``simulate``'s shares (:func:`simulate_threaded`, :class:`ProcessPool`) and the sweep's chunks
(:mod:`netpbc.sweeps.executors`) both run on it. Each share is one call of the pure function,
so the numbers are those of one call on the whole batch (samples are independent).
"""

from __future__ import annotations

import atexit
import concurrent.futures as cf
from typing import Any, Callable, Iterable, Iterator

import jax
import jax.numpy as jnp
import numpy as np

from . import _procworker, compile_cache
from .effects import is_random
from .parallel import Execution, default_workers
from .simulation import Trajectory, simulate, simulate_with


def worker_count(n: int | None = None, what: str = "workers") -> int:
    """The number of workers: ``n`` checked, or (None) the cores this process may use.

    Raises:
        ValueError: ``n`` is not a positive integer.
    """
    if n is None:
        return default_workers()
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
        raise ValueError(f"workers must be a positive integer ({what}), got {n!r}.")
    return int(n)


def is_dask_client(ex) -> bool:
    """``ex`` is a ``distributed.Client`` (not an executor yet: see :func:`as_executor`)."""
    return type(ex).__module__.split(".")[0] == "distributed" and hasattr(ex, "submit") and hasattr(ex, "scheduler")


def as_executor(ex, retries: int = 0):
    """``ex`` as a :class:`concurrent.futures.Executor`: a Dask client through
    ``client.get_executor(pure=False, retries=retries)``, an executor as it is."""
    if is_dask_client(ex):
        return ex.get_executor(pure=False, retries=retries)
    if not isinstance(ex, cf.Executor):
        raise ValueError(f"executor must be a concurrent.futures.Executor or a distributed.Client, got "
                         f"{type(ex).__name__}; pass e.g. concurrent.futures.ThreadPoolExecutor(2).")
    return ex


def map_shares(fn: Callable, items: Iterable, executor=None, num_workers: int | None = None,
               retries: int = 0, names: Callable[[int], str] | None = None) -> Iterator[tuple[int, Any]]:
    """``(k, fn(*items[k]))`` for every item, in the order they finish.

    Args:
        fn: a function of one item's arguments (a tuple; picklable for processes and Dask).
        items: the argument tuples, one per share.
        executor: None: ``num_workers`` threads of this process (one: in this thread, in order);
            else any :class:`concurrent.futures.Executor` or a ``distributed.Client``.
        num_workers: threads when ``executor`` is None (default :func:`worker_count`).
        retries: a Dask client's retries of a failed share.
        names: ``k -> name`` of share ``k``'s task on a Dask cluster (its key, as the dashboard
            and ``client.processing()`` show it); ignored by other executors.

    On an error the shares not yet started are cancelled and the error is raised.
    """
    items = list(items)
    if executor is None:
        w = worker_count(num_workers, "threads")
        if w == 1 or len(items) == 1:
            for k, args in enumerate(items):
                yield k, fn(*args)
            return
        with cf.ThreadPoolExecutor(max_workers=min(w, len(items)), thread_name_prefix="netpbc") as pool:
            yield from map_shares(fn, items, pool)
        return
    ex = as_executor(executor, retries)
    dask = type(ex).__module__.split(".")[0] == "distributed"
    futs = {(ex.submit(fn, *args, key=names(k)) if dask and names else ex.submit(fn, *args)): k
            for k, args in enumerate(items)}
    try:
        for fut in cf.as_completed(futs):
            k = futs.pop(fut)
            yield k, fut.result()
    finally:
        for fut in futs:
            fut.cancel()


# ---------------------------------------------------------------------- simulate over shares
def split_batch(net, q0, v0, zeta0, parts: int, who: str):
    """Validate a one-axis batch and cut it into ``parts`` equal shares (the last padded with
    copies of sample 0, so one compilation serves all); returns ``(B, [(q0, v0, zeta0) per
    share])`` as numpy arrays (``zeta0`` None stays None).

    Raises:
        ValueError: the network has random effects (their per-sample streams are numbered over
            the whole batch), or ``q0`` is not ``(B, N, n)``.
    """
    if is_random(net):
        raise ValueError(f"{who}: the network has random effects, whose per-sample streams are numbered over the "
                         "whole batch; use simulate (or simulate_sharded) with key=.")
    q0 = np.asarray(q0)
    if q0.ndim != 3:
        raise ValueError(f"q0 has shape {q0.shape}; {who} splits one batch axis: pass (B, N, n).")
    B = q0.shape[0]
    v0 = np.zeros_like(q0) if v0 is None else np.asarray(v0)
    w = int(min(parts, B))
    size = -(-B // w)
    pad = lambda a: None if a is None else np.concatenate([a, np.repeat(a[:1], size * w - B, axis=0)])  # noqa: E731
    qs, vs, zs = pad(q0), pad(v0), pad(None if zeta0 is None else np.asarray(zeta0))
    parts_ = [slice(i * size, (i + 1) * size) for i in range(w)]
    return B, [(qs[sl], vs[sl], None if zs is None else zs[sl]) for sl in parts_]


def join_trajectories(outs: list, B: int) -> Trajectory:
    """One :class:`~netpbc.simulation.Trajectory` from the shares' field dicts (batch axis 0),
    cut to ``B`` samples."""
    join = lambda *xs: None if xs[0] is None else jnp.concatenate([jnp.asarray(x) for x in xs], axis=0)[:B]  # noqa: E731
    fields = {k: join(*(o.get(k) for o in outs)) for k in ("q", "v", "zeta", "tau", "storage", "status", "failure_time", "xi")}
    mons = [o.get("monitors") for o in outs]
    monitors = None if mons[0] is None else {k: join(*(m[k] for m in mons)) for k in mons[0]}
    return Trajectory(t=jnp.asarray(outs[0]["t"]), dt=jnp.asarray(outs[0]["dt"]), monitors=monitors,  # t, dt: every share's
                      **fields)


def _simulate_shares(net, q0, v0, args, kwargs, parts: int, who: str, executor=None):
    """``simulate`` of ``q0`` in ``parts`` shares, each one :func:`netpbc._procworker.simulate_share`
    (every core busy: sub-batches), on ``executor`` (None: threads), joined."""
    B, shares = split_batch(net, q0, v0, kwargs.pop("zeta0", None), parts, who)
    if len(shares) == 1 and executor is None:
        q, v, z = shares[0]
        return simulate(net, q, v, *args, zeta0=z, **kwargs)
    outs = [None] * len(shares)
    items = [(net, q, v, z, args, kwargs) for q, v, z in shares]
    for k, out in map_shares(_procworker.simulate_share, items, executor, len(shares)):
        outs[k] = out
    return join_trajectories(outs, B)


def simulate_threaded(net, q0, v0, *args, workers: int | None = None, **kwargs) -> Trajectory:
    """:func:`netpbc.simulate` of a batch split over ``workers`` Python threads (default: the
    cores this process may use): each thread runs the same compiled rollout on its share (the
    shares padded to one size, so one compilation serves all; every core busy, so each share
    runs in cache-sized sub-batches, :class:`netpbc.parallel.Execution`), JAX releases the GIL
    while a compiled program runs, and the results are joined along the batch axis. The numbers
    are those of one call.

    Args:
        net, q0, v0, *args, **kwargs: as :func:`netpbc.simulate`; ``q0: (B, N, n)`` (one batch
            axis), ``v0`` the same shape or None, ``zeta0`` (keyword) ``(B, E, n)`` or None.
        workers: number of threads (>= 1).

    Raises:
        ValueError: ``workers`` is not a positive integer, ``q0`` has no batch axis, or the
            network has random effects (their streams are numbered over the whole batch).
    """
    w = worker_count(workers, "threads")
    return _simulate_shares(net, q0, v0, args, dict(kwargs), w, "simulate_threaded")


def simulate_sharded(net, q0, v0, *args, shard: bool | str = True, **kwargs) -> Trajectory:
    """:func:`netpbc.simulate` with its batch sharded over the process's CPU devices, a shared-step
    adaptive solve included (``shard=True``: partitioned by XLA, the unsharded numbers;
    ``"per_device"``: one shared-step solve per device on its share, the unsharded numbers to the
    tolerance); refuses to run on a single device so a benchmark or a script cannot silently use
    one core.

    Raises:
        RuntimeError: the process has one device (call :func:`netpbc.parallel.use_cpu_devices` first).
        ValueError: ``shard`` is neither True nor ``"per_device"``.
    """
    if shard is not True and shard != "per_device":
        raise ValueError(f"shard must be True or 'per_device' for simulate_sharded, got {shard!r}.")
    if jax.local_device_count() < 2:
        raise RuntimeError("simulate_sharded: this process has one device; call netpbc.parallel.use_cpu_devices(n) "
                           "before JAX starts, or set XLA_FLAGS=--xla_force_host_platform_device_count=n.")
    return simulate_with(Execution(shard=shard), net, q0, v0, *args, **kwargs)


class ProcessPool:
    """Worker processes that run :func:`netpbc.simulate` on shares of a batch.

    Each worker is a fresh Python (``spawn``) with its own JAX: one CPU device, XLA on one thread
    (``single_thread``), the parent's ``jax_enable_x64`` and persistent compilation cache (the
    directory of :func:`netpbc.enable_compilation_cache`, or off, as the parent has it when the
    pool is made), each share run in sub-batches (every core busy). A worker compiles a rollout the first time it sees its shapes and keeps it, so
    repeated calls pay no compilation; the numbers are those of one ``simulate`` call. The
    network travels by pickling (in memory, between processes, never from a results file), so
    its classes must be importable (defined in a module, not in a notebook's ``__main__``). Use
    it as a context manager, or call :meth:`close`.

    Args:
        workers: number of processes (default: the cores this process may use).
        single_thread: XLA on one thread per worker (the processes are the parallelism).

    Example:
        >>> with netpbc.executors.ProcessPool(2) as pool:   # doctest: +SKIP
        ...     traj = pool.simulate(net, q0, v0, t_final=1.0, dt=1e-3)
    """

    def __init__(self, workers: int | None = None, single_thread: bool = True):
        import multiprocessing as mp

        self.workers = worker_count(workers, "processes")
        x64 = bool(jax.config.read("jax_enable_x64"))
        init = (x64, bool(single_thread), compile_cache.current_setting())
        self._pool = cf.ProcessPoolExecutor(self.workers, mp_context=mp.get_context("spawn"),
                                            initializer=_procworker.init, initargs=init)

    @property
    def executor(self) -> cf.Executor:
        """The pool as a :class:`concurrent.futures.Executor` (for :func:`map_shares`, a sweep)."""
        return self._pool

    def start(self) -> list[int]:
        """Start every worker now (JAX imported) and return their process ids."""
        return [f.result() for f in [self._pool.submit(_procworker.ping) for _ in range(self.workers)]]

    def simulate(self, net, q0, v0, *args, **kwargs) -> Trajectory:
        """:func:`netpbc.simulate` of ``q0: (B, N, n)`` split over the workers (arguments as
        :func:`simulate_threaded`'s). Errors of ``simulate`` itself are raised as the worker raised them."""
        return _simulate_shares(net, q0, v0, args, dict(kwargs), self.workers, "ProcessPool.simulate", self._pool)

    def close(self) -> None:
        """Stop the workers."""
        self._pool.shutdown(wait=True, cancel_futures=True)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


_POOLS: dict = {}


def simulate_processes(net, q0, v0, *args, workers: int | None = None, **kwargs) -> Trajectory:
    """:func:`netpbc.simulate` of ``q0: (B, N, n)`` over ``workers`` processes: a
    :class:`ProcessPool` kept for this process (one per ``workers``, closed at exit), so the
    workers' compiled rollouts serve the next call."""
    w = worker_count(workers, "processes")
    pool = _POOLS.get(w)
    if pool is None:
        pool = _POOLS[w] = ProcessPool(w)
        atexit.register(pool.close)
    return pool.simulate(net, q0, v0, *args, **kwargs)
