"""Who runs the chunks: threads of this process (spread over its CPU devices), a Dask cluster,
or any :class:`concurrent.futures.Executor`. An explicit layer around the pure chunk function
(:func:`netpbc.sweeps.chunk._run_task`).
"""

from __future__ import annotations

import concurrent.futures as cf
import dataclasses
import math
import os
import uuid
from typing import Iterator

import jax
import numpy as np

from ..sampling import SampleSet
from .chunk import _merge, _run_task
from .problem import _to_jax

def _local_workers(num_workers: int | None) -> int:
    if num_workers is None:
        try:
            return max(1, len(os.sched_getaffinity(0)))
        except AttributeError:  # pragma: no cover (macOS, Windows)
            return max(1, os.cpu_count() or 1)
    if isinstance(num_workers, bool) or not isinstance(num_workers, (int, np.integer)) or num_workers < 1:
        raise ValueError(f"num_workers must be a positive integer (threads of a local sweep), got {num_workers!r}.")
    return int(num_workers)

def _slice(samples: SampleSet, lo: int, hi: int) -> dict[str, np.ndarray]:
    return {k: v[lo:hi] for k, v in samples.values.items()}

def _run_local(problem, samples, todo, width, workers) -> Iterator[tuple[int, dict]]:
    """Threads: every chunk split into sub-batches of ``width``, run on ``workers`` threads."""
    with jax.enable_x64(problem.x64):
        problem = dataclasses.replace(problem, net=_to_jax(problem.net))  # convert once, not per sub-batch
    devices = jax.local_devices() if jax.default_backend() == "cpu" else []
    units = []
    for i, lo, hi in todo:
        for u in range(lo, hi, width):
            units.append((i, u, min(u + width, hi)))
    parts: dict[int, list] = {i: [] for i, _, _ in todo}
    left = {i: 0 for i, _, _ in todo}
    for i, _, _ in units:
        left[i] += 1

    def work(j, lo, hi):
        dev = devices[j % len(devices)] if len(devices) > 1 else None
        if dev is None:
            return _run_task(problem, _slice(samples, lo, hi), width)
        with jax.default_device(dev):
            return _run_task(problem, _slice(samples, lo, hi), width)

    if workers == 1:
        for j, (i, lo, hi) in enumerate(units):
            parts[i].append((lo, work(j, lo, hi)))
            left[i] -= 1
            if not left[i]:
                yield i, _merge(parts.pop(i))
        return
    pool = cf.ThreadPoolExecutor(max_workers=workers, thread_name_prefix="netpbc-sweep")
    try:
        futs = {pool.submit(work, j, lo, hi): (i, lo) for j, (i, lo, hi) in enumerate(units)}
        for fut in cf.as_completed(futs):
            i, lo = futs.pop(fut)
            parts[i].append((lo, fut.result()))
            left[i] -= 1
            if not left[i]:
                yield i, _merge(parts.pop(i))
    finally:
        pool.shutdown(wait=True, cancel_futures=True)

MAX_WIDTH = 512  #: widest jitted call: wider batches run slower per sample on CPU (caches)

def _width(chunk: int, parts: int = 1) -> int:
    """The compiled batch width for ``chunk`` samples split in ``parts``: at most ``MAX_WIDTH``,
    rounded up to a multiple of 8 from 64 on (so that groups of 8 / 64 samples align)."""
    w = min(int(math.ceil(chunk / parts)), MAX_WIDTH)
    return w if w < 64 else 8 * int(math.ceil(w / 8))

def _is_dask_client(ex) -> bool:
    return type(ex).__module__.split(".")[0] == "distributed" and hasattr(ex, "submit") and hasattr(ex, "scheduler")

def _run_dask(client, problem, samples, todo, width, retries, digest) -> Iterator[tuple[int, dict]]:
    from distributed import as_completed

    token = uuid.uuid4().hex[:8]
    futs = {}
    for i, lo, hi in todo:
        fut = client.submit(
            _run_task, problem, _slice(samples, lo, hi), width, digest,
            key=f"netpbc-sweep-{digest[:10]}-{token}-{i:06d}", retries=retries, pure=False,
        )
        futs[fut] = i
    try:
        for fut in as_completed(list(futs)):
            i = futs.pop(fut)
            try:
                res = fut.result()
            except Exception as err:
                raise RuntimeError(f"chunk {i} failed on the Dask cluster after {retries} retries: {err!r}") from err
            fut.release()
            yield i, res
    finally:
        for fut in futs:
            fut.cancel()

def _run_executor(ex, problem, samples, todo, width, digest) -> Iterator[tuple[int, dict]]:
    futs = {ex.submit(_run_task, problem, _slice(samples, lo, hi), width, digest): i for i, lo, hi in todo}
    try:
        for fut in cf.as_completed(futs):
            yield futs.pop(fut), fut.result()
    finally:
        for fut in futs:
            fut.cancel()
