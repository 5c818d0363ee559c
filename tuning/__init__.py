"""tuning: gradient-based gain tuning of netpbc networks, positive and certified at every step.

The paper's last Remark proposes tuning ``Pi``, ``Delta``, ``K`` with the storage function as a
cost subject to the network dynamics. This package does it well-posed (docs/THEORY.md, "What the paper leaves open"): the cost is
the *normalised* storage decay plus a torque-effort term with a fixed normaliser, the gains are
optimised in a positive, bounded parametrisation whose default bounds keep RK4 accurate, and
the result is re-simulated with ``dt/4`` before it is returned. Every positive gain keeps the
paper's theorems true, so the tuned network is certified by construction (``netpbc.certify``
checks it on trajectories).

    >>> from tuning import tune, cost, load
    >>> J = cost(net, q0, v0, t_final=5.0, dt=1e-3, objective="storage", effort_weight=0.02)
    >>> result = tune(net, q0, v0, params=("Pi", "K"), t_final=5.0, dt=1e-3, steps=200)
    >>> result = tune(net, q0, v0, steps=200, optimizer=Optimizer("lbfgs"), multistart=Multistart(8),
    ...               warmup=Warmup(horizon=1.0, steps=20), rollout=Rollout(refine=False))
    >>> result = tune(net, q0, v0, steps=200, torque_limit=50.0)    # or TorqueLimit(50.0, mode="saturate")
    >>> result.network, result.gains, result.history, result.initial_cost, result.final_cost
    >>> result.peak_torque, result.torque_limit_holds, result.torque   # peak / RMS torque before -> after
    >>> result.save("tuned.npz", scenario=sc); load("tuned.npz")   # or load(path, net=net)

The options beyond the problem come as small frozen objects (:mod:`tuning.options`: ``Optimizer``,
``Bounds``, ``Checkpoint``, ``Rollout``, ``Robust``, ``Multistart``, ``Warmup``, ``TorqueLimit``), validated when built.
See docs/TUNING.md for the objective formulas, the torque normaliser, the bounds rule and the
checkpoint format. tuning never changes JAX's global configuration.
"""

import importlib

# Lazy exports (PEP 562): ``import tuning`` (and ``netpbc --help``, which registers ``tune``)
# does not import JAX; the first use of a name imports its module.
_EXPORTS = {
    "bounds": ("default_upper", "fastest_rate_estimate", "resolve_bounds"),
    "compiled": ("cost_and_grad", "default_optimizer", "trace_count"),
    "loop": ("tune",),
    "objectives": ("DEFAULT_EFFORT_WEIGHT", "OBJECTIVES", "Evaluation", "cost", "effort_scale", "evaluate", "reference_gains"),
    "optim": ("irprop_minus",),
    "options": ("Bounds", "Checkpoint", "Multistart", "Optimizer", "Robust", "Rollout", "TorqueLimit", "Warmup"),
    "result": ("BoundWarning", "History", "IntegrationAccuracyWarning", "TuneResult", "load"),
    "robust": ("RISKS", "replace_model", "sample_models"),
}
_WHERE = {name: mod for mod, names in _EXPORTS.items() for name in names}
_SUBMODULES = ("bounds", "checkpoint", "cli", "compiled", "loop", "multistart", "objectives", "optim", "options", "paper",
               "plotting", "report", "result", "resume", "robust", "run", "warmup")


def __getattr__(name: str):
    if name in _WHERE:
        value = getattr(importlib.import_module(f".{_WHERE[name]}", __name__), name)
        globals()[name] = value
        return value
    if name in _SUBMODULES:
        return importlib.import_module(f".{name}", __name__)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | set(_WHERE) | set(_SUBMODULES))


__all__ = [
    "BoundWarning",
    "Bounds",
    "Checkpoint",
    "Multistart",
    "Optimizer",
    "Robust",
    "Rollout",
    "TorqueLimit",
    "Warmup",
    "DEFAULT_EFFORT_WEIGHT",
    "OBJECTIVES",
    "RISKS",
    "Evaluation",
    "History",
    "IntegrationAccuracyWarning",
    "TuneResult",
    "cost",
    "cost_and_grad",
    "default_optimizer",
    "default_upper",
    "effort_scale",
    "evaluate",
    "fastest_rate_estimate",
    "irprop_minus",
    "load",
    "reference_gains",
    "replace_model",
    "resolve_bounds",
    "sample_models",
    "trace_count",
    "tune",
]

from . import run as _run  # noqa: E402,F401  (declares the scenario files' [tuning] table)
