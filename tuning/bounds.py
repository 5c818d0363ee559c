"""Positive, bounded gains: the unconstrained parametrisation and the default bounds rule.

**Parametrisation.** Each tuned gain ``g`` (any shape: scalar, per agent, per edge, per dof) is
``g = exp(l(theta))`` elementwise, with ``theta`` unconstrained and ``l`` mapping onto the open
interval ``(log low, log high)``::

    no bounds        l = theta
    low only         l = a + softplus(theta - a)                       a = log low
    high only        l = b - softplus(b - theta)                       b = log high
    both             l = a + (b - a) * sigmoid(4 (theta - (a + b)/2) / (b - a))

so every iterate is positive and inside its bounds by construction (the result is also clipped
to ``[low, high]`` to absorb the last ulp of ``exp(log x)``, and to the smallest normal float
from below when there is no lower bound). Far from a bound ``l ~ theta``, so an optimiser step
of ``eta`` in ``theta`` changes the gain by about ``eta`` relatively.

**Default bounds: dt times the fastest closed-loop rate stays well inside RK4's region.**
RK4 is stable for ``|lambda dt| <= 2.785`` on the negative real axis (2.83 on the imaginary
axis); its local error grows like ``(lambda dt)^5 / 120``. The default upper bounds keep an
upper estimate ``rho`` of the fastest closed-loop rate at ``dt * rho <= margin = 0.5`` (18% of
the real-axis limit; local error ~3e-4 per step). ``rho`` adds the rates of the coupled
blocks (a Gershgorin-type upper estimate), with ``m = lambda_min(M)`` over the agents at
``q_d(0)`` and at the initial conditions and ``L1 = lambda_max`` of the unweighted Laplacian.
Each law gives its rule (:meth:`Controller.fastest_rate` and :meth:`Controller.gain_caps`, in its
own file; ``max`` of a matrix gain is its largest eigenvalue); the built-in ones::

    ArtificialSpring   rho = max Pi + max K / m + max K_zeta
                       Pi, K_zeta <= margin / (3 dt),     K <= margin m / (3 dt)
    SlotineLiSync,     rho = lambda_max(A) + max K / m,   lambda_max(A) <= max Pi + max Delta L1
    BacksteppingSync   Pi <= margin / (4 dt),  Delta <= margin / (4 dt L1),  K <= margin m / (2 dt)
    ArcakDiffusive     rho = max K / m + sqrt(max K_z L1 / m)
                       K <= margin m / (2 dt),  K_z <= m (margin / (2 dt))^2 / L1
    PassiveOutputSync  rho = Cor. 1's + max Gamma / m (the slope of Gamma tanh at 0)
                       Pi <= margin / (4 dt), Delta <= margin / (4 dt L1), K, Gamma <= margin m / (4 dt)

With an inertia-scaled damping gain ``K = netpbc.gains.InertiaScaled(k)`` (Cor. 1, Prop. 2, the
fifth law) the tuned value is ``k`` and its share of ``rho`` is ``max k``, not ``max K / m`` (the
``s`` block's eigenvalues are ``-k``: docs/THEORY.md, "Inertia-scaled gains"), so its cap is
``k <= margin / (2 dt)`` (``/ (4 dt)`` for the fifth law): at ``dt = 1e-3`` that is 250 1/s, where a
constant ``K`` on a 7-joint arm is capped near ``0.5 lambda_min(M) / (2 dt)``, below 1.

(the block eigenvalues: ``-Pi``, ``-K/m``, ``-K_zeta`` for Prop. 1; ``-A`` and ``-K/m`` for
Cor. 1; the roots of ``lambda^2 + (a + k) lambda + a k + a/m`` per eigenvalue ``a`` of ``A``
for Prop. 2, bounded by ``a + k/m``; a damped spring for Arcak.) Each gain's term is at most its
share, so ``dt * rho <= margin`` on the whole box. ``tests/test_tuning.py`` checks the rule
against :mod:`netpbc.stability`'s Jacobian eigenvalues. The estimate linearises at the
equilibrium (Coriolis terms vanish there); :func:`tuning.tune`'s dt/4 re-simulation is the
backstop for what it misses. No lower bound by default: positivity is the parametrisation's.
"""

from __future__ import annotations

import math
import warnings
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from netpbc.controllers.base import agent_map
from netpbc.network import Network

RATE_MARGIN = 0.5
RK4_REAL_LIMIT = 2.785293563405282


