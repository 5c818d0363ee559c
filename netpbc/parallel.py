"""Multi-core throughput as an explicit layer around the pure rollouts.

``simulate`` is one pure JAX program; it never starts threads. To use several cores, split the
batch over CPU devices:

1. give the process several CPU devices *before JAX initialises its backend* (before the first
   array is created): :func:`use_cpu_devices` (``jax.config.update("jax_num_cpu_devices", n)``),
   or ``XLA_FLAGS=--xla_force_host_platform_device_count=n`` in the environment, or
   ``python -m netpbc ... --cpu-devices n``; netpbc never does this on import;
2. then ``simulate`` (``shard=None``, the default) places the batch axis of the rollout state
   sharded over the devices (:func:`shard_state`, ``jax.sharding.NamedSharding``) and XLA's
   partitioner runs each device's share of the one jitted rollout on its own core
   (:data:`per_device_trajectory`: ``shard_map``; fixed-step and per-sample steppers act on
   each sample alone, so the program needs no communication and every sample's trajectory is
   the unsharded one). A shared-step adaptive solve
   (``Diffrax(per_sample=False)``) needs the devices to agree on every step (an all-reduce
   per step, slower than one device on a small machine): it is sharded only with ``shard=True``
   (:func:`simulate_sharded`), with the unsharded numbers, or with ``shard="per_device"``: one
   shared-step solve per device on its share (no communication; numbers equal to the
   unsharded ones to the tolerance, as with :func:`simulate_threaded`).

On a process with one CPU device, :func:`simulate_threaded` is the other explicit layer: threads
that each run the pure ``simulate`` on a share of the batch (what ``simulate`` did inside itself
before it became pure). :class:`ProcessPool` (and :func:`simulate_processes`) runs the shares in
worker processes instead, each a fresh Python with its own single-threaded XLA that keeps its
compiled rollouts between calls: nothing is shared between the shares (no GIL, no XLA thread
pool), so the cores scale best, at the price of one compilation per worker. The sweep (:func:`netpbc.sweep`) has its own explicit executors
(threads over devices, Dask).
"""

from __future__ import annotations

import os

import jax
import jax.numpy as jnp
import numpy as np


def use_cpu_devices(n: int | None = None) -> int:
    """Give this process ``n`` CPU devices (default: the cores it may use). Must run before JAX
    initialises its backend; returns ``n``.

    Raises:
        ValueError: ``n`` is not a positive integer.
        RuntimeError: JAX's backend is already initialised (an array was created); call this
            first thing in the script, or set ``XLA_FLAGS=--xla_force_host_platform_device_count=n``.
    """
    from jax._src import xla_bridge

    if n is None:
        n = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
        raise ValueError(f"n must be a positive integer (CPU devices), got {n!r}.")
    if xla_bridge.backends_are_initialized():
        have = jax.device_count("cpu") if jax.default_backend() == "cpu" else 0
        if have == n:
            return int(n)
        raise RuntimeError(
            f"use_cpu_devices({n}): JAX's backend is already initialised with {have} CPU device(s). Call it "
            "before any JAX array is created, or set XLA_FLAGS=--xla_force_host_platform_device_count="
            f"{n} in the environment before Python starts."
        )
    jax.config.update("jax_num_cpu_devices", int(n))
    return int(n)


def _last(a):
    from jax.sharding import PartitionSpec

    return PartitionSpec(*([None] * (a.ndim - 1)), "batch")


def shard_state(x0, shard: bool | None = None):
    """Pad and place a batch-last rollout state ``x0`` (leaves ``(..., B)``) over the process's
    CPU devices; returns ``(x0, B, mesh)`` (``B`` the batch before padding, ``mesh`` None when
    not sharded).

    Not sharded (``x0`` returned as it is): one device, ``shard=False``, a batch smaller than
    twice the device count, traced leaves (inside a user's ``jit``/``grad``/``vmap``, where the
    caller's program decides placement), or a backend other than CPU. Padding repeats sample 0.
    """
    from jax.sharding import Mesh, NamedSharding

    from ._checks import is_concrete

    B = x0.q.shape[-1]
    if shard is False or jax.default_backend() != "cpu" or not is_concrete(x0):
        return x0, B, None
    devices = jax.local_devices()
    d = len(devices)
    if d < 2 or B < 2 * d:
        return x0, B, None
    from .rollout import pad_batch

    pad = (-B) % d
    x0 = jax.tree_util.tree_map(lambda a: pad_batch(a, pad), x0)
    mesh = Mesh(np.array(devices), ("batch",))
    return jax.tree_util.tree_map(lambda a: jax.device_put(a, NamedSharding(mesh, _last(a))), x0), B, mesh


