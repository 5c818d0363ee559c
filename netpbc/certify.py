"""Storage-function certificates: what the paper's theorems promise, checked on a trajectory.

For each sample of a :class:`~netpbc.Trajectory` (docs/THEORY.md, "Certificates and tight rates"):

* ``beta_paper`` (1/s): the paper's rate ``k3/k2`` (Prop. 1 eq. 21, Prop. 2 eq. 38); NaN for
  Cor. 1 (the paper gives none) and for laws whose guarantee is "S non-increasing" (Arcak, a
  custom edge potential).
* ``beta_tight`` (1/s): the tight rate from the same storage function, taken per agent and per
  edge (e.g. Cor. 1: ``min_i 2 lmin(K_i + D_i) / lmax(M_i)``, ``D_i`` the joint damping), from
  :meth:`Controller.rates`. ``lmax(M_i)`` is the model's rigorous bound over every ``q``
  (:meth:`Model.mass_upper_bound`: point masses, pendulums, the two-link arm, MuJoCo trees) so
  the rate holds along the whole trajectory; a model without one (``from_lagrangian``) uses the
  largest value at the saved points, and the certificate notes it.
* ``lambda_max_M``: the largest ``lambda_max(M_i(q_i(t)))`` met at the saved points (over agents);
  ``lambda_bound_M`` the value the rate used (the largest over agents).
* ``measured_rate`` (1/s): least-squares slope of ``-log S(t)`` over the saved points where
  ``S(t)/S(0) > floor`` (``1e-20`` in float64, ``1e-8`` in float32: above round-off).
* ``max_violation``: ``max_t [S(t) - S(0) exp(-beta_tight t)] / S(0)`` (<= 0 when the bound holds;
  ``max_violation_paper`` likewise with ``beta_paper``); for a "non-increasing" guarantee the
  largest relative increase ``max_t [S(t_{j+1}) - S(t_j)] / S(0)``. A run that starts at the
  equilibrium (``S(0) = 0``) is measured in absolute terms (``S`` itself).
* ``rate_residual``: ``max_t |dS/dt - closed form| / max_t |closed form|`` where ``dS/dt`` is
  the exact derivative of ``S`` along the simulated vector field (a JVP), and the closed form
  is the law's (e.g. ``-q~^T Pi^2 q~ - s^T K s - |grad P|^2``). It tests the theorem's algebra
  (skew-symmetry of ``Mdot - 2C`` included) at every saved state.
* ``storage_mismatch``: ``max_t |traj.storage - S(x(t))| / S(x(0))`` with ``S`` the law's storage
  of *this* network at the saved states (a trajectory of another network is caught).
* ``holds``: :func:`netpbc.certificate_math.verdict` (the same test as the sweep's
  ``certificate_holds``) and ``storage_mismatch <= rtol``.
* With effects (:mod:`netpbc.effects`): ``covered`` says per sample whether the theorem still
  applies (:mod:`netpbc.effects.certificate`); where it does not, ``beta_*`` are NaN,
  ``max_violation`` and ``holds`` are those of "S non-increasing", ``ultimate_storage`` is
  ``max S / S(0)`` over the last quarter of the run, and the notes say which effect voids what.

Cost: one jitted pass over the saved points (``lax.map``, no batched LAPACK: ``M`` solves are
unrolled Cholesky factorisations, and eigenvalues of ``M`` at saved points, needed only without a
model bound, are taken on the host), then host numpy.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from . import certificate_math as cm
from ._checks import warn_float32_once
from .controllers.base import EXPONENTIAL, agent_map, mass_bounds
from .models.base import lambda_max_upper
from .models.mass_bound import mass_upper_bound
from .network import Network, State
from .simulation import Status, Trajectory


MIN_SAVED_POINTS = 5  #: fewest saved points (t0 included) from which certify checks the bound
MAX_HOST_MASS = 50_000_000  #: most entries of M at saved points copied to the host when a bound exists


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
    guarantee: str = EXPONENTIAL
    min_decay_rate: np.ndarray | None = None
    lambda_bound_M: np.ndarray | None = None
    covered: np.ndarray | None = None
    ultimate_storage: np.ndarray | None = None

    @property
    def all_hold(self) -> bool:
        """Every sample's certificate holds."""
        return bool(np.all(self.holds))

    def summary(self) -> str:
        """A short multi-line text summary (worst case over samples)."""
        def f(x, worst=np.nanmin, fmt=".4g"):  # "-" where there is no finite value, as in netpbc paper's table
            x = np.asarray(x, dtype=float)
            x = x[~np.isnan(x)]
            return "-" if x.size == 0 else f"{worst(x):{fmt}}"

        what = "S <= S(0) exp(-beta* t)" if self.guarantee == EXPONENTIAL else "S non-increasing"
        lines = [
            f"certificate for {self.law} ({what}): {'holds' if self.all_hold else 'FAILS'} "
            f"({int(np.sum(self.holds))}/{np.size(self.holds)} samples)",
            f"  beta_paper    = {f(self.beta_paper)} 1/s",
            f"  beta_tight    = {f(self.beta_tight)} 1/s",
            f"  measured rate = {f(self.measured_rate)} 1/s (slowest sample)",
            f"  max violation = {f(self.max_violation, np.max, '.3g')} (relative to S(0); <= {self.rtol:g} required)",
            f"  dS/dt residual= {f(self.rate_residual, np.max, '.3g')} (<= {self.rate_rtol:g} required)",
        ]
        lines += [f"  note: {n}" for n in self.notes]
        return "\n".join(lines)

    def __str__(self) -> str:
        return self.summary()


