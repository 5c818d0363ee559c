"""Monte Carlo sweeps: many samples, every core, flat memory, resumable, on a Dask cluster.

``sweep(net, samples)`` simulates every sample of a :class:`~netpbc.sampling.SampleSet`
(initial conditions, gains of the law, per-agent model parameters, in any combination) and
returns a :class:`pandas.DataFrame`, one row per sample: the sample's values, its ``status``
(``ok`` / ``diverged`` / ``nonfinite``), ``failure_time``, and the metrics.

How it runs
-----------
The samples are cut into chunks of ``chunk_size``. A chunk is one jitted call of
:func:`_metrics_rollout`: the fixed-step RK4 loop of :mod:`netpbc.simulation`
(:func:`~netpbc.simulation.guarded_step`: :func:`~netpbc.simulation.rk4_step` with the same
divergence freezing as ``simulate``) in a ``lax.scan`` whose carry holds the state and running
metric accumulators only. Nothing per time step is stored, so only ``(B,)`` metric arrays leave
the chunk: memory is ``O(chunk_size)`` whatever the number of samples or steps. Initial
conditions use the rollout's batch-last layout ``(N, n, B)``; when gains or model parameters
vary per sample, the rollout is ``jax.vmap``-ed over the network PyTree's batched leaves
(``in_axes`` built from the sample set) and over groups of consecutive samples that share one
network, each group a batch-last ``(N, n, g)`` state. ``g`` is the largest of ``B, 64, 8, 1``
whose aligned blocks each hold one network: a chunk of one gain set runs unbatched, and
``product(grid(...), initial_conditions(...))`` (gains slowest) keeps long runs, which vectorise
several times better than one network per sample (``g = 1``, what independent random gains need).

A chunk runs in jitted calls of the same width (at most ``MAX_WIDTH = 512`` samples: wider
batches run slower per sample on CPU), the last one padded, so one compilation serves the whole
sweep (one per group size met).

Every core (``executor=None``)
------------------------------
A local sweep runs in this process on a pool of threads, one per core the process may use
(``os.sched_getaffinity``); each chunk is split into as many equal sub-batches (of at most
``MAX_WIDTH``). JAX releases the GIL while a compiled computation runs, and the XLA CPU client
executes concurrent calls on separate threads of its pool (one per core), so the sub-batches run
on all cores at once. We chose threads over the two alternatives because

* host devices (``XLA_FLAGS=--xla_force_host_platform_device_count``) must be set before JAX
  initialises, which a library may not do and which a notebook has usually already done (if
  the process does have several CPU devices, the threads spread over them), and
* a process pool (or a Dask ``LocalCluster``) pays an interpreter start, a JAX import and a
  compilation per worker (seconds each) and pickles every chunk both ways; one process compiles
  once and shares it.

Pass ``num_workers=1`` for a single-core run. ``executor=dask.distributed.Client(...)`` sends
each chunk as one task to that cluster instead (local or many machines, see docs/SWEEPS.md);
any :class:`concurrent.futures.Executor` also works. Whatever runs a chunk, it runs the same
function with the same options, and the rollout of a sample does not depend on the other samples
of its chunk, so the table is the same to float64 round-off everywhere and in any chunking.

Nothing lost (``out=DIR``)
--------------------------
Each finished chunk is written atomically (temporary file, ``fsync``, ``os.replace``) as
``DIR/chunks/chunk-NNNNNN.parquet`` beside ``DIR/manifest.json``, which records a SHA-256 hash of
the problem: the network (classes, static fields, every array), the samples, ``t0``, ``dt``, the
number of steps, ``chunk_size``, the metrics, the precision and the certificate tolerances. A rerun
with the same problem reads the finished chunks and computes only the others, so a killed sweep
resumes; a different problem in the same directory is refused. Chunks are written by this
process (the Dask client), so ``DIR`` needs no shared file system. On a Dask cluster, a task whose
worker dies is rescheduled by the scheduler and a task that raises is retried ``retries`` times.

Metrics
-------
Time points ``t_k = t0 + k dt``, ``k = 0..K`` (``K = t_final / dt``), every RK4 step; ``q~ = q - q_d``.
``simulate(..., save_every=1)`` followed by :func:`~netpbc.certify` gives the same numbers.

* ``final_error``: ``max_{i,d} |q~_i,d(T)|``.
* ``settling_time``: ``t_{j+1} - t0`` for the last ``j`` with ``max |q~(t_j)| > 2 % max |q~(t0)|``
  (0 if never, ``inf`` if still outside the band at ``T``).
* ``peak_torque``: ``max_{k,i,d} |tau|``; ``effort``: ``int_0^T |tau|^2 dt`` (trapezoid rule,
  compensated summation).
* ``storage_ratio``: ``S(T) / S(0)`` of the law's storage function.
* ``measured_rate``: least-squares slope of ``-log(S/S(0))`` against ``t`` over the points with
  ``S/S(0) > floor`` (as :func:`~netpbc.certify`; running Welford sums).
* ``beta_paper``, ``beta_tight``: the law's certified rates (``controller.rates``) with
  ``lambda_max_M``, the largest ``lambda_max(M_i(q_i(t_k)))`` met (running max).
* ``min_decay_rate``: ``min_{k >= 1} -log(S(t_k)/S(0)) / (t_k - t0)`` over the points with
  ``S/S(0) > rtol``; ``S(t) <= S(0) exp(-beta t)`` for all ``t`` iff it is ``>= beta``.
* ``rate_residual``: ``max |dS/dt - closed form| / max |closed form|`` with ``dS/dt`` by JVP
  along the vector field (as :func:`~netpbc.certify`).
* ``certificate_holds``: ``ok``, ``S(0) > 0``, ``rate_residual <= rate_rtol`` and
  ``min_decay_rate >= beta_tight (1 - rtol)`` (for Arcak's law, which has no rate, the largest
  step increase of ``S`` is ``<= rtol S(0)``, exactly :func:`~netpbc.certify`'s test). The rate
  test implies certify's ``max_violation <= rtol``; certify's ``storage_mismatch`` is zero by
  construction here (``S`` is evaluated from this network at the simulated states).

Samples that did not finish (``status`` not ``ok``) have NaN metrics and
``certificate_holds = False``: a sweep never refuses a step size; unstable samples are rows.
Custom metrics: pass :class:`Metric` objects in ``metrics``.
"""