# ---------------------------------------------------------------------- problem constants
def mass_extremes(net: Network, q0: Any = None) -> tuple[float, float]:
    """``(min, max)`` eigenvalue of the agents' ``M_i(q)`` at ``q_d(0)`` and at every ``q0`` sample."""
    N, n = net.num_agents, net.dim
    qd = np.asarray(net.reference.derivatives(jnp.zeros((), jnp.result_type(float)), n)[0])
    pts = [np.broadcast_to(qd, (N, n))]
    if q0 is not None:
        pts += list(np.asarray(q0, dtype=float).reshape(-1, N, n))
    q = jnp.asarray(np.stack(pts, -1))  # (N, n, P)
    lam = agent_map(net, lambda m, qi: jnp.linalg.eigvalsh(m.mass(qi)), q)  # (N, n, P)
    lam = np.asarray(lam)
    return float(lam.min()), float(lam.max())


def laplacian_lmax(graph) -> float:
    """``lambda_max`` of the unweighted Laplacian ``B B^T`` (exact for N <= 2000, else ``2 max degree``)."""
    if graph.num_edges == 0:
        return 0.0
    if graph.num_agents <= 2000:
        B = np.asarray(graph.incidence(), dtype=float)
        return float(np.linalg.eigvalsh(B @ B.T)[-1])
    return float(2 * np.max(np.asarray(graph.degree())))


def _gmax(x) -> float:
    return float(np.max(np.asarray(x)))


def fastest_rate_estimate(net: Network, q0: Any = None) -> float:
    """The rule's upper estimate ``rho`` (1/s) of the fastest closed-loop rate (module docstring):
    the law's :meth:`~netpbc.controllers.Controller.fastest_rate`."""
    m, _ = mass_extremes(net, q0)
    return float(net.controller.fastest_rate(net, m, laplacian_lmax(net.graph)))


def default_upper(net: Network, dt: float, q0: Any = None, margin: float = RATE_MARGIN) -> dict[str, float]:
    """``{gain: high}`` of the default rule for every gain of the law (inf where the rule has none):
    the law's :meth:`~netpbc.controllers.Controller.gain_caps` at ``r = margin / dt``."""
    c = net.controller
    m, _ = mass_extremes(net, q0)
    caps = c.gain_caps(net, margin / float(dt), m, laplacian_lmax(net.graph))
    if not caps:
        warnings.warn(f"no default bounds rule for {type(c).__name__}: its gains are only kept positive.", stacklevel=3)
    return {k: float(caps.get(k, math.inf)) for k in c.node_gains + c.edge_gains}


# ---------------------------------------------------------------------- resolving bounds
def resolve_bounds(net: Network, params: tuple[str, ...], bounds: Any, dt: float, q0: Any = None,
                   margin: float = RATE_MARGIN) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """``{gain: (low, high)}`` arrays of the gain's shape, from the user's ``bounds`` and the default rule.

    ``bounds``: None (defaults), one ``(low, high)`` pair for every tuned gain, or
    ``{gain: (low, high)}``. ``low = None`` or 0: no lower bound; ``high = None``: the default rule;
    ``high = inf``: no upper bound. Each entry a number or an array broadcasting to the gain's shape.
    """
    defaults = default_upper(net, dt, q0, margin)
    gains = net.controller.gains
    if bounds is None:
        spec = {k: (None, None) for k in params}
    elif isinstance(bounds, dict):
        unknown = [k for k in bounds if k not in params]
        if unknown:
            raise ValueError(f"bounds names {unknown}, which are not tuned; tuned gains are {list(params)}.")
        spec = {k: bounds.get(k, (None, None)) for k in params}
    elif isinstance(bounds, (tuple, list)) and len(bounds) == 2:
        spec = {k: tuple(bounds) for k in params}
    else:
        raise ValueError(
            f"bounds must be None, a pair (low, high) or a dict {{gain: (low, high)}}, got {bounds!r}."
        )
    out = {}
    for k in params:
        pair = spec[k]
        if not (isinstance(pair, (tuple, list)) and len(pair) == 2):
            raise ValueError(f"bounds[{k!r}] must be a pair (low, high), got {pair!r}.")
        g0 = np.asarray(gains[k], dtype=float)
        lo_in, hi_in = pair
        try:
            lo = np.broadcast_to(np.asarray(0.0 if lo_in is None else lo_in, dtype=float), g0.shape).copy()
            hi = np.broadcast_to(np.asarray(defaults[k] if hi_in is None else hi_in, dtype=float), g0.shape).copy()
        except ValueError:
            raise ValueError(f"bounds[{k!r}] = {pair!r} does not broadcast to the gain's shape {g0.shape}.") from None
        if np.any(~np.isfinite(lo)) or np.any(lo < 0):
            raise ValueError(f"bounds[{k!r}]: low must be finite and >= 0 (0 or None: no lower bound), got {lo_in!r}.")
        if np.any(np.isnan(hi)) or np.any(hi <= lo):
            raise ValueError(f"bounds[{k!r}]: high must exceed low, got low={lo_in!r}, high={hi_in!r}.")
        outside = (g0 <= lo) | (g0 >= hi)
        if np.any(outside):
            i = np.unravel_index(int(np.argmax(outside)), g0.shape) if g0.ndim else ()
            rule = " (the default dt rule: dt * fastest rate <= %.2g)" % margin if hi_in is None else ""
            raise ValueError(
                f"{k}{list(i) if i else ''} = {g0[i]:g} starts outside its bounds ({lo[i]:g}, {hi[i]:g}){rule}; "
                f"start strictly inside, widen bounds[{k!r}], or use a smaller dt."
            )
        out[k] = (lo, hi)
    return out


