"""What every law shares: gain validation, the network-level state layout, and agent maps.

Inside a rollout every network array is ``(N, n, B)`` (agents, dofs, batch last) and every
edge array ``(E, n, B)``; node gains broadcast as ``(N, n, 1)``, edge gains as ``(E, n, 1)``.
A law is a pure function of ``(net, t, q, v, zeta)`` returning the torque ``tau`` and the
edge-state rate ``dzeta/dt`` (None for laws without edge state).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._checks import (
    as_float,
    check_gain_shape,
    check_positive,
    check_setpoint_shape,
    is_concrete,
    per_edge,
    per_node,
    setpoint,
)

if TYPE_CHECKING:  # pragma: no cover
    from ..network import Network


class Controller(eqx.Module):
    """Base class of the four laws. Subclasses set the class attributes below.

    Class attributes:
        name: short identifier used in scenario files and tables.
        title: the paper's name for the law.
        node_gains / edge_gains / setpoints: field names by kind (for validation and tuning).
        has_edge_state: the law integrates an edge state (``zeta`` or ``z``).
        needs_connected: its guarantee needs a connected graph.
        needs_edges: refuses an empty edge list.
    """

    name: ClassVar[str] = ""
    title: ClassVar[str] = ""
    node_gains: ClassVar[tuple[str, ...]] = ()
    edge_gains: ClassVar[tuple[str, ...]] = ()
    setpoints: ClassVar[tuple[str, ...]] = ()
    has_edge_state: ClassVar[bool] = False
    needs_connected: ClassVar[bool] = False
    needs_edges: ClassVar[bool] = False

    # ------------------------------------------------------------------ construction
    def _set_gains(self, **gains: Any) -> None:
        for key, value in gains.items():
            arr = as_float(value, key)
            if key not in self.setpoints:
                check_positive(arr, key)
            elif is_concrete(arr) and not np.all(np.isfinite(np.asarray(arr))):
                raise ValueError(f"{key} must be finite, got {np.asarray(arr)}.")
            setattr(self, key, arr)

    def is_affine(self) -> bool:
        """The law is affine in the state for linear agents (all four laws; not with a custom potential)."""
        return True

    @property
    def gains(self) -> dict[str, jax.Array]:
        """``{name: array}`` of the positive gains (not set points)."""
        return {k: getattr(self, k) for k in self.node_gains + self.edge_gains}

    def replace(self, **gains: Any) -> "Controller":
        """A copy with some gains or set points replaced (values may be traced)."""
        out = self
        for key, value in gains.items():
            if key not in self.node_gains + self.edge_gains + self.setpoints:
                raise ValueError(f"{type(self).__name__} has no gain {key!r}; it has {self.node_gains + self.edge_gains + self.setpoints}.")
            arr = as_float(value, key)
            if key not in self.setpoints:
                check_positive(arr, key)
            out = eqx.tree_at(lambda c, key=key: getattr(c, key), out, arr)
        return out

    def validate(self, graph, n: int) -> None:
        """Check gain shapes against ``N``, ``E``, ``n`` and the graph's structure."""
        N, E = graph.num_agents, graph.num_edges
        for key in self.node_gains:
            check_gain_shape(getattr(self, key), key, N, n, "agent")
        for key in self.edge_gains:
            check_gain_shape(getattr(self, key), key, E, n, "edge")
        for key in self.setpoints:
            check_setpoint_shape(getattr(self, key), key, E, n)
        if self.needs_edges and E == 0:
            raise ValueError(
                f"{type(self).__name__} needs at least one edge, but the graph's edge list is empty; "
                "add edges (e.g. Graph.ring(N))."
            )
        if self.needs_connected and N > 1:
            comps = graph.components()
            if len(comps) > 1:
                shown = "; ".join(str(c) for c in comps[:5]) + ("; ..." if len(comps) > 5 else "")
                raise ValueError(
                    f"{type(self).__name__} needs a connected graph (its synchronization guarantee), but the "
                    f"graph has {len(comps)} components: {shown}. Add edges joining them."
                )

    # ------------------------------------------------------------------ the law
    def init_edge_state(self, net: "Network", q0: jax.Array, zeta0: jax.Array | None):
        """Initial edge state ``(E, n, B)`` from ``q0: (N, n, B)``; None for laws without one."""
        return None

    def closed_loop(self, net: "Network", t, q, v, zeta):
        """``(tau (N, n, B), dzeta/dt (E, n, B) or None)`` at time ``t``."""
        raise NotImplementedError

    def computed_torque(self, net: "Network", t, q, v, zeta):
        """``(a_r, w, f, dzeta/dt)`` when the law is ``tau = M a_r + C(q, v) w + g + f``
        (all ``(N, n, B)``), else None. :meth:`Network.vector_field` then evaluates the law and
        the plant in one pass over each agent's model (:meth:`Model.computed_torque_dynamics`)."""
        return None

    def storage(self, net: "Network", t, q, v, zeta) -> jax.Array:
        """The law's storage function ``S``, ``(B,)``."""
        raise NotImplementedError

    def storage_rate(self, net: "Network", t, q, v, zeta) -> jax.Array:
        """The closed form of ``dS/dt`` along the closed loop, ``(B,)``."""
        raise NotImplementedError

    def rates(self, net: "Network", lam_max_M: np.ndarray) -> dict[str, np.ndarray]:
        """``{"beta_paper", "beta_tight"}`` (1/s) given ``lambda_max(M)`` per sample; NaN where none."""
        nan = np.full(np.shape(lam_max_M), np.nan)
        return {"beta_paper": nan, "beta_tight": nan}

    def describe(self) -> str:
        """One line: the law's name and gains."""
        parts = []
        for k in self.node_gains + self.edge_gains + self.setpoints:
            x = getattr(self, k)
            parts.append(f"{k}={float(x):g}" if is_concrete(x) and x.size == 1 else f"{k}=<{tuple(x.shape)}>")
        return f"{type(self).__name__}({', '.join(parts)})"

    def __repr__(self) -> str:
        return self.describe()


