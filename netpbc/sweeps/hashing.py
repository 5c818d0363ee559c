"""A canonical, process-independent SHA-256 of a sweep problem (network, samples, horizon,
chunking, metrics, precision, tolerances): what makes a resumed sweep safe.
"""

from __future__ import annotations

import dataclasses
import hashlib
from functools import partial
from typing import Any

import jax
import numpy as np

from ..sampling import SampleSet
from .problem import FORMAT, _Problem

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
    _canon((problem.columns, problem.x64, problem.rtol, problem.rate_rtol, problem.floor, problem.key_data), h)
    for m in problem.custom:
        _canon((m.name, m.init, m.update, m.finalize), h)
    if problem.stepper is not None:  # the default (RK4) keeps the hashes of older stores
        _canon(problem.stepper, h)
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
        "stepper": "rk4" if problem.stepper is None else problem.stepper.name,
    }
