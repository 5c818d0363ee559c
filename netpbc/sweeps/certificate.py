"""The sweep's certificate: streaming accumulators and the per-sample verdict.

``_cert_init / _cert_update / _cert_final`` run the accumulator of
:mod:`netpbc.certificate_math` (the one :func:`netpbc.certify` runs over saved points) at every
step: the smallest measured decay rate, the largest step increase of ``S`` and the residual of
the law's closed-form ``dS/dt``; ``_effects_*`` run the effects' monitor of
:mod:`netpbc.effects.certificate` (the one certify runs) at every step. :func:`_host_metrics`
turns them and ``lambda_max(M)`` into the certified rates (``controller.rates``), ``covered``
(:func:`netpbc.effects.certificate.coverage`) and ``certificate_holds``
(:func:`netpbc.certificate_math.sample_verdict`) on the host, exactly as certify does. Theory:
docs/THEORY.md, "Certificates and tight rates".
"""

from __future__ import annotations

import warnings

import numpy as np

from .. import certificate_math as cm
from ..controllers.base import mass_bounds
from ..effects import certificate as fxc
from ..simulation import Status
from .fields import _replace_fields


def _cert_init(o):
    return cm.accumulate_init(o.storage)


def _cert_update(c, o, rtol):
    return cm.accumulate_update(c, o.k, o.t - o.t0, o.storage, o.storage_dot, o.storage_rate, rtol)


def _cert_final(c, o):
    out = cm.accumulate_final(c)
    return {"min_decay_rate": out["min_decay_rate"], "_max_increase": out["max_increase"],
            "rate_residual": out["rate_residual"], "_S0": out["S0"]}


def _effects_init(o):
    return fxc.monitor_init(o.net, o.t, o.x, o.tau, o.storage)


def _effects_update(c, o):
    return fxc.monitor_update(c, o.net, o.t, o.x, o.tau)


def _effects_final(c, o):
    out = fxc.monitor_final(c)
    return {"_saturated": out["saturated"], "_storage_jump": out["storage_jump"]}


def _host_metrics(problem, values: dict, status: np.ndarray, outs: dict) -> None:
    """The certified rates (``controller.rates``, host numpy, per distinct network), ``covered``
    and the verdict, written into ``outs`` (``problem``: a :class:`~netpbc.sweeps.problem._Problem`)."""
    cols = set(problem.columns)
    if "max_increase" in cols:
        outs["max_increase"] = outs["_max_increase"]
    if not cols & {"beta_paper", "beta_tight", "certificate_holds", "covered", "lambda_bound_M"}:
        return
    net = problem.net
    N = net.num_agents
    lam = np.stack([np.asarray(outs[f"_lambda_M{i}"], dtype=float) for i in range(N)], axis=1)  # (b, N), as certify
    b = lam.shape[0]
    beta_p, beta_t, lam_used = np.full(b, np.nan), np.full(b, np.nan), np.full(b, np.nan)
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
            lam_used[idx] = np.nanmax(mass_bounds(net_g, lam[idx]), axis=1)
        ok = status == Status.OK
        covered = None
        if fxc.names(net):
            covered, _ = fxc.coverage(net, outs["_saturated"], outs["_storage_jump"], outs["rate_residual"],
                                      problem.rtol, problem.rate_rtol)
        acc = {"min_decay_rate": outs.get("min_decay_rate"), "max_increase": outs.get("_max_increase"),
               "rate_residual": outs.get("rate_residual")}
        if covered is None and "certificate_holds" not in cols:
            v = {"beta_paper": beta_p, "beta_tight": beta_t}  # the rates only: no accumulator was run
        else:
            v = cm.sample_verdict(net.controller.guarantee(), ok, covered, beta_p, beta_t, acc, problem.rtol,
                                  problem.rate_rtol)
    outs["beta_paper"] = np.where(ok, v["beta_paper"], np.nan)
    outs["beta_tight"] = np.where(ok, v["beta_tight"], np.nan)
    outs["lambda_bound_M"] = np.where(ok, lam_used, np.nan)
    if "certificate_holds" in cols:
        outs["certificate_holds"] = v["holds"]
    if covered is not None or "covered" in cols:
        outs["covered"] = np.ones(b, bool) if covered is None else np.asarray(covered, bool)
