"""Torque limits an MJCF model's actuators really impose, and the check of a law's torque against them.

MuJoCo clamps, per actuator, its force to ``forcerange`` (``actuator_forcelimited``) and its
control to ``ctrlrange`` (``actuator_ctrllimited``); the joint's summed actuator force to its
``actuatorfrcrange`` (``jnt_actfrclimited``); an actuator with gear ``g`` on a joint applies
``g * force`` to the dof. What bounds the generalized force at a dof, read from those fields:

* ``gear * forcerange`` of each actuator on it (summed over the dof's actuators);
* a motor's (no bias: force ``gain * ctrl``) ``gear * gain * ctrlrange``;
* the joint's ``actuatorfrcrange`` (intersected with the above).

A position or velocity servo's ``ctrlrange`` (an actuator with a bias, force
``kp (ctrl - q) - kv v``) bounds the *set point*, not the force: ``kp * ctrlrange`` (4.2-6.1 kN m
on an iiwa14) limits nothing. :func:`force_limits` leaves such a dof unlimited and names the
actuator; :func:`torque_excess` compares a law's torque with the limits (``simulate`` warns
once when the nominal law asks more than them at the initial states).

Reads only the numpy fields of the model's ``mjx.Model`` (the same names as ``mujoco.MjModel``'s);
imports no JAX.
"""

from __future__ import annotations

import dataclasses

import numpy as np

__all__ = ["ForceLimits", "force_limits", "torque_excess"]

_JOINT_TRN = 0  # mjTRN_JOINT
_BIAS_NONE = 0  # mjBIAS_NONE
_GAIN_FIXED = 0  # mjGAIN_FIXED


@dataclasses.dataclass(frozen=True)
class ForceLimits:
    """Per-dof generalized-force limits of one MJCF model.

    Attributes:
        low, high: ``(n,)`` limits (N m or N); ``-inf`` / ``inf`` where nothing limits the dof.
        servos: ``(actuator name, joint name, kp * ctrlrange)`` of each servo whose ``ctrlrange``
            is the only range on its dof (a position range, not a torque limit).
        source: ``(n,)`` what limits each dof (``"forcerange"``, ``"actuatorfrcrange"``,
            ``"motor ctrlrange"``, joined by ``" + "``; ``""`` where unlimited).
    """

    low: np.ndarray
    high: np.ndarray
    servos: tuple = ()
    source: tuple = ()

    @property
    def any(self) -> bool:
        """Some dof is limited."""
        return bool(np.any(np.isfinite(self.low)) or np.any(np.isfinite(self.high)))


def _name(mx, adr_field: str, i: int, kind: str) -> str:
    names = getattr(mx, "names", b"")
    adr = getattr(mx, adr_field, None)
    if adr is None or not len(names):
        return f"{kind} {i}"
    raw = bytes(names[int(adr[i]):]).split(b"\0", 1)[0].decode()
    return raw or f"{kind} {i}"


