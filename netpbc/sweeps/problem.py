"""The problem a chunk solves (:class:`_Problem`, picklable numpy leaves) and the validation of
a sample set against the network (:func:`_resolve`) and of the requested metrics.
"""

from __future__ import annotations

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._checks import check_positive, float_dtype
from ..controllers.base import check_spd
from ..effects import certificate as fxc
from ..network import Network
from ..sampling import INITIAL_KEYS, SampleSet
from .fields import _effect_field
from .metrics import DEFAULT_METRICS, OPTIONAL_METRICS, Metric

STATUS_LABELS = ("ok", "diverged", "nonfinite")

FORMAT = "netpbc-sweep/1"

_RESERVED = ("sample", "status", "failure_time")

_MODEL_ALIASES = {"mass": "m", "gravity": "g0"}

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
    stepper: object = None  # a netpbc.steppers.Stepper; None is RK4
    key_data: tuple | None = None  # the PRNG key of random effects (netpbc.effects), as uint32 words

def _to_numpy(tree):
    return jax.tree_util.tree_map(lambda a: np.asarray(a) if isinstance(a, (jax.Array, np.ndarray)) else a, tree)

def _to_jax(tree):
    def conv(a):
        if isinstance(a, np.ndarray):
            return jnp.asarray(a, dtype=float_dtype()) if np.issubdtype(a.dtype, np.floating) else jnp.asarray(a)
        return a

    return jax.tree_util.tree_map(conv, tree)

def _pad(a: np.ndarray, width: int) -> np.ndarray:
    if a.shape[0] == width:
        return a
    reps = np.repeat(a[-1:], width - a.shape[0], axis=0)
    return np.concatenate([a, reps], axis=0)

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
        if name in _RESERVED or name in DEFAULT_METRICS or name in OPTIONAL_METRICS:
            raise ValueError(f"sample name {name!r} clashes with a column of the sweep table; rename it.")
        if name == "stream":  # the random effects' stream index of each sample (added by sweep)
            kinds[name] = ("stream", name)
            continue
        fx = _effect_field(net, name)
        if fx is not None:
            effect, old = fxc.parameter_value(net, *fx)
            if shape != tuple(old.shape):
                raise ValueError(f"samples[{name!r}] has per-sample shape {shape}; {effect}.{fx[1]} "
                                 f"has shape {tuple(old.shape)} in this network (set its shape there, e.g. per edge).")
            if np.any(arr < 0):
                raise ValueError(f"samples[{name!r}] must be >= 0 ({effect}.{fx[1]}).")
            if fx[1] == "mass_scale" and np.any(arr <= 0):
                raise ValueError(f"samples[{name!r}] must be > 0 ({effect}.mass_scale: the plant's masses and inertias "
                                 "times it).")
            kinds[name] = ("effect", fx)
            continue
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
            if name in ctrl.matrix_gains and len(shape) == 3 and shape[-1] == shape[-2]:
                check_spd(arr.reshape((-1,) + shape[-2:]), f"samples[{name!r}]")  # every sample, not only the first
            elif name not in ctrl.setpoints:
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
                    f"{type(ctrl).__name__} {gains}, a parameter of {type(model).__name__} {tuple(fields)}, nor an "
                    "effect parameter <Effect>_<field> of the network's effects (e.g. Delay_seconds, PacketLoss_p, "
                    "mass_scale, or plant_<field> of a ModelError's plant)."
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
            if m.name in DEFAULT_METRICS or m.name in OPTIONAL_METRICS or m.name in _RESERVED or any(c.name == m.name for c in custom):
                raise ValueError(f"custom metric name {m.name!r} is taken; give it another name.")
            custom.append(m)
        elif isinstance(m, str) and (m in DEFAULT_METRICS or m in OPTIONAL_METRICS):
            if m not in cols:
                cols.append(m)
        else:
            raise ValueError(f"unknown metric {m!r}; choose from {DEFAULT_METRICS + OPTIONAL_METRICS} or pass netpbc.sweeps.Metric objects.")
    return tuple(cols), tuple(custom)
