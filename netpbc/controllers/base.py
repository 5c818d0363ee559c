"""The law interface: what a distributed law gives and what certify, tuning, sweeps and the CLI use.

A law is an :class:`equinox.Module` whose array fields are its gains, with one file in
``netpbc/controllers/`` and a ``@register`` line (docs/EXTENDING.md walks through writing one).
Inside a rollout every network array is ``(N, n, B)`` (agents, dofs, batch last) and every edge
array ``(E, n, B)``; node gains broadcast as ``(N, n, 1)`` (or act as ``(N, n, n)`` matrices),
edge gains as ``(E, n, 1)``.

What a law implements (``t`` scalar, ``q, v: (N, n, B)``, ``zeta: (E, n, B)`` or None):

==============================  ===========================================================
``computed_torque``             ``(a_r, w, f, dzeta/dt)``: the law is
                                ``tau = M a_r + C(q, v) w + g - f_p(q, w) + f`` (the fast path);
``closed_loop``                 or directly ``(tau, dzeta/dt)`` (default: from the above)
``storage`` (abstract)          ``S``, ``(B,)``
``storage_rate``                closed form of ``dS/dt`` along the closed loop (default: the
                                JVP of ``storage`` along the vector field, an autodiff fallback)
``tuning_storage``              the storage tuning's ``"storage"`` objective decays, ``(B,)``
                                (default: ``storage``; a law whose ``S`` misses a tuned gain
                                gives one that depends on all of them)
``guarantee``                   :data:`EXPONENTIAL` or :data:`NON_INCREASING`
``block_rates``                 ``{"beta_paper", "beta_tight"}`` given per-agent ``lambda_max(M_i)``
``equilibrium_edge_state``      the edge state of the equilibrium the certificate is about
``reference_gains``             tuning's reference value of every tunable gain
``fastest_rate``/``gain_caps``  the step-size rule of :mod:`tuning.bounds`
``equilibrium_spectrum``        the linearization's eigenvalues in closed form, or None (``check_dt``)
==============================  ===========================================================

A law's damping gain of ``s`` listed in ``inertia_gains`` also takes ``netpbc.gains.InertiaScaled(k)``,
``K(q) = k M(q)``; the law applies it with :mod:`netpbc.controllers.inertia_scaled`'s helpers.

Passive forces ``f_p(q, v)`` of the model (joint damping and springs, :meth:`Model.passive`)
are compensated in the reference terms: the torque holds ``-f_p(q, w)`` with ``w`` the law's
reference velocity, so the closed loop sees ``f_p(q, v) - f_p(q, w)`` (``-D s`` for linear
dampers): every theorem then holds with ``K + D`` (docs/THEORY.md, "Certificates and tight rates").
"""

from __future__ import annotations

import abc
from typing import Any, ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._checks import as_float, check_positive, check_setpoint_shape, is_concrete, per_edge, setpoint
from ..state import State

EXPONENTIAL = "exponential"  #: ``S(t) <= S(0) exp(-beta_tight t)``
NON_INCREASING = "non-increasing"  #: ``S(t) <= S(s)`` for ``t >= s``

LAWS: dict[str, type] = {}  #: the registry: ``{Controller.name: class}`` (scenario files, CLI)


def register(cls: type) -> type:
    """Class decorator: add a law to :data:`LAWS` under its ``name`` (scenario files, the CLI)."""
    if not (isinstance(cls, type) and issubclass(cls, Controller)):
        raise ValueError(f"register expects a Controller subclass, got {cls!r}.")
    if not cls.name or not cls.name.isidentifier():
        raise ValueError(f"{cls.__name__}.name must be a non-empty identifier, got {cls.name!r}.")
    if cls.name in LAWS and LAWS[cls.name].__qualname__ != cls.__qualname__:
        raise ValueError(f"a law named {cls.name!r} is already registered ({LAWS[cls.name].__name__}).")
    LAWS[cls.name] = cls
    return cls