def force_limits(mx) -> ForceLimits:
    """The per-dof force limits of an ``mjx.Model`` (or ``mujoco.MjModel``) ``mx`` (module docstring)."""
    nv = int(np.asarray(mx.dof_jntid).shape[0])
    low, high = np.zeros(nv), np.zeros(nv)
    bounded = np.zeros(nv, bool)  # some actuator drives the dof, every one bounded
    unbounded = np.zeros(nv, bool)
    src = [set() for _ in range(nv)]
    servo_on = {}
    for a in range(int(np.asarray(mx.actuator_trntype).shape[0])):
        if int(mx.actuator_trntype[a]) != _JOINT_TRN:
            continue
        jnt = int(mx.actuator_trnid[a][0])
        dof = int(mx.jnt_dofadr[jnt])
        gear = float(mx.actuator_gear[a][0])
        biased = int(mx.actuator_biastype[a]) != _BIAS_NONE and np.any(np.asarray(mx.actuator_biasprm[a][1:3]) != 0)
        if bool(mx.actuator_forcelimited[a]):
            lo, hi = np.asarray(mx.actuator_forcerange[a], float)
            what = "forcerange"
        elif bool(mx.actuator_ctrllimited[a]) and not biased and int(mx.actuator_gaintype[a]) == _GAIN_FIXED:
            lo, hi = float(mx.actuator_gainprm[a][0]) * np.asarray(mx.actuator_ctrlrange[a], float)
            what = "motor ctrlrange"
        else:
            unbounded[dof] = True
            if biased and bool(mx.actuator_ctrllimited[a]):
                kp = float(mx.actuator_gainprm[a][0])
                servo_on.setdefault(dof, []).append(
                    (_name(mx, "name_actuatoradr", a, "actuator"), _name(mx, "name_jntadr", jnt, "joint"),
                     tuple(sorted(gear * kp * np.asarray(mx.actuator_ctrlrange[a], float)))))
            continue
        lo, hi = sorted((gear * lo, gear * hi))
        low[dof] += lo
        high[dof] += hi
        bounded[dof] = True
        src[dof].add(what)
    ok = bounded & ~unbounded
    low, high = np.where(ok, low, -np.inf), np.where(ok, high, np.inf)
    lim = np.asarray(getattr(mx, "jnt_actfrclimited", np.zeros(0, bool)), bool)
    for j in np.flatnonzero(lim):
        dof = int(mx.jnt_dofadr[j])
        lo, hi = np.asarray(mx.jnt_actfrcrange[j], float)
        low[dof], high[dof] = max(low[dof], lo), min(high[dof], hi)
        src[dof].add("actuatorfrcrange")
    servos = tuple(s for dof, ss in sorted(servo_on.items()) if not np.isfinite(high[dof]) and not np.isfinite(low[dof])
                   for s in ss)
    return ForceLimits(low, high, servos, tuple(" + ".join(sorted(s)) for s in src))


def servo_message(servos) -> str:
    """One line per position/velocity servo whose ``ctrlrange`` is no torque limit."""
    return "; ".join(f"actuator {a!r} on joint {j!r}: kp x ctrlrange = [{lo:.4g}, {hi:.4g}] N m is a position range, "
                     "not a torque limit" for a, j, (lo, hi) in servos)


def torque_excess(limits: ForceLimits, tau, joint_names=()) -> str | None:
    """Where a torque ``tau (N, n, B)`` (N m or N; numpy) exceeds the limits, as one sentence naming
    the worst agent, joint, torque and range (agent and sample indices from 0); None when within them."""
    tau = np.asarray(tau, float)
    lo, hi = limits.low[None, :, None], limits.high[None, :, None]
    over = np.maximum(np.where(np.isfinite(hi), tau - hi, 0.0), np.where(np.isfinite(lo), lo - tau, 0.0))
    over = np.where(np.isfinite(over), over, 0.0)
    if not np.any(over > 0):
        return None
    i, d, b = np.unravel_index(int(np.argmax(over)), over.shape)
    names = tuple(joint_names)
    joint = names[d] if d < len(names) else f"dof {d}"
    count = int(np.sum(np.any(over > 0, axis=(0, 1))))
    return (f"agent {i}, joint {joint!r}: the law asks {tau[i, d, b]:.4g} N m of a range "
            f"[{limits.low[d]:.4g}, {limits.high[d]:.4g}] ({limits.source[d] or 'limits'}) at the initial state "
            f"of sample {b} ({count} of {tau.shape[-1]} samples exceed a range)")


def model_force_limits(model) -> ForceLimits | None:
    """The force limits of an MJCF agent's model (:func:`force_limits`), or None: not an MJCF
    model, no ``mjx.Model``, robots of several kinds stacked (limits per kind), or nothing limited."""
    from .models.mjcf import MJCFModel

    if not isinstance(model, MJCFModel) or model.mjx_model.model is None or model.mixed:
        return None
    lim = force_limits(model.mjx_model.model)
    return lim if lim.any else None
