"""Sample sets for Monte Carlo sweeps (:func:`netpbc.sweep`).

A :class:`SampleSet` is a batch of ``S`` samples: named arrays that all have a leading sample
axis of length ``S``. A name is one of

* an initial condition: ``q0``, ``v0`` (each ``(S, N, n)``) or ``zeta0`` (``(S, E, n)``, for
  laws with an edge state);
* a gain or set point of the network's law (``Pi``, ``K``, ``K_zeta``, ``Delta``, ``zeta_d``,
  ...): ``(S,)`` for one value shared by all agents (edges), ``(S, N)`` / ``(S, E)`` per agent
  (edge), ``(S, N, n)`` / ``(S, E, n)`` per agent (edge) and dof, and for the law's matrix gains
  ``(S, N, n, n)`` / ``(S, E, n, n)`` (or ``(S, 1, n, n)``, one shared matrix), every sample
  checked symmetric positive definite;
* a parameter of the agent model, by field name (``m``, ``length``, ``m1``, ...) or by the
  constructor's name where it differs (``mass`` for ``m``, ``gravity`` for ``g0``): ``(S,)``
  shared by all agents or ``(S, N)`` one per agent;
* a parameter of the true plant under :class:`~netpbc.effects.ModelError` (the law keeps the
  network's model): ``mass_scale`` (every mass and inertia of the plant times it; the shape of
  the effect's ``mass_scale``: ``(S,)`` for a scalar, ``(S, N)`` per agent), or ``plant_<field>``
  for a field of its ``plant=`` model (``plant_m2``, ``plant_body_mass``), e.g.
  ``uniform(1000, mass_scale=(1.3, 1.6), shape=(N,))``;
* any other effect parameter as ``<Effect>_<field>`` (``Delay_seconds``, ``PacketLoss_p``).

The names are resolved against the network when the sweep runs (so one sample set serves any
law that has those gains), and :func:`netpbc.sweep` refuses a name the network does not have.
Sample sets are plain host (numpy) data: cheap to slice, hash, pickle and send to a cluster.

Build them with :func:`initial_conditions`, :func:`grid`, :func:`from_arrays`,
:func:`model_params`, :func:`uniform`, and combine them with :func:`product` (every pairing),
:func:`join` (side by side, equal lengths) and :func:`concat` (one after the other)::

    ics = npc.sampling.initial_conditions(net, num=1000, q_range=(-1, 1), v_range=(-1, 1), seed=0)
    gains = npc.sampling.grid(Pi=[1, 2, 4], K=[5, 10, 20])         # 9 gain sets
    samples = npc.sampling.product(gains, ics)                      # 9000 samples
    df = npc.sweep(net, samples)

Each sample's values become DataFrame columns: a scalar per sample is the column ``name``; an
array per sample is flattened into ``name[i]`` (1-D) or ``name[i,j]`` (2-D) columns.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from typing import Any, Iterable, Mapping

import jax
import numpy as np

INITIAL_KEYS = ("q0", "v0", "zeta0")

__all__ = [
    "INITIAL_KEYS",
    "SampleSet",
    "concat",
    "from_arrays",
    "grid",
    "initial_conditions",
    "join",
    "model_params",
    "product",
    "uniform",
]


def _check_name(name: Any) -> str:
    if not isinstance(name, str) or not name.isidentifier():
        raise ValueError(f"sample names must be Python identifiers (a gain, model parameter, q0, v0 or zeta0), got {name!r}.")
    return name


def _as_samples(name: str, value: Any) -> np.ndarray:
    try:
        arr = np.array(value, dtype=float)
    except (TypeError, ValueError) as err:
        raise ValueError(f"sample values for {name!r} must be numbers or arrays of numbers, got {value!r}.") from err
    if arr.ndim == 0:
        raise ValueError(
            f"sample values for {name!r} must have a leading sample axis, got the scalar {float(arr):g}; "
            f"pass a list, e.g. {name}=[{float(arr):g}] for one sample."
        )
    if arr.shape[0] == 0:
        raise ValueError(f"sample values for {name!r} are empty; give at least one sample.")
    if not np.all(np.isfinite(arr)):
        idx = tuple(int(i) for i in np.argwhere(~np.isfinite(arr))[0])
        raise ValueError(f"sample values for {name!r} contain a non-finite value at index {idx}; samples must be finite.")
    return arr


@dataclass(frozen=True)
class SampleSet:
    """A batch of samples: ``{name: array}`` with a common leading sample axis.

    Attributes:
        values: ``{name: (S, ...) float64 numpy array}`` in column order.

    A PyTree (the arrays are its leaves), so ``jax.tree_util.tree_map`` works on it.
    ``len(s)`` is ``S``; ``s[i]``, ``s[a:b]`` and ``s[index_array]`` select samples.
    """

    values: Mapping[str, np.ndarray]

    def __post_init__(self):
        vals = {}
        S = None
        for name, value in self.values.items():
            _check_name(name)
            arr = value if isinstance(value, np.ndarray) and value.dtype == np.float64 else _as_samples(name, value)
            if S is None:
                S = arr.shape[0]
            elif arr.shape[0] != S:
                raise ValueError(
                    f"sample arrays disagree on the number of samples: {name!r} has {arr.shape[0]}, "
                    f"earlier ones {S}; give every name the same leading length (or use product())."
                )
            arr = np.ascontiguousarray(arr)
            arr.setflags(write=False)
            vals[name] = arr
        if not vals:
            raise ValueError("a sample set needs at least one named array (e.g. initial_conditions(net, num=...)).")
        object.__setattr__(self, "values", vals)

    # ------------------------------------------------------------------ container protocol
    def __len__(self) -> int:
        return next(iter(self.values.values())).shape[0]

    @property
    def names(self) -> tuple[str, ...]:
        """The sample names, in column order."""
        return tuple(self.values)

    def __contains__(self, name: str) -> bool:
        return name in self.values

    def __iter__(self):
        return iter(self.values)

    def __getitem__(self, idx) -> "SampleSet":
        """Select samples: an int, a slice or an index / boolean array."""
        if isinstance(idx, str):
            raise TypeError(f"index a SampleSet by samples; read the array of {idx!r} as samples.values[{idx!r}].")
        if isinstance(idx, (int, np.integer)):
            idx = slice(int(idx), int(idx) + 1) if idx != -1 else slice(-1, None)
        return SampleSet({k: v[idx] for k, v in self.values.items()})

    def sample_shape(self, name: str) -> tuple[int, ...]:
        """The shape of one sample's value of ``name``."""
        return tuple(self.values[name].shape[1:])

    def __repr__(self) -> str:
        parts = ", ".join(f"{k}: {self.sample_shape(k)}" for k in self.values)
        return f"SampleSet({len(self)} samples; {parts})"

    # ------------------------------------------------------------------ table columns
    def columns(self) -> dict[str, np.ndarray]:
        """``{column: (S,) array}``: scalars as ``name``, arrays flattened to ``name[i]`` / ``name[i,j]``."""
        out = {}
        for name, arr in self.values.items():
            if arr.ndim == 1:
                out[name] = arr
                continue
            for idx in np.ndindex(*arr.shape[1:]):
                out[f"{name}[{','.join(str(i) for i in idx)}]"] = arr[(slice(None),) + idx]
        return out

    def to_frame(self):
        """The samples as a :class:`pandas.DataFrame` (one row per sample, see :meth:`columns`)."""
        import pandas as pd

        df = pd.DataFrame(self.columns())
        df.index.name = "sample"
        return df