def _mass_lambda(m, q):
    """``lambda_max(M(q))`` exactly in jnp for ``n <= 2``; the matrix itself (flattened) above."""
    M = m.mass(q)
    return lambda_max_upper(M)[None] if M.shape[-1] <= 2 else M.reshape(-1)


@partial(jax.jit, static_argnames=("want_mass",))
def _along(net: Network, t, q, v, zeta, want_mass: bool):
    """At saved states (``(T, N, n, B)`` etc.), one saved point per loop step: ``dS/dt`` by JVP,
    the law's closed form, ``S``, and (``want_mass``) ``lambda_max(M)`` or ``M`` per agent."""

    def one(args):
        t, q, v, zeta = args
        x = State(q, v, zeta)
        dx, _ = net.vector_field(t, x)
        dSdt = jax.jvp(lambda tt, xx: net.storage(tt, xx), (t, x), (jnp.ones_like(t), dx))[1]
        closed = net.storage_rate(t, x)
        mass = agent_map(net, _mass_lambda, q) if want_mass else jnp.zeros((0,), q.dtype)  # (N, k, B)
        return dSdt, closed, net.storage(t, x), mass

    return jax.lax.map(one, (t, q, v, zeta))


@partial(jax.jit, static_argnames=("rtol",))
def _accumulate(elapsed, S, dSdt, closed, rtol: float):
    """:mod:`netpbc.certificate_math`'s accumulator over the saved points (``(T, B)`` arrays)."""

    def step(c, xs):
        k, e, s, d, cl = xs
        return cm.accumulate_update(c, k, e, s, d, cl, rtol), None

    ks = jnp.arange(S.shape[0], dtype=jnp.int32)
    c, _ = jax.lax.scan(step, cm.accumulate_init(S[0]), (ks, elapsed, S, dSdt, closed))
    return cm.accumulate_final(c)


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


