"""What certify and the sweeps ask of a network's effects (docs/THEORY.md#effects).

Code outside :mod:`netpbc.effects` does not read ``net.effects``; it asks here:

* :func:`names` (the effects' names, empty without any), :func:`edge_state_rows` (the edge state's
  rows a trajectory of this network holds), :func:`parameter` / :func:`parameter_value` /
  :func:`with_parameter` (an effect's number sampled by a sweep like a gain);
* the monitor (:func:`monitor_init` / :func:`monitor_update` / :func:`monitor_final`, JAX,
  ``(B,)`` arrays): what the certificate must know about each visited state, folded in at every
  point that the caller sees (every saved point in :func:`netpbc.certify`, every step in a sweep):
  whether the applied torque touched a :class:`Saturation` limit, and how far the law's storage
  differs between the graphs a :class:`Switching` schedules; between saved points certify adds
  what the stepper recorded at every step (:func:`recorded_saturation`, ``Trajectory.monitors``);
* :func:`coverage`: per sample, whether the theorems still cover the trajectory, and notes that
  say which effect voids what. Where they do not, :func:`netpbc.certificate_math.sample_verdict`
  claims no rate and checks ``S`` non-increasing instead:

  - Saturation: covered on the samples whose torque stayed inside the limits at every monitored
    point (the closed loop is then the theorem's); on the others ``dS/dt`` gains
    ``s^T (tau_sat - tau)``.
  - Switching: covered when the law's storage does not depend on which edges are on (e.g. Arcak,
    Prop. 1, whose edge terms cancel in ``dS/dt`` for any weight) and ``dS/dt`` matches the
    closed form; otherwise ``S`` jumps at a switch. Covered means the storage bound only: with an
    edge state the formation is not certified (a note says so).
  - SampledData, MeasurementNoise, Delay, PacketLoss: never covered (the law sees held, noisy,
    old or missing values). What certify reports there beyond ``S`` non-increasing
    (``ultimate_storage``) is a measurement, not a bound.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from .. import certificate_math as cm
from ..certificate_math import storage_ref
from . import field
from ..state import State
from .base import Saturation, Switching, find, node_value


def names(net) -> tuple[str, ...]:
    """The names of the network's effects, ``()`` without any."""
    return tuple(e.name for e in net.effects)


def edge_state_rows(net) -> int:
    """Rows of the edge state a trajectory of ``net`` holds: ``E``, or ``2E`` (one copy per
    endpoint) under Delay / PacketLoss."""
    return 2 * net.num_edges if net.effects and field.communicates(net) else net.num_edges


ALIASES = {"delay": ("Delay", "seconds"), "loss": ("PacketLoss", "p"), "q_std": ("MeasurementNoise", "q_std"),
           "v_std": ("MeasurementNoise", "v_std"), "sample_period": ("SampledData", "period"),
           "mass_scale": ("ModelError", "mass_scale")}
PLANT_PREFIX = "plant_"  #: ``plant_<field>``: a parameter of the true model of an effect that replaces the plant


def _get(obj, path: str):
    for part in path.split("."):
        obj = getattr(obj, part, None)
    return obj


def parameter(net, name: str):
    """``(index, field)`` of a sample name ``<Effect>_<field>`` (or an alias of :data:`ALIASES`;
    or ``plant_<field>``, a parameter of the true model that an effect which ``replaces_plant``
    holds, field ``"plant.<field>"``, by its field or constructor name) among the network's
    effects; None when it names none."""
    cls, _, fld = name.partition("_")
    cls, fld = ALIASES.get(name, (cls, fld))
    for i, e in enumerate(net.effects):
        if type(e).__name__ == cls and fld and isinstance(getattr(e, fld, None), jax.Array):
            return i, fld
    if name.startswith(PLANT_PREFIX):
        want = name[len(PLANT_PREFIX):]
        for i, e in enumerate(net.effects):
            plant = getattr(e, "plant", None) if e.replaces_plant else None
            if plant is None:
                continue
            names = {plant.arg_names.get(f, f): f for f in plant._param_fields()}
            fld = want if want in plant._param_fields() else names.get(want)
            if fld is not None:
                return i, f"plant.{fld}"
    return None


def parameter_value(net, index: int, fld: str):
    """``(effect name, value)`` of the network's effect ``index``'s field ``fld`` (a dotted path
    for a plant parameter, ``"plant.m1"``)."""
    e = net.effects[index]
    return type(e).__name__, _get(e, fld)