def law_class(name: str) -> type:
    """The registered law called ``name`` (a clear error listing the known ones)."""
    if name not in LAWS:
        raise ValueError(f"unknown law {name!r}; registered laws are {sorted(LAWS)}.")
    return LAWS[name]


class Controller(eqx.Module):
    """Base class of the laws. Subclasses set the class attributes and implement the methods below.

    Class attributes:
        name: short identifier (registry key) used in scenario files, tables and the CLI.
        title: the paper's name for the law.
        node_gains / edge_gains / setpoints: field names by kind (validation, sampling, tuning).
        matrix_gains: gains that may also be full symmetric positive definite matrices
            ``(N, n, n)`` (one ``n x n`` block per agent; ``(E, n, n)`` per edge), as the paper allows.
        inertia_gains: damping gains of ``s`` that may also be ``netpbc.gains.InertiaScaled(k)``,
            ``K(q) = k M(q)``; the law then applies them with the helpers of
            :mod:`netpbc.controllers.inertia_scaled` (``damp``, ``damping_power``, ``damping_rates``).
        reference_gains: ``{gain: value}``: tuning's reference gains (the effort normaliser
            ``tau0``), the paper's Section 5 values for the built-in laws.
        options: ``{argument: type}`` of the constructor's non-gain (static) options a scenario
            file may set, e.g. ``{"backstepping": bool}``.
        has_edge_state: the law integrates an edge state (``zeta`` or ``z``).
        needs_connected: its guarantee needs a connected graph.
        needs_edges: refuses an empty edge list.
        has_agent_state: the law integrates a state of its own per agent, ``State.xi (N, p, B)``
            (the adaptive laws' ``theta_hat``): :meth:`init_agent_state`, :meth:`with_agent_state`,
            :meth:`agent_state_rate`.
        covers_plant_error: the law's theorem holds when the plant's inertial parameters differ from
            its model's (an effect that ``replaces_plant``, :class:`~netpbc.effects.ModelError`, with
            a true model of the same structure): the adaptive laws.
    """

    name: ClassVar[str] = ""
    title: ClassVar[str] = ""
    node_gains: ClassVar[tuple[str, ...]] = ()
    edge_gains: ClassVar[tuple[str, ...]] = ()
    setpoints: ClassVar[tuple[str, ...]] = ()
    matrix_gains: ClassVar[tuple[str, ...]] = ()
    inertia_gains: ClassVar[tuple[str, ...]] = ()
    reference_gains: ClassVar[dict[str, float]] = {}
    options: ClassVar[dict[str, type]] = {}
    has_edge_state: ClassVar[bool] = False
    needs_connected: ClassVar[bool] = False
    needs_edges: ClassVar[bool] = False
    has_agent_state: ClassVar[bool] = False
    covers_plant_error: ClassVar[bool] = False

    # ------------------------------------------------------------------ construction
    def _set_gains(self, **gains: Any) -> None:
        for key, value in gains.items():
            setattr(self, key, self._check_gain(key, value))

    def _check_gain(self, key: str, value: Any) -> jax.Array:
        if getattr(value, "inertia_scaled", False):  # a state-dependent gain form: asks the object
            if key not in self.inertia_gains:
                accepts = f"; it accepts one for {list(self.inertia_gains)}" if self.inertia_gains else ""
                raise ValueError(f"{type(self).__name__}.{key} does not accept an inertia-scaled gain {value!r} (its "
                                 f"closed loop does not damp s through {key}){accepts}; pass a constant gain.")
            return value
        arr = as_float(value, key)
        if key in self.setpoints:
            if is_concrete(arr) and not np.all(np.isfinite(np.asarray(arr))):
                raise ValueError(f"{key} must be finite, got {np.asarray(arr)}.")
        elif arr.ndim == 3:  # a matrix gain: SPD here, its shape against N, n in validate()
            if key in self.matrix_gains and arr.shape[-1] == arr.shape[-2]:
                check_spd(arr, key)
        elif key in self.matrix_gains and arr.ndim == 2 and arr.shape[0] == arr.shape[1] and is_concrete(arr) \
                and np.any(np.asarray(arr) <= 0) and np.allclose(np.asarray(arr), np.asarray(arr).T):
            raise ValueError(
                f"{key} has shape {tuple(arr.shape)} and reads as one value per agent (edge) and dof, but some are <= 0; "
                f"a symmetric matrix shared by every agent is (1, n, n): pass {key}=G[None] (or one per agent, (N, n, n))."
            )
        else:
            check_positive(arr, key)
        return arr

    def is_affine(self) -> bool:
        """The law is affine in the state for linear agents: then ``simulate`` may roll linear agents
        out by transition matrices. Default False (safe); the four paper laws say True (Prop. 1
        not with a custom potential)."""
        return False

    @property
    def gains(self) -> dict[str, jax.Array]:
        """``{name: array}`` of the positive gains (not set points); ``k`` for an inertia-scaled gain."""
        return {k: _gain_value(getattr(self, k)) for k in self.node_gains + self.edge_gains}

    @property
    def tunable_gains(self) -> tuple[str, ...]:
        """The gains :func:`tuning.tune` may touch (all of :attr:`gains` by default)."""
        return self.node_gains + self.edge_gains

    def replace(self, **gains: Any) -> "Controller":
        """A copy with some gains or set points replaced (values may be traced)."""
        out = self
        for key, value in gains.items():
            if key not in self.node_gains + self.edge_gains + self.setpoints:
                raise ValueError(f"{type(self).__name__} has no gain {key!r}; it has {self.node_gains + self.edge_gains + self.setpoints}.")
            current = getattr(self, key, None)
            if getattr(current, "inertia_scaled", False) and not getattr(value, "inertia_scaled", False):
                value = type(current)(value)  # an array replaces k and keeps the form (tuning, sweeps)
            arr = self._check_gain(key, value)
            out = eqx.tree_at(lambda c, key=key: getattr(c, key), out, arr)
        return out

    def validate(self, graph, n: int) -> None:
        """Check gain shapes against ``N``, ``E``, ``n`` and the graph's structure."""
        N, E = graph.num_agents, graph.num_edges
        for key in self.node_gains:
            g = getattr(self, key)
            if getattr(g, "inertia_scaled", False):
                g.check_shape(key, N, n)
                continue
            check_gain_shape(g, key, N, n, "agent", key in self.matrix_gains)
        for key in self.edge_gains:
            check_gain_shape(getattr(self, key), key, E, n, "edge", key in self.matrix_gains)
        for key in self.setpoints:
            check_setpoint_shape(getattr(self, key), key, E, n)
        if self.needs_edges and E == 0:
            raise ValueError(
                f"{type(self).__name__} needs at least one edge, but the graph's edge list is empty; "
                "add edges (e.g. Graph.ring(N))."
            )
        if self.needs_connected and N > 1 and not graph.is_connected():  # (is_connected: no lists, fast at N = 1e7)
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

    # ------------------------------------------------------------------ the law's agent state
    # A law with a state of its own per agent (the adaptive laws' parameter estimate) keeps every
    # method's signature: the closed loop (netpbc.effects.field) first binds the current agent
    # state with with_agent_state(x.xi), then calls computed_torque, storage, ... on that copy.
    def init_agent_state(self, net: "Network", q0: jax.Array) -> jax.Array | None:
        """Initial agent state ``(N, p, B)`` from ``q0: (N, n, B)``; None for laws without one."""
        return None

    def with_agent_state(self, xi: jax.Array | None) -> "Controller":
        """A copy of the law holding the agent state ``xi (N, p, B)`` its methods then read.
        Default: the law itself (no agent state)."""
        return self

    def bound_agent_state(self) -> jax.Array | None:
        """The agent state bound by :meth:`with_agent_state`, ``(N, p, B)``, or None."""
        return None

    def agent_state_rate(self, net: "Network", t, q, v, zeta) -> jax.Array | None:
        """``d xi / dt``, ``(N, p, B)``, of the bound agent state (:meth:`with_agent_state`) along
        the closed loop; None for laws without one."""
        return None

    def computed_torque_and_agent_rate(self, net: "Network", t, q, v, zeta):
        """``(computed_torque(...), agent_state_rate(...))`` from one evaluation: a law with an
        agent state overrides it to share the work of the two (errors, regressor). Default: the
        two methods."""
        return self.computed_torque(net, t, q, v, zeta), self.agent_state_rate(net, t, q, v, zeta)

    def computed_torque(self, net: "Network", t, q, v, zeta):
        """``(a_r, w, f, dzeta/dt)`` when the law is ``tau = M a_r + C(q, v) w + g - f_p(q, w) + f``
        (``a_r, w, f: (N, n, B)``; ``f_p`` the model's passive force, compensated at the
        reference velocity ``w``), else None. :meth:`Network.vector_field` then evaluates the law
        and the plant in one pass over each agent's model (:meth:`Model.computed_torque_dynamics`)."""
        return None

    def closed_loop(self, net: "Network", t, q, v, zeta):
        """``(tau (N, n, B), dzeta/dt (E, n, B) or None)`` at time ``t``. Default: from
        :meth:`computed_torque` (a law implements one of the two)."""
        ct = self.computed_torque(net, t, q, v, zeta)
        if ct is None:
            raise NotImplementedError(f"{type(self).__name__} implements neither computed_torque nor closed_loop.")
        a_r, w, f, zeta_dot = ct
        return reference_torque(net, q, v, a_r, w) + f, zeta_dot

    @abc.abstractmethod
    def storage(self, net: "Network", t, q, v, zeta) -> jax.Array:
        """The law's storage function ``S``, ``(B,)``, zero at :meth:`equilibrium`."""

    def storage_rate(self, net: "Network", t, q, v, zeta) -> jax.Array:
        """The closed form of ``dS/dt`` along the closed loop, ``(B,)``.

        Default (a law without a closed form): the JVP of :meth:`storage` along the vector field,
        exact but not an independent check (certify's ``rate_residual`` is then 0 by construction).
        """
        x = State(q, v, zeta, self.bound_agent_state())
        dx, _ = net.vector_field(t, x)
        return jax.jvp(lambda tt, xx: net.storage(tt, xx), (t, x), (jnp.ones_like(t), dx))[1]

    def tuning_storage(self, net: "Network", t, q, v, zeta) -> jax.Array:
        """The storage function tuning's ``"storage"`` objective normalises and integrates, ``(B,)``.

        Zero exactly at :meth:`equilibrium` and positive elsewhere, and it must depend on every
        gain in :attr:`tunable_gains` (else the cost cannot tune that gain: docs/TUNING.md, "Which
        storage"). Default: :meth:`storage`. A law whose ``S`` leaves out part of the state (Cor. 1's
        ``S_s = 1/2 s^T M s`` misses ``q~`` and with it ``Pi`` and ``Delta``) overrides it in its own file.
        """
        return self.storage(net, t, q, v, zeta)

    def has_own_tuning_storage(self) -> bool:
        """The law gives its own :meth:`tuning_storage` (not :meth:`storage`)."""
        return type(self).tuning_storage is not Controller.tuning_storage

    def has_closed_form_rate(self) -> bool:
        """The law gives its own :meth:`storage_rate` (not the autodiff fallback)."""
        return type(self).storage_rate is not Controller.storage_rate

    # ------------------------------------------------------------------ the guarantee
    def guarantee(self) -> str:
        """What the certificate checks: :data:`EXPONENTIAL` (``S <= S(0) e^{-beta_tight t}``) or
        :data:`NON_INCREASING`. Default exponential."""
        return EXPONENTIAL

    def relative_position_offset(self, net: "Network", q, zeta) -> jax.Array | None:
        """For a law whose edge state integrates the relative positions (Arcak's ``z' = B^T v``):
        ``zeta - B^T q``, ``(E, n, B)``, constant along its nominal closed loop, so that its edge
        state's set point is a formation of the agents; a change of it (an edge switched off while
        the agents move) offsets the formation. None (default) for laws without one."""
        return None

    def equilibrium_edge_state(self, net: "Network", q: jax.Array) -> jax.Array | None:
        """The edge state ``(E, n, B)`` at the equilibrium with positions ``q``; None without one."""
        return None

    def equilibrium(self, net: "Network", t, dtype=None):
        """The state the certificate is about, one sample: ``q = 1 (x) q_d(t)``, ``v = 1 (x) q_d'(t)``
        (``(N, n, 1)``) and the law's equilibrium edge state; ``S = 0`` there."""
        dtype = dtype or jnp.result_type(float)
        qd, dqd, _ = net.reference.derivatives(jnp.asarray(t, dtype), net.dim)
        shape = (net.num_agents, net.dim, 1)
        q = jnp.broadcast_to(qd[None, :, None], shape).astype(dtype)
        v = jnp.broadcast_to(dqd[None, :, None], shape).astype(dtype)
        zeta = self.equilibrium_edge_state(net, q)
        return State(q, v, None if zeta is None else jnp.asarray(zeta, dtype))

    def block_rates(self, net: "Network", lam_bar: np.ndarray) -> dict[str, np.ndarray]:
        """``{"beta_paper", "beta_tight"}`` (1/s, ``(B,)``) given ``lam_bar: (B, N)``, an upper bound
        of ``lambda_max(M_i(q_i))`` per sample and agent along the trajectory. Default NaN."""
        nan = np.full(np.shape(lam_bar)[:1], np.nan)
        return {"beta_paper": nan, "beta_tight": nan}

    def rates(self, net: "Network", lam_max_M: np.ndarray) -> dict[str, np.ndarray]:
        """The certified rates given the largest ``lambda_max(M)`` met: ``(B,)`` (over agents) or
        ``(B, N)`` (per agent). Where the model has a rigorous bound over all ``q``
        (:meth:`Model.mass_upper_bound`) the rates use it instead, so they hold along the whole
        trajectory. NaN for laws whose guarantee is :data:`NON_INCREASING`."""
        lam = mass_bounds(net, lam_max_M)
        if self.guarantee() != EXPONENTIAL:
            nan = np.full(lam.shape[:1], np.nan)
            return {"beta_paper": nan, "beta_tight": nan}
        return self.block_rates(net, lam)

    # ------------------------------------------------------------------ the step-size rule (tuning.bounds)
    def equilibrium_spectrum(self, net: "Network") -> np.ndarray | None:
        """The eigenvalues (1/s) of the nominal closed loop linearized at :meth:`equilibrium` at
        ``t = 0``, in closed form, where the law's fastest rates do not depend on the state (an
        inertia-scaled damping gain): ``check_dt`` then uses them and forms no Jacobian
        (:func:`netpbc.stability.max_stable_dt`). Default None (the Jacobian is formed)."""
        return None

    def fastest_rate(self, net: "Network", m: float, L1: float) -> float:
        """An upper estimate of the fastest closed-loop rate (1/s) at the equilibrium, given
        ``m = lambda_min(M)`` over the agents and ``L1 = lambda_max`` of the unweighted
        Laplacian (tuning/bounds.py's rule). Default: no rule (raises)."""
        raise ValueError(f"no rate rule for {type(self).__name__}; pass bounds=(low, high) explicitly.")

    def gain_caps(self, net: "Network", r: float, m: float, L1: float) -> dict[str, float]:
        """``{gain: high}`` so that every gain's share of :meth:`fastest_rate` is at most its part
        of ``r = margin / dt``; empty when the law has no rule (gains only kept positive)."""
        return {}

    # ------------------------------------------------------------------ display
    def describe(self) -> str:
        """One line: the law's name and gains."""
        parts = []
        for k in self.node_gains + self.edge_gains + self.setpoints:
            x = getattr(self, k)
            if getattr(x, "inertia_scaled", False):
                parts.append(f"{k}={x!r}")
                continue
            parts.append(f"{k}={float(x):g}" if is_concrete(x) and x.size == 1 else f"{k}=<{tuple(x.shape)}>")
        return f"{type(self).__name__}({', '.join(parts)})"

    def __repr__(self) -> str:
        return self.describe()


