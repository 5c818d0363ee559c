"""Robustness: what happens off the theorems' assumptions (docs/THEORY.md#effects).

Compose effects on a network, ``Network(graph, model, law, effects=(Saturation(5.0), Delay(0.05)))``,
and simulate as usual (``simulate(net, q0, v0, key=jax.random.key(0))`` for the random ones).
Effects are PyTrees whose numbers are traced: new limits, delays, probabilities or noise
levels reuse the compiled rollout.

============================  ==============================================================
:class:`Saturation`           torque limits per agent and dof (MJCF actuator ranges by default)
:class:`MeasurementNoise`     white noise on the measured ``q, v``, held over a sample period
:class:`SampledData`          the law every ``period`` s, zero-order hold in between
:class:`Delay`                per-edge communication delay (constant or bounded time-varying)
:class:`PacketLoss`           lost messages (independent or Gilbert-Elliott bursts), last value held
:class:`Switching`            edges on and off over time
:class:`ModelError`           the plant follows another model than the law's (masses, payloads)
============================  ==============================================================

Saturation, Switching and ModelError act in :meth:`netpbc.Network.vector_field` (every stepper that
evaluates it: RK4, the adaptive diffrax solvers); the others need a state between steps and run
in :class:`~netpbc.effects.stepper.EffectRK4`, which ``simulate`` picks for ``method="rk4"``
(with Switching too: it holds the schedule over each step).
"""

from __future__ import annotations

import math

import numpy as np

from .._checks import is_concrete
from .base import (
    EFFECTS, Delay, Effect, MeasurementNoise, PacketLoss, SampledData, Saturation, Switching, actuator_limits, find,
    resolve_effects,
)
from .model_error import MassScaled, ModelError, with_mass_scale, with_plant
from .stepper import EffectRK4, sample_keys

__all__ = [
    "Delay", "Effect", "EffectRK4", "MassScaled", "MeasurementNoise", "ModelError", "PacketLoss", "SampledData",
    "Saturation", "Switching", "actuator_limits", "configure", "has_effects", "is_random", "nominal", "stepper_level",
    "with_mass_scale", "with_plant",
]


def has_effects(net) -> bool:
    """The network has effects (off the paper's closed loop)."""
    return bool(net.effects)


def stepper_level(net) -> list:
    """The network's effects that need :class:`EffectRK4` under fixed-step RK4."""
    return [e for e in net.effects if e.stepper_level]


def is_random(net) -> bool:
    """The network has a random effect (needs a PRNG key)."""
    return any(e.random for e in net.effects)


def nominal(net, x=None):
    """The network without its effects (the theorem's closed loop; the effects that replace the
    plant kept, since the stepper integrates the true plant: :class:`ModelError`), and ``x`` with
    one edge state per edge (the mean of the endpoints' copies under Delay / PacketLoss); ``x``
    None: the network."""
    from .field import nominal_state

    kept = tuple(e for e in net.effects if e.replaces_plant)
    bare = net.replace(effects=kept) if len(kept) != len(net.effects) else net
    return bare if x is None else (bare, nominal_state(net, x))


def _check_period(value, dt, what: str) -> None:
    if not is_concrete((value, dt)):
        return
    p, h = float(value), float(dt)
    m = round(p / h)
    if m < 1 or abs(m * h - p) > 1e-9 * max(p, h):
        raise ValueError(f"{what} = {p:g} s is not a whole number of steps of dt = {h:g} s; pick a multiple of dt "
                         f"(e.g. {max(m, 1) * h:g} s) or a dt that divides it.")


