"""Execution of one rollout program on this process's devices: an explicit layer between the
pure rollout (:mod:`netpbc.rollout`) and ``simulate``.

``simulate`` is one pure JAX program; it never starts threads. To use several cores inside it,
split the batch over CPU devices:

1. give the process several CPU devices *before JAX initialises its backend* (before the first
   array is created): :func:`use_cpu_devices` (``jax.config.update("jax_num_cpu_devices", n)``),
   or ``XLA_FLAGS=--xla_force_host_platform_device_count=n`` in the environment, or
   ``python -m netpbc ... --cpu-devices n``; netpbc never does this on import;
2. then :func:`run_trajectory` (what ``simulate`` calls, with :class:`Execution`'s defaults)
   places the batch axis of the rollout state sharded over the devices (:func:`shard_state`)
   and each device runs its share of the one jitted rollout on its own core
   (:data:`per_device_trajectory`: ``shard_map``). Steppers whose samples are independent
   (``Stepper.independent_samples``) need no communication, so every sample's trajectory is the
   unsharded one. A shared-step adaptive solve (``Stepper.shared_step``) needs the devices to
   agree on every step: it is sharded only with ``Execution(shard=True)`` (XLA partitions the one
   solve: an all-reduce per step, the unsharded numbers) or ``Execution(shard="per_device")``
   (one shared-step solve per device on its share: no communication; numbers equal to the
   unsharded ones to the tolerance).

On one CPU device (the default process) a concrete batch large enough to pay for it is split
into equal shares run by threads of this process instead (:func:`thread_count`,
:func:`run_threaded`): each thread runs the one jitted rollout on its share, XLA releases the
GIL while it runs, and the shares are joined along the batch axis, so a plain ``simulate``
uses every core with the numbers of a one-thread call (each sample's rollout depends on that
sample alone; per-sample fields of the stepper, such as the effects' random keys, are sliced
with it: :meth:`netpbc.steppers.Stepper.for_samples`). Inside a user's ``jit``/``grad``/``vmap``
(traced inputs) nothing is split: the caller's program decides. ``Execution(threads=1)`` opts out.

Threads, processes and clusters (a batch split into shares, each share one ``simulate``) are the
next layer up, :mod:`netpbc.executors`, which :func:`netpbc.sweep` uses too.
"""

from __future__ import annotations

import dataclasses
import os
from functools import partial

import jax
import numpy as np

from ._checks import is_concrete
from .rollout import pad_batch, trajectory, trajectory_with_fallback

SUB_BATCH = 256  #: samples per sub-batch when every core is busy (:class:`Execution`'s default)
#: The fewest samples per thread for which the default splits a batch over threads. Measured by
#: ``benchmarks/default_cores.py --threshold`` (RESULTS.md, ``default_cores``; 2 cores, load 11):
#: batches of 2-256 samples over 1 s ran 5-24 % slower split (no idle core to gain, the share's
#: sub-batches and hand-off to pay), 2,000 samples over 10 s 1.4x faster. Small batches (a single
#: run, a tuning evaluation, the tests) stay on one thread; Monte Carlo batches split.
MIN_SHARE = 128