# ---------------------------------------------------------------------- gains
def _gain_value(x):
    """A gain's array: ``k`` of an inertia-scaled gain, else ``x``."""
    return x.k if getattr(x, "inertia_scaled", False) else x


def check_gain_shape(x: jax.Array, name: str, count: int, n: int, what: str, matrix: bool) -> None:
    """A gain is a scalar, ``(count,)``, ``(count, n)`` or (matrix gains) ``(count, n, n)``, one
    symmetric positive definite matrix per agent (edge), or ``(1, n, n)``, one matrix shared by
    all (a bare ``(n, n)`` is refused: it reads as ``(count, n)`` when ``count == n``)."""
    symbol = "N" if what == "agent" else "E"
    ok = ((), (count,), (count, n)) + (((count, n, n), (1, n, n)) if matrix else ())
    if tuple(x.shape) not in ok:
        extra = (f", ({symbol}, n, n) = ({count}, {n}, {n}) (a symmetric positive definite matrix per {what}) "
                 f"or (1, n, n) = (1, {n}, {n}) (one matrix shared by every {what}: pass G[None])") if matrix else ""
        raise ValueError(
            f"{name} has shape {tuple(x.shape)}; expected a scalar, ({symbol},) = ({count},) "
            f"(one per {what}), ({symbol}, n) = ({count}, {n}) (one per {what} and dof){extra}."
        )


