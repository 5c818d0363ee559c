"""The closed loop with effects: :func:`vector_field` is :meth:`netpbc.Network.vector_field` of a
network with effects; the laws are unchanged.

* Switching: the graph is replaced by a :class:`GatedGraph` whose ``apply_BT`` and ``apply_B``
  multiply every edge's terms by its weight at ``t``.
* Delay, PacketLoss (communication): every edge ``k = (a, b)`` is split into two half-edges,
  one per endpoint. The law runs on an augmented network of ``N + 2E`` agents: the ``N`` agents,
  then one *view* agent per half-edge holding the neighbour's state as received
  (``views = (q, v)``, ``(2E, n, B)`` each). Half-edge ``k`` (tail's) joins ``a -> N + k``,
  half-edge ``E + k`` (head's) joins ``N + E + k -> b``: ``B^T x`` on it is the received
  neighbour value minus the endpoint's own (orientation kept), and ``B y``'s share for the view
  agent is dropped with the view agents' rows. The edge state has one copy per half-edge
  ``(2E, n, B)``. Node gains of a view agent are the neighbour's, edge gains are repeated.
* Saturation (any effect that ``acts_on_torque``): ``tau`` is clipped; a computed-torque law's fused
  acceleration gets ``M^{-1} (tau_sat - tau)``.
* Sampled data / noise: the torque and the edge-state rate are ``held`` (given by the stepper).
* ModelError (any effect that ``replaces_plant``): the law's torque comes from the network's
  (nominal) model, the acceleration from the plant's ``forward_dynamics`` of the applied torque
  (:func:`plant_model`); the fused computed-torque pass is not taken.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp

from ..controllers.base import agent_map, compensated_feedback, reference_torque
from ..graph import Graph
from ..models.base import solve_spd
from ..state import State
from .base import Delay, PacketLoss, Switching, find


class GatedGraph(Graph):
    """A :class:`~netpbc.Graph` whose edge terms are scaled by ``gate (E,)`` (:class:`Switching`)."""

    gate: jax.Array

    def apply_BT(self, x):
        return _per_edge(self.gate, x) * (x[self.head] - x[self.tail])

    def apply_B(self, y):
        return super().apply_B(_per_edge(self.gate, y) * y)


def _per_edge(g, x):
    return g.reshape(g.shape + (1,) * (x.ndim - 1))


def _raw(cls, **fields):
    """An instance of an equinox Module built from its fields, without ``__init__``'s checks (traced
    endpoints inside a rollout)."""
    obj = object.__new__(cls)
    for k, v in fields.items():
        object.__setattr__(obj, k, v)
    return obj


def communicates(net) -> bool:
    """The network has Delay or PacketLoss: the law sees received neighbour values."""
    return find(net.effects, Delay) is not None or find(net.effects, PacketLoss) is not None


def half_edges(graph) -> tuple[jax.Array, jax.Array]:
    """``(me, nb)``: the endpoint and the neighbour of each half-edge, ``(2E,)`` each."""
    return (jnp.concatenate([graph.tail, graph.head]), jnp.concatenate([graph.head, graph.tail]))


def current_views(net, q, v):
    """The undelayed, lossless neighbour values ``(q[nb], v[nb])``, ``(2E, n, B)`` each."""
    _, nb = half_edges(net.graph)
    return q[nb], v[nb]


def _tile_controller(c, nb, n_agents):

    def node(g):
        if getattr(g, "inertia_scaled", False):  # K = InertiaScaled(k): tile k, keep the form
            per_agent = g.k.ndim == 2 or (g.k.ndim == 1 and g.k.shape[0] == n_agents)
            return eqx.tree_at(lambda s: s.k, g, node(g.k)) if per_agent else g
        return g if g.ndim == 0 else jnp.concatenate([g, g[nb]], axis=0)

    def edge(g, setpoint=False):
        if g.ndim == 0 or (setpoint and g.ndim == 1):
            return g
        return jnp.concatenate([g, g], axis=0)

    names = c.node_gains + c.edge_gains + c.setpoints
    vals = ([node(getattr(c, k)) for k in c.node_gains] + [edge(getattr(c, k)) for k in c.edge_gains]
            + [edge(getattr(c, k), True) for k in c.setpoints])
    return eqx.tree_at(lambda cc: tuple(getattr(cc, k) for k in names), c, tuple(vals)) if names else c


def law_network(net, t, gate=None, augment=True):
    """The network the law runs on at ``t``: gated (Switching; ``gate (E,)`` given by the stepper,
    else the schedule at ``t``) and augmented (communication, unless ``augment=False``)."""
    g = net.graph
    sw = find(net.effects, Switching)
    if gate is None and sw is not None:
        gate = sw.gate(t)
    if not (augment and communicates(net)):
        if gate is None:
            return net
        graph = _raw(GatedGraph, num_agents=g.num_agents, tail=g.tail, head=g.head, weights=g.weights, gate=gate)
        return eqx.tree_at(lambda m: m.graph, net, graph)
    N, E = g.num_agents, g.num_edges
    _, nb = half_edges(g)
    views = N + jnp.arange(2 * E, dtype=g.tail.dtype)
    fields = dict(num_agents=N + 2 * E, tail=jnp.concatenate([g.tail, views[E:]]),
                  head=jnp.concatenate([views[:E], g.head]), weights=jnp.concatenate([g.weights, g.weights]))
    graph = _raw(Graph, **fields) if gate is None else _raw(GatedGraph, gate=jnp.concatenate([gate, gate]), **fields)
    return eqx.tree_at(lambda m: (m.graph, m.controller), net, (graph, _tile_controller(net.controller, nb, N)))


def bind(net, x):
    """``net`` with the law holding the agent state ``x.xi`` (:meth:`Controller.with_agent_state`);
    ``net`` itself when the state has none."""
    if x.xi is None:
        return net
    return eqx.tree_at(lambda m: m.controller, net, net.controller.with_agent_state(x.xi))


def agent_rate(net, t, x, gate=None):
    """``d xi / dt`` of the law's agent state (``(N, p, B)``; None without one), on the gated graph
    with the undelayed neighbour values."""
    if x.xi is None:
        return None
    lnet = law_network(net, t, gate, augment=False)
    return lnet.controller.agent_state_rate(lnet, t, x.q, x.v, x.zeta)


def law_terms_and_rate(net, t, x, views=None, gate=None):
    """``(law_terms(...), agent_rate(...))`` at ``(t, x)``; without a communication effect the law
    evaluates both at once (:meth:`Controller.computed_torque_and_agent_rate`), sharing its work."""
    if x.xi is None or communicates(net):
        return law_terms(net, t, x.q, x.v, x.zeta, views, gate), agent_rate(net, t, x, gate)
    lnet = law_network(net, t, gate)
    return lnet.controller.computed_torque_and_agent_rate(lnet, t, x.q, x.v, x.zeta)


def law_terms(net, t, q, v, zeta, views=None, gate=None):
    """The law's ``computed_torque`` terms ``(a_r, w, f, dzeta/dt)`` for the ``N`` agents (None for
    a law without them), with switching and the received neighbour values ``views``."""
    lnet = law_network(net, t, gate)
    if not communicates(net):
        return lnet.controller.computed_torque(lnet, t, q, v, zeta)
    if views is None:
        views = current_views(net, q, v)
    N = net.num_agents
    ct = lnet.controller.computed_torque(lnet, t, jnp.concatenate([q, views[0]]), jnp.concatenate([v, views[1]]), zeta)
    if ct is None:
        raise ValueError(f"Delay and PacketLoss need a law with computed_torque; {type(net.controller).__name__} "
                         "implements closed_loop only. Drop the effect or give the law a computed_torque.")
    a_r, w, f, zeta_dot = ct
    return a_r[:N], w[:N], f[:N], zeta_dot


def replaces_plant(net) -> bool:
    """An effect of the network makes the plant follow another model than the law's."""
    return any(e.replaces_plant for e in net.effects)


