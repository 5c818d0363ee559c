"""What a certificate of a network with effects claims (docs/THEORY.md#effects).

The theorems are about the nominal closed loop. :func:`review` decides per sample whether the
trajectory is still covered, and where it is not, replaces the claim by what still applies:

* Saturation: covered on the samples whose torque stayed inside the limits at every saved point
  (the closed loop is then the theorem's); on the others ``dS/dt`` gains ``s^T (tau_sat - tau)``,
  no rate is claimed and ``S`` non-increasing is checked instead.
* Switching: covered when the law's storage does not depend on which edges are on (checked at the
  saved states for every scheduled graph, e.g. Arcak, Prop. 1, whose edge terms cancel in
  ``dS/dt`` for any weight) and ``dS/dt`` matches the closed form; otherwise ``S`` jumps at a switch
  and only ``S`` non-increasing is checked.
* SampledData, MeasurementNoise, Delay, PacketLoss: never covered (the law sees held, noisy, old or
  missing values); ``S`` non-increasing at the saved points is checked, and the ultimate bound
  ``max S / S(0)`` over the last quarter of the run is reported (noise: ``S`` does not reach 0).
"""

from __future__ import annotations

import numpy as np

from ..controllers.base import NON_INCREASING
from .base import Saturation, Switching, find


def _saturated(net, traj, B: int) -> np.ndarray:
    sat = find(net.effects, Saturation)
    if sat is None:
        return np.zeros(B, bool)
    N, n = net.num_agents, net.dim
    tau = np.asarray(traj.tau, float).reshape((B, -1, N, n))
    lo = np.broadcast_to(np.asarray(sat.low, float), (N, n))
    hi = np.broadcast_to(np.asarray(sat.high, float), (N, n))
    tol = 1e-9 * np.maximum(np.abs(hi - lo), 1.0)
    with np.errstate(invalid="ignore"):
        hit = (tau <= lo + tol) | (tau >= hi - tol)
    hit = hit.reshape(B, -1).any(axis=1)
    mon = getattr(traj, "monitors", None) or {}
    if "saturated_steps" in mon:  # recorded at every step inside the rollout, between saved points too
        hit = hit | (np.asarray(mon["saturated_steps"]).reshape(B) > 0)
    return hit


def _graph_dependent_storage(net, traj, B: int, rtol: float) -> np.ndarray:
    """``(B,)``: the law's storage at the saved states changes with the scheduled edge weights."""
    import jax
    import jax.numpy as jnp

    from ..network import State
    from . import field

    sw = find(net.effects, Switching)
    q, v = (jnp.moveaxis(jnp.reshape(a, (B,) + a.shape[len(traj.batch_shape):]), 0, -1) for a in (traj.q, traj.v))
    zeta = None if traj.zeta is None else jnp.moveaxis(jnp.reshape(traj.zeta, (B,) + traj.zeta.shape[len(traj.batch_shape):]), 0, -1)

    @jax.jit
    def storages(net, t, q, v, zeta):
        def one(gate):
            def at(args):
                tt, qq, vv, zz = args
                lnet, x = field.storage_parts(net, tt, State(qq, vv, zz), gate)
                return lnet.controller.storage(lnet, tt, x.q, x.v, x.zeta)
            return jax.lax.map(at, (t, q, v, zeta))
        return jax.vmap(one)(sw.on)  # (S, T, B)

    Ss = np.asarray(storages(net, jnp.asarray(traj.t), q, v, zeta), float)
    ref = np.where(Ss[0, 0] > 0, Ss[0, 0], 1.0)
    with np.errstate(invalid="ignore"):
        return np.nanmax(np.abs(Ss - Ss[:1]), axis=(0, 1)) / ref > rtol


def review(net, traj, S, elapsed, ok, mismatch, rate_residual, rate_rtol, rtol, beta_paper, beta_tight, viol, viol_p,
           holds):
    """``(covered, beta_paper, beta_tight, viol, viol_p, holds, ultimate, notes)`` for the effects of
    ``net`` (module docstring); all arrays ``(B,)``."""
    B = S.shape[1]
    covered = np.ones(B, bool)
    notes = []
    carried = [e.name for e in net.effects if e.carried]
    if carried:
        covered[:] = False
        notes.append(f"{', '.join(carried)}: the law acts on held, noisy, old or missing values, which the theorems do "
                     "not cover; no rate is claimed; checked instead: S non-increasing at the saved points "
                     "(and the ultimate bound max S/S(0) over the last quarter, ultimate_storage).")
    sat = _saturated(net, traj, B)
    if find(net.effects, Saturation) is not None:
        if np.any(sat):
            notes.append(f"Saturation was active on {int(sat.sum())} of {B} samples: there dS/dt = closed form + "
                         "s^T (tau_sat - tau), no rate is claimed and S non-increasing is checked instead; the other "
                         "samples stayed inside the limits at the saved points and are certified as nominal.")
        else:
            notes.append("Saturation never acted at the saved points: the closed loop is the theorem's.")
        covered &= ~sat
    if find(net.effects, Switching) is not None:
        dep = _graph_dependent_storage(net, traj, B, rtol)
        resid = np.asarray(rate_residual) > rate_rtol
        if np.any(dep | resid):
            notes.append("Switching: the law's storage depends on the graph (it jumps at a switch) or dS/dt leaves the "
                         "closed form: the theorems hold between switches only; S non-increasing is checked instead.")
        else:
            notes.append("Switching: the storage and its closed-form rate do not depend on which edges are on, so the "
                         "theorem's bound holds across switches.")
        covered &= ~(dep | resid)
    off = ~covered
    nan = np.full(B, np.nan)
    beta_paper = np.where(off, nan, beta_paper)
    beta_tight = np.where(off, nan, beta_tight)
    from ..certificate_math import bound_violation

    inc = bound_violation(NON_INCREASING, elapsed, S, nan)
    viol = np.where(off, inc, viol)
    viol_p = np.where(off, inc, viol_p)
    with np.errstate(invalid="ignore"):
        holds = np.where(off, ok & (inc <= rtol) & (mismatch <= rtol), holds)
    T = S.shape[0]
    ref = np.where(S[0] > 0, S[0], 1.0)
    with np.errstate(invalid="ignore"):
        ultimate = np.nanmax(S[T - max(T // 4, 1):], axis=0) / ref
    return covered, beta_paper, beta_tight, viol, viol_p, holds.astype(bool), ultimate, notes