from __future__ import annotations

import concurrent.futures as cf
import dataclasses
import hashlib
import json
import math
import os
import threading
import uuid
import warnings
from functools import cached_property, partial
from pathlib import Path
from typing import Any, Callable, Iterator, Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ._checks import as_float, check_positive, float_dtype
from .network import Network, State
from .sampling import INITIAL_KEYS, SampleSet
from .simulation import Status, _prepare_state, guarded_step, num_steps_for

__all__ = ["DEFAULT_METRICS", "Metric", "Observation", "SETTLING_BAND", "sweep"]

SETTLING_BAND = 0.02  #: settling-time band, relative to max |q~(t0)|
DEFAULT_METRICS = (
    "final_error",
    "settling_time",
    "peak_torque",
    "effort",
    "storage_ratio",
    "measured_rate",
    "beta_paper",
    "beta_tight",
    "min_decay_rate",
    "rate_residual",
    "lambda_max_M",
    "certificate_holds",
)
STATUS_LABELS = ("ok", "diverged", "nonfinite")
FORMAT = "netpbc-sweep/1"
_RESERVED = ("sample", "status", "failure_time")
_MODEL_ALIASES = {"mass": "m", "gravity": "g0"}


# ---------------------------------------------------------------------- what a metric sees
class Observation:
    """One time point ``t_k`` of every sample of a chunk, as a metric sees it (batch axis last).

    Attributes:
        net: the network (inside a vmapped rollout: the network of this group of samples).
        k: step index (int32 scalar), ``t = t0 + k dt``.
        t, t0, dt: time, initial time and step (s).
        x: the :class:`~netpbc.State` (``q, v: (N, n, B)``, ``zeta: (E, n, B)`` or None).
        tau: the law's torque at ``(t, x)``, ``(N, n, B)``.

    Derived quantities are computed on first use (and shared by the metrics that use them).
    """

    def __init__(self, net: Network, k, t, t0, dt, x: State, tau):
        self.net, self.k, self.t, self.t0, self.dt, self.x, self.tau = net, k, t, t0, dt, x, tau

    @cached_property
    def qtilde(self) -> jax.Array:
        """``q - q_d(t)``, ``(N, n, B)``."""
        qd, _, _ = self.net.reference.derivatives(self.t, self.net.dim)
        return self.x.q - qd[:, None]

    @cached_property
    def error(self) -> jax.Array:
        """``max_{i,d} |q~|``, ``(B,)``."""
        e = jnp.abs(self.qtilde)
        return e.reshape(-1, e.shape[-1]).max(0)

    @cached_property
    def storage(self) -> jax.Array:
        """The law's storage function ``S``, ``(B,)``."""
        return self.net.storage(self.t, self.x)

    @cached_property
    def storage_dot(self) -> jax.Array:
        """``dS/dt`` along the closed loop, by JVP (as :func:`~netpbc.certify`), ``(B,)``."""
        net, t, x = self.net, self.t, self.x
        dx, _ = net.vector_field(t, x)
        return jax.jvp(lambda tt, xx: net.storage(tt, xx), (t, x), (jnp.ones_like(t), dx))[1]

    @cached_property
    def storage_rate(self) -> jax.Array:
        """The law's closed form of ``dS/dt`` (docs/THEORY.md), ``(B,)``."""
        return self.net.storage_rate(self.t, self.x)

    @cached_property
    def lambda_max_M(self) -> jax.Array:
        """``max_i lambda_max(M_i(q_i))``, ``(B,)``."""
        from .controllers.base import agent_map

        def lam(m, q):
            M = m.mass(q)
            n = M.shape[-1]
            if n == 1:
                return M[0, 0]
            if n == 2:
                a, b, d = M[0, 0], 0.5 * (M[0, 1] + M[1, 0]), M[1, 1]
                return 0.5 * (a + d) + jnp.sqrt(0.25 * (a - d) ** 2 + b * b)
            return jnp.linalg.eigvalsh(M)[-1]

        return agent_map(self.net, lam, self.x.q).max(0)

    @cached_property
    def torque_sq(self) -> jax.Array:
        """``|tau|^2`` summed over agents and dofs, ``(B,)``."""
        return (self.tau * self.tau).reshape(-1, self.tau.shape[-1]).sum(0)

    @cached_property
    def torque_max(self) -> jax.Array:
        """``max_{i,d} |tau|``, ``(B,)``."""
        a = jnp.abs(self.tau)
        return a.reshape(-1, a.shape[-1]).max(0)


