"""What a sweep measures: running metrics over every time point of a rollout.

A :class:`Metric` is ``init / update / finalize`` on :class:`Observation` objects (one time point
of every sample of a chunk, batch axis last); the built-in ones (:data:`DEFAULT_METRICS`) are
built by :func:`_builtin_metrics` from :mod:`netpbc.certificate_math` (the accumulators
:func:`netpbc.certify` runs over saved points) and :mod:`netpbc.sweeps.certificate` (their
streaming wrappers and the effects' monitor). Definitions of every column: :mod:`netpbc.sweeps`.

Imports (data flow): :mod:`~netpbc.sweeps.fields` -> :mod:`~netpbc.sweeps.certificate` -> this
module -> :mod:`~netpbc.sweeps.problem` -> :mod:`~netpbc.sweeps.chunk`.
"""

from __future__ import annotations

import dataclasses
import threading
from functools import cached_property, partial
from typing import Any, Callable

import jax
import jax.numpy as jnp

from .. import certificate_math as cm
from ..controllers.base import agent_map
from ..network import Network, State
from .certificate import _cert_final, _cert_init, _cert_update, _effects_final, _effects_init, _effects_update

SETTLING_BAND = 0.02  #: settling-time band, relative to max |q~(t0)|

DEFAULT_METRICS = (
    "final_error",
    "settling_time",
    "peak_torque",
    "effort",
    "storage_ratio",
    "measured_rate",
    "beta_paper",
    "beta_tight",
    "min_decay_rate",
    "rate_residual",
    "lambda_max_M",
    "certificate_holds",
)

#: columns computed on request only (``metrics=[*DEFAULT_METRICS, "covered"]``): ``covered`` (the
#: theorem still covers the sample under the network's effects; added by default with effects),
#: ``max_increase`` (``max_k [S(t_{k+1}) - S(t_k)] / S_ref``, certify's ``max_violation`` of a
#: non-increasing check) and ``lambda_bound_M`` (the ``lambda_max(M)`` the rate used, certify's field)
OPTIONAL_METRICS = ("covered", "max_increase", "lambda_bound_M")

class Observation:
    """One time point ``t_k`` of every sample of a chunk, as a metric sees it (batch axis last).

    Attributes:
        net: the network (inside a vmapped rollout: the network of this group of samples).
        k: step index (int32 scalar), ``t = t0 + k dt``.
        t: time (s).
        t0: initial time (s).
        dt: step (s).
        x: the :class:`~netpbc.State` (``q, v: (N, n, B)``, ``zeta: (E, n, B)`` or None).
        tau: the law's torque at ``(t, x)``, ``(N, n, B)``.

    Derived quantities are computed on first use (and shared by the metrics that use them).
    """

    def __init__(self, net: Network, k, t, t0, dt, x: State, tau):
        self.net, self.k, self.t, self.t0, self.dt, self.x, self.tau = net, k, t, t0, dt, x, tau

    @cached_property
    def qtilde(self) -> jax.Array:
        """``q - q_d(t)``, ``(N, n, B)``."""
        qd, _, _ = self.net.reference.derivatives(self.t, self.net.dim)
        return self.x.q - qd[:, None]

    @cached_property
    def error(self) -> jax.Array:
        """``max_{i,d} |q~|``, ``(B,)``."""
        e = jnp.abs(self.qtilde)
        return e.reshape(-1, e.shape[-1]).max(0)

    @cached_property
    def storage(self) -> jax.Array:
        """The law's storage function ``S``, ``(B,)``."""
        return self.net.storage(self.t, self.x)

    @cached_property
    def storage_dot(self) -> jax.Array:
        """``dS/dt`` along the closed loop, by JVP (as :func:`~netpbc.certify`), ``(B,)``."""
        net, t, x = self.net, self.t, self.x
        dx, _ = net.vector_field(t, x)
        return jax.jvp(lambda tt, xx: net.storage(tt, xx), (t, x), (jnp.ones_like(t), dx))[1]

    @cached_property
    def storage_rate(self) -> jax.Array:
        """The law's closed form of ``dS/dt`` (docs/THEORY.md, one section per law), ``(B,)``."""
        return self.net.storage_rate(self.t, self.x)

    @cached_property
    def lambda_agents(self) -> jax.Array:
        """``lambda_max(M_i(q_i))`` per agent (``n <= 2``: exact) or a rigorous upper bound of it
        (``n >= 3``: :func:`netpbc.certificate_math.mass_lambda` with ``exact=False``, no LAPACK
        call inside the rollout), ``(N, B)``."""
        return agent_map(self.net, lambda m, q: cm.mass_lambda(m, q, exact=False), self.x.q)

    @cached_property
    def lambda_max_M(self) -> jax.Array:
        """``max_i lambda_max(M_i(q_i))`` (as :attr:`lambda_agents`), ``(B,)``."""
        return self.lambda_agents.max(0)

    @cached_property
    def torque_sq(self) -> jax.Array:
        """``|tau|^2`` summed over agents and dofs, ``(B,)``."""
        return (self.tau * self.tau).reshape(-1, self.tau.shape[-1]).sum(0)

    @cached_property
    def torque_max(self) -> jax.Array:
        """``max_{i,d} |tau|``, ``(B,)``."""
        a = jnp.abs(self.tau)
        return a.reshape(-1, a.shape[-1]).max(0)