def plant_model(net):
    """The model the plant follows: the network's, through every effect that ``replaces_plant``."""
    model = net.model
    for e in net.effects:
        if e.replaces_plant:
            model = e.plant_model(model)
    return model


def plant_acceleration(net, q, v, tau):
    """``dv/dt`` ``(N, n, B)`` of the plant (:func:`plant_model`) under the applied torque ``tau``."""
    pnet = eqx.tree_at(lambda m: m.model, net, plant_model(net)) if replaces_plant(net) else net
    return agent_map(pnet, lambda m, q, v, u: m.forward_dynamics(q, v, u), q, v, tau)


def _actuate(net, t, q, v, tau, a=None):
    """The torque the plant receives (every effect that ``acts_on_torque``, in order) and, for a
    fused computed-torque pass, its acceleration corrected by ``M^{-1} (tau_applied - tau)``."""
    acting = [e for e in net.effects if e.acts_on_torque]
    if not acting:
        return tau, a
    tau_s = tau
    for e in acting:
        tau_s = e.torque(t, q, v, tau_s)
    if a is not None:
        a = a + agent_map(net, lambda m, qi, d: solve_spd(m.mass(qi), d), q, tau_s - tau)
    return tau_s, a


def law_output(net, t, x, views=None, gate=None, asked: bool = False, terms=None):
    """The applied torque ``(N, n, B)`` (after every effect on the actuators) and ``dzeta/dt`` of
    the law at ``(t, x)``; with ``asked``, also the law's own torque before them (the monitors).
    ``terms``: the law's :func:`law_terms` at ``(t, x)`` when the caller has them."""
    net = bind(net, x)
    ct = law_terms(net, t, x.q, x.v, x.zeta, views, gate) if terms is None else terms
    if ct is None:
        lnet = law_network(net, t, gate)
        tau, zeta_dot = lnet.controller.closed_loop(lnet, t, x.q, x.v, x.zeta)
    else:
        a_r, w, f, zeta_dot = ct
        tau = reference_torque(net, x.q, x.v, a_r, w) + f
    applied = _actuate(net, t, x.q, x.v, tau)[0]
    return (applied, zeta_dot, tau) if asked else (applied, zeta_dot)