jax.tree_util.register_pytree_node(
    SampleSet,
    lambda s: (tuple(s.values.values()), tuple(s.values)),
    lambda names, leaves: _unflatten(names, leaves),
)


def _unflatten(names, leaves) -> SampleSet:
    out = object.__new__(SampleSet)
    object.__setattr__(out, "values", dict(zip(names, leaves)))
    return out


# ---------------------------------------------------------------------- constructors
def from_arrays(**arrays: Any) -> SampleSet:
    """Explicit samples: each keyword is a name and an array whose leading axis is the sample.

    Example: ``from_arrays(Pi=[1.0, 2.0], K=[10.0, 20.0])`` is two gain sets (not a grid).
    """
    return SampleSet({_check_name(k): _as_samples(k, v) for k, v in arrays.items()})


def model_params(**params: Any) -> SampleSet:
    """Per-sample model parameters, e.g. ``model_params(mass=[[1, 1.1, 0.9], ...])`` (``(S,)`` or ``(S, N)``).

    Names are the model's field names (``m``, ``length``, ``m1``, ...) or the constructor's
    (``mass``, ``gravity``); the sweep checks them against the network's model.
    """
    return from_arrays(**params)


def initial_conditions(
    net,
    num: int,
    q_range: tuple[float, float] = (-1.0, 1.0),
    v_range: tuple[float, float] = (-1.0, 1.0),
    seed: int = 0,
    zeta_range: tuple[float, float] | None = None,
) -> SampleSet:
    """``num`` initial conditions drawn uniformly: ``q0, v0`` of shape ``(num, N, n)``.

    Args:
        net: the :class:`~netpbc.Network` (fixes ``N``, ``n``, ``E``).
        num: number of samples (>= 1).
        q_range, v_range: ``(low, high)`` of the uniform draws of positions and velocities
            (absolute values, the position units of the model).
        seed: seed of ``numpy.random.default_rng``; ``q0`` is drawn first, then ``v0`` (the
            convention of ``Scenario.initial_state``, so the same seed gives the same states).
        zeta_range: also draw ``zeta0 (num, E, n)`` for laws with an edge state (default: the
            law's own start, e.g. ``zeta_d``).
    """
    from .network import Network

    if not isinstance(net, Network):
        raise ValueError(f"net must be a netpbc.Network, got {type(net).__name__}.")
    if isinstance(num, bool) or not isinstance(num, (int, np.integer)) or num < 1:
        raise ValueError(f"num must be a positive integer, got {num!r}.")
    rng = np.random.default_rng(_seed(seed))
    N, n, E = net.num_agents, net.dim, net.num_edges
    lo, hi = _range(q_range, "q_range")
    q0 = rng.uniform(lo, hi, (int(num), N, n))
    lo, hi = _range(v_range, "v_range")
    v0 = rng.uniform(lo, hi, (int(num), N, n))
    out = {"q0": q0, "v0": v0}
    if zeta_range is not None:
        if not net.controller.has_edge_state:
            raise ValueError(f"zeta_range was given but {type(net.controller).__name__} has no edge state; drop zeta_range.")
        lo, hi = _range(zeta_range, "zeta_range")
        out["zeta0"] = rng.uniform(lo, hi, (int(num), E, n))
    return SampleSet(out)