@dataclasses.dataclass(frozen=True, eq=False)
class Metric:
    """A running metric: ``init(obs_0) -> carry``, ``update(carry, obs_k) -> carry`` at every time
    point ``k = 0..K``, ``finalize(carry, obs_K) -> (B,) array`` (the column ``name``).

    All three are pure JAX functions of :class:`Observation` objects; the carry is a PyTree of
    ``(B,)`` arrays (the running quantities). Example, the time-average of ``max |q~|``::

        mean_err = Metric("mean_error", init=lambda o: jnp.zeros_like(o.error),
                          update=lambda c, o: c + o.error,
                          finalize=lambda c, o: c * o.dt / (o.t - o.t0 + o.dt))

    Use it with ``sweep(..., metrics=[*DEFAULT_METRICS, mean_err])`` (``from netpbc.sweeps import
    DEFAULT_METRICS, Metric``). A Dask cluster receives it by ``cloudpickle``: define it in your
    script or notebook (sent by value) or in a module that the workers can import.
    """

    name: str
    init: Callable[[Observation], Any]
    update: Callable[[Any, Observation], Any]
    finalize: Callable[[Any, Observation], Any]

def _neumaier(acc, x):
    s, c = acc
    t = s + x
    c = c + jnp.where(jnp.abs(s) >= jnp.abs(x), (s - t) + x, (x - t) + s)
    return t, c

def _settle_final(c, o):
    thr, last = c
    t_end = o.t0 + (last + 1).astype(o.t.dtype) * o.dt
    return jnp.where(last >= o.k, jnp.inf, t_end - o.t0)

def _effort_final(c, o):
    (s, comp), first = c
    return o.dt * ((s + comp) - 0.5 * (first + o.torque_sq))

def _rate_init(o):
    return cm.rate_fit_init(o.storage)

def _rate_update(c, o, floor):
    return cm.rate_fit_update(c, o.t - o.t0, o.storage, floor)

def _rate_final(c, o):
    return cm.rate_fit_final(c)

def _lam_update(c, o):
    return jnp.maximum(c, o.lambda_agents)

def _lam_final(c, o):
    """The largest over agents, and per agent (``_lambda_M<i>``: what the certified rates use, as
    in certify)."""
    return {"lambda_max_M": c.max(0), **{f"_lambda_M{i}": c[i] for i in range(c.shape[0])}}

def _builtin_metrics(rtol: float, floor: float) -> dict[str, Metric]:
    """The built-in accumulators (one object per tolerance pair, cached so jit reuses its trace)."""
    key = (float(rtol), float(floor))
    with _CACHE_LOCK:
        if key in _BUILTIN_CACHE:
            return _BUILTIN_CACHE[key]
    out = {
        "final_error": Metric("final_error", lambda o: (), lambda c, o: c, lambda c, o: o.error),
        "settling_time": Metric(
            "settling_time",
            lambda o: (SETTLING_BAND * o.error, jnp.full(o.error.shape, -1, jnp.int32)),
            lambda c, o: (c[0], jnp.where(o.error > c[0], o.k, c[1]).astype(jnp.int32)),
            _settle_final,
        ),
        "peak_torque": Metric(
            "peak_torque", lambda o: jnp.full_like(o.torque_max, -jnp.inf), lambda c, o: jnp.maximum(c, o.torque_max),
            lambda c, o: c,
        ),
        "effort": Metric(
            "effort",
            lambda o: ((jnp.zeros_like(o.torque_sq), jnp.zeros_like(o.torque_sq)), o.torque_sq),
            lambda c, o: (_neumaier(c[0], o.torque_sq), c[1]),
            _effort_final,
        ),
        "storage_ratio": Metric("storage_ratio", lambda o: o.storage, lambda c, o: c, lambda c, o: o.storage / c),
        "measured_rate": Metric("measured_rate", _rate_init, partial(_rate_update, floor=floor), _rate_final),
        "lambda_max_M": Metric(
            "lambda_max_M", lambda o: jnp.full_like(o.lambda_agents, -jnp.inf), _lam_update, _lam_final
        ),
        "certificate": Metric("certificate", _cert_init, partial(_cert_update, rtol=rtol), _cert_final),
        "effects": Metric("effects", _effects_init, _effects_update, _effects_final),
    }
    with _CACHE_LOCK:
        return _BUILTIN_CACHE.setdefault(key, out)

_BUILTIN_CACHE: dict = {}

_CACHE_LOCK = threading.Lock()

# which accumulators each requested column needs
_NEEDS = {
    "final_error": ("final_error",),
    "settling_time": ("settling_time",),
    "peak_torque": ("peak_torque",),
    "effort": ("effort",),
    "storage_ratio": ("storage_ratio",),
    "measured_rate": ("measured_rate",),
    "beta_paper": ("lambda_max_M",),
    "beta_tight": ("lambda_max_M",),
    "lambda_max_M": ("lambda_max_M",),
    "min_decay_rate": ("certificate",),
    "rate_residual": ("certificate",),
    "certificate_holds": ("certificate", "lambda_max_M"),
    "covered": ("certificate", "lambda_max_M"),
    "max_increase": ("certificate",),
    "lambda_bound_M": ("lambda_max_M",),
}

# with effects, what the certified rates and the verdict need besides (netpbc.effects.certificate)
_NEEDS_EFFECTS = ("certificate", "lambda_max_M", "effects")
_EFFECT_COLUMNS = ("beta_paper", "beta_tight", "certificate_holds", "covered")