def vector_field(net, t, x, views=None, held=None, gate=None):
    """``(dx/dt, tau)`` of a network with effects; ``held = (tau, dzeta/dt)`` under sampled data,
    ``gate (E,)`` the edge weights held over the step (Switching).

    One jitted function of its arguments (``t`` as an array, so a Python float is traced, not
    a new program): a rollout calls it four times a RK4 step and once more for the last saved
    point's torque, the certificate and the step-size check call it too, and every call with the
    same shapes and static structure reuses one trace (a 7-joint arm ring's field costs 0.2-0.3 s
    to trace) instead of tracing it again. XLA inlines the call: the compiled program is the same.
    """
    return _vector_field(net, jnp.asarray(t), x, views, held, gate)


@eqx.filter_jit
def _vector_field(net, t, x, views, held, gate):
    net = bind(net, x)
    if held is not None:
        if x.xi is not None:
            raise ValueError(f"{type(net.controller).__name__} has an agent state, which SampledData and "
                             "MeasurementNoise do not hold yet; drop the effect or use a law without one.")
        tau, zeta_dot = held
        return State(x.v, plant_acceleration(net, x.q, x.v, tau), zeta_dot), tau
    # a closed_loop law, or a plant other than the law's model: the law's applied torque, then the
    # plant's forward dynamics; else the fused computed-torque pass over the network's model
    ct, xi_dot = law_terms_and_rate(net, t, x, views, gate)
    if ct is None or replaces_plant(net):
        tau, zeta_dot = law_output(net, t, x, views, gate, terms=ct)
        return State(x.v, plant_acceleration(net, x.q, x.v, tau), zeta_dot, xi_dot), tau
    a_r, w, f, zeta_dot = ct
    f = compensated_feedback(net, x.q, w, f)
    tau, a = agent_map(net, lambda m, q, v, a_r, w, f: m.computed_torque_dynamics(q, v, a_r, w, f),
                       x.q, x.v, a_r, w, f)
    tau, a = _actuate(net, t, x.q, x.v, tau, a)
    return State(x.v, a, zeta_dot, xi_dot), tau


def storage_parts(net, t, x, gate=None):
    """``(network, state)`` the law's storage is evaluated on: the graph gated at ``t`` and one edge
    state per edge, the law holding the agent state ``x.xi``."""
    return law_network(bind(net, x), t, gate, augment=False), nominal_state(net, x)


def nominal_state(net, x):
    """``x`` with one edge state per edge (the mean of the endpoints' copies under communication
    effects), for the law's storage."""
    if x.zeta is None or not communicates(net) or x.zeta.shape[0] != 2 * net.num_edges:
        return x
    E = net.num_edges
    return x._replace(zeta=0.5 * (x.zeta[:E] + x.zeta[E:]))


def edge_state_copies(net, zeta):
    """An ``(E, n, B)`` edge state as the endpoints' copies ``(2E, n, B)`` under communication effects."""
    if zeta is None or not communicates(net) or zeta.shape[0] == 2 * net.num_edges:
        return zeta
    return jnp.concatenate([zeta, zeta], axis=0)
