"""The networked closed loop: graph + agent model + law + reference.

:class:`Network` is a PyTree (``equinox.Module``). Static: ``N``, ``n``, the law's and the
model's classes. Traced: gains, model parameters, edge endpoints, reference parameters, so a
rollout compiled once serves every value of them. It is validated when built (outside
``jit``); values that are tracers (a user differentiating with respect to a gain) are not
inspected.
"""

from __future__ import annotations

from typing import Any

import equinox as eqx
import jax

from ._checks import is_concrete
from .controllers.base import Controller
from .effects import field
from .effects.base import resolve_effects
from .graph import Graph
from .models.base import Model
from .reference import Reference, as_reference
from .state import State

__all__ = ["Network", "State"]


class Network(eqx.Module):
    """A network of Euler-Lagrange agents under one of the paper's laws.

    Args:
        graph: the :class:`~netpbc.Graph` (``N`` agents, ``E`` edges).
        model: a one-agent model (:mod:`netpbc.models`); parameters scalar or leading axis ``N``.
        controller: one of :mod:`netpbc.controllers`.
        reference: the common reference ``q_d(t)``: a :mod:`netpbc.reference` object, a number
            or array (constant), or a callable ``t -> q_d(t)``. Default 0.
        effects: robustness effects (:mod:`netpbc.effects`: ``Saturation``, ``MeasurementNoise``,
            ``SampledData``, ``Delay``, ``PacketLoss``, ``Switching``), at most one of each; their
            numbers are traced. Default none (the paper's closed loop).

    Raises:
        ValueError: when gains or parameters do not fit the graph (shape, sign), or the law
            needs a connected graph or edges that the graph lacks.
    """

    graph: Graph
    model: Model
    controller: Controller
    reference: Reference
    effects: tuple = ()

    def __init__(self, graph: Graph, model: Model, controller: Controller, reference: Any = 0.0,
                 effects: Any = ()):
        if not isinstance(graph, Graph):
            raise ValueError(f"graph must be a netpbc.Graph, got {type(graph).__name__}.")
        if not isinstance(model, Model):
            raise ValueError(f"model must be a netpbc model (netpbc.models.*), got {type(model).__name__}.")
        if not isinstance(controller, Controller):
            raise ValueError(f"controller must be one of netpbc.controllers.*, got {type(controller).__name__}.")
        reference = as_reference(reference)
        n = model.dim
        model.validate_agents(graph.num_agents)
        if is_concrete((graph.tail, graph.head)):
            controller.validate(graph, n)
        reference.check_dim(n)
        _warn_uncompensated(model)
        self.graph = graph
        self.model = model
        self.controller = controller
        self.reference = reference
        self.effects = resolve_effects(effects, graph, model)

    # ------------------------------------------------------------------ sizes
    @property
    def num_agents(self) -> int:
        """``N``."""
        return self.graph.num_agents

    @property
    def num_edges(self) -> int:
        """``E``."""
        return self.graph.num_edges

    @property
    def dim(self) -> int:
        """``n``, degrees of freedom per agent."""
        return self.model.dim

    @property
    def state_size(self) -> int:
        """Length of one sample's state: ``2 N n`` plus ``E n`` for edge-state laws."""
        return 2 * self.num_agents * self.dim + (self.num_edges * self.dim if self.controller.has_edge_state else 0)

    def replace(self, **kwargs: Any) -> "Network":
        """A copy with components (``graph=``, ``model=``, ``controller=``, ``reference=``,
        ``effects=``) or gains of the law (``Pi=``, ``K=``, ...) replaced; validated like a new network."""
        parts = {k: kwargs.pop(k) for k in ("graph", "model", "controller", "reference", "effects") if k in kwargs}
        controller = parts.get("controller", self.controller)
        if kwargs:
            controller = controller.replace(**kwargs)
        return Network(
            graph=parts.get("graph", self.graph),
            model=parts.get("model", self.model),
            controller=controller,
            reference=parts.get("reference", self.reference),
            effects=parts.get("effects", self.effects),
        )

    # ------------------------------------------------------------------ dynamics
    # The closed loop is evaluated once, in netpbc.effects.field: the nominal loop passed through
    # the network's field-level effects (none: the paper's closed loop, to the operation).
    def vector_field(self, t, x: State) -> tuple[State, jax.Array]:
        """Closed-loop rates and torque at ``(t, x)``: ``(dx/dt, tau (N, n, B))`` for the model plant.

        Computed-torque laws (:meth:`Controller.computed_torque`) evaluate law and plant in one
        pass over each agent's model, the other laws the torque and then the model's forward
        dynamics. The model's passive force is compensated at the law's reference velocity
        ``w`` (``tau`` holds ``-f_p(q, w)``). With effects (:mod:`netpbc.effects`): saturated and
        switched, with undelayed, lossless neighbour values (the stepper supplies held ones).
        """
        return field.vector_field(self, t, x)

    def storage(self, t, x: State) -> jax.Array:
        """The law's storage function ``S`` at ``t``, ``(B,)`` (with effects: on the graph switched
        on at ``t``, and with two copies of each edge state under Delay/PacketLoss, at their mean)."""
        net, x = field.storage_parts(self, t, x)
        return net.controller.storage(net, t, x.q, x.v, x.zeta)

    def applied_torque(self, t, x: State) -> jax.Array:
        """The torque the plant receives at ``(t, x)``, ``(N, n, B)`` (N m or N): the law's,
        saturated with :class:`~netpbc.effects.Saturation` (undelayed neighbour values, no hold)."""
        return field.law_output(self, t, x)[0]

    def storage_rate(self, t, x: State) -> jax.Array:
        """The law's closed form of ``dS/dt`` (docs/THEORY.md), ``(B,)``."""
        net, x = field.storage_parts(self, t, x)
        return net.controller.storage_rate(net, t, x.q, x.v, x.zeta)

    def __repr__(self) -> str:
        return (
            f"Network({self.graph!r}, {self.model!r}, {self.controller!r}, "
            f"reference={type(self.reference).__name__}"
            + (f", effects=({', '.join(e.name for e in self.effects)})" if self.effects else "") + ")"
        )


def _warn_uncompensated(model: Model) -> None:
    """Warn (once per network) when the plant applies forces the laws cannot compensate."""
    import warnings

    from .models.passive import uncompensated_forces

    found = uncompensated_forces(model)
    if found:
        warnings.warn(
            f"{model!r} applies forces the laws do not compensate and the theorems do not cover: "
            f"{'; '.join(found)}. Tracking and the certificate may fail; remove them from the model "
            "(e.g. frictionloss=\"0\" in the MJCF) to certify.",
            stacklevel=3,
        )
