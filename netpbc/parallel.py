"""Multi-core throughput as an explicit layer around the pure rollouts.

``simulate`` is one pure JAX program; it never starts threads. To use several cores, split the
batch over CPU devices:

1. give the process several CPU devices *before JAX initialises its backend* (before the first
   array is created): :func:`use_cpu_devices` (``jax.config.update("jax_num_cpu_devices", n)``),
   or ``XLA_FLAGS=--xla_force_host_platform_device_count=n`` in the environment, or
   ``python -m netpbc ... --cpu-devices n``; netpbc never does this on import;
2. call :func:`simulate_sharded`: the batch axis of ``q0, v0`` is sharded over the devices
   (``jax.sharding.NamedSharding``), and XLA's partitioner runs each device's share of the one
   jitted rollout on its own core. Every sample's trajectory is the one of a plain
   ``simulate`` call (fixed-step steppers act per sample; adaptive ones share the step size
   over the whole batch, as they do unsharded).

The sweep (:func:`netpbc.sweep`) has its own explicit executors (threads over devices, Dask).
"""

from __future__ import annotations

import os
from typing import Any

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


def batch_sharding(devices=None):
    """A ``NamedSharding`` that splits axis 0 over ``devices`` (default: all local devices)."""
    from jax.sharding import Mesh, NamedSharding, PartitionSpec

    devices = list(jax.local_devices() if devices is None else devices)
    return NamedSharding(Mesh(np.array(devices), ("batch",)), PartitionSpec("batch"))


def shard_batch(x: Any, devices=None) -> tuple[jax.Array, int]:
    """``x: (B, ...)`` padded to a multiple of the device count (copies of sample 0) and placed
    sharded over the devices; returns ``(x_sharded, B)``."""
    sharding = batch_sharding(devices)
    d = sharding.mesh.devices.size
    x = jnp.asarray(x)
    B = x.shape[0]
    pad = (-B) % d
    if pad:
        x = jnp.concatenate([x, jnp.repeat(x[:1], pad, axis=0)], axis=0)
    return jax.device_put(x, sharding), B


def simulate_sharded(net, q0, v0, *args, devices=None, **kwargs):
    """:func:`netpbc.simulate` with the batch ``q0, v0: (B, N, n)`` sharded over CPU devices.

    Same arguments and result as ``simulate`` (one batch axis); with one device it is
    ``simulate``. Returns a :class:`~netpbc.Trajectory` of batch ``(B,)``.
    """
    from .simulation import simulate

    devices = list(jax.local_devices() if devices is None else devices)
    q0, v0 = np.asarray(q0), np.asarray(v0)
    q0, v0 = np.broadcast_arrays(q0, v0)
    if q0.ndim != 3:
        raise ValueError(f"q0 has shape {q0.shape}; simulate_sharded takes one batch axis: (B, N, n).")
    if len(devices) == 1:
        return simulate(net, q0, v0, *args, **kwargs)
    q, B = shard_batch(q0, devices)
    v, _ = shard_batch(v0, devices)
    if kwargs.get("zeta0") is not None and np.ndim(kwargs["zeta0"]) == 3:
        kwargs["zeta0"], _ = shard_batch(kwargs["zeta0"], devices)
    traj = simulate(net, q, v, *args, **kwargs)
    return traj[:B] if q.shape[0] != B else traj
