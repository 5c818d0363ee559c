"""Storage-function certificates: what the paper's theorems promise, checked on a trajectory.

For each sample of a :class:`~netpbc.Trajectory`:

* ``beta_paper`` (1/s): the paper's rate ``k3/k2`` (Prop. 1 eq. 21, Prop. 2 eq. 38); NaN for
  Cor. 1 (the paper gives none) and Arcak (asymptotic only).
* ``beta_tight`` (1/s): the tight rate from the same storage function, docs/THEORY.md#tight-rates-per-agent-and-per-edge:
  ``2 lmin(P^-1 Q)`` blockwise; Cor. 1: ``2 lmin(K)/lmax(M)``. ``lmax(M)`` is the largest
  ``lambda_max(M_i(q_i(t)))`` met along this sample's trajectory.
* ``measured_rate`` (1/s): least-squares slope of ``-log S(t)`` over the saved points where
  ``S(t)/S(0) > floor`` (``1e-20`` in float64, ``1e-8`` in float32: above round-off).
* ``max_violation``: ``max_t [S(t) - S(0) exp(-beta_tight t)] / S(0)`` (<= 0 when the bound
  holds; ``max_violation_paper`` likewise with ``beta_paper``); for Arcak the largest relative
  increase ``max_t [S(t_{j+1}) - S(t_j)] / S(0)``.
* ``rate_residual``: ``max_t |dS/dt - closed form| / max_t |closed form|`` where ``dS/dt`` is
  the exact derivative of ``S`` along the simulated vector field (a JVP), and the closed form
  is the law's ``storage_rate`` (docs/THEORY.md#certificates; e.g. ``-q~^T Pi^2 q~ - s^T K s - |grad P|^2``). It tests the theorem's
  algebra (skew-symmetry of ``Mdot - 2C`` included) at every saved state.
* ``storage_mismatch``: ``max_t |traj.storage - S(x(t))| / S(x(0))`` with ``S`` the law's storage
  of *this* network at the saved states: the bound is only about ``net``'s storage when the
  trajectory's stored ``S`` is it (a trajectory of another network, or an edited one, is caught).
* ``holds``: the sample finished, ``max_violation <= rtol``, ``rate_residual <= rate_rtol`` and
  ``storage_mismatch <= rtol``.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field

import jax
import jax.numpy as jnp
import numpy as np

from .controllers.base import agent_map
from .network import Network, State
from .simulation import Status, Trajectory


@dataclass(frozen=True)
class Certificate:
    """Per-sample certificate arrays (shape = the trajectory's batch shape). See module docstring."""

    law: str
    beta_paper: np.ndarray
    beta_tight: np.ndarray
    measured_rate: np.ndarray
    max_violation: np.ndarray
    max_violation_paper: np.ndarray
    rate_residual: np.ndarray
    lambda_max_M: np.ndarray
    holds: np.ndarray
    rtol: float
    rate_rtol: float
    notes: tuple[str, ...] = field(default=())
    storage_mismatch: np.ndarray | None = None

    @property
    def all_hold(self) -> bool:
        """Every sample's certificate holds."""
        return bool(np.all(self.holds))

    def summary(self) -> str:
        """A short multi-line text summary (worst case over samples)."""
        f = lambda x: "n/a" if np.all(np.isnan(x)) else f"{np.nanmin(x):.4g}"  # noqa: E731
        lines = [
            f"certificate for {self.law}: {'holds' if self.all_hold else 'FAILS'} "
            f"({int(np.sum(self.holds))}/{np.size(self.holds)} samples)",
            f"  beta_paper    = {f(self.beta_paper)} 1/s",
            f"  beta_tight    = {f(self.beta_tight)} 1/s",
            f"  measured rate = {f(self.measured_rate)} 1/s (slowest sample)",
            f"  max violation = {np.nanmax(self.max_violation):.3g} (relative to S(0); <= {self.rtol:g} required)",
            f"  dS/dt residual= {np.nanmax(self.rate_residual):.3g} (<= {self.rate_rtol:g} required)",
        ]
        lines += [f"  note: {n}" for n in self.notes]
        return "\n".join(lines)

    def __str__(self) -> str:
        return self.summary()


@jax.jit
def _along(net: Network, t, q, v, zeta):
    """At saved states (``(T, N, n, B)`` etc.): ``dS/dt`` by JVP, the closed form, ``lmax(M)``."""

    def one(t, q, v, zeta):
        x = State(q, v, zeta)
        dx, _ = net.vector_field(t, x)
        dSdt = jax.jvp(lambda tt, xx: net.storage(tt, xx), (t, x), (jnp.ones_like(t), dx))[1]
        closed = net.storage_rate(t, x)
        lam = agent_map(net, lambda m, qi: jnp.linalg.eigvalsh(m.mass(qi))[-1], q)  # (N, B)
        return dSdt, closed, lam.max(0), net.storage(t, x)

    return jax.vmap(one)(t, q, v, zeta)


def _to_internal(traj: Trajectory):
    """Trajectory fields ``(*batch, T, ...)`` to ``(T, ..., B)``."""
    batch = traj.batch_shape
    B = int(np.prod(batch)) if batch else 1

    def conv(x):
        if x is None:
            return None
        x = jnp.reshape(x, (B,) + x.shape[len(batch):])
        return jnp.moveaxis(x, 0, -1)

    return conv(traj.q), conv(traj.v), conv(traj.zeta), conv(traj.storage), batch, B


def _decay_rate(t: np.ndarray, rel: np.ndarray, floor: float) -> np.ndarray:
    """Least-squares slope of ``-log rel`` against ``t`` per column, over entries above ``floor``."""
    w = (np.isfinite(rel) & (rel > floor)).astype(float)
    y = np.log(np.where(w > 0, rel, 1.0))
    x = t[:, None]
    sw, sx, sy = w.sum(0), (w * x).sum(0), (w * y).sum(0)
    sxx, sxy = (w * x * x).sum(0), (w * x * y).sum(0)
    den = sxx - sx * sx / np.maximum(sw, 1)
    slope = (sxy - sx * sy / np.maximum(sw, 1)) / np.where(den > 0, den, np.nan)
    return np.where(sw >= 2, -slope, np.nan)


def certify(net: Network, traj: Trajectory, rtol: float | None = None, rate_rtol: float | None = None,
            floor: float | None = None) -> Certificate:
    """Check the law's storage-function guarantee along a simulated trajectory.

    Args:
        net: the network that produced ``traj`` (concrete gains).
        traj: from :func:`~netpbc.simulate`.
        rtol: allowed ``max_violation`` (default ``1e-6`` in float64, ``1e-4`` in float32).
        rate_rtol: allowed ``rate_residual`` (default ``1e-8`` in float64, ``1e-3`` in float32).
        floor: smallest ``S(t)/S(0)`` used to fit ``measured_rate``.

    Returns:
        A :class:`Certificate` with one entry per sample.
    """
    q, v, zeta, S, batch, B = _to_internal(traj)
    f64 = q.dtype == jnp.float64
    rtol = (1e-6 if f64 else 1e-4) if rtol is None else rtol
    rate_rtol = (1e-8 if f64 else 1e-3) if rate_rtol is None else rate_rtol
    floor = (1e-20 if f64 else 1e-8) if floor is None else floor
    t = jnp.asarray(traj.t)
    dSdt, closed, lam, S_net = (np.asarray(a, dtype=float) for a in _along(net, t, q, v, zeta))  # (T, B)
    S = np.asarray(S, dtype=float)  # (T, B)
    tt = np.asarray(t, dtype=float)
    ok = np.asarray(traj.status).reshape(B) == Status.OK
    with np.errstate(invalid="ignore", divide="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        lam_max = np.nanmax(np.where(np.isfinite(lam), lam, np.nan), axis=0)
        lam_max = np.where(np.isfinite(lam_max), lam_max, np.nan)
        rates = net.controller.rates(net, lam_max)
        beta_paper = np.broadcast_to(np.asarray(rates["beta_paper"], dtype=float), (B,))
        beta_tight = np.broadcast_to(np.asarray(rates["beta_tight"], dtype=float), (B,))
        S0 = S[0]
        rel = S / S0
        notes = []
        if net.controller.name == "arcak":
            viol = np.nanmax(np.diff(S, axis=0), axis=0) / S0 if S.shape[0] > 1 else np.zeros(B)
            viol_p = viol
            notes.append("Arcak's law has no exponential rate: the certificate is that S never increases.")
        else:
            viol = np.nanmax(rel - np.exp(-beta_tight[None] * (tt - tt[0])[:, None]), axis=0)
            viol_p = np.nanmax(rel - np.exp(-beta_paper[None] * (tt - tt[0])[:, None]), axis=0)
        measured = _decay_rate(tt - tt[0], rel, floor)
        scale = np.nanmax(np.abs(closed), axis=0)
        resid = np.nanmax(np.abs(dSdt - closed), axis=0) / np.where(scale > 0, scale, 1.0)
        mismatch = np.nanmax(np.abs(S - S_net), axis=0) / np.where(S_net[0] > 0, S_net[0], 1.0)
    viol = np.where(np.isfinite(viol), viol, np.inf)
    mismatch = np.where(np.isfinite(mismatch), mismatch, np.inf)
    holds = ok & (viol <= rtol) & (resid <= rate_rtol) & (mismatch <= rtol) & (S0 > 0)
    if np.any(ok & (mismatch > rtol)):
        notes.append("the trajectory's storage is not this network's S at its states (another network's "
                     "trajectory, or an edited one): not certified.")
    if np.any(S0 <= 0):
        notes.append("some samples start at S(0) = 0 (already at the equilibrium): nothing to certify.")
    shape = lambda a: np.asarray(a).reshape(batch)  # noqa: E731
    return Certificate(
        law=type(net.controller).__name__,
        beta_paper=shape(beta_paper),
        beta_tight=shape(beta_tight),
        measured_rate=shape(measured),
        max_violation=shape(viol),
        max_violation_paper=shape(viol_p),
        rate_residual=shape(resid),
        lambda_max_M=shape(lam_max),
        holds=shape(holds),
        rtol=rtol,
        rate_rtol=rate_rtol,
        notes=tuple(notes),
        storage_mismatch=shape(mismatch),
    )
