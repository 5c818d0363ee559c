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
* ``lambda_max_M``: the largest ``lambda_max(M_i(q_i(t)))`` met at the saved points (over agents;
  exact: :func:`netpbc.certificate_math.mass_lambda` with ``exact=True``); ``lambda_bound_M`` the
  value the rate used (the largest over agents).
* ``measured_rate`` (1/s, a measurement): least-squares slope of ``-log(S(t)/S_ref)`` over the
  saved points where ``S(t)/S_ref > floor`` (``1e-20`` in float64, ``1e-8`` in float32: above
  round-off); ``S_ref = S(0)``, or 1 for a run that starts at the equilibrium
  (:func:`netpbc.certificate_math.storage_ref`). The same streaming fit as the sweep's column.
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
* ``holds``: :func:`netpbc.certificate_math.sample_verdict` (the same test as the sweep's
  ``certificate_holds``) and ``storage_mismatch <= rtol``; :attr:`Certificate.checked` says per
  sample what was tested (``S <= S(0) exp(-beta* t)`` or ``S non-increasing``).
* With effects (:mod:`netpbc.effects`): ``covered`` says per sample whether the theorem still
  applies (:func:`netpbc.effects.certificate.coverage`, from the effects' monitor folded over the
  saved points, the one the sweep runs at every step); where it does not, ``beta_*`` are NaN,
  ``max_violation`` and ``holds`` are those of "S non-increasing", and the notes say which effect
  voids what. ``ultimate_storage`` (``max S / S_ref`` over the last quarter of the run) is a
  measurement, not a bound; :attr:`Certificate.MEASUREMENTS` lists the fields that are.

The trajectory is checked first (:func:`check_trajectory`): one of another network's shapes
(agents, dofs, edge state, storage) is refused with a one-line ValueError before any JAX
transform; one of another network with the same shapes is not certified (``storage_mismatch``).

Cost: one jitted scan over the saved points (the accumulators of :mod:`netpbc.certificate_math`
and the effects' monitor; ``M`` solves are unrolled Cholesky factorisations, ``lambda_max(M)``
closed form for ``n <= 2``, ``eigvalsh`` above), then host numpy.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field
from functools import partial
from typing import ClassVar

import jax
import jax.numpy as jnp
import numpy as np

from . import certificate_math as cm
from ._checks import warn_float32_once
from .controllers.base import EXPONENTIAL, NON_INCREASING, agent_map, mass_bounds
from .effects import certificate as fxc
from .models.mass_bound import mass_upper_bound
from .network import Network, State
from .simulation import Status, Trajectory


MIN_SAVED_POINTS = 5  #: fewest saved points (t0 included) from which certify checks the bound
MAX_HOST_MASS = 50_000_000  #: kept for compatibility: ``lambda_max(M)`` is now taken inside the pass, no host copy

EXPONENTIAL_CLAIM = "S <= S(0) exp(-beta* t)"  #: what ``checked`` says of a sample certified with its rate
NON_INCREASING_CLAIM = "S non-increasing"  #: what ``checked`` says of a sample certified "S never increases"