def check_spd(x: jax.Array, name: str) -> None:
    """Refuse a matrix gain ``(N, n, n)`` that is not symmetric positive definite (skipped for tracers)."""
    if not is_concrete(x):
        return
    a = np.asarray(x, dtype=float)
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} must be finite; pass a symmetric positive definite matrix per agent.")
    asym = np.abs(a - np.swapaxes(a, -1, -2)).max(axis=(-1, -2))
    scale = np.abs(a).max(axis=(-1, -2))
    bad = np.flatnonzero(asym > 1e-12 * np.maximum(scale, 1.0))
    if bad.size:
        raise ValueError(f"{name}[{bad[0]}] is not symmetric (|G - G^T| = {asym[bad[0]]:.3g}); the paper's "
                         f"gains are symmetric positive definite: pass (G + G^T) / 2.")
    ev = np.linalg.eigvalsh(a)
    bad = np.flatnonzero(ev[:, 0] <= 0)
    if bad.size:
        raise ValueError(f"{name}[{bad[0]}] is not positive definite (smallest eigenvalue {ev[bad[0], 0]:.4g}); "
                         f"the paper's theorems need positive definite gains.")


def node(x: jax.Array) -> jax.Array:
    """A diagonal node gain shaped to broadcast against ``(N, n, B)`` (see :func:`apply_node`)."""
    if x.ndim == 0:
        return x
    if x.ndim == 1:
        return x[:, None, None]
    return x[:, :, None]