@dataclasses.dataclass(frozen=True, eq=False)
class Metric:
    """A running metric: ``init(obs_0) -> carry``, ``update(carry, obs_k) -> carry`` at every time
    point ``k = 0..K``, ``finalize(carry, obs_K) -> (B,) array`` (the column ``name``).

    All three are pure JAX functions of :class:`Observation` objects; the carry is a PyTree of
    ``(B,)`` arrays (the running quantities). Example, the time-average of ``max |q~|``::

        mean_err = Metric("mean_error", init=lambda o: jnp.zeros_like(o.error),
                          update=lambda c, o: c + o.error,
                          finalize=lambda c, o: c * o.dt / (o.t - o.t0 + o.dt))

    Use it with ``sweep(..., metrics=[*DEFAULT_METRICS, mean_err])`` (``from netpbc.montecarlo import
    DEFAULT_METRICS, Metric``). A Dask cluster receives it by ``cloudpickle``: define it in your
    script or notebook (sent by value) or in a module that the workers can import.
    """

    name: str
    init: Callable[[Observation], Any]
    update: Callable[[Any, Observation], Any]
    finalize: Callable[[Any, Observation], Any]


def _neumaier(acc, x):
    s, c = acc
    t = s + x
    c = c + jnp.where(jnp.abs(s) >= jnp.abs(x), (s - t) + x, (x - t) + s)
    return t, c


def _settle_final(c, o):
    thr, last = c
    t_end = o.t0 + (last + 1).astype(o.t.dtype) * o.dt
    return jnp.where(last >= o.k, jnp.inf, t_end - o.t0)


def _effort_final(c, o):
    (s, comp), first = c
    return o.dt * ((s + comp) - 0.5 * (first + o.torque_sq))


def _welford_init(o):
    z = jnp.zeros_like(o.storage)
    return o.storage, z, z, z, z, z


def _welford_update(c, o, floor):
    S0, n, mx, my, cxx, cxy = c
    rel = o.storage / S0
    w = (jnp.isfinite(rel) & (rel > floor)).astype(rel.dtype)
    x = jnp.broadcast_to(o.t - o.t0, rel.shape)
    y = jnp.log(jnp.where(w > 0, rel, 1.0))
    n1 = n + w
    inv = jnp.where(n1 > 0, w / jnp.where(n1 > 0, n1, 1.0), 0.0)
    dx, dy = x - mx, y - my
    mx1, my1 = mx + inv * dx, my + inv * dy
    return S0, n1, mx1, my1, cxx + w * dx * (x - mx1), cxy + w * dx * (y - my1)


def _welford_final(c, o):
    _, n, _, _, cxx, cxy = c
    slope = cxy / jnp.where(cxx > 0, cxx, jnp.nan)
    return jnp.where(n >= 2, -slope, jnp.nan)


def _cert_init(o):
    S0 = o.storage
    z = jnp.zeros_like(S0)
    return S0, jnp.full_like(S0, jnp.inf), S0, jnp.full_like(S0, -jnp.inf), z, z


def _cert_update(c, o, rtol):
    S0, rmin, prev, maxinc, maxres, maxcl = c
    S = o.storage
    rel = S / S0
    elapsed = o.t - o.t0
    valid = (o.k >= 1) & jnp.isfinite(rel) & (rel > rtol)
    r = -jnp.log(jnp.where(valid, rel, 1.0)) / jnp.where(o.k >= 1, elapsed, 1.0)
    rmin = jnp.minimum(rmin, jnp.where(valid, r, jnp.inf))
    maxinc = jnp.where(o.k >= 1, jnp.maximum(maxinc, S - prev), maxinc)
    closed = o.storage_rate
    maxres = jnp.maximum(maxres, jnp.abs(o.storage_dot - closed))
    maxcl = jnp.maximum(maxcl, jnp.abs(closed))
    return S0, rmin, S, maxinc, maxres, maxcl


def _cert_final(c, o):
    S0, rmin, _, maxinc, maxres, maxcl = c
    return {
        "min_decay_rate": rmin,
        "_max_increase": maxinc / S0,
        "rate_residual": maxres / jnp.where(maxcl > 0, maxcl, 1.0),
        "_S0": S0,
    }


def _lam_update(c, o):
    return jnp.maximum(c, o.lambda_max_M)