def with_parameter(net, index: int, fld: str, value):
    """``net`` with its effect ``index``'s field ``fld`` (or dotted path) set to ``value``."""
    import equinox as eqx

    return eqx.tree_at(lambda n: _get(n.effects[index], fld), net, value)


def tracking_error(net, t, q):
    """``(B,)`` or None: where an effect makes the plant another model than the law's
    (``replaces_plant``), the tracking error ``max_{i,d} |q - q_d(t)|`` (rad or m) at its largest
    over the last quarter of the saved points (:func:`netpbc.certificate_math.tracking_error`), a
    measurement; None otherwise. ``t (T,)``, ``q (T, N, n, B)``."""
    if not field.replaces_plant(net):
        return None
    qd = jax.vmap(lambda tt: net.reference.derivatives(tt, net.dim)[0])(jnp.asarray(t))  # (T, n)
    e = jnp.abs(jnp.asarray(q) - qd[:, None, :, None])
    return cm.tracking_error(np.asarray(e.max(axis=(1, 2))))


def _hit(net, tau):
    """``(B,)`` bool: the applied torque ``tau (N, n, B)`` sits at a Saturation limit."""
    sat = find(net.effects, Saturation)
    if sat is None:
        return jnp.zeros(tau.shape[-1], bool)
    lo, hi = (jnp.broadcast_to(node_value(a), tau.shape[:2] + (1,)) for a in (sat.low, sat.high))
    span = hi - lo
    tol = jnp.where(jnp.isfinite(span), 1e-9 * jnp.maximum(jnp.abs(span), 1.0), 0.0)
    hit = (tau <= lo + tol) | (tau >= hi - tol)
    return hit.reshape(-1, tau.shape[-1]).any(axis=0)


def _jump(net, t, x):
    """``(B,)``: ``max_g |S_g(t, x) - S_0(t, x)|`` over the graphs ``g`` a Switching schedules (the
    law's storage on each); zeros without Switching."""
    sw = find(net.effects, Switching)
    if sw is None:
        return jnp.zeros(x.q.shape[-1], x.q.dtype)

    def on(gate):
        lnet, xx = field.storage_parts(net, t, x, gate)
        return lnet.controller.storage(lnet, t, xx.q, xx.v, xx.zeta)

    Ss = jax.vmap(on)(sw.on)  # (G, B)
    return jnp.max(jnp.abs(Ss - Ss[:1]), axis=0)


def monitor_init(net, t, x, tau, S0):
    """The monitor at ``t_0``: ``x`` batch-last (``q: (N, n, B)``), ``tau (N, n, B)`` the applied
    torque, ``S0 (B,)`` the storage; point ``t_0`` is folded in."""
    return _hit(net, tau), _jump(net, t, x), storage_ref(S0)


def monitor_update(c, net, t, x, tau):
    """Fold in one more point ``(t, x, tau)``."""
    hit, jump, ref = c
    return hit | _hit(net, tau), jnp.maximum(jump, _jump(net, t, x)), ref


def monitor_final(c) -> dict:
    """``{"saturated": (B,) bool, "storage_jump": (B,) relative to S_ref}``."""
    hit, jump, ref = c
    return {"saturated": hit, "storage_jump": jump / ref}


def recorded_saturation(traj, B: int) -> np.ndarray:
    """``(B,)`` bool: the stepper recorded, at some step between the saved points, a law torque
    beyond a Saturation limit (``Trajectory.monitors["saturated_steps"]``; all False without)."""
    mon = getattr(traj, "monitors", None) or {}
    if "saturated_steps" not in mon:
        return np.zeros(B, bool)
    return np.asarray(mon["saturated_steps"]).reshape(B) > 0


def formation_drift(net, q, zeta):
    """``(B,)``: how far a law's relative-position offset (:meth:`Controller.relative_position_offset`,
    ``zeta - B^T q`` for Arcak, constant along its nominal loop) moved between the first and the last
    saved point, ``max |off(T) - off(0)|`` (rad or m); None for laws without one or no effects.
    ``q (T, N, n, B)``, ``zeta (T, E or 2E, n, B)``."""
    if not net.effects or zeta is None:
        return None
    bare = net.replace(effects=())
    # one edge state per edge (the mean of the endpoints' copies under Delay / PacketLoss)
    ends = [(q[i], field.nominal_state(net, State(q[i], None, zeta[i])).zeta) for i in (0, -1)]
    offs = [bare.controller.relative_position_offset(bare, qi, zi) for qi, zi in ends]
    if offs[0] is None:
        return None
    d = np.abs(np.asarray(offs[1]) - np.asarray(offs[0]))
    return d.reshape(-1, d.shape[-1]).max(axis=0)