def apply_node(G: jax.Array, x: jax.Array) -> jax.Array:
    """``G_i x_i`` per agent (or edge) for ``x: (N, n, B)``: ``G`` scalar, ``(N,)``, ``(N, n)``,
    ``(N, n, n)`` or ``(1, n, n)`` (one shared matrix)."""
    if G.ndim == 3:
        return jnp.matmul(G, x)
    return node(G) * x


def apply_edge(G: jax.Array, x: jax.Array) -> jax.Array:
    """``G_k x_k`` per edge for ``x: (E, n, B)``: ``G`` scalar, ``(E,)``, ``(E, n)`` or ``(E, n, n)``."""
    return apply_node(G, x)


def edge(x: jax.Array) -> jax.Array:
    """An edge gain shaped to broadcast against ``(E, n, B)``."""
    return per_edge(x)


def edge_setpoint(x: jax.Array) -> jax.Array:
    """An edge set point shaped to broadcast against ``(E, n, B)``."""
    return setpoint(x)


def node_matrices(x, N: int, n: int) -> np.ndarray:
    """A concrete node gain as ``(N, n, n)`` numpy matrices."""
    a = np.asarray(x, dtype=float)
    if a.ndim == 3:
        return np.broadcast_to(a, (N, n, n))
    return np.einsum("ij,jk->ijk", concrete_node(a, N, n), np.eye(n))