@dataclass(frozen=True)
class Certificate:
    """Per-sample certificate arrays (shape = the trajectory's batch shape). See module docstring.

    Guarantees checked against the theorem: ``holds`` with ``checked`` (what was tested, per
    sample), ``max_violation``, ``rate_residual``, ``storage_mismatch``. Measurements (numbers
    read off the trajectory, claimed by no theorem; listed in :attr:`MEASUREMENTS`):
    ``measured_rate``, ``lambda_max_M``, ``min_decay_rate`` and, with effects,
    ``ultimate_storage`` (and ``tracking_error``, ``max |q - q_d|`` over the last quarter, when
    an effect replaces the plant: :class:`~netpbc.effects.ModelError`).
    """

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
    tracking_error: np.ndarray | None = None

    MEASUREMENTS: ClassVar[tuple[str, ...]] = ("measured_rate", "lambda_max_M", "min_decay_rate", "ultimate_storage",
                                               "tracking_error")

    @property
    def all_hold(self) -> bool:
        """Every sample's certificate holds."""
        return bool(np.all(self.holds))

    @property
    def checked(self) -> np.ndarray:
        """Per sample, what was checked: :data:`EXPONENTIAL_CLAIM` where the law's rate is claimed
        (an exponential guarantee, covered by the theorem), else :data:`NON_INCREASING_CLAIM`."""
        rate = self.guarantee == EXPONENTIAL
        cov = np.ones(np.shape(self.holds), bool) if self.covered is None else np.asarray(self.covered, bool)
        return np.where(cov & rate, EXPONENTIAL_CLAIM, NON_INCREASING_CLAIM)

    def summary(self) -> str:
        """A short multi-line text summary (worst case over samples): what was checked, how many
        samples hold it, and the measurements, named as such."""
        def f(x, worst=np.nanmin, fmt=".4g", where=None):  # "-" where there is no finite value
            x = np.asarray(x, dtype=float).ravel()
            if where is not None:
                x = x[np.asarray(where, bool).ravel()]
            x = x[~np.isnan(x)]
            return "-" if x.size == 0 else f"{worst(x):{fmt}}"

        checked = self.checked.ravel()
        rate = checked == EXPONENTIAL_CLAIM
        B, k = checked.size, int(np.sum(self.holds))
        if rate.all():
            what = EXPONENTIAL_CLAIM
        elif not rate.any():
            what = NON_INCREASING_CLAIM
        else:
            what = f"{EXPONENTIAL_CLAIM} on {int(rate.sum())} samples, {NON_INCREASING_CLAIM} on {B - int(rate.sum())}"
        # the residual is part of the test where the theorem covers the sample
        resid_checked = np.ones(B, bool) if self.covered is None else np.asarray(self.covered, bool).ravel()
        foreign = self.storage_mismatch is not None and np.any(~(np.asarray(self.storage_mismatch) <= self.rtol))
        lines = [
            f"certificate for {self.law} ({what}): {'holds' if self.all_hold else 'FAILS'} "
            f"({k} of {B} samples hold)" + ("; the trajectory's storage is not this network's (storage_mismatch)"
                                           if foreign else ""),
            f"  beta_paper    = {f(self.beta_paper)} 1/s",
            f"  beta_tight    = {f(self.beta_tight)} 1/s" + ("" if rate.any() else " (no rate claimed)"),
        ]
        viol = np.asarray(self.max_violation, dtype=float).ravel()
        rows = (  # (samples it applies to, name, values, what it is)
            (rate, "max violation ", viol, f"(relative to S(0), of {EXPONENTIAL_CLAIM}; <= {self.rtol:g} required)"),
            (~rate, "max increase  ", viol, f"(relative to S(0), of S between saved points; <= {self.rtol:g} required)"),
            (resid_checked, "dS/dt residual", self.rate_residual, f"(<= {self.rate_rtol:g} required)"),
            (~resid_checked, "dS/dt residual", self.rate_residual,
             f"on the {int((~resid_checked).sum())} samples no theorem covers (measured, not checked)"),
        )
        lines += [f"  {name}= {f(x, np.max, '.3g', mask)} {what}" for mask, name, x, what in rows if mask.any()]
        lines.append(f"  measured rate = {f(self.measured_rate)} 1/s (a measurement, slowest sample)")
        if self.ultimate_storage is not None:
            lines.append(f"  ultimate S/S(0) = {f(self.ultimate_storage, np.max, '.3g')} (a measurement: max over the "
                         "last quarter of the run, not a bound)")
        if self.tracking_error is not None:
            lines.append(f"  tracking error = {f(self.tracking_error, np.max, '.3g')} (a measurement: max |q - q_d| over "
                         "the last quarter of the run, the plant not the law's model)")
        lines += [f"  note: {n}" for n in self.notes]
        return "\n".join(lines)

    def __str__(self) -> str:
        return self.summary()


def _shape_error(what: str, got, want: str, hint: str = "") -> ValueError:
    return ValueError(f"traj.{what} has shape {tuple(got)}; this network's trajectory has {want}: "
                      f"{hint or 'certify a trajectory with the network that produced it'}.")


