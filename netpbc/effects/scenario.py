"""The ``[effects]`` table of a scenario file (:mod:`netpbc.scenario`)::

    [effects]
    seed = 0                         # PRNG seed of the random effects (default 0)
    [effects.saturation]             # limit = 5.0 (or low = [...], high = [...]); empty: MJCF actuator ranges
    limit = 5.0
    [effects.delay]                  # seconds (scalar or per edge), amplitude, frequency, max_seconds
    seconds = 0.05
    [effects.sampled_data]
    period = 0.01
    [effects.measurement_noise]      # q_std, v_std, period
    q_std = 0.001
    [effects.packet_loss]            # p, period, recover (Gilbert-Elliott)
    p = 0.1
    period = 0.01
    [effects.switching]              # times = [...], on = [[1, 0, ...], ...] (one row per time)
    times = [0.0, 2.0]
    on = [[1, 1, 1], [1, 0, 1]]
    [effects.model_error]            # the plant's masses and inertias times mass_scale (scalar or one per agent)
    mass_scale = 1.4                 # (or model_error = { mass_scale = [1.3, 1.5, 1.6] })

Every sub-table's keys are the arguments of the effect's constructor (``model_error`` takes
``mass_scale``: a true model of another class is built in Python, ``ModelError(plant=...)``).
"""

from __future__ import annotations

from typing import Any

from .base import Delay, MeasurementNoise, PacketLoss, SampledData, Saturation, Switching
from .model_error import ModelError

TABLES = {
    "saturation": (Saturation, {"limit", "low", "high"}),
    "delay": (Delay, {"seconds", "amplitude", "frequency", "max_seconds"}),
    "sampled_data": (SampledData, {"period"}),
    "measurement_noise": (MeasurementNoise, {"q_std", "v_std", "period"}),
    "packet_loss": (PacketLoss, {"p", "period", "recover"}),
    "switching": (Switching, {"times", "on"}),
    "model_error": (ModelError, {"mass_scale"}),
}


def from_table(table: dict, fail) -> tuple[tuple, int]:
    """``(effects, seed)`` from a parsed ``[effects]`` table; ``fail(table, key, msg)`` builds the
    scenario's error (file, key and line)."""
    effects = []
    seed = 0
    for name, value in table.items():
        if name == "seed":
            if not isinstance(value, int):
                raise fail("effects", "seed", f"expected an integer, got {value!r}")
            seed = value
            continue
        if name not in TABLES or not isinstance(value, dict):
            raise fail("effects", name, f"unknown effect {name!r}; use tables [effects.<name>] with <name> one of "
                                        f"{sorted(TABLES)} (and seed = <int>)")
        cls, keys = TABLES[name]
        for key in value:
            if key not in keys:
                raise fail(f"effects.{name}", key, f"unknown key {key!r}; {cls.__name__} takes {sorted(keys)}")
        try:
            effects.append(cls(**value))
        except (TypeError, ValueError) as err:
            raise fail(f"effects.{name}", None, str(err)) from err
    return tuple(effects), seed


def describe(effects: Any) -> str:
    """One line naming the effects (CLI output)."""
    return ", ".join(e.name for e in effects) if effects else "none"
