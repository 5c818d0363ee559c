"""netpbc: passivity-based distributed control of networked Euler-Lagrange systems in JAX.

Implements Reyes-Baez, van der Schaft & Jayawardhana, *Passivity based distributed tracking
control of networked Euler-Lagrange systems*: the Arcak baseline, artificial springs
(Prop. 1), Slotine-Li synchronization (Cor. 1) and backstepping synchronization (Prop. 2) on
a jitted, vmapped network simulator with storage-function certificates.

netpbc never changes JAX's global configuration; for float64 call
``jax.config.update("jax_enable_x64", True)`` first (the CLI does it unless ``--float32``).
"""

from . import controllers, models, reference, sampling, steppers
from .certify import Certificate, certify
from .graph import Graph
from .network import Network, State
from .simulation import Status, Trajectory, simulate, trace_count
from .sweeps import sweep
from . import effects  # noqa: E402  (after Network: effects build on it)

__version__ = "0.1.0"

__all__ = [
    "Certificate",
    "Graph",
    "Network",
    "State",
    "Status",
    "Trajectory",
    "certify",
    "controllers",
    "effects",
    "models",
    "reference",
    "sampling",
    "simulate",
    "sweep",
    "trace_count",
]
