"""The ``method=`` strings of ``simulate`` and the sweep, mapped onto stepper objects.

Above every stepper (:mod:`netpbc.steppers`, :mod:`netpbc.rosenbrock`) so that none of them
imports another; :func:`netpbc.effects.configure` afterwards puts a network's stateful effects on
the stepper that can carry them.
"""

from __future__ import annotations

from . import linear as lin
from .effects import has_effects
from .rosenbrock import RosenbrockW
from .steppers import RK4, Dopri5, Dopri8, Exact, Kvaerno5, Plant, Stepper, TransitionMatrix, Tsit5

ADAPTIVE = ("tsit5", "dopri5", "dopri8", "kvaerno5")
METHODS = ("rk4", "exact") + ADAPTIVE + ("rosw",)
_DIFFRAX = {"tsit5": Tsit5, "dopri5": Dopri5, "dopri8": Dopri8, "kvaerno5": Kvaerno5}


def from_method(net, method: str | Stepper = "rk4", plant: str = "model") -> Stepper:
    """The stepper object that ``simulate(method=..., plant=...)`` names.

    A :class:`~netpbc.steppers.Stepper` is returned as it is (checked against ``plant``).
    ``"rk4"`` on an affine closed loop without effects, of state size
    ``<= netpbc.linear.LINEAR_MAX_STATE``, maps to :class:`~netpbc.steppers.TransitionMatrix`
    (RK4's trajectory to round-off; pass ``method=netpbc.steppers.RK4()`` for plain RK4);
    ``"tsit5"``, ``"dopri5"``, ``"dopri8"``: :class:`~netpbc.steppers.Diffrax` at ``rtol = atol
    = 1e-10`` with one shared step size (``netpbc.steppers.Tsit5(rtol=...)`` for other
    tolerances); ``"kvaerno5"`` per sample; ``"rosw"``: :class:`~netpbc.rosenbrock.RosenbrockW` at ``rtol = atol = 1e-10``.

    Raises:
        ValueError: an unknown name, or a stepper that disagrees with ``plant``.
    """
    if isinstance(method, Stepper):
        if method.plant != plant and plant != "model":
            raise ValueError(f"plant = {plant!r} steps the physics itself: drop plant= or pass "
                             f"method=netpbc.steppers.Plant({plant!r}) (got the stepper {method.name}).")
        return method
    if not isinstance(method, str) or method not in METHODS:
        raise ValueError(f"method = {method!r} is not available; use one of {METHODS} or pass a stepper object "
                         "(netpbc.steppers.RK4(), netpbc.steppers.Tsit5(rtol=1e-8), ...).")
    if plant != "model":
        if method != "rk4":
            raise ValueError(f"plant = {plant!r} steps the physics itself: use method='rk4' (got {method!r}).")
        return Plant(plant)
    if method == "exact":
        return Exact()
    if method == "rosw":
        return RosenbrockW(1e-10, 1e-10)
    if method in _DIFFRAX:
        return _DIFFRAX[method]()
    if not has_effects(net) and lin.is_affine(net) and net.state_size <= lin.LINEAR_MAX_STATE:
        return TransitionMatrix()
    return RK4()
