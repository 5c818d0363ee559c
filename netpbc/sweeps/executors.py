"""Who runs the sweep's chunks: threads of this process (spread over its CPU devices), a Dask
cluster, or any :class:`concurrent.futures.Executor`, all through the one executor layer
(:func:`netpbc.executors.map_shares`) around the pure chunk function
(:func:`netpbc.sweeps.chunk._run_task`).
"""

from __future__ import annotations

import dataclasses
import math
import uuid
from typing import Iterator

import jax
import numpy as np

from ..executors import map_shares, worker_count
from ..sampling import SampleSet
from .chunk import _merge, _run_task
from .problem import _to_jax

MAX_WIDTH = 512  #: widest jitted call: wider batches run slower per sample on CPU (caches)


def _local_workers(num_workers: int | None) -> int:
    return worker_count(num_workers, "threads of a local sweep")


def _slice(samples: SampleSet, lo: int, hi: int) -> dict[str, np.ndarray]:
    return {k: v[lo:hi] for k, v in samples.values.items()}


def _run_local(problem, samples, todo, width, workers) -> Iterator[tuple[int, dict]]:
    """Threads: every chunk split into sub-batches of ``width``, run on ``workers`` threads, the
    ``j``-th on CPU device ``j mod d``; a chunk is yielded when all its sub-batches are done."""
    with jax.enable_x64(problem.x64):
        problem = dataclasses.replace(problem, net=_to_jax(problem.net))  # convert once, not per sub-batch
    devices = jax.local_devices() if jax.default_backend() == "cpu" else []
    units = [(i, u, min(u + width, hi)) for i, lo, hi in todo for u in range(lo, hi, width)]
    parts: dict[int, list] = {i: [] for i, _, _ in todo}
    left = {i: 0 for i, _, _ in todo}
    for i, _, _ in units:
        left[i] += 1

    def work(j, lo, hi):
        if len(devices) < 2:
            return _run_task(problem, _slice(samples, lo, hi), width)
        with jax.default_device(devices[j % len(devices)]):
            return _run_task(problem, _slice(samples, lo, hi), width)

    for k, res in map_shares(work, [(j, lo, hi) for j, (_, lo, hi) in enumerate(units)], None, workers):
        i, lo, _ = units[k]
        parts[i].append((lo, res))
        left[i] -= 1
        if not left[i]:
            yield i, _merge(parts.pop(i))


def _width(chunk: int, parts: int = 1) -> int:
    """The compiled batch width for ``chunk`` samples split in ``parts``: at most ``MAX_WIDTH``,
    rounded up to a multiple of 8 from 64 on (so that groups of 8 / 64 samples align)."""
    w = min(int(math.ceil(chunk / parts)), MAX_WIDTH)
    return w if w < 64 else 8 * int(math.ceil(w / 8))


def _run_executor(ex, problem, samples, todo, width, digest, retries: int = 0) -> Iterator[tuple[int, dict]]:
    """Any executor (a Dask client through ``get_executor``): one task per chunk."""
    items = [(problem, _slice(samples, lo, hi), width, digest) for _, lo, hi in todo]
    token = uuid.uuid4().hex[:8]  # a Dask task's key: netpbc-sweep-<problem>-<run>-<chunk>
    names = lambda k: f"netpbc-sweep-{(digest or '')[:10]}-{token}-{todo[k][0]:06d}"  # noqa: E731
    for k, res in map_shares(_run_task, items, ex, retries=retries, names=names):
        yield todo[k][0], res


def _run_dask(client, problem, samples, todo, width, retries, digest) -> Iterator[tuple[int, dict]]:
    """A Dask cluster: :func:`_run_executor` on ``client.get_executor()``, ``retries`` per chunk."""
    it = _run_executor(client, problem, samples, todo, width, digest, retries)
    while True:
        try:
            yield next(it)
        except StopIteration:
            return
        except Exception as err:
            raise RuntimeError(f"a chunk failed on the Dask cluster after {retries} retries: {err!r}") from err