def grid(**values: Iterable[Any]) -> SampleSet:
    """The Cartesian grid of the given values: ``grid(Pi=[1, 2, 4], K=[5, 10, 20])`` is 9 samples.

    Each keyword is a gain of the law (or a model parameter) and a list of its values; a value
    is a number or an array (one per agent, e.g. ``K=[[10, 12, 14], [20, 24, 28]]``). The first
    keyword varies slowest (``itertools.product`` order).
    """
    if not values:
        raise ValueError("grid() needs at least one keyword, e.g. grid(K=[5, 10, 20]).")
    cols = {}
    for name, vals in values.items():
        _check_name(name)
        if isinstance(vals, (str, bytes)) or not isinstance(vals, Iterable):
            raise ValueError(f"grid({name}=...) must be a list of values, got {vals!r}; e.g. {name}=[1.0, 2.0].")
        arr = _as_samples(name, list(vals) if not isinstance(vals, np.ndarray) else vals)
        cols[name] = arr
    sizes = [a.shape[0] for a in cols.values()]
    idx = np.array(list(itertools.product(*[range(s) for s in sizes])), dtype=np.int64).reshape(-1, len(sizes))
    return SampleSet({name: arr[idx[:, j]] for j, (name, arr) in enumerate(cols.items())})


def uniform(num: int, seed: int = 0, shape: tuple[int, ...] = (), **ranges: tuple[float, float]) -> SampleSet:
    """``num`` samples with each keyword drawn uniformly from its ``(low, high)``.

    ``shape`` is one sample's shape: ``()`` for one value shared by all agents, ``(N,)`` for
    one value per agent. Draws are in keyword order from ``numpy.random.default_rng(seed)``.
    Example: ``uniform(1000, mass=(0.8, 1.2), shape=(6,))`` perturbs six agents' masses.
    """
    if isinstance(num, bool) or not isinstance(num, (int, np.integer)) or num < 1:
        raise ValueError(f"num must be a positive integer, got {num!r}.")
    if not ranges:
        raise ValueError("uniform() needs at least one keyword range, e.g. uniform(100, K=(5.0, 20.0)).")
    shape = tuple(int(s) for s in shape)
    rng = np.random.default_rng(_seed(seed))
    out = {}
    for name, r in ranges.items():
        lo, hi = _range(r, name)
        out[_check_name(name)] = rng.uniform(lo, hi, (int(num),) + shape)
    return SampleSet(out)