# ---------------------------------------------------------------------- shared network pieces
def node(x: jax.Array) -> jax.Array:
    """A node gain shaped to broadcast against ``(N, n, B)``."""
    return per_node(x)


def edge(x: jax.Array) -> jax.Array:
    """An edge gain shaped to broadcast against ``(E, n, B)``."""
    return per_edge(x)


def edge_setpoint(x: jax.Array) -> jax.Array:
    """An edge set point shaped to broadcast against ``(E, n, B)``."""
    return setpoint(x)


def reference_terms(net: "Network", t) -> tuple[jax.Array, jax.Array, jax.Array]:
    """``(q_d, q_d', q_d'')`` at ``t``, each ``(n, 1)`` to broadcast against ``(N, n, B)``."""
    qd, dqd, ddqd = net.reference.derivatives(t, net.dim)
    return qd[:, None], dqd[:, None], ddqd[:, None]


def agent_map(net: "Network", fn, *arrays: jax.Array) -> jax.Array:
    """Apply a one-agent function ``fn(model, *xs)`` to ``(N, n, B)`` arrays.

    The model is vmapped over agents (per-agent parameters) and the batch (last axis); ``fn``
    may return a tuple of ``(n,)`` arrays (each mapped alike).
    """
    model = net.model.broadcast_agents(net.num_agents)
    k = len(arrays)
    over_batch = jax.vmap(fn, in_axes=(None,) + (-1,) * k, out_axes=-1)
    over_agents = jax.vmap(over_batch, in_axes=(model.agent_axes(),) + (0,) * k, out_axes=0)
    return over_agents(model, *arrays)


def inverse_dynamics(net: "Network", q, v, a, w) -> jax.Array:
    """``M(q) a + C(q, v) w + g(q)`` for every agent and sample, ``(N, n, B)``."""
    return agent_map(net, lambda m, q, v, a, w: m.inverse_dynamics(q, v, a, w), q, v, a, w)


def kinetic_form(net: "Network", q, s) -> jax.Array:
    """``1/2 sum_i s_i^T M_i(q_i) s_i``, ``(B,)``."""
    per = agent_map(net, lambda m, q, s: 0.5 * s @ (m.mass(q) @ s), q, s)  # (N, B)
    return per.sum(0)


def weighted_square(w: jax.Array, x: jax.Array) -> jax.Array:
    """``sum w x^2`` over all but the batch axis: ``x (*, n, B)`` to ``(B,)``."""
    return (w * x * x).reshape(-1, x.shape[-1]).sum(0)


def concrete_node(x, N: int, n: int) -> np.ndarray:
    """A concrete node gain as ``(N, n)`` numpy."""
    a = np.asarray(x, dtype=float)
    if a.ndim == 1:
        a = a[:, None]
    return np.broadcast_to(a, (N, n))


def concrete_edge(x, E: int, n: int) -> np.ndarray:
    """A concrete edge gain as ``(E, n)`` numpy."""
    return concrete_node(x, E, n)