def configure(net, stepper, dt, key, batch_size: int, num_steps: int | None = None):
    """The stepper a network with effects runs on, checked (a ValueError naming the effect and
    the fix for an unsupported combination), with one PRNG key per sample for the random ones.

    The stepper is asked what it can run (:class:`netpbc.steppers.Stepper`'s declarations): one
    that hosts carried effects (:class:`~netpbc.steppers.RK4`) is replaced by :class:`EffectRK4`
    when the network has effects that need a state between steps; a network without effects gets
    ``stepper`` back unchanged. Effects that only replace the plant's model (:class:`ModelError`)
    run on every stepper whose ``plant`` is ``"model"`` (they act in the vector field it
    integrates; ``TransitionMatrix`` and ``Exact`` check that the plant is affine too) and are
    refused by another plant (``plant="mjx"`` steps the network's own model).
    """
    import jax

    if not net.effects:
        return stepper
    plant_fx = ", ".join(e.name for e in net.effects if e.replaces_plant)
    if plant_fx and stepper.plant != "model":
        raise ValueError(f"{plant_fx} makes the plant another model than the law's, but plant={stepper.plant!r} steps "
                         f"the network's own model ({stepper.name}); use plant='model' (the default).")
    if all(e.replaces_plant for e in net.effects):
        return stepper  # the plant's model enters through the vector field that every model stepper evaluates
    names = ", ".join(e.name for e in net.effects)
    if not stepper.field_effects:
        raise ValueError(stepper.effects_refusal(names))
    level = stepper_level(net)
    carried = [e for e in level if e.carried]
    if not level or not (stepper.hosts_carried_effects or stepper.carries_effects):
        if carried:
            which = ", ".join(e.name for e in carried)
            raise ValueError(f"{which} keep a state between fixed steps (sample-and-hold, delay buffer, held "
                             f"messages) and need method='rk4'; {stepper.name} cannot carry it. Use method='rk4'.")
        return stepper  # field effects only (an adaptive solver reads a schedule at every evaluation)
    _check_against_run(net, dt, num_steps)
    for e in level:
        val = getattr(e, "period", None)
        if val is not None:
            _check_period(val, dt, f"{e.name}.period")
    keys = None
    if is_random(net):
        rnd = ", ".join(e.name for e in net.effects if e.random)
        seeds = [e.seed for e in net.effects if e.random and e.seed is not None]
        if key is None and seeds:
            key = jax.random.key(seeds[0])
        if key is None:
            raise ValueError(f"{rnd} draw random numbers: pass simulate(..., key=jax.random.key(0)) (same key, same "
                             "rollout; every sample gets its own stream), or give the effect a seed=.")
        if not (hasattr(key, "dtype") and jax.dtypes.issubdtype(key.dtype, jax.dtypes.prng_key)):
            key = jax.random.wrap_key_data(key) if getattr(key, "shape", ()) == (2,) else key
        import jax.numpy as jnp

        # sample b's stream is fold_in(key, b): independent of the other samples and of the batch size
        keys = sample_keys(key, jnp.arange(batch_size))
    return EffectRK4(keys=keys, buffer_len=_buffer_len(net, dt))


def _check_against_run(net, dt, num_steps) -> None:
    """Refuse effect parameters that make the run meaningless (a ValueError naming the fix): a
    delay as long as the horizon, a hold, sensor or message period longer than the run, a noisy
    sensor without a sample rate."""
    noise = find(net.effects, MeasurementNoise)
    if noise is not None and noise.period is None and find(net.effects, SampledData) is None:
        raise ValueError("MeasurementNoise needs the sensor's sample period: MeasurementNoise(q_std, v_std, "
                         "period=0.001) (one draw per sensor sample, whatever dt), or a SampledData effect whose "
                         "period it shares.")
    loss = find(net.effects, PacketLoss)  # (p = 1, every message lost, is refused when it is built)
    if num_steps is None or not is_concrete(dt):
        return
    T = float(num_steps) * float(dt)
    delay = find(net.effects, Delay)
    if delay is not None and is_concrete(delay.seconds) and float(np.min(np.asarray(delay.seconds))) >= T:
        raise ValueError(f"Delay({float(np.min(np.asarray(delay.seconds))):g} s) on a {T:g} s run: no message sent "
                         "during the run arrives, so the neighbours never update; shorten the delay or lengthen "
                         "t_final.")
    for e in (find(net.effects, SampledData), noise, loss):
        p = None if e is None else e.period
        if p is not None and is_concrete(p) and float(p) > T:
            raise ValueError(f"{e.name}.period = {float(p):g} s is longer than the run ({T:g} s): the law (or the "
                             "messages) would update once; shorten the period or lengthen t_final.")


def _buffer_len(net, dt) -> int:
    """The delay ring buffer's length in steps (0 without :class:`Delay`)."""
    delay = find(net.effects, Delay)
    if delay is None:
        return 0
    need = None if not is_concrete(dt) else math.ceil(delay.max_seconds / float(dt) - 1e-9) + 2
    if delay.buffer_steps is not None:
        L = delay.buffer_steps
        if need is not None and L < need:
            raise ValueError(f"Delay.buffer_steps = {L} is too short for max_seconds = {delay.max_seconds:g} s at "
                             f"dt = {float(dt):g} s; it needs {need}.")
        return L
    if need is None:
        raise ValueError("Delay sizes its history buffer from dt, which is traced here: pass "
                         "Delay(..., buffer_steps=ceil(max_seconds / dt) + 2) or a concrete dt.")
    return int(need)