def coverage(net, saturated, storage_jump, rate_residual, rtol: float, rate_rtol: float, drift=None):
    """``(covered (B,) bool or None, notes)``: where the theorems still cover each sample.

    Args:
        net: the network (None covered is returned without effects).
        saturated: ``(B,)`` bool, :func:`monitor_final`'s ``saturated``.
        storage_jump: ``(B,)``, :func:`monitor_final`'s ``storage_jump``.
        rate_residual: ``(B,)``, the certificate's ``rate_residual``.
        rtol, rate_rtol: the certificate's tolerances.
        drift: ``(B,)`` or None, :func:`formation_drift`.
    """
    if not net.effects:
        return None, []
    saturated = np.asarray(saturated, dtype=bool)
    B = saturated.shape[0]
    covered = np.ones(B, bool)
    notes = []
    carried = [e.name for e in net.effects if e.carried and e.voids_theorem and not e.certificate_note()]
    if carried:
        covered[:] = False
        notes.append(f"{', '.join(carried)}: the law acts on held, noisy, old or missing values, which the theorems do "
                     "not cover; no rate is claimed; checked instead: S non-increasing at the saved points. "
                     "ultimate_storage (max S/S(0) over the last quarter) is a measurement, not a bound.")
    # a law whose theorem holds with another plant of its model's structure (the adaptive laws) covers those effects
    adapts = [e for e in net.effects if e.replaces_plant and net.controller.covers_plant_error]
    if adapts:
        notes.append(f"{', '.join(e.name for e in adapts)}: {type(net.controller).__name__} estimates the plant's "
                     "parameters, and its theorem (S with the parameter error non-increasing) covers the model error.")
    skip = {id(e) for e in adapts}
    own = [e.certificate_note() for e in net.effects if e.voids_theorem and e.certificate_note() and id(e) not in skip]
    other = [e.name for e in net.effects if e.voids_theorem and not e.carried and not e.certificate_note()
             and id(e) not in skip]
    if own:
        covered[:] = False
        notes += own
    if other:
        covered[:] = False
        notes.append(f"{', '.join(other)}: outside the theorems' assumptions; no rate is claimed; checked instead: S "
                     "non-increasing at the saved points.")
    if find(net.effects, Saturation) is not None:
        if np.any(saturated):
            notes.append(f"Saturation was active on {int(saturated.sum())} of {B} samples: there dS/dt = closed form + "
                         "s^T (tau_sat - tau), no rate is claimed and S non-increasing is checked instead; the other "
                         "samples stayed inside the limits at the monitored points and are certified as nominal.")
        else:
            notes.append("Saturation never acted at the monitored points: the closed loop is the theorem's.")
        covered &= ~saturated
    if find(net.effects, Switching) is not None:
        with np.errstate(invalid="ignore"):
            dep = np.asarray(storage_jump, dtype=float) > rtol
            resid = np.asarray(rate_residual, dtype=float) > rate_rtol
        if np.any(dep | resid):
            notes.append("Switching: the law's storage depends on the graph (it jumps at a switch) or dS/dt leaves the "
                         "closed form: the theorems hold between switches only; S non-increasing is checked instead.")
        else:
            notes.append("Switching: the storage and its closed-form rate do not depend on which edges are on, so the "
                         "theorem's bound holds across switches.")
        if net.controller.has_edge_state:
            notes.append(f"Switching with an edge state ({type(net.controller).__name__}): the edge state of an edge "
                         "that is off keeps its own dynamics and need not follow B^T q, so the formation (relative "
                         "positions reaching their set-points) is not certified, only the storage bound.")
        lost = np.zeros(B, bool) if drift is None else np.asarray(drift, float) > 1e-9
        if np.any(lost):
            notes.append(f"Switching: the formation is lost on {int(lost.sum())} of {B} samples: while an edge was off "
                         f"its edge state stopped following the agents, so zeta - B^T q moved by up to "
                         f"{float(np.nanmax(drift)):.3g} and the relative positions settle that far from their "
                         "set-points; those samples are not covered.")
        covered &= ~(dep | resid | lost)
    return covered, notes