def _builtin_metrics(rtol: float, floor: float) -> dict[str, Metric]:
    """The built-in accumulators (one object per tolerance pair, cached so jit reuses its trace)."""
    key = (float(rtol), float(floor))
    with _CACHE_LOCK:
        if key in _BUILTIN_CACHE:
            return _BUILTIN_CACHE[key]
    out = {
        "final_error": Metric("final_error", lambda o: (), lambda c, o: c, lambda c, o: o.error),
        "settling_time": Metric(
            "settling_time",
            lambda o: (SETTLING_BAND * o.error, jnp.full(o.error.shape, -1, jnp.int32)),
            lambda c, o: (c[0], jnp.where(o.error > c[0], o.k, c[1]).astype(jnp.int32)),
            _settle_final,
        ),
        "peak_torque": Metric(
            "peak_torque", lambda o: jnp.full_like(o.torque_max, -jnp.inf), lambda c, o: jnp.maximum(c, o.torque_max),
            lambda c, o: c,
        ),
        "effort": Metric(
            "effort",
            lambda o: ((jnp.zeros_like(o.torque_sq), jnp.zeros_like(o.torque_sq)), o.torque_sq),
            lambda c, o: (_neumaier(c[0], o.torque_sq), c[1]),
            _effort_final,
        ),
        "storage_ratio": Metric("storage_ratio", lambda o: o.storage, lambda c, o: c, lambda c, o: o.storage / c),
        "measured_rate": Metric("measured_rate", _welford_init, partial(_welford_update, floor=floor), _welford_final),
        "lambda_max_M": Metric(
            "lambda_max_M", lambda o: jnp.full_like(o.storage, -jnp.inf), _lam_update, lambda c, o: c
        ),
        "certificate": Metric("certificate", _cert_init, partial(_cert_update, rtol=rtol), _cert_final),
    }
    with _CACHE_LOCK:
        return _BUILTIN_CACHE.setdefault(key, out)


_BUILTIN_CACHE: dict = {}
_CACHE_LOCK = threading.Lock()
# which accumulators each requested column needs
_NEEDS = {
    "final_error": ("final_error",),
    "settling_time": ("settling_time",),
    "peak_torque": ("peak_torque",),
    "effort": ("effort",),
    "storage_ratio": ("storage_ratio",),
    "measured_rate": ("measured_rate",),
    "beta_paper": ("lambda_max_M",),
    "beta_tight": ("lambda_max_M",),
    "lambda_max_M": ("lambda_max_M",),
    "min_decay_rate": ("certificate",),
    "rate_residual": ("certificate",),
    "certificate_holds": ("certificate", "lambda_max_M"),
}


# ---------------------------------------------------------------------- the compiled chunk
def _rollout_core(net: Network, x0: State, t0, dt, num_steps: int, metrics: tuple[Metric, ...]):
    B = x0.q.shape[-1]
    if x0.zeta is None and net.controller.has_edge_state:
        x0 = State(x0.q, x0.v, net.controller.init_edge_state(net, x0.q, None))
    tau0, _ = net.controller.closed_loop(net, t0, x0.q, x0.v, x0.zeta)
    k0 = jnp.zeros((), jnp.int32)
    carries = tuple(m.init(Observation(net, k0, t0, t0, dt, x0, tau0)) for m in metrics)
    status0 = jnp.zeros((B,), jnp.int32)
    tfail0 = jnp.full((B,), jnp.inf, x0.q.dtype)

    def step(carry, k):
        x, status, tfail, cs = carry
        t = t0 + k * dt
        x_new, tau, status, tfail = guarded_step(net, t, x, dt, status, tfail)
        obs = Observation(net, k, t, t0, dt, x, tau)
        cs = tuple(m.update(c, obs) for m, c in zip(metrics, cs))
        return (x_new, status, tfail, cs), None

    carry = (x0, status0, tfail0, carries)
    (xT, status, tfail, cs), _ = jax.lax.scan(step, carry, jnp.arange(num_steps, dtype=jnp.int32))
    kT = jnp.asarray(num_steps, jnp.int32)
    tT = t0 + kT * dt
    tauT, _ = net.controller.closed_loop(net, tT, xT.q, xT.v, xT.zeta)
    obs = Observation(net, kT, tT, t0, dt, xT, tauT)
    outs = {}
    for m, c in zip(metrics, cs):
        res = m.finalize(m.update(c, obs), obs)
        res = res if isinstance(res, dict) else {m.name: res}
        for name, val in res.items():
            val = jnp.broadcast_to(jnp.asarray(val), (B,))
            if jnp.issubdtype(val.dtype, jnp.floating):
                val = jnp.where(status == Status.OK, val, jnp.nan)
            outs[name] = val
    return status, tfail, outs


