"""Compatibility module: the sweep now lives in :mod:`netpbc.sweeps` (split into problem, chunk,
metrics, certificate, executors, store, hashing and api). Every public name is re-exported."""

from .sweeps import DEFAULT_METRICS, SETTLING_BAND, Metric, Observation, sweep  # noqa: F401
from .sweeps.chunk import _metrics_rollout, _rollout_core, _run_task  # noqa: F401
from .sweeps.executors import MAX_WIDTH  # noqa: F401

__all__ = ["DEFAULT_METRICS", "Metric", "Observation", "SETTLING_BAND", "sweep"]