# ---------------------------------------------------------------------- combinators
def _sets(args, fn: str) -> list[SampleSet]:
    for i, a in enumerate(args):
        if not isinstance(a, SampleSet):
            raise ValueError(f"{fn}() takes SampleSets (from netpbc.sampling), got {type(a).__name__} as argument {i}.")
    if not args:
        raise ValueError(f"{fn}() needs at least one SampleSet.")
    return list(args)


def _disjoint(sets: list[SampleSet], fn: str) -> None:
    seen: dict[str, int] = {}
    for i, s in enumerate(sets):
        for name in s.names:
            if name in seen:
                raise ValueError(
                    f"{fn}(): {name!r} appears in sample sets {seen[name]} and {i}; a name may come from one set "
                    "only (use concat() to append samples of the same names)."
                )
            seen[name] = i


def product(*sets: SampleSet) -> SampleSet:
    """Every pairing of the samples of the given sets (``len = prod(len(s))``).

    The first set varies slowest: ``product(grid(K=[5, 10]), ics)`` is all of ``ics`` at
    ``K = 5``, then all of them at ``K = 10``. Names must be disjoint.
    """
    sets = _sets(sets, "product")
    _disjoint(sets, "product")
    sizes = [len(s) for s in sets]
    total = int(np.prod(sizes))
    out = {}
    for j, s in enumerate(sets):
        inner = int(np.prod(sizes[j + 1:])) if j + 1 < len(sizes) else 1
        idx = (np.arange(total) // inner) % sizes[j]
        for name, arr in s.values.items():
            out[name] = arr[idx]
    return SampleSet(out)


def join(*sets: SampleSet) -> SampleSet:
    """Side by side: sample ``i`` takes sample ``i`` of every set (equal lengths, disjoint names)."""
    sets = _sets(sets, "join")
    _disjoint(sets, "join")
    lengths = {len(s) for s in sets}
    if len(lengths) > 1:
        raise ValueError(f"join() needs sets of equal length, got lengths {[len(s) for s in sets]}; use product() for every pairing.")
    out = {}
    for s in sets:
        out.update(s.values)
    return SampleSet(out)


def concat(*sets: SampleSet) -> SampleSet:
    """One after the other: sets with the same names and per-sample shapes, appended."""
    sets = _sets(sets, "concat")
    names = sets[0].names
    for i, s in enumerate(sets[1:], 1):
        if set(s.names) != set(names):
            raise ValueError(f"concat(): set {i} has names {sorted(s.names)}, set 0 has {sorted(names)}; they must match.")
        for name in names:
            if s.sample_shape(name) != sets[0].sample_shape(name):
                raise ValueError(
                    f"concat(): {name!r} has per-sample shape {s.sample_shape(name)} in set {i} but "
                    f"{sets[0].sample_shape(name)} in set 0."
                )
    return SampleSet({name: np.concatenate([s.values[name] for s in sets], axis=0) for name in names})


# ---------------------------------------------------------------------- helpers
def _range(r: Any, name: str) -> tuple[float, float]:
    try:
        lo, hi = (float(x) for x in r)
    except (TypeError, ValueError) as err:
        raise ValueError(f"{name} must be a pair (low, high) of numbers, got {r!r}.") from err
    if not (np.isfinite(lo) and np.isfinite(hi) and lo <= hi):
        raise ValueError(f"{name} = ({lo:g}, {hi:g}) must be finite with low <= high.")
    return lo, hi


def _seed(seed: Any) -> int:
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}.")
    return int(seed)