def default_workers() -> int:
    """The cores this process may use: the one worker count every executor defaults to."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


@dataclasses.dataclass(frozen=True)
class Execution:
    """How one rollout program runs on this process's devices (never what it computes).

    Attributes:
        shard: None (default): shard a concrete batch of at least two samples per device over the
            process's CPU devices when it has several, except a shared-step adaptive solve; True:
            that one too (XLA partitions the one solve: an all-reduce per step, the unsharded
            numbers); ``"per_device"``: that one as one shared-step solve per device on its share
            (numbers equal to the unsharded ones to the tolerance); False: never.
        sub_batch: run the batch in sub-batches of this many samples, one after the other inside
            the one program (:func:`netpbc.rollout.sub_batched`): the same numbers, the working set
            of ``sub_batch`` samples. None (default): :data:`SUB_BATCH` when every core is busy
            (the batch sharded over several devices, or ``cores_busy``), else the whole batch;
            0: the whole batch. Only for steppers whose samples are independent. Static.
        cores_busy: this program is one of several running at once (a thread's or a worker
            process's share, :mod:`netpbc.executors`), so sub-batches keep a light model in cache;
            it is then never split over threads.
        threads: how many threads of this process share a concrete batch on one CPU device (each
            running the one compiled rollout on its share; the numbers of one call). None
            (default): :func:`default_workers` when the batch has at least :data:`MIN_SHARE`
            samples per thread, or at least two samples whose field is large (arms:
            :func:`heavy_samples`), else one; 1: never split (one thread); ``n``: ``n`` threads (at
            most one per sample). Traced calls, several devices, shared-step solves and
            ``cores_busy`` run on one thread whatever it says.
    """

    shard: bool | str | None = None
    sub_batch: int | None = None
    cores_busy: bool = False
    threads: int | None = None

    def __post_init__(self):
        if not (self.shard is None or isinstance(self.shard, bool) or self.shard == "per_device"):
            raise ValueError(f"shard must be None, True, False or 'per_device', got {self.shard!r}.")
        sb = self.sub_batch
        if sb is not None and (isinstance(sb, bool) or not isinstance(sb, (int, np.integer)) or sb < 0):
            raise ValueError(f"sub_batch must be None or an integer >= 0 (samples per sub-batch; 0: all at once), "
                             f"got {sb!r}.")
        th = self.threads
        if th is not None and (isinstance(th, bool) or not isinstance(th, (int, np.integer)) or th < 1):
            raise ValueError(f"threads must be None (every core when it pays) or an integer >= 1 (1: one thread), "
                             f"got {th!r}.")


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

    B = x0.q.shape[-1]
    if shard is False or jax.default_backend() != "cpu" or not is_concrete(x0):
        return x0, B, None
    devices = jax.local_devices()
    d = len(devices)
    if d < 2 or B < 2 * d:
        return x0, B, None
    pad = (-B) % d
    x0 = jax.tree_util.tree_map(lambda a: pad_batch(a, pad), x0)
    mesh = Mesh(np.array(devices), ("batch",))
    return jax.tree_util.tree_map(lambda a: jax.device_put(a, NamedSharding(mesh, _last(a))), x0), B, mesh


def _replicated(tree):
    from jax.sharding import PartitionSpec

    return jax.tree_util.tree_map(lambda _: PartitionSpec(), tree)


def _per_device_impl(stepper, net, x0, t0, dt, num_steps, save_every, mesh, sub_batch=0):
    """:func:`netpbc.rollout.trajectory` with each device of ``mesh`` running its own share of
    the batch (``shard_map`` inside one jitted program, the network replicated: no
    communication between devices), in sub-batches of ``sub_batch`` samples (0: at once)."""
    def body(net, x):
        return trajectory(stepper, net, x, t0, dt, num_steps, save_every, sub_batch)

    out_shape = jax.eval_shape(body, net, x0)
    return jax.shard_map(body, mesh=mesh, in_specs=(_replicated(net), jax.tree_util.tree_map(_last, x0)),
                         out_specs=jax.tree_util.tree_map(_last, out_shape), check_vma=False)(net, x0)


per_device_trajectory = jax.jit(_per_device_impl, static_argnames=("num_steps", "save_every", "mesh", "sub_batch"))


def thread_count(execution: Execution, stepper, net, x0, t0, dt) -> int:
    """How many threads share the batch of ``x0 (..., B)`` (:class:`Execution`'s ``threads``):
    1 unless every input is concrete, the backend is one CPU device, the stepper has no shared
    step and the program is not already one of several (``cores_busy``)."""
    if execution.cores_busy or execution.threads == 1 or jax.default_backend() != "cpu":
        return 1
    B = int(x0.q.shape[-1])
    if B < 2 or jax.local_device_count() > 1 or stepper.shared_step:
        return 1
    if not is_concrete((stepper, net, x0, t0, dt)):
        return 1
    if execution.threads is None:
        w = default_workers()
        if w > 1 and B < 2 * MIN_SHARE and heavy_samples(net, x0, t0):
            return min(w, B)
        return max(1, min(w, B // MIN_SHARE))
    return min(int(execution.threads), B)


def heavy_samples(net, x0, t0) -> bool:
    """Whether each sample's rollout pays for a thread of its own: the closed loop's field has more
    than :data:`netpbc.rk4.STAGE_LOOP_EQNS` equations (arms: about 1,800 for a 7-joint MJCF arm;
    point masses 50-80, whose batches split from :data:`MIN_SHARE` samples a thread). On a ring of
    six iiwa14-like arms (benchmarks/arm_threads.py) two threads ran 4 and 64 samples 1.3-1.6x
    faster over two runs, the same numbers. One sample's field is traced for it (cached: a
    repeated call is nearly free)."""
    from .rk4 import STAGE_LOOP_EQNS, field_size

    one = jax.tree_util.tree_map(lambda a: a[..., :1], x0)
    return field_size(net, t0, one) > STAGE_LOOP_EQNS


def _take(a, ids):
    return np.take(np.asarray(a), ids, axis=-1)


def run_threaded(execution: Execution, stepper, net, x0, t0, dt, num_steps: int, save_every: int, threads: int):
    """:func:`netpbc.rollout.trajectory` of ``x0 (..., B)`` in ``threads`` equal shares (the last
    padded with copies of sample 0, so one compilation serves all), one per thread, each share in
    sub-batches (every core busy; ``execution.sub_batch`` when given), joined along the batch
    axis: the numbers of one call. None when the stepper's samples cannot run apart
    (:meth:`~netpbc.steppers.Stepper.for_samples` says None)."""
    import concurrent.futures as cf

    B = int(x0.q.shape[-1])
    size = -(-B // threads)
    w = -(-B // size)
    # sub-batches split the state only: a stepper with per-sample fields runs its share at once
    sub = (SUB_BATCH if execution.sub_batch is None else int(execution.sub_batch)) if stepper.independent_samples else 0
    shares = []
    for i in range(w):
        ids = np.arange(i * size, (i + 1) * size)
        ids[ids >= B] = 0
        s = stepper.for_samples(ids)
        if s is None:
            return None
        shares.append((s, jax.tree_util.tree_map(lambda a: _take(a, ids), x0)))

    def one(share):
        s, x = share
        return jax.block_until_ready(trajectory(s, net, x, t0, dt, num_steps, save_every, sub))

    with cf.ThreadPoolExecutor(max_workers=w, thread_name_prefix="netpbc-share") as pool:
        outs = list(pool.map(one, shares))
    join = lambda *xs: jax.numpy.asarray(np.concatenate([np.asarray(x) for x in xs], axis=-1)[..., :B])  # noqa: E731
    return jax.tree_util.tree_map(join, *outs)


def run_trajectory(execution: Execution, stepper, net, x0, t0, dt, num_steps: int, save_every: int):
    """:func:`netpbc.rollout.trajectory` of ``x0 (..., B)`` run as ``execution`` says: sharded
    over the CPU devices, per device, in sub-batches; the padding of a sharded batch cut off.

    A shared-step adaptive solve in which a sample failed is solved again sample by sample:
    decided on the host for a concrete call (the per-sample solve compiles only when needed), by
    ``lax.cond`` inside the program when traced (``jit``, ``grad``, ``vmap``): the same numbers
    either way. Returns ``(xs, taus, S, status, tfail)`` as :func:`~netpbc.rollout.trajectory`.

    Raises:
        ValueError: ``execution.sub_batch`` for a stepper whose samples are not independent.
    """
    threads = thread_count(execution, stepper, net, x0, t0, dt)
    out = run_threaded(execution, stepper, net, x0, t0, dt, num_steps, save_every, threads) if threads > 1 else None
    if out is not None:
        return out
    shared = stepper.shared_step
    shard = execution.shard
    # a stepper with per-sample state of its own (the effects' keys and buffers) keeps the batch on one device
    want = (shard in (True, "per_device")) if shared else (shard is not False and stepper.independent_samples)
    x0, B, mesh = shard_state(x0, want)
    concrete = is_concrete((net, x0, dt))
    per_device = mesh is not None and (not shared or shard == "per_device")
    sub_batch = execution.sub_batch
    if sub_batch is None:
        sub_batch = SUB_BATCH if stepper.independent_samples and (execution.cores_busy or per_device) else 0
    elif sub_batch and not stepper.independent_samples:
        raise ValueError(f"sub_batch = {sub_batch}: {stepper.name} does not act on each sample alone (a shared step "
                         "size, or the effects' per-sample buffers); drop sub_batch (or use per_sample=True).")
    sub_batch = int(sub_batch)
    run = trajectory_with_fallback if shared and not concrete else partial(trajectory, sub_batch=sub_batch)
    go = lambda x, s=stepper: run(s, net, x, t0, dt, num_steps, save_every)  # noqa: E731
    if per_device:
        go = lambda x, s=stepper: per_device_trajectory(s, net, x, t0, dt, num_steps, save_every, mesh,  # noqa: E731
                                                        sub_batch)
    out = go(x0)
    if shared and concrete and not bool(np.all(np.asarray(out[3]) == 0)):
        out = go(x0, dataclasses.replace(stepper, per_sample=True))
    if x0.q.shape[-1] != B:  # drop the padding of a sharded batch
        out = jax.tree_util.tree_map(lambda a: a[..., :B], out)
    return out
