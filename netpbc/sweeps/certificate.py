"""The sweep's certificate: streaming rate/violation accumulators and the per-sample verdict.

``_cert_init / _cert_update / _cert_final`` run the accumulator of
:mod:`netpbc.certificate_math` (the one :func:`netpbc.certify` runs over saved points) at every
step: the smallest measured decay rate, the largest step increase of ``S`` and the residual of
the law's closed-form ``dS/dt``; the verdict is :func:`netpbc.certificate_math.verdict`, by the
law's :meth:`~netpbc.controllers.base.Controller.guarantee`;
:func:`_host_metrics` turns them and ``lambda_max(M)`` into the certified rates
(``controller.rates``) and ``certificate_holds`` on the host. Theory: docs/THEORY.md,
"Certificates and tight rates".
"""

from __future__ import annotations

import warnings
from typing import TYPE_CHECKING

import jax.numpy as jnp
import numpy as np

from .. import certificate_math as cm
from ..simulation import Status

if TYPE_CHECKING:
    from .problem import _Problem

def _cert_init(o):
    return cm.accumulate_init(o.storage)


def _cert_update(c, o, rtol):
    return cm.accumulate_update(c, o.k, o.t - o.t0, o.storage, o.storage_dot, o.storage_rate, rtol)


def _cert_final(c, o):
    out = cm.accumulate_final(c)
    return {"min_decay_rate": out["min_decay_rate"], "_max_increase": out["max_increase"],
            "rate_residual": out["rate_residual"], "_S0": out["S0"]}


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
    net_keys = {k: kv for k, kv in problem.kinds.items() if kv[0] not in ("initial", "stream")}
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
        if net.effects:  # conservative: no rate is claimed under any effect; S non-increasing is the check
            # (netpbc.certify decides per sample which effect voids the theorem: docs/THEORY.md#effects)
            beta_p, beta_t = np.full(b, np.nan), np.full(b, np.nan)
            outs["beta_paper"], outs["beta_tight"] = beta_p, beta_t
            if "certificate_holds" in cols:
                from ..controllers.base import NON_INCREASING

                outs["certificate_holds"] = cm.verdict(NON_INCREASING, ok, beta_t, outs["min_decay_rate"],
                                                       outs["_max_increase"], np.zeros(b), problem.rtol,
                                                       problem.rate_rtol)
            return
        outs["beta_paper"], outs["beta_tight"] = beta_p, beta_t
        if "certificate_holds" in cols:
            outs["certificate_holds"] = cm.verdict(net.controller.guarantee(), ok, beta_t, outs["min_decay_rate"],
                                                   outs["_max_increase"], outs["rate_residual"], problem.rtol,
                                                   problem.rate_rtol)
