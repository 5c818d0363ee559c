"""``sweep``: the public entry point (validation, chunking, resume, the table). See :mod:`netpbc.sweeps`.
"""

from __future__ import annotations

import concurrent.futures as cf
import math
import os
from typing import Any, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from .._checks import float_dtype
from ..effects import certificate as fxc
from ..executors import is_dask_client
from ..network import Network
from ..sampling import SampleSet
from ..simulation import num_steps_for
from .executors import _local_workers, _run_dask, _run_executor, _run_local, _width
from .hashing import _describe, _problem_hash
from .metrics import Metric
from .problem import STATUS_LABELS, _Problem, _resolve, _resolve_metrics, _to_numpy
from .store import _Store

def _chunk_frame(samples: SampleSet, lo: int, hi: int, res: dict, order: Sequence[str]):
    import pandas as pd

    cols = dict(samples[lo:hi].columns())
    cols["status"] = pd.Categorical.from_codes(np.asarray(res["status"], dtype=np.int64), categories=list(STATUS_LABELS))
    cols["failure_time"] = np.asarray(res["failure_time"], dtype=float)
    for name in order:
        cols[name] = res[name]
    df = pd.DataFrame(cols, index=pd.RangeIndex(lo, hi, name="sample"))
    return df

def _normalise(df):
    import pandas as pd

    df["status"] = pd.Categorical(df["status"].astype(str), categories=list(STATUS_LABELS))
    df.index = pd.RangeIndex(int(df.index[0]), int(df.index[0]) + len(df), name="sample")
    return df

def _sweep_stepper(net: Network, stepper: Any, plant: str):
    """The sweep's stepper (None: RK4, the compiled default), checked against ``net`` before tracing."""
    from ..steppers import RK4, Plant, Stepper

    if plant not in ("model", "mjx"):
        raise ValueError(f"plant must be 'model' or 'mjx', got {plant!r}.")
    if stepper is None and plant == "mjx":
        stepper = Plant("mjx")
    if stepper is None:
        return None
    if fxc.names(net):
        names = ", ".join(fxc.names(net))
        raise ValueError(f"stepper = {getattr(stepper, 'name', stepper)!r}: a sweep of a network with effects ({names}) "
                         "runs on netpbc.effects' own RK4 stepper; drop stepper= (and plant=).")
    if not isinstance(stepper, Stepper):
        raise ValueError(f"stepper must be a netpbc.steppers.Stepper (e.g. netpbc.steppers.RK4()), got {type(stepper).__name__}.")
    if plant == "mjx" and stepper.plant != "mjx":
        raise ValueError(f"plant = {plant!r} but the stepper {stepper.name} steps plant = {stepper.plant!r}: drop plant= "
                         "or pass stepper=netpbc.steppers.Plant('mjx').")
    stepper.check(net)
    return None if stepper == RK4() else stepper  # the compiled default