def agent_extremes(x, N: int, n: int, add=None) -> tuple[np.ndarray, np.ndarray]:
    """``(lambda_min, lambda_max)`` per agent ``(N,)`` of a concrete node gain (plus ``add (N, n, n)``)."""
    G = node_matrices(x, N, n)
    if add is not None:
        G = G + add
    ev = np.linalg.eigvalsh(0.5 * (G + np.swapaxes(G, -1, -2)))
    return ev[:, 0], ev[:, -1]


def gain_max(x) -> float:
    """Largest entry (or eigenvalue, for matrix gains ``(N, n, n)``) of a concrete gain."""
    a = np.asarray(x, dtype=float)
    return float(np.linalg.eigvalsh(a)[..., -1].max()) if a.ndim == 3 else float(a.max())


def concrete_node(x, N: int, n: int) -> np.ndarray:
    """A concrete diagonal node gain as ``(N, n)`` numpy."""
    a = np.asarray(x, dtype=float)
    if a.ndim == 1:
        a = a[:, None]
    return np.broadcast_to(a, (N, n))


def concrete_edge(x, E: int, n: int) -> np.ndarray:
    """A concrete edge gain as ``(E, n)`` numpy."""
    return concrete_node(x, E, n)


# ---------------------------------------------------------------------- shared network pieces
def reference_terms(net: "Network", t) -> tuple[jax.Array, jax.Array, jax.Array]:
    """``(q_d, q_d', q_d'')`` at ``t``, each ``(n, 1)`` to broadcast against ``(N, n, B)``."""
    qd, dqd, ddqd = net.reference.derivatives(t, net.dim)
    return qd[:, None], dqd[:, None], ddqd[:, None]


