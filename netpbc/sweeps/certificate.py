"""The sweep's certificate: streaming rate/violation accumulators and the per-sample verdict.

``_cert_init / _cert_update / _cert_final`` accumulate, at every time point, the smallest
measured decay rate ``-log(S/S0)/(t - t0)``, the largest step increase of ``S`` and the residual
of the law's closed-form ``dS/dt`` (as :func:`netpbc.certify` does on a saved trajectory);
:func:`_host_metrics` turns them and ``lambda_max(M)`` into the certified rates
(``controller.rates``) and ``certificate_holds`` on the host. Theory: docs/THEORY.md,
"Certificates and tight rates".
"""

from __future__ import annotations

import warnings
from typing import TYPE_CHECKING

import jax.numpy as jnp
import numpy as np

from ..simulation import Status

if TYPE_CHECKING:
    from .problem import _Problem

def _cert_init(o):
    S0 = o.storage
    z = jnp.zeros_like(S0)
    return S0, jnp.full_like(S0, jnp.inf), S0, jnp.full_like(S0, -jnp.inf), z, z

def _cert_update(c, o, rtol):
    S0, rmin, prev, maxinc, maxres, maxcl = c
    S = o.storage
    rel = S / S0
    elapsed = o.t - o.t0
    valid = (o.k >= 1) & jnp.isfinite(rel) & (rel > rtol)
    r = -jnp.log(jnp.where(valid, rel, 1.0)) / jnp.where(o.k >= 1, elapsed, 1.0)
    rmin = jnp.minimum(rmin, jnp.where(valid, r, jnp.inf))
    maxinc = jnp.where(o.k >= 1, jnp.maximum(maxinc, S - prev), maxinc)
    closed = o.storage_rate
    maxres = jnp.maximum(maxres, jnp.abs(o.storage_dot - closed))
    maxcl = jnp.maximum(maxcl, jnp.abs(closed))
    return S0, rmin, S, maxinc, maxres, maxcl

def _cert_final(c, o):
    S0, rmin, _, maxinc, maxres, maxcl = c
    return {
        "min_decay_rate": rmin,
        "_max_increase": maxinc / S0,
        "rate_residual": maxres / jnp.where(maxcl > 0, maxcl, 1.0),
        "_S0": S0,
    }

def _host_metrics(problem: _Problem, values: dict, status: np.ndarray, outs: dict) -> None:
    """The certified rates (``controller.rates``, host numpy, per distinct network) and the verdict."""
    from .problem import _replace_fields

    cols = set(problem.columns)
    if not cols & {"beta_paper", "beta_tight", "certificate_holds"}:
        return
    net = problem.net
    lam = np.asarray(outs["lambda_max_M"], dtype=float)
    b = lam.shape[0]
    beta_p, beta_t = np.full(b, np.nan), np.full(b, np.nan)
    net_keys = {k: kv for k, kv in problem.kinds.items() if kv[0] != "initial"}
    if net_keys:
        rows = np.concatenate([np.asarray(values[k], dtype=float).reshape(b, -1) for k in net_keys], axis=1)
        _, first, inverse = np.unique(rows, axis=0, return_index=True, return_inverse=True)
        groups = [(np.flatnonzero(inverse.ravel() == g), int(i)) for g, i in enumerate(first)]
    else:
        groups = [(np.arange(b), None)]
    with np.errstate(all="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        for idx, row in groups:
            net_g = net if row is None else _replace_fields(net, net_keys, {k: np.asarray(values[k])[row] for k in net_keys})
            rates = net_g.controller.rates(net_g, lam[idx])
            beta_p[idx] = np.broadcast_to(np.asarray(rates["beta_paper"], dtype=float), idx.shape)
            beta_t[idx] = np.broadcast_to(np.asarray(rates["beta_tight"], dtype=float), idx.shape)
        ok = status == Status.OK
        beta_p = np.where(ok, beta_p, np.nan)
        beta_t = np.where(ok, beta_t, np.nan)
        outs["beta_paper"], outs["beta_tight"] = beta_p, beta_t
        if "certificate_holds" in cols:
            resid_ok = outs["rate_residual"] <= problem.rate_rtol
            if net.controller.name == "arcak":
                decays = outs["_max_increase"] <= problem.rtol
            else:
                decays = outs["min_decay_rate"] >= beta_t * (1.0 - problem.rtol)
            outs["certificate_holds"] = ok & decays & resid_ok & (outs["_S0"] > 0)