def sweep(
    net: Network,
    samples: SampleSet,
    t_final: float = 10.0,
    dt: float = 1e-3,
    metrics: Sequence[str | Metric] | None = None,
    chunk_size: int = 1024,
    executor: Any = None,
    out: str | os.PathLike | None = None,
    progress: bool = True,
    *,
    t0: float = 0.0,
    num_workers: int | None = None,
    retries: int = 3,
    rtol: float | None = None,
    rate_rtol: float | None = None,
    floor: float | None = None,
    stepper: Any = None,
    plant: str = "model",
    key: Any = None,
):
    """Simulate every sample and return one row of metrics per sample (see the module docstring).

    Args:
        net: the :class:`~netpbc.Network`; its gains and parameters are the defaults that the
            samples override.
        samples: a :class:`~netpbc.sampling.SampleSet` with at least ``q0`` (``v0`` defaults to
            zero), plus any gains of the law and model parameters.
        t_final: horizon (s), a whole number of steps of ``dt``.
        dt: RK4 step (s). Never refused: samples it does not keep stable are ``diverged`` rows.
        metrics: column names from :data:`DEFAULT_METRICS` and/or :class:`Metric` objects
            (default: all of :data:`DEFAULT_METRICS`).
        chunk_size: samples per jitted call (memory is ``O(chunk_size)``).
        executor: None (this process, all cores), a ``dask.distributed.Client`` (one task per
            chunk on its cluster) or a :class:`concurrent.futures.Executor`.
        out: directory for resumable results (manifest + one Parquet file per chunk).
        progress: show a progress bar (tqdm).
        t0: initial time (s).
        num_workers: threads of a local sweep (default: the cores this process may use).
        retries: Dask retries of a chunk whose task raises (a lost worker's chunk is
            rescheduled by the scheduler in any case).
        rtol, rate_rtol, floor: the certificate's tolerances, defaults as
            :func:`~netpbc.certify` (1e-6, 1e-8, 1e-20 in float64; 1e-4, 1e-3, 1e-8 in float32).
        stepper: the stepper of every sample's rollout (:mod:`netpbc.steppers`): default
            :class:`~netpbc.steppers.RK4` with step ``dt``; e.g. ``TransitionMatrix()`` for an
            affine loop, ``Diffrax(diffrax.Kvaerno5(), per_sample=True)`` for stiff arms (the metrics
            see every ``t_k = t0 + k dt`` in any case). Part of the problem hash.
        plant: ``"model"`` (default) or ``"mjx"`` (MJX steps the physics; the same as
            ``stepper=Plant("mjx")``).
        key: PRNG key (``jax.random.key(0)``) or integer seed for the network's random effects
            (:mod:`netpbc.effects`); sample ``i`` draws from ``fold_in(key, i)`` (a ``stream``
            column records ``i``), so a resumed or re-chunked sweep gives the same rows. Effect
            parameters are sampled like gains: ``Delay_seconds`` (alias ``delay``), ``PacketLoss_p``
            (``loss``), ``MeasurementNoise_q_std`` (``q_std``), ``SampledData_period``, ...

    Returns:
        A :class:`pandas.DataFrame` indexed by ``sample`` (0..S-1) with the sample columns,
        ``status`` (categorical ``ok``/``diverged``/``nonfinite``), ``failure_time`` and the
        metrics. ``df.attrs`` holds ``problem_hash``, ``chunks_computed`` and ``chunks_reused``.

    Raises:
        ValueError: a sample name the network lacks, a shape or value it refuses, a bad
            horizon, or an ``out`` directory holding a different sweep.
    """
    import pandas as pd

    if not isinstance(net, Network):
        raise ValueError(f"net must be a netpbc.Network, got {type(net).__name__}.")
    if not isinstance(samples, SampleSet):
        raise ValueError(
            f"samples must be a netpbc.sampling.SampleSet (e.g. sampling.initial_conditions(net, num=100)), got {type(samples).__name__}."
        )
    if not (isinstance(dt, (int, float, np.floating)) and math.isfinite(float(dt)) and float(dt) > 0):
        raise ValueError(f"dt must be a positive number of seconds, got {dt!r}.")
    if not (isinstance(t_final, (int, float, np.floating)) and math.isfinite(float(t_final))):
        raise ValueError(f"t_final must be a finite number of seconds, got {t_final!r}.")
    num_steps = num_steps_for(t_final, dt)
    if isinstance(chunk_size, bool) or not isinstance(chunk_size, (int, np.integer)) or chunk_size < 1:
        raise ValueError(f"chunk_size must be a positive integer, got {chunk_size!r}.")
    if isinstance(retries, bool) or not isinstance(retries, (int, np.integer)) or retries < 0:
        raise ValueError(f"retries must be a non-negative integer, got {retries!r}.")
    workers = _local_workers(num_workers)
    if executor is not None and not (is_dask_client(executor) or isinstance(executor, cf.Executor)):
        hint = " (pass a Client: executor=Client(cluster))" if "Cluster" in type(executor).__name__ else ""
        raise ValueError(
            f"executor must be None, a dask.distributed.Client or a concurrent.futures.Executor, got {type(executor).__name__}{hint}."
        )
    columns, custom = _resolve_metrics(metrics)
    key_data = None
    if fxc.names(net):
        if "certificate_holds" in columns and "covered" not in columns:
            columns = columns + ("covered",)  # which samples the theorem still covers (netpbc.effects.certificate)
        from ..effects import configure, is_random
        from ..sampling import from_arrays, join
        from ..steppers import RK4

        if is_random(net):
            if key is None:
                configure(net, RK4(), dt, None, 1)  # the error naming the random effects and the fix
            if isinstance(key, (int, np.integer)):
                key = jax.random.key(int(key))
            key_data = tuple(int(w) for w in np.asarray(jax.random.key_data(key)).ravel())
            if "stream" not in samples.names:
                samples = join(samples, from_arrays(stream=np.arange(len(samples), dtype=float)))
        configure(net, RK4(), dt, key, 1)
    kinds = _resolve(net, samples)
    stepper = _sweep_stepper(net, stepper, plant)
    x64 = float_dtype() == jnp.float64
    problem = _Problem(
        net=_to_numpy(net),
        kinds=kinds,
        t0=float(t0),
        dt=float(dt),
        num_steps=int(num_steps),
        columns=columns,
        custom=custom,
        x64=bool(x64),
        rtol=float((1e-6 if x64 else 1e-4) if rtol is None else rtol),
        rate_rtol=float((1e-8 if x64 else 1e-3) if rate_rtol is None else rate_rtol),
        floor=float((1e-20 if x64 else 1e-8) if floor is None else floor),
        stepper=stepper,
        key_data=key_data,
    )
    S = len(samples)
    C = int(min(chunk_size, S))
    chunks = [(i, lo, min(lo + C, S)) for i, lo in enumerate(range(0, S, C))]
    digest = _problem_hash(problem, samples, int(chunk_size))
    order = list(columns) + [m.name for m in custom]

    frames: dict[int, Any] = {}
    store = None
    if out is not None:
        store = _Store(out, digest, _describe(problem, samples, int(chunk_size)), len(chunks))
        for i, lo, hi in chunks:
            df = store.load(i, lo, hi)
            if df is not None:
                frames[i] = _normalise(df)
    todo = [c for c in chunks if c[0] not in frames]
    reused = len(frames)

    from tqdm.auto import tqdm

    bar = tqdm(total=S, initial=sum(len(f) for f in frames.values()), disable=not progress, desc="sweep", unit="sample",
               dynamic_ncols=True)
    bounds = {i: (lo, hi) for i, lo, hi in chunks}
    try:
        if todo:
            if executor is None:
                width = _width(C, workers)
                results = _run_local(problem, samples, todo, width, workers)
            elif is_dask_client(executor):
                results = _run_dask(executor, problem, samples, todo, _width(C), int(retries), digest)
            else:
                results = _run_executor(executor, problem, samples, todo, _width(C), digest)
            for i, res in results:
                lo, hi = bounds[i]
                df = _chunk_frame(samples, lo, hi, res, order)
                if store is not None:
                    store.write(i, df)
                frames[i] = df
                bar.update(hi - lo)
    finally:
        bar.close()
    table = pd.concat([frames[i] for i, _, _ in chunks], axis=0) if len(chunks) > 1 else frames[0]
    table.attrs.update({"problem_hash": digest, "chunks_computed": len(todo), "chunks_reused": reused})
    return table