def _observed_lambda(mass: np.ndarray, n: int) -> np.ndarray:
    """``(B, N)``: the largest ``lambda_max(M_i)`` over the saved points, from ``_along``'s output
    ``(T, N, k, B)`` (``k = 1``: the eigenvalue; ``k = n^2``: the matrix, eigenvalues on the host)."""
    T, N, k, B = mass.shape
    if k == 1:
        lam = mass[:, :, 0, :]
    else:
        M = np.moveaxis(mass, 2, -1).reshape(T, N, B, n, n)
        lam = np.linalg.eigvalsh(0.5 * (M + np.swapaxes(M, -1, -2)))[..., -1]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        lam = np.nanmax(np.where(np.isfinite(lam), lam, np.nan), axis=0)  # (N, B)
    return lam.T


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

    Raises:
        ValueError: ``traj`` has fewer than :data:`MIN_SAVED_POINTS` saved points (the bound is
            checked at the saved points only).

    Warns:
        PrecisionWarning: once per process, for a float32 trajectory.
    """
    T = int(np.shape(traj.t)[0])
    if T < MIN_SAVED_POINTS:
        raise ValueError(
            f"traj has {T} saved point(s) (t = {np.asarray(traj.t).round(6).tolist()}); certify needs at least "
            f"{MIN_SAVED_POINTS} to check the bound S(t) <= S(0) exp(-beta t) between t0 and the end: save more "
            "often (a smaller save_every or dt, or a longer t_final)."
        )
    q, v, zeta, S, batch, B = _to_internal(traj)
    f64 = q.dtype == jnp.float64
    warn_float32_once(q.dtype, "certify")
    rtol = (1e-6 if f64 else 1e-4) if rtol is None else rtol
    rate_rtol = (1e-8 if f64 else 1e-3) if rate_rtol is None else rate_rtol
    floor = (1e-20 if f64 else 1e-8) if floor is None else floor
    law = net.controller
    guarantee = law.guarantee()
    t = jnp.asarray(traj.t)
    has_bound = mass_upper_bound(net.model, net.num_agents) is not None
    T, n = t.shape[0], net.dim
    # M at the saved points: its eigenvalue in jnp for n <= 2; above, the matrices go to the host
    # (skipped for very long runs when the model's bound makes them unnecessary)
    want_mass = n <= 2 or not has_bound or T * net.num_agents * n * n * B <= MAX_HOST_MASS
    dSdt, closed, S_net, mass = _along(net, t, q, v, zeta, want_mass=want_mass)
    S = jnp.asarray(S, dtype=dSdt.dtype)
    elapsed = t - t[0]
    acc = {k: np.asarray(a, dtype=float) for k, a in _accumulate(elapsed, S, dSdt, closed, float(rtol)).items()}
    S, S_net, tt = np.asarray(S, dtype=float), np.asarray(S_net, dtype=float), np.asarray(elapsed, dtype=float)
    ok = np.asarray(traj.status).reshape(B) == Status.OK
    notes = []
    if want_mass:
        lam_obs = _observed_lambda(np.asarray(mass, dtype=float), n)  # (B, N)
    else:
        lam_obs = np.full((B, net.num_agents), np.nan)
        notes.append("lambda_max_M at the saved points not computed (a long run; the rate uses the model's bound).")
    with np.errstate(invalid="ignore", divide="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        lam_max = np.nanmax(lam_obs, axis=1)
        rates = law.rates(net, lam_obs)
        beta_paper = np.broadcast_to(np.asarray(rates["beta_paper"], dtype=float), (B,))
        beta_tight = np.broadcast_to(np.asarray(rates["beta_tight"], dtype=float), (B,))
        lam_used = np.nanmax(mass_bounds(net, lam_obs), axis=1)
        viol = cm.bound_violation(guarantee, tt, S, beta_tight)
        viol_p = cm.bound_violation(guarantee, tt, S, beta_paper)
        S0 = S[0]
        ref = np.where(S0 > 0, S0, 1.0)
        measured = _decay_rate(tt, S / ref, floor)
        mismatch = np.nanmax(np.abs(S - S_net), axis=0) / np.where(S_net[0] > 0, S_net[0], 1.0)
    viol = np.where(np.isfinite(viol), viol, np.inf)
    mismatch = np.where(np.isfinite(mismatch), mismatch, np.inf)
    holds = cm.verdict(guarantee, ok, beta_tight, acc["min_decay_rate"], acc["max_increase"], acc["rate_residual"],
                       rtol, rate_rtol) & (mismatch <= rtol)
    covered = ultimate = None
    if net.effects:  # where an effect voids the theorem: no rate, and what still applies (netpbc.effects)
        from .effects.certificate import review

        covered, beta_paper, beta_tight, viol, viol_p, holds, ultimate, fx_notes = review(
            net, traj, S, tt, ok, mismatch, acc["rate_residual"], rate_rtol, rtol, beta_paper, beta_tight, viol,
            viol_p, holds)
        notes += fx_notes
    if guarantee != EXPONENTIAL:
        notes.append(f"{type(law).__name__} certifies no exponential rate: the certificate is that S never increases.")
    elif not has_bound:
        notes.append(f"{type(net.model).__name__} gives no bound of lambda_max(M) over all q: beta_tight uses the "
                     "largest value at the saved points (save more often for a safer rate).")
    if not law.has_closed_form_rate():
        notes.append(f"{type(law).__name__} has no closed-form dS/dt: rate_residual compares the JVP with itself.")
    if np.any(ok & (mismatch > rtol)):
        notes.append("the trajectory's storage is not this network's S at its states (another network's "
                     "trajectory, or an edited one): not certified.")
    if np.any(S0 <= 0):
        notes.append("some samples start at the equilibrium (S(0) = 0): they hold when S stays below rtol (absolute).")
    bad = ok & ~holds & (mismatch <= rtol) & (True if covered is None else covered)
    if np.any(bad & (acc["rate_residual"] > rate_rtol)):
        notes.append("dS/dt differs from the law's closed form: the closed loop is not the theorem's (a passive or "
                     "unmodelled force, or a law whose storage_rate is wrong).")
    elif np.any(bad):
        notes.append("S decays slower than the certified rate on some samples (integration error: try a smaller dt).")
    if np.any(~ok):
        notes.append("some samples did not finish (diverged or non-finite): not certified.")
    shape = lambda a: np.asarray(a).reshape(batch)  # noqa: E731
    return Certificate(
        law=type(law).__name__,
        beta_paper=shape(beta_paper),
        beta_tight=shape(beta_tight),
        measured_rate=shape(measured),
        max_violation=shape(viol),
        max_violation_paper=shape(viol_p),
        rate_residual=shape(acc["rate_residual"]),
        lambda_max_M=shape(lam_max),
        holds=shape(holds),
        rtol=rtol,
        rate_rtol=rate_rtol,
        notes=tuple(notes),
        storage_mismatch=shape(mismatch),
        guarantee=guarantee,
        min_decay_rate=shape(acc["min_decay_rate"]),
        lambda_bound_M=shape(lam_used),
        covered=None if covered is None else shape(covered),
        ultimate_storage=None if ultimate is None else shape(ultimate),
    )

