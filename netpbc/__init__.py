"""netpbc: passivity-based distributed control of networked Euler-Lagrange systems in JAX.

Implements Reyes-Baez, van der Schaft & Jayawardhana, *Passivity based distributed tracking
control of networked Euler-Lagrange systems*: the Arcak baseline, artificial springs
(Prop. 1), Slotine-Li synchronization (Cor. 1) and backstepping synchronization (Prop. 2) on
a jitted, vmapped network simulator with storage-function certificates.

netpbc never changes JAX's global configuration; for float64 call
``jax.config.update("jax_enable_x64", True)`` first (the CLI does it unless ``--float32``).
A float32 run warns once (:class:`PrecisionWarning`) that accuracy claims need float64.
"""

import os as _os
import sys as _sys

__version__ = "0.1.0"

__all__ = [
    "Certificate",
    "Graph",
    "Network",
    "PrecisionWarning",
    "State",
    "Status",
    "Trajectory",
    "certify",
    "controllers",
    "enable_compilation_cache",
    "executors",
    "gains",
    "io",
    "effects",
    "models",
    "parallel",
    "reference",
    "sampling",
    "simulate",
    "simulate_with",
    "steppers",
    "sweep",
    "trace_count",
]


def _import_all() -> None:
    """Import the public names (JAX with them). ``import netpbc`` does this at once, except while
    the ``netpbc`` command starts (``python -m netpbc``, the ``netpbc`` script): there it waits
    until a subcommand runs, so ``netpbc --help`` answers without importing JAX."""
    from importlib import import_module

    # import_module, not `from . import x`: that would ask this module's __getattr__ for x
    controllers, io, models, reference, sampling, steppers = (
        import_module(f"{__name__}.{m}") for m in ("controllers", "io", "models", "reference", "sampling", "steppers"))
    from ._checks import PrecisionWarning
    from .compile_cache import enable_compilation_cache
    from .certify import Certificate, certify  # the function replaces the submodule's name here
    from .graph import Graph
    from .network import Network, State
    from .simulation import Status, Trajectory, simulate, simulate_with, trace_count
    from .sweeps import sweep

    effects, executors, parallel, gains = (
        import_module(f"{__name__}.{m}") for m in ("effects", "executors", "parallel", "gains"))
    globals().update(
        gains=gains, executors=executors, parallel=parallel, simulate_with=simulate_with, enable_compilation_cache=enable_compilation_cache,
        controllers=controllers, effects=effects, io=io, models=models, reference=reference, sampling=sampling, steppers=steppers,
        PrecisionWarning=PrecisionWarning, Certificate=Certificate, certify=certify, Graph=Graph, Network=Network,
        State=State, Status=Status, Trajectory=Trajectory, simulate=simulate, trace_count=trace_count, sweep=sweep,
    )


def __getattr__(name: str):
    """The lazy case: the first public name used imports them all."""
    if name in __all__:
        _import_all()
        return globals()[name]
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def _command_starting() -> bool:
    """True while the ``netpbc`` command imports this package: ``python -m netpbc`` (Python sets
    ``sys.argv[0]`` to ``"-m"`` while it locates the module) or the ``netpbc`` console script."""
    argv0 = _sys.argv[0] if _sys.argv else ""
    return argv0 == "-m" or _os.path.splitext(_os.path.basename(argv0))[0] == "netpbc"


if not _command_starting():
    _import_all()