def simulate_sharded(net, q0, v0, *args, shard: bool | str = True, **kwargs):
    """:func:`netpbc.simulate` with its batch sharded over the process's CPU devices (what
    ``simulate`` does by default, ``shard=None``, whenever the process has several); refuses to
    run on a single device so a benchmark or a script cannot silently use one core.

    ``shard``: True (a shared-step adaptive solve partitioned by XLA, the unsharded numbers) or
    ``"per_device"`` (one shared-step solve per device on its share: no communication, the
    numbers equal to the unsharded ones to the tolerance); fixed-step and per-sample steppers
    run each device's share alone either way.

    Raises:
        RuntimeError: the process has one device (call :func:`use_cpu_devices` first).
        ValueError: ``shard`` is neither True nor ``"per_device"``.
    """
    from .simulation import simulate

    if shard is not True and shard != "per_device":
        raise ValueError(f"shard must be True or 'per_device' for simulate_sharded, got {shard!r}.")
    if jax.local_device_count() < 2:
        raise RuntimeError("simulate_sharded: this process has one device; call netpbc.parallel.use_cpu_devices(n) "
                           "before JAX starts, or set XLA_FLAGS=--xla_force_host_platform_device_count=n.")
    return simulate(net, q0, v0, *args, shard=shard, **kwargs)


def simulate_threaded(net, q0, v0, *args, workers: int | None = None, **kwargs):
    """:func:`netpbc.simulate` of a batch split over ``workers`` Python threads (default: the
    cores this process may use), an explicit executor around the pure function: each thread runs
    the same compiled rollout on its share (the shares padded to one size, so one compilation
    serves all), JAX releases the GIL while a compiled program runs, and the results are joined
    along the batch axis. The numbers are those of one call. Use it on one CPU device, where it
    is what ``simulate`` did before it became pure; with several devices, ``simulate`` shards.

    Args:
        net, q0, v0, *args, **kwargs: as :func:`netpbc.simulate`; ``q0: (B, N, n)`` (one batch
            axis), ``v0`` the same shape or None, ``zeta0`` (keyword) ``(B, E, n)`` or None.
        workers: number of threads (>= 1).

    Returns:
        The :class:`~netpbc.simulation.Trajectory` of the whole batch.

    Raises:
        ValueError: ``workers`` is not a positive integer, ``q0`` has no batch axis, or the
            network has random effects (their streams are numbered over the whole batch).
    """
    import concurrent.futures as cf

    from .simulation import simulate

    from ._procworker import FIELDS

    w = _check_workers(workers, "threads")
    B, shares = _split_batch(net, q0, v0, kwargs.pop("zeta0", None), w, "simulate_threaded")
    if len(shares) == 1:
        q, v, z = shares[0]
        return simulate(net, q, v, *args, zeta0=z, **kwargs)
    with cf.ThreadPoolExecutor(len(shares)) as ex:
        # every core busy: simulate's default sub_batch runs each share in cache-sized sub-batches
        futs = [ex.submit(simulate, net, q, v, *args, zeta0=z, _cores_busy=True, **kwargs) for q, v, z in shares]
        outs = [{k: getattr(f.result(), k) for k in FIELDS} for f in futs]
    return _join(outs, B)