def agent_map(net: "Network", fn, *arrays: jax.Array) -> jax.Array:
    """Apply a one-agent function ``fn(model, *xs)`` to ``(N, n, B)`` arrays.

    The model is vmapped over agents (per-agent parameters) and the batch (last axis); ``fn``
    may return a tuple of ``(n,)`` arrays (each mapped alike).
    """
    return model_map(net.model, net.num_agents, fn, *arrays)


def model_map(model, N: int, fn, *arrays: jax.Array) -> jax.Array:
    """:func:`agent_map` for a model of ``N`` agents outside a network (``arrays: (N, n, B)``)."""
    model = model.broadcast_agents(N)
    k = len(arrays)
    over_batch = jax.vmap(fn, in_axes=(None,) + (-1,) * k, out_axes=-1)
    over_agents = jax.vmap(over_batch, in_axes=(model.agent_axes(),) + (0,) * k, out_axes=0)
    return over_agents(model, *arrays)


def passive_force(net: "Network", q, v) -> jax.Array | None:
    """The model's passive force ``f_p(q, v)``, ``(N, n, B)``; None when the model has none."""
    if not net.model.has_passive_forces():
        return None
    return agent_map(net, lambda m, q, v: m.passive(q, v), q, v)


def compensated_feedback(net: "Network", q, w, f) -> jax.Array:
    """``f - f_p(q, w)``: a computed-torque law's feedback with the passive force compensated at
    the reference velocity ``w`` (``f`` unchanged when the model has no passive force)."""
    fp = passive_force(net, q, w)
    return f if fp is None else f - fp