@partial(jax.jit, static_argnames=("num_steps", "metrics", "batched", "group"))
def _metrics_rollout(net: Network, x0: State, t0, dt, num_steps: int, metrics: tuple[Metric, ...], batched, group: int):
    """One chunk: ``(status (B,), failure_time (B,), {metric: (B,)})``; no trajectory is kept.

    ``batched`` is None (every sample shares ``net``; state ``(N, n, B)``) or a tuple of bools,
    one per leaf of ``net``, marking the leaves with a leading axis of ``G = B / group`` network
    values; then the rollout is vmapped over those leaves and over groups of ``group``
    consecutive samples, each group a batch-last ``(N, n, group)`` state that shares one network.
    """
    _TRACES["metrics_rollout"] += 1
    if batched is None:
        return _rollout_core(net, x0, t0, dt, num_steps, metrics)
    B = x0.q.shape[-1]
    G = B // group
    treedef = jax.tree_util.tree_structure(net)
    axes = jax.tree_util.tree_unflatten(treedef, [0 if b else None for b in batched])
    # (..., B) -> (..., group, G): sample G_idx * group + j sits at [..., j, G_idx]
    split = lambda a: jnp.swapaxes(a.reshape(a.shape[:-1] + (G, group)), -1, -2)  # noqa: E731
    run = jax.vmap(lambda nn, xx: _rollout_core(nn, xx, t0, dt, num_steps, metrics), in_axes=(axes, -1), out_axes=-1)
    out = run(net, jax.tree_util.tree_map(split, x0))
    return jax.tree_util.tree_map(lambda a: jnp.swapaxes(a, -1, -2).reshape(a.shape[:-2] + (B,)), out)