def _split_batch(net, q0, v0, zeta0, workers: int, who: str):
    """Validate a one-axis batch for an executor and cut it into ``workers`` equal shares (the
    last padded with copies of sample 0, so one compilation serves all); returns
    ``(B, [(q0, v0, zeta0) per share])`` as numpy arrays (``zeta0`` None stays None)."""
    if getattr(net, "effects", ()):
        from .effects import is_random

        if is_random(net):  # each share would restart the per-sample streams at sample 0
            raise ValueError(f"{who}: the network has random effects, whose per-sample streams are "
                             "numbered over the whole batch; use simulate (or simulate_sharded) with key=.")
    q0 = np.asarray(q0)
    if q0.ndim != 3:
        raise ValueError(f"q0 has shape {q0.shape}; {who} splits one batch axis: pass (B, N, n).")
    B = q0.shape[0]
    v0 = np.zeros_like(q0) if v0 is None else np.asarray(v0)
    w = int(min(workers, B))
    size = -(-B // w)
    pad = lambda a: None if a is None else np.concatenate([a, np.repeat(a[:1], size * w - B, axis=0)])  # noqa: E731
    qs, vs, zs = pad(q0), pad(v0), pad(None if zeta0 is None else np.asarray(zeta0))
    parts = [slice(i * size, (i + 1) * size) for i in range(w)]
    return B, [(qs[sl], vs[sl], None if zs is None else zs[sl]) for sl in parts]


def _join(outs: list, B: int):
    """One :class:`~netpbc.simulation.Trajectory` from the shares' field dicts (batch axis 0)."""
    from .simulation import Trajectory

    join = lambda *xs: None if xs[0] is None else jnp.concatenate([jnp.asarray(x) for x in xs], axis=0)[:B]  # noqa: E731
    fields = {k: join(*(o[k] for o in outs)) for k in ("q", "v", "zeta", "tau", "storage", "status", "failure_time")}
    # (t and dt are the same in every share)
    return Trajectory(t=jnp.asarray(outs[0]["t"]), dt=jnp.asarray(outs[0]["dt"]), **fields)


def _default_workers() -> int:
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


def _check_workers(workers, what: str) -> int:
    if workers is None:
        return _default_workers()
    if isinstance(workers, bool) or not isinstance(workers, (int, np.integer)) or workers < 1:
        raise ValueError(f"workers must be a positive integer ({what}), got {workers!r}.")
    return int(workers)


class ProcessPool:
    """Worker processes that run :func:`netpbc.simulate` on shares of a batch, an explicit
    executor around the pure function.

    Each worker is a fresh Python (``spawn``) with its own JAX: one CPU device, XLA on one thread
    (``single_thread``), the parent's ``jax_enable_x64``, each share run in sub-batches (``simulate``'s
    default when every core is busy, ``sub_batch=None``). A worker compiles a rollout the first
    time it sees its shapes and keeps it, so repeated calls (a parameter study, a training loop
    of many batches) pay no compilation; the numbers are those of one ``simulate`` call
    (fixed-step and per-sample steppers act on each sample alone). The network, the law and the
    model are sent to the workers by pickling, so their classes must be importable (defined in a
    module, not in ``__main__`` of a notebook). Use it as a context manager, or call
    :meth:`close`.

    Args:
        workers: number of processes (default: the cores this process may use).
        single_thread: XLA on one thread per worker (the processes are the parallelism).

    Example:
        >>> with netpbc.parallel.ProcessPool(2) as pool:   # doctest: +SKIP
        ...     traj = pool.simulate(net, q0, v0, t_final=1.0, dt=1e-3)
    """

    def __init__(self, workers: int | None = None, single_thread: bool = True):
        import concurrent.futures as cf
        import multiprocessing as mp

        from . import _procworker

        self.workers = _check_workers(workers, "processes")
        x64 = bool(jax.config.read("jax_enable_x64"))
        self._pool = cf.ProcessPoolExecutor(self.workers, mp_context=mp.get_context("spawn"),
                                            initializer=_procworker.init, initargs=(x64, bool(single_thread)))

    def start(self) -> list[int]:
        """Start every worker now (JAX imported) and return their process ids; otherwise they start
        on the first call."""
        from . import _procworker

        return [f.result() for f in [self._pool.submit(_procworker.ping) for _ in range(self.workers)]]

    def simulate(self, net, q0, v0, *args, **kwargs):
        """:func:`netpbc.simulate` of ``q0: (B, N, n)`` split over the workers.

        Args:
            net, q0, v0, *args, **kwargs: as :func:`netpbc.simulate`; ``q0: (B, N, n)`` (one batch
                axis), ``v0`` the same shape or None, ``zeta0`` (keyword) ``(B, E, n)`` or None.

        Returns:
            The :class:`~netpbc.simulation.Trajectory` of the whole batch.

        Raises:
            ValueError: ``q0`` has no batch axis, or the network has random effects (their streams
                are numbered over the whole batch). Errors of ``simulate`` itself are raised here
                as the worker raised them.
        """
        from . import _procworker

        B, shares = _split_batch(net, q0, v0, kwargs.pop("zeta0", None), self.workers, "ProcessPool.simulate")
        futs = [self._pool.submit(_procworker.simulate_share, net, q, v, args, dict(kwargs, zeta0=z))
                for q, v, z in shares]
        return _join([f.result() for f in futs], B)

    def close(self) -> None:
        """Stop the workers."""
        self._pool.shutdown(wait=True, cancel_futures=True)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


_POOLS: dict = {}


def simulate_processes(net, q0, v0, *args, workers: int | None = None, **kwargs):
    """:func:`netpbc.simulate` of ``q0: (B, N, n)`` over ``workers`` processes: a
    :class:`ProcessPool` kept for this process (one per ``workers``, closed at exit), so the
    workers' compiled rollouts serve the next call. See :class:`ProcessPool` for what is sent to
    the workers. Returns the :class:`~netpbc.simulation.Trajectory` of the whole batch."""
    import atexit

    w = _check_workers(workers, "processes")
    pool = _POOLS.get(w)
    if pool is None:
        pool = _POOLS[w] = ProcessPool(w)
        atexit.register(pool.close)
    return pool.simulate(net, q0, v0, *args, **kwargs)


def _replicated(tree):
    from jax.sharding import PartitionSpec

    return jax.tree_util.tree_map(lambda _: PartitionSpec(), tree)


def _per_device_impl(stepper, net, x0, t0, dt, num_steps, save_every, mesh, sub_batch=0):
    """:func:`netpbc.rollout.trajectory` with each device of ``mesh`` running its own share of
    the batch (``shard_map`` inside one jitted program, the network replicated: no
    communication between devices), in sub-batches of ``sub_batch`` samples (0: at once)."""
    from .rollout import trajectory

    def body(net, x):
        return trajectory(stepper, net, x, t0, dt, num_steps, save_every, sub_batch)

    out_shape = jax.eval_shape(body, net, x0)
    return jax.shard_map(body, mesh=mesh, in_specs=(_replicated(net), jax.tree_util.tree_map(_last, x0)),
                         out_specs=jax.tree_util.tree_map(_last, out_shape), check_vma=False)(net, x0)


per_device_trajectory = jax.jit(_per_device_impl, static_argnames=("num_steps", "save_every", "mesh", "sub_batch"))
