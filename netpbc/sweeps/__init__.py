"""``netpbc.sweeps``: Monte Carlo sweeps: many samples, every core, flat memory, resumable, on a Dask cluster.

``sweep(net, samples)`` simulates every sample of a :class:`~netpbc.sampling.SampleSet`
(initial conditions, gains of the law, per-agent model parameters, in any combination) and
returns a :class:`pandas.DataFrame`, one row per sample: the sample's values, its ``status``
(``ok`` / ``diverged`` / ``nonfinite``), ``failure_time``, and the metrics.

How it runs
-----------
The samples are cut into chunks of ``chunk_size``. A chunk is one jitted call of
:func:`netpbc.sweeps.chunk._metrics_rollout`: the one rollout driver of ``simulate``
(:func:`netpbc.rollout.drive`, the :class:`~netpbc.steppers.RK4` stepper with the same
divergence freezing) with blocks of one step and an observer whose carry holds the running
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

* host devices (``XLA_FLAGS=--xla_force_host_platform_device_count``,
  :func:`netpbc.parallel.use_cpu_devices`) must be set before JAX initialises, which a library
  may not do on import and which a notebook has usually already done (if the process does have
  several CPU devices, the threads spread over them), and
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
* ``measured_rate``: least-squares slope of ``-log(S/S_ref)`` against ``t`` over the points with
  ``S/S_ref > floor`` (``S_ref = S(0)``, or 1 for a run that starts at the equilibrium; a
  measurement; :func:`netpbc.certificate_math.rate_fit_update`, the fit certify runs).
* ``beta_paper``, ``beta_tight``: the law's certified rates (``controller.rates``) with
  ``lambda_max_M``, the largest ``lambda_max(M_i(q_i(t_k)))`` met (running max;
  :func:`netpbc.certificate_math.mass_lambda` with ``exact=False``: exact for ``n <= 2``, a
  rigorous upper bound above). NaN on the samples an effect voids (``covered`` False).
* ``min_decay_rate``: ``min_{k >= 1} -log(S(t_k)/S_ref) / (t_k - t0)`` over the points with
  ``S/S_ref > rtol``; ``S(t) <= S(0) exp(-beta t)`` for all ``t`` iff it is ``>= beta``.
* ``rate_residual``: ``max |dS/dt - closed form| / max |closed form|`` with ``dS/dt`` by JVP
  along the vector field (as :func:`~netpbc.certify`).
* ``certificate_holds``: :func:`netpbc.certificate_math.sample_verdict`, certify's test: ``ok``,
  ``rate_residual <= rate_rtol`` and ``min_decay_rate >= beta_tight (1 - rtol)`` (for a law
  without a rate, Arcak's, or where an effect voids the theorem: the largest step increase of
  ``S`` is ``<= rtol S_ref``). The rate test implies certify's ``max_violation <= rtol``;
  certify's ``storage_mismatch`` is zero by construction here (``S`` is evaluated from this
  network at the simulated states).
* ``covered`` (networks with effects; added to the table when ``certificate_holds`` is):
  :func:`netpbc.effects.certificate.coverage` from the effects' monitor run at every step
  (Saturation: the torque touched a limit; Switching: the storage depends on the graph).
* On request (:data:`OPTIONAL_METRICS`): ``max_increase`` (certify's ``max_violation`` of the
  non-increasing check), ``lambda_bound_M`` (certify's field), ``covered``.

Samples that did not finish (``status`` not ``ok``) have NaN metrics and
``certificate_holds = False``: a sweep never refuses a step size; unstable samples are rows.
Custom metrics: pass :class:`Metric` objects in ``metrics``.

Modules, in data-flow order (each imports only those before it): :mod:`~netpbc.sweeps.fields`
(the network fields a sample sets) -> :mod:`~netpbc.sweeps.certificate` (the certificate's
streaming accumulators and host verdict, from :mod:`netpbc.certificate_math` and
:mod:`netpbc.effects.certificate`) -> :mod:`~netpbc.sweeps.metrics` (observations, running
metrics) -> :mod:`~netpbc.sweeps.problem` (what a chunk solves, the validation of samples against
the network) -> :mod:`~netpbc.sweeps.chunk` (the pure, jitted metrics rollout) ->
:mod:`~netpbc.sweeps.executors` (who runs the chunks) -> :mod:`~netpbc.sweeps.store` /
:mod:`~netpbc.sweeps.hashing` (resumable output) -> :mod:`~netpbc.sweeps.api` (``sweep``, the table).
"""

from .api import sweep
from .metrics import DEFAULT_METRICS, OPTIONAL_METRICS, SETTLING_BAND, Metric, Observation

__all__ = ["DEFAULT_METRICS", "Metric", "OPTIONAL_METRICS", "Observation", "SETTLING_BAND", "sweep"]