def _group_size(rows: np.ndarray) -> int:
    """The largest ``g`` in (B, 64, 8, 1) such that each aligned block of ``g`` rows is one network."""
    B = rows.shape[0]
    for g in (B, 64, 8):
        if g <= B and B % g == 0:
            blocks = rows.reshape(B // g, g, -1)
            if np.array_equal(blocks, np.broadcast_to(blocks[:, :1], blocks.shape)):
                return g
    return 1


_TRACES = {"metrics_rollout": 0}


# ---------------------------------------------------------------------- the problem a chunk solves
@dataclasses.dataclass(frozen=True)
class _Problem:
    """Everything a chunk needs, picklable (numpy leaves), identical on every worker."""

    net: Network  # numpy leaves
    kinds: dict  # sample name -> ("initial" | "gain" | "model", field)
    t0: float
    dt: float
    num_steps: int
    columns: tuple  # requested built-in columns
    custom: tuple  # custom Metric objects (pickled by cloudpickle when sent)
    x64: bool
    rtol: float
    rate_rtol: float
    floor: float


def _to_numpy(tree):
    return jax.tree_util.tree_map(lambda a: np.asarray(a) if isinstance(a, (jax.Array, np.ndarray)) else a, tree)


def _to_jax(tree):
    def conv(a):
        if isinstance(a, np.ndarray):
            return jnp.asarray(a, dtype=float_dtype()) if np.issubdtype(a.dtype, np.floating) else jnp.asarray(a)
        return a

    return jax.tree_util.tree_map(conv, tree)


def _replace_fields(net: Network, kinds: dict, values: dict) -> Network:
    for name, (kind, field) in kinds.items():
        if kind == "gain":
            net = eqx.tree_at(lambda n, f=field: getattr(n.controller, f), net, values[name])
        elif kind == "model":
            net = eqx.tree_at(lambda n, f=field: getattr(n.model, f), net, values[name])
    return net


def _pad(a: np.ndarray, width: int) -> np.ndarray:
    if a.shape[0] == width:
        return a
    reps = np.repeat(a[-1:], width - a.shape[0], axis=0)
    return np.concatenate([a, reps], axis=0)


_PROBLEMS: dict = {}


def _run_task(problem: _Problem, values: dict[str, np.ndarray], width: int, digest: str | None = None) -> dict[str, np.ndarray]:
    """Compute one chunk (or sub-batch): ``{column: (b,) array}`` for its ``b`` samples, in
    jitted calls of ``width`` samples (the last one padded).

    A pure function of its arguments: what a thread, a process or a Dask worker runs. With the
    problem's ``digest`` a worker process keeps the first copy it unpickles and reuses it for the
    later chunks, so that static parts (a custom potential, a user's callables) stay the same
    objects and the compiled rollout is reused.
    """
    if digest is not None:
        with _CACHE_LOCK:
            if digest not in _PROBLEMS and len(_PROBLEMS) >= 8:
                _PROBLEMS.pop(next(iter(_PROBLEMS)))
            problem = _PROBLEMS.setdefault(digest, problem)
    b = next(iter(values.values())).shape[0]
    with jax.enable_x64(problem.x64):
        if b <= width:
            return _run_piece(problem, values, width)
        parts = [(lo, _run_piece(problem, {k: v[lo:lo + width] for k, v in values.items()}, width))
                 for lo in range(0, b, width)]
        return _merge(parts)


def _run_piece(problem: _Problem, values: dict[str, np.ndarray], width: int) -> dict[str, np.ndarray]:
    b = next(iter(values.values())).shape[0]
    padded = {k: _pad(np.asarray(v), width) for k, v in values.items()}
    net = _to_jax(problem.net)
    q0 = padded["q0"]
    v0 = padded.get("v0", np.zeros_like(q0))
    x0, _ = _prepare_state(net, q0, v0, padded.get("zeta0"))
    if "zeta0" not in padded:
        x0 = State(x0.q, x0.v, None)  # the law's own start, computed per sample in the rollout
    net_keys = {k: kv for k, kv in problem.kinds.items() if kv[0] != "initial"}
    batched, group = None, width
    if net_keys:
        rows = np.concatenate([padded[k].reshape(width, -1) for k in net_keys], axis=1)
        group = _group_size(rows)
        pick = (lambda a: a[0]) if group == width else (lambda a: a[::group])  # noqa: E731
        net = _replace_fields(net, net_keys, {k: as_float(pick(padded[k]), k) for k in net_keys})
        if group < width:
            mask = _replace_fields(jax.tree_util.tree_map(lambda _: False, net), net_keys, {k: True for k in net_keys})
            batched = tuple(bool(m) for m in jax.tree_util.tree_leaves(mask))
    dtype = float_dtype()
    metrics = _metric_objects(problem)
    status, tfail, outs = _metrics_rollout(
        net, x0, jnp.asarray(problem.t0, dtype), jnp.asarray(problem.dt, dtype), problem.num_steps, metrics, batched,
        group,
    )
    status = np.asarray(status)[:b]
    res = {"status": status, "failure_time": np.asarray(tfail, dtype=float)[:b]}
    outs = {k: np.asarray(v)[:b] for k, v in outs.items()}
    _host_metrics(problem, values, status, outs)
    for name in problem.columns:
        res[name] = outs[name]
    for m in problem.custom:
        if m.name not in outs:
            raise ValueError(f"custom metric {m.name!r}: finalize must return one (B,) array, not a dict.")
        res[m.name] = outs[m.name]
    return res


def _metric_objects(problem: _Problem) -> tuple[Metric, ...]:
    builtin = _builtin_metrics(problem.rtol, problem.floor)
    needed = []
    for col in problem.columns:
        for acc in _NEEDS[col]:
            if builtin[acc] not in needed:
                needed.append(builtin[acc])
    return tuple(needed) + tuple(problem.custom)


def _host_metrics(problem: _Problem, values: dict, status: np.ndarray, outs: dict) -> None:
    """The certified rates (``controller.rates``, host numpy, per distinct network) and the verdict."""
    cols = set(problem.columns)
    if not cols & {"beta_paper", "beta_tight", "certificate_holds"}:
        return
    net = problem.net
    lam = np.asarray(outs["lambda_max_M"], dtype=float)
    b = lam.shape[0]
    beta_p, beta_t = np.full(b, np.nan), np.full(b, np.nan)
    net_keys = {k: kv for k, kv in problem.kinds.items() if kv[0] != "initial"}
    if net_keys:
        rows = np.concatenate([np.asarray(values[k], dtype=float).reshape(b, -1) for k in net_keys], axis=1)
        _, first, inverse = np.unique(rows, axis=0, return_index=True, return_inverse=True)
        groups = [(np.flatnonzero(inverse.ravel() == g), int(i)) for g, i in enumerate(first)]
    else:
        groups = [(np.arange(b), None)]
    with np.errstate(all="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        for idx, row in groups:
            net_g = net if row is None else _replace_fields(net, net_keys, {k: np.asarray(values[k])[row] for k in net_keys})
            rates = net_g.controller.rates(net_g, lam[idx])
            beta_p[idx] = np.broadcast_to(np.asarray(rates["beta_paper"], dtype=float), idx.shape)
            beta_t[idx] = np.broadcast_to(np.asarray(rates["beta_tight"], dtype=float), idx.shape)
        ok = status == Status.OK
        beta_p = np.where(ok, beta_p, np.nan)
        beta_t = np.where(ok, beta_t, np.nan)
        outs["beta_paper"], outs["beta_tight"] = beta_p, beta_t
        if "certificate_holds" in cols:
            resid_ok = outs["rate_residual"] <= problem.rate_rtol
            if net.controller.name == "arcak":
                decays = outs["_max_increase"] <= problem.rtol
            else:
                decays = outs["min_decay_rate"] >= beta_t * (1.0 - problem.rtol)
            outs["certificate_holds"] = ok & decays & resid_ok & (outs["_S0"] > 0)


# ---------------------------------------------------------------------- validation
def _resolve(net: Network, samples: SampleSet) -> dict:
    """``{name: (kind, field)}``; checks every name, shape and value against the network."""
    ctrl, model = net.controller, net.model
    gains = ctrl.node_gains + ctrl.edge_gains + ctrl.setpoints
    fields = model._param_fields()
    N, E, n = net.num_agents, net.num_edges, net.dim
    kinds = {}
    for name in samples.names:
        shape = samples.sample_shape(name)
        arr = samples.values[name]
        if name in _RESERVED or name in DEFAULT_METRICS:
            raise ValueError(f"sample name {name!r} clashes with a column of the sweep table; rename it.")
        if name in INITIAL_KEYS:
            want = (E, n) if name == "zeta0" else (N, n)
            if name == "zeta0" and not ctrl.has_edge_state:
                raise ValueError(f"samples hold zeta0 but {type(ctrl).__name__} has no edge state; drop zeta0.")
            if shape != want:
                raise ValueError(
                    f"samples[{name!r}] has per-sample shape {shape}; expected {want} "
                    f"({'(E, n)' if name == 'zeta0' else '(N, n)'}) for this network."
                )
            kinds[name] = ("initial", name)
        elif name in gains:
            if name not in ctrl.setpoints:
                check_positive(arr, f"samples[{name!r}]")
            try:
                net.replace(**{name: arr[0]})
            except ValueError as err:
                raise ValueError(f"samples[{name!r}] (per-sample shape {shape}): {err}") from err
            kinds[name] = ("gain", name)
        else:
            field = name if name in fields else _MODEL_ALIASES.get(name)
            if field not in fields:
                raise ValueError(
                    f"sample name {name!r} is neither an initial condition {INITIAL_KEYS}, a gain of "
                    f"{type(ctrl).__name__} {gains}, nor a parameter of {type(model).__name__} {tuple(fields)}."
                )
            probe = eqx.tree_at(lambda m, f=field: getattr(m, f), model, jnp.asarray(arr[0]))
            try:
                probe.validate_agents(N)
            except ValueError as err:
                raise ValueError(f"samples[{name!r}] (per-sample shape {shape}): {err}") from err
            kinds[name] = ("model", field)
    if "q0" not in kinds:
        raise ValueError(
            "samples hold no initial positions q0; combine them with initial conditions, e.g. "
            "sampling.product(samples, sampling.initial_conditions(net, num=100))."
        )
    return kinds


def _resolve_metrics(metrics) -> tuple[tuple[str, ...], tuple[Metric, ...]]:
    if metrics is None:
        return DEFAULT_METRICS, ()
    if isinstance(metrics, (str, Metric)):
        metrics = [metrics]
    cols, custom = [], []
    for m in metrics:
        if isinstance(m, Metric):
            if m.name in DEFAULT_METRICS or m.name in _RESERVED or any(c.name == m.name for c in custom):
                raise ValueError(f"custom metric name {m.name!r} is taken; give it another name.")
            custom.append(m)
        elif isinstance(m, str) and m in DEFAULT_METRICS:
            if m not in cols:
                cols.append(m)
        else:
            raise ValueError(f"unknown metric {m!r}; choose from {DEFAULT_METRICS} or pass netpbc.montecarlo.Metric objects.")
    return tuple(cols), tuple(custom)


# ---------------------------------------------------------------------- hashing
def _canon(obj: Any, h, depth: int = 0) -> None:
    """Feed a canonical, process-independent serialisation of ``obj`` to the hash ``h``."""
    if depth > 50:
        raise ValueError("object nesting too deep to hash")
    if isinstance(obj, (jax.Array, np.ndarray, np.generic)):
        a = np.ascontiguousarray(np.asarray(obj))
        h.update(f"A{a.dtype.str}{a.shape}".encode())
        h.update(a.tobytes())
    elif obj is None or isinstance(obj, (bool, int, float, str, bytes)):
        h.update(f"{type(obj).__name__}:{obj!r};".encode())
    elif isinstance(obj, (list, tuple)):
        h.update(f"{type(obj).__name__}[{len(obj)}".encode())
        for x in obj:
            _canon(x, h, depth + 1)
        h.update(b"]")
    elif isinstance(obj, dict):
        h.update(f"dict[{len(obj)}".encode())
        for k in sorted(obj, key=str):
            _canon(str(k), h, depth + 1)
            _canon(obj[k], h, depth + 1)
        h.update(b"]")
    elif isinstance(obj, SampleSet):
        _canon(dict(obj.values), h, depth + 1)
        _canon(list(obj.names), h, depth + 1)
    elif dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        h.update(f"D{type(obj).__module__}.{type(obj).__qualname__}(".encode())
        for f in dataclasses.fields(obj):
            h.update(f.name.encode())
            _canon(getattr(obj, f.name, None), h, depth + 1)
        h.update(b")")
    elif isinstance(obj, partial):
        _canon((obj.func, obj.args, obj.keywords), h, depth + 1)
    elif callable(obj) and hasattr(obj, "__code__"):
        h.update(f"F{getattr(obj, '__module__', '')}.{getattr(obj, '__qualname__', '')}".encode())
        _canon_code(obj.__code__, h)
        _canon(obj.__defaults__, h, depth + 1)
        cells = [c.cell_contents for c in (obj.__closure__ or ()) if _cell_ok(c)]
        _canon(cells, h, depth + 1)
    elif isinstance(obj, type):
        h.update(f"T{obj.__module__}.{obj.__qualname__}".encode())
    else:
        h.update(f"R{type(obj).__module__}.{type(obj).__qualname__}:{obj!r}".encode())


def _cell_ok(cell) -> bool:
    try:
        cell.cell_contents
        return True
    except ValueError:
        return False


def _canon_code(code, h) -> None:
    h.update(code.co_code)
    h.update(repr(code.co_names).encode())
    for c in code.co_consts:
        if hasattr(c, "co_code"):
            _canon_code(c, h)
        else:
            h.update(repr(c).encode())


def _problem_hash(problem: _Problem, samples: SampleSet, chunk_size: int) -> str:
    h = hashlib.sha256()
    _canon(FORMAT, h)
    _canon(problem.net, h)
    _canon(problem.kinds, h)
    _canon(samples, h)
    _canon((problem.t0, problem.dt, problem.num_steps, int(chunk_size)), h)
    _canon((problem.columns, problem.x64, problem.rtol, problem.rate_rtol, problem.floor), h)
    for m in problem.custom:
        _canon((m.name, m.init, m.update, m.finalize), h)
    return h.hexdigest()


def _describe(problem: _Problem, samples: SampleSet, chunk_size: int) -> dict:
    net = problem.net
    return {
        "law": type(net.controller).__name__,
        "model": type(net.model).__name__,
        "reference": type(net.reference).__name__,
        "num_agents": net.num_agents,
        "num_edges": net.num_edges,
        "dim": net.dim,
        "t0": problem.t0,
        "dt": problem.dt,
        "num_steps": problem.num_steps,
        "t_final": problem.t0 + problem.num_steps * problem.dt,
        "num_samples": len(samples),
        "samples": {k: list(samples.sample_shape(k)) for k in samples.names},
        "chunk_size": int(chunk_size),
        "metrics": list(problem.columns) + [m.name for m in problem.custom],
        "dtype": "float64" if problem.x64 else "float32",
        "rtol": problem.rtol,
        "rate_rtol": problem.rate_rtol,
        "floor": problem.floor,
    }


# ---------------------------------------------------------------------- the output directory
class _Store:
    """``DIR/manifest.json`` + ``DIR/chunks/chunk-NNNNNN.parquet``, each written atomically."""

    def __init__(self, out: str | os.PathLike, digest: str, description: dict, num_chunks: int):
        self.dir = Path(out)
        self.chunks = self.dir / "chunks"
        self.manifest = self.dir / "manifest.json"
        self.chunks.mkdir(parents=True, exist_ok=True)
        if self.manifest.exists():
            try:
                old = json.loads(self.manifest.read_text())
            except (OSError, json.JSONDecodeError) as err:
                raise ValueError(f"out = {str(self.dir)!r} holds an unreadable manifest.json ({err}); delete the directory or pass another out.") from err
            if old.get("problem_hash") != digest or old.get("format") != FORMAT:
                diff = [f"{k}: {old.get('description', {}).get(k)!r} -> {v!r}" for k, v in description.items()
                        if old.get("description", {}).get(k) != v]
                what = "; ".join(diff[:6]) if diff else "the gains, samples or model parameters differ"
                raise ValueError(
                    f"out = {str(self.dir)!r} holds a different sweep (manifest hash {str(old.get('problem_hash'))[:12]}, "
                    f"this one {digest[:12]}; {what}). Refusing to mix them: pass another out directory, or "
                    "delete this one to start over."
                )
        else:
            manifest = {"format": FORMAT, "problem_hash": digest, "num_chunks": num_chunks, "description": description}
            from . import __version__

            manifest["netpbc_version"] = __version__
            self._atomic_write(self.manifest, json.dumps(manifest, indent=2, sort_keys=True).encode())
        for tmp in self.chunks.glob(".*.tmp"):  # left by a killed run
            try:
                tmp.unlink()
            except OSError:
                pass

    def path(self, i: int) -> Path:
        return self.chunks / f"chunk-{i:06d}.parquet"

    def load(self, i: int, lo: int, hi: int):
        import pandas as pd

        p = self.path(i)
        if not p.exists():
            return None
        try:
            df = pd.read_parquet(p, engine="pyarrow")
        except Exception:  # noqa: BLE001  (a damaged file is recomputed)
            return None
        if len(df) != hi - lo or int(df.index[0]) != lo:
            return None
        return df

    def write(self, i: int, df) -> None:
        p = self.path(i)
        tmp = p.with_name(f".{p.name}.{uuid.uuid4().hex}.tmp")
        df.to_parquet(tmp, engine="pyarrow")
        self._sync_replace(tmp, p)

    def _atomic_write(self, target: Path, data: bytes) -> None:
        tmp = target.with_name(f".{target.name}.{uuid.uuid4().hex}.tmp")
        tmp.write_bytes(data)
        self._sync_replace(tmp, target)

    @staticmethod
    def _sync_replace(tmp: Path, target: Path) -> None:
        fd = os.open(tmp, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
        os.replace(tmp, target)
        try:
            dfd = os.open(target.parent, os.O_RDONLY)
        except OSError:
            return
        try:
            os.fsync(dfd)
        except OSError:
            pass
        finally:
            os.close(dfd)


# ---------------------------------------------------------------------- executors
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


def _merge(parts: list) -> dict[str, np.ndarray]:
    parts = [p for _, p in sorted(parts, key=lambda x: x[0])]
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}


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


# ---------------------------------------------------------------------- the table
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
    if executor is not None and not (_is_dask_client(executor) or isinstance(executor, cf.Executor)):
        hint = " (pass a Client: executor=Client(cluster))" if "Cluster" in type(executor).__name__ else ""
        raise ValueError(
            f"executor must be None, a dask.distributed.Client or a concurrent.futures.Executor, got {type(executor).__name__}{hint}."
        )
    columns, custom = _resolve_metrics(metrics)
    kinds = _resolve(net, samples)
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
            elif _is_dask_client(executor):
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