def check_trajectory(net: Network, traj: Trajectory) -> None:
    """Refuse, before any JAX transform, a ``traj`` that is not a trajectory of ``net``'s shapes
    (agents, dofs, edge state, storage, torques) or has too few saved points: a one-line
    ValueError naming the mismatch."""
    if not isinstance(net, Network):
        raise ValueError(f"net must be a netpbc.Network, got {type(net).__name__}.")
    if not isinstance(traj, Trajectory):
        raise ValueError(f"traj must be a netpbc.Trajectory (from netpbc.simulate), got {type(traj).__name__}.")
    t = np.shape(traj.t)
    if len(t) != 1:
        raise ValueError(f"traj.t has shape {tuple(t)}; expected (T,) saved times.")
    T = t[0]
    if T < MIN_SAVED_POINTS:
        raise ValueError(
            f"traj has {T} saved point(s) (t = {np.asarray(traj.t).round(6).tolist()}); certify needs at least "
            f"{MIN_SAVED_POINTS} to check the bound S(t) <= S(0) exp(-beta t) between t0 and the end: save more "
            "often (a smaller save_every or dt, or a longer t_final)."
        )
    batch = tuple(np.shape(traj.status))
    N, n, E = net.num_agents, net.dim, net.num_edges
    want = batch + (T, N, n)
    for name in ("q", "v", "tau"):
        got = np.shape(getattr(traj, name))
        if tuple(got) != want:
            raise _shape_error(name, got, f"(..., T, N, n) = {want} ({N} agents of {n} dofs, batch {batch}, {T} saved "
                                          "points)")
    got = np.shape(traj.storage)
    if tuple(got) != batch + (T,):
        raise _shape_error("storage", got, f"(..., T) = {batch + (T,)}")
    has_edge = net.controller.has_edge_state
    if has_edge and traj.zeta is None:
        raise ValueError(f"traj.zeta is None but {type(net.controller).__name__} has an edge state: certify a "
                         "trajectory with the network that produced it.")
    if not has_edge and traj.zeta is not None:
        raise ValueError(f"traj.zeta has shape {tuple(np.shape(traj.zeta))} but {type(net.controller).__name__} has no "
                         "edge state: certify a trajectory with the network that produced it.")
    if has_edge:
        rows = fxc.edge_state_rows(net)
        zw = batch + (T, rows, n)
        got = np.shape(traj.zeta)
        if tuple(got) != zw:
            what = f"{rows} = 2E edge-state copies" if rows != E else f"E = {E} edges"
            raise _shape_error("zeta", got, f"(..., T, rows, n) = {zw} ({what})")
    has_agent = net.controller.has_agent_state
    xi = getattr(traj, "xi", None)
    if has_agent != (xi is not None):
        have = "None" if xi is None else f"shape {tuple(np.shape(xi))}"
        raise ValueError(f"traj.xi is {have} but {type(net.controller).__name__} "
                         f"{'has' if has_agent else 'has no'} agent state: certify a trajectory with the network that produced it.")
    if has_agent and tuple(np.shape(xi))[:len(batch) + 2] != batch + (T, N):
        raise _shape_error("xi", np.shape(xi), f"(..., T, N, p) = {batch + (T, N)} + (p,)")


@partial(jax.jit, static_argnames=("rtol", "floor"))
def _scan(net: Network, t, q, v, zeta, tau, S, rtol: float, floor: float, xi=None):
    """One pass over the saved points (``(T, N, n, B)`` etc., ``S: (T, B)``): the shared
    accumulators of :mod:`netpbc.certificate_math` (``dS/dt`` by JVP against the law's closed
    form, the decay rate, the measured-rate fit), the effects' monitor, ``lambda_max(M)`` per
    agent (exact) and the storage mismatch ``max |S - S_net|``."""
    e = t - t[0]

    def at(k):
        x = State(q[k], v[k], None if zeta is None else zeta[k], None if xi is None else xi[k])
        dx, _ = net.vector_field(t[k], x)
        Sn, dSdt = jax.jvp(lambda tt, xx: net.storage(tt, xx), (t[k], x), (jnp.ones_like(t[k]), dx))
        lam = agent_map(net, lambda m, qq: cm.mass_lambda(m, qq, exact=True), x.q)  # (N, B)
        return x, dSdt, net.storage_rate(t[k], x), Sn, lam

    # the field, the storage and its JVP are traced and compiled once, in the scan's body: the
    # network's storage at t_0 (Sn0, the mismatch's scale) is the body's at k = 0, carried out
    x0 = State(q[0], v[0], None if zeta is None else zeta[0], None if xi is None else xi[0])
    c0 = (cm.accumulate_init(S[0]), cm.rate_fit_init(S[0]), fxc.monitor_init(net, t[0], x0, tau[0], S[0]),
          jnp.full((q.shape[1], q.shape[-1]), -jnp.inf, q.dtype), jnp.zeros_like(S[0]), jnp.zeros_like(S[0]))

    def step(c, k):
        acc, fit, mon, lmax, mism, Sn0 = c
        x, dSdt, closed, Sn, lam = at(k)
        acc = cm.accumulate_update(acc, k, e[k], S[k], dSdt, closed, rtol)
        fit = cm.rate_fit_update(fit, e[k], S[k], floor)
        mon = fxc.monitor_update(mon, net, t[k], x, tau[k])
        lmax = jnp.maximum(lmax, jnp.where(jnp.isfinite(lam), lam, -jnp.inf))
        Sn0 = jnp.where(k == 0, Sn, Sn0)
        return (acc, fit, mon, lmax, jnp.maximum(mism, jnp.abs(S[k] - Sn)), Sn0), None

    (acc, fit, mon, lmax, mism, Sn0), _ = jax.lax.scan(step, c0, jnp.arange(t.shape[0], dtype=jnp.int32))
    out = dict(cm.accumulate_final(acc))
    out.update(fxc.monitor_final(mon))
    out["measured_rate"] = cm.rate_fit_final(fit)
    out["lambda_agents"] = lmax
    out["storage_mismatch"] = mism / cm.storage_ref(Sn0)
    return out