def reference_torque(net: "Network", q, v, a, w) -> jax.Array:
    """``M(q) a + C(q, v) w + g(q) - f_p(q, w)`` for every agent and sample, ``(N, n, B)``."""
    tau = agent_map(net, lambda m, q, v, a, w: m.inverse_dynamics(q, v, a, w), q, v, a, w)
    return compensated_feedback(net, q, w, tau)


def passive_power(net: "Network", q, v, w, s) -> jax.Array:
    """``s^T [f_p(q, v) - f_p(q, w)]`` summed over agents, ``(B,)``: what the model's passive force
    adds to ``dS/dt`` once compensated at ``w`` (``-s^T D s`` for linear dampers; 0 without)."""
    if not net.model.has_passive_forces():
        return jnp.zeros(q.shape[-1], q.dtype)
    diff = passive_force(net, q, v) - passive_force(net, q, w)
    return (s * diff).reshape(-1, q.shape[-1]).sum(0)


def kinetic_form(net: "Network", q, s) -> jax.Array:
    """``1/2 sum_i s_i^T M_i(q_i) s_i``, ``(B,)``."""
    per = agent_map(net, lambda m, q, s: 0.5 * s @ (m.mass(q) @ s), q, s)  # (N, B)
    return per.sum(0)


def weighted_square(w: jax.Array, x: jax.Array) -> jax.Array:
    """``sum w x^2`` over all but the batch axis: ``x (*, n, B)`` to ``(B,)``."""
    return (w * x * x).reshape(-1, x.shape[-1]).sum(0)


def node_quadratic(G: jax.Array, x: jax.Array) -> jax.Array:
    """``sum_i x_i^T G_i x_i`` for ``x: (N, n, B)``, ``(B,)`` (any node gain shape)."""
    return (x * apply_node(G, x)).reshape(-1, x.shape[-1]).sum(0)


# ---------------------------------------------------------------------- per-agent constants of the rates
def damping_matrices(net: "Network") -> np.ndarray | None:
    """``D_i = -d f_p / d v`` per agent at ``q_d(0)``, ``(N, n, n)`` numpy; None without passive forces."""
    if not net.model.has_passive_forces():
        return None
    N, n = net.num_agents, net.dim
    qd = net.reference.derivatives(jnp.zeros((), jnp.result_type(float)), n)[0]
    q = jnp.broadcast_to(qd[None, :, None], (N, n, 1))
    D = agent_map(net, lambda m, qi: m.damping_matrix(qi).reshape(-1), q)  # (N, n*n, 1)
    D = np.asarray(D, dtype=float)[..., 0].reshape(N, n, n)
    return 0.5 * (D + np.swapaxes(D, -1, -2))


def damped_gain_min(net: "Network", K) -> np.ndarray:
    """``lambda_min(K_i + D_i)`` per agent ``(N,)``: the damping gain with the model's damping."""
    return agent_extremes(K, net.num_agents, net.dim, damping_matrices(net))[0]


def mass_bounds(net: "Network", lam_max_M) -> np.ndarray:
    """``(B, N)``: the model's rigorous ``lambda_max(M_i)`` bound where it has one, else the
    observed ``lam_max_M`` (``(B,)`` over agents or ``(B, N)`` per agent)."""
    from ..models.mass_bound import mass_upper_bound

    lam = np.asarray(lam_max_M, dtype=float)
    lam = lam.reshape(lam.shape[:1] + (-1,)) if lam.ndim else lam.reshape(1, 1)
    N = net.num_agents
    bound = mass_upper_bound(net.model, N)
    if bound is not None:
        return np.broadcast_to(bound, (lam.shape[0], N)).copy()
    return np.broadcast_to(lam, (lam.shape[0], N)).copy()


def min_over_agents(num: np.ndarray, lam_bar: np.ndarray) -> np.ndarray:
    """``min_i 2 num_i / lam_bar_i`` per sample: ``num (N,)``, ``lam_bar (B, N)`` to ``(B,)``."""
    return np.min(2.0 * num[None, :] / lam_bar, axis=1)