# ---------------------------------------------------------------------- the map theta <-> gain
def _safe(a, finite, fill):
    return jnp.where(finite, a, fill)


def theta_to_gain(theta: jax.Array, low: jax.Array, high: jax.Array) -> jax.Array:
    """``g = clip(exp(l(theta)), low, high)`` elementwise (module docstring). Traceable."""
    has_lo = low > 0
    has_hi = jnp.isfinite(high)
    a = jnp.log(jnp.where(has_lo, low, 1.0))
    b = jnp.log(jnp.where(has_hi, high, 1.0))
    l_none = theta
    l_lo = a + jax.nn.softplus(theta - a)
    l_hi = b - jax.nn.softplus(b - theta)
    width = jnp.where(has_lo & has_hi, b - a, 1.0)
    l_both = a + width * jax.nn.sigmoid(4.0 * (theta - 0.5 * (a + b)) / width)
    ell = jnp.where(has_lo, jnp.where(has_hi, l_both, l_lo), jnp.where(has_hi, l_hi, l_none))
    info = jnp.finfo(theta.dtype)
    return jnp.clip(jnp.exp(ell), jnp.where(has_lo, low, info.tiny), jnp.minimum(high, info.max))


def gain_to_theta(g: np.ndarray, low: np.ndarray, high: np.ndarray) -> np.ndarray:
    """The inverse map (numpy, float64): ``theta`` with ``exp(l(theta)) = g`` for ``low < g < high``."""
    g, low, high = (np.asarray(x, dtype=float) for x in (g, low, high))
    ell = np.log(g)
    has_lo, has_hi = low > 0, np.isfinite(high)
    with np.errstate(divide="ignore", invalid="ignore"):
        a = np.log(np.where(has_lo, low, 1.0))
        b = np.log(np.where(has_hi, high, 1.0))
        inv_sp = lambda y: y + np.log(-np.expm1(-y))  # softplus^{-1}(y) = log(expm1(y)), stable  # noqa: E731
        t_lo = a + inv_sp(ell - a)
        t_hi = b - inv_sp(b - ell)
        width = np.where(has_lo & has_hi, b - a, 1.0)
        u = (ell - a) / width
        t_both = 0.5 * (a + b) + width / 4.0 * (np.log(u) - np.log1p(-u))
    return np.where(has_lo, np.where(has_hi, t_both, t_lo), np.where(has_hi, t_hi, ell))


def _softplus(x):
    return np.logaddexp(0.0, x)


def _sigmoid(x):
    return 0.5 * (1.0 + np.tanh(0.5 * x))


def theta_to_gain_np(theta: np.ndarray, low: np.ndarray, high: np.ndarray, dtype=np.float64) -> tuple[np.ndarray, np.ndarray]:
    """:func:`theta_to_gain` and its elementwise derivative ``d gain / d theta`` in numpy float64
    (deterministic, no XLA kernels); the gains are returned in ``dtype``."""
    th = np.asarray(theta, dtype=np.float64)
    low, high = np.asarray(low, dtype=np.float64), np.asarray(high, dtype=np.float64)
    has_lo, has_hi = low > 0, np.isfinite(high)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        a = np.log(np.where(has_lo, low, 1.0))
        b = np.log(np.where(has_hi, high, 1.0))
        width = np.where(has_lo & has_hi, b - a, 1.0)
        s_lo, s_hi = _sigmoid(th - a), _sigmoid(b - th)
        z = 4.0 * (th - 0.5 * (a + b)) / width
        s_both = _sigmoid(z)
        l_lo, d_lo = a + _softplus(th - a), s_lo
        l_hi, d_hi = b - _softplus(b - th), s_hi
        l_both, d_both = a + width * s_both, 4.0 * s_both * (1.0 - s_both)
    ell = np.where(has_lo, np.where(has_hi, l_both, l_lo), np.where(has_hi, l_hi, th))
    dell = np.where(has_lo, np.where(has_hi, d_both, d_lo), np.where(has_hi, d_hi, 1.0))
    info = np.finfo(np.dtype(dtype))
    with np.errstate(over="ignore"):
        g = np.minimum(np.exp(ell), np.finfo(np.float64).max)
    g_out = np.clip(g.astype(dtype), np.where(has_lo, low, info.tiny).astype(dtype),
                    np.minimum(high, info.max).astype(dtype))
    return g_out, np.minimum(g * dell, np.finfo(np.float64).max)