def _to_internal(traj: Trajectory):
    """Trajectory fields ``(*batch, T, ...)`` to ``(T, ..., B)``."""
    batch = traj.batch_shape
    B = int(np.prod(batch)) if batch else 1

    def conv(x):
        if x is None:
            return None
        x = jnp.reshape(x, (B,) + x.shape[len(batch):])
        return jnp.moveaxis(x, 0, -1)

    return conv(traj.q), conv(traj.v), conv(traj.zeta), conv(traj.tau), conv(traj.storage), batch, B


def _to_internal_field(traj: Trajectory, x):
    """One trajectory field ``(*batch, T, ...)`` as ``(T, ..., B)`` (None stays None)."""
    if x is None:
        return None
    batch = traj.batch_shape
    B = int(np.prod(batch)) if batch else 1
    return jnp.moveaxis(jnp.reshape(x, (B,) + x.shape[len(batch):]), 0, -1)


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
            checked at the saved points only), or its shapes (agents, dofs, edge state, storage)
            are not those of a trajectory of ``net`` (:func:`check_trajectory`).

    Warns:
        PrecisionWarning: once per process, for a float32 trajectory.
    """
    check_trajectory(net, traj)
    q, v, zeta, tau, S, batch, B = _to_internal(traj)
    f64 = q.dtype == jnp.float64
    warn_float32_once(q.dtype, "certify")
    rtol = (1e-6 if f64 else 1e-4) if rtol is None else rtol
    rate_rtol = (1e-8 if f64 else 1e-3) if rate_rtol is None else rate_rtol
    floor = (1e-20 if f64 else 1e-8) if floor is None else floor
    law = net.controller
    guarantee = law.guarantee()
    t = jnp.asarray(traj.t, dtype=q.dtype)
    has_bound = mass_upper_bound(net.model, net.num_agents) is not None
    S = jnp.asarray(S, dtype=q.dtype)
    xi = _to_internal_field(traj, traj.xi)
    out = {k: np.asarray(a) for k, a in _scan(net, t, q, v, zeta, jnp.asarray(tau, q.dtype), S, float(rtol),
                                                float(floor), xi).items()}
    acc = {k: np.asarray(out[k], dtype=float) for k in ("min_decay_rate", "max_increase", "rate_residual")}
    S, tt = np.asarray(S, dtype=float), np.asarray(t - t[0], dtype=float)
    ok = np.asarray(traj.status).reshape(B) == Status.OK
    notes = []
    lam_obs = np.asarray(out["lambda_agents"], dtype=float).T  # (B, N)
    lam_obs = np.where(np.isfinite(lam_obs), lam_obs, np.nan)
    with np.errstate(invalid="ignore", divide="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        lam_max = np.nanmax(lam_obs, axis=1)
        rates = law.rates(net, lam_obs)
        lam_used = np.nanmax(mass_bounds(net, lam_obs), axis=1)
        saturated = np.asarray(out["saturated"], bool) | fxc.recorded_saturation(traj, B)  # between saved points too
        covered, fx_notes = fxc.coverage(net, saturated, out["storage_jump"], acc["rate_residual"], rtol, rate_rtol,
                                         fxc.formation_drift(net, q, zeta))
        v_ = cm.sample_verdict(guarantee, ok, covered, rates["beta_paper"], rates["beta_tight"], acc, rtol, rate_rtol)
        beta_paper, beta_tight = v_["beta_paper"], v_["beta_tight"]
        viol = cm.bound_violation(guarantee, tt, S, beta_tight)
        viol_p = cm.bound_violation(guarantee, tt, S, beta_paper)
        if covered is not None:
            inc = cm.bound_violation(NON_INCREASING, tt, S, np.nan)
            viol, viol_p = np.where(covered, viol, inc), np.where(covered, viol_p, inc)
        mismatch = np.asarray(out["storage_mismatch"], dtype=float)
    viol = np.where(np.isfinite(viol), viol, np.inf)
    mismatch = np.where(np.isfinite(mismatch), mismatch, np.inf)
    holds = v_["holds"] & (mismatch <= rtol)
    ultimate = None if covered is None else cm.ultimate_storage(S)
    tracking = fxc.tracking_error(net, t, q)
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
    if np.any(S[0] <= 0):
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
        measured_rate=shape(np.asarray(out["measured_rate"], dtype=float)),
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
        tracking_error=None if tracking is None else shape(tracking),
    )
