"""Adaptive Corollary 1: Slotine-Li synchronized tracking with the inertial parameters estimated.

Corollary 1's law (:class:`~netpbc.controllers.SlotineLiSync`) cancels ``M a_r + C(q, v) v_r + g``
with the law's model. That form is linear in the inertial parameters ``theta`` (Slotine and Li,
"On the adaptive control of robot manipulators"): ``M a_r + C(q, v) v_r + g = Y(q, v, v_r, a_r) theta``
with the regressor of :meth:`Model.regressor`. The adaptive law replaces ``theta`` by an estimate
``theta_hat_i`` per agent, its agent state (``State.xi``, ``(N, p, B)``)::

    v_r = 1 (x) q_d' - (A (x) I) q~,   s = v - v_r,   a_r = 1 (x) q_d'' - (A (x) I)(v - 1 (x) q_d')
    tau_i = Y_i theta_hat_i - f_p(q_i, v_r,i) - K_i s_i,            theta_hat_i' = -Gamma_i Y_i^T s_i

with ``Y_i = Y(q_i, v_i, v_r,i, a_r,i)`` and ``theta_hat_i(0)`` the network model's
``inertial_parameters()`` (or ``theta0``). With the plant's true parameters ``theta_i`` (those of
:class:`netpbc.effects.ModelError`'s ``plant``, else the network's model) and
``theta~ = theta_hat - theta``, the closed loop is ``q~' = -(A (x) I) q~ + s``,
``M s' + C s + K s = Y theta~`` and the storage::

    S = 1/2 sum_i s_i^T M_i(q_i) s_i + 1/2 sum_i theta~_i^T Gamma_i^-1 theta~_i,     S' = -s^T (K + D) s <= 0

(the cross terms ``s^T Y theta~`` cancel). ``S`` is non-increasing, so ``s`` and ``theta~`` stay
bounded; ``s`` is square integrable with a bounded derivative, so ``s -> 0`` (Barbalat) and then
``q~ -> 0`` (the stable filter ``q~' = -A q~ + s``). No exponential rate is claimed (it would
need persistent excitation), and ``theta_hat`` need not converge to ``theta``
(docs/THEORY.md, "Adaptive laws").

Implementation: the torque is written as Cor. 1's computed-torque terms with the law's model
plus ``Y (theta_hat - theta_0)`` (``theta_0`` the model's parameters), since
``Y theta_0 = M_0 a_r + C_0 v_r + g_0``: the fused pass of :meth:`Network.vector_field` is kept,
and with ``theta_hat = theta_0`` the law is Cor. 1's to the operation. Projection: none. The law
never inverts an estimated mass matrix, so an estimate that is not physically consistent (a
negative mass on the way) does not break the law or the storage argument; the plant's own
dynamics stay those of the true model. Passive forces (joint dampers) are compensated with the
law's model and not adapted.
"""

from __future__ import annotations

from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._checks import as_float, is_concrete
from .base import NON_INCREASING, apply_node, kinetic_form, node_quadratic, passive_power, register
from .slotine_li_sync import SlotineLiSync


def _agent_parameters(model, N: int) -> jax.Array:
    """``model.inertial_parameters()`` per agent, ``(N, p)``."""
    m = model.broadcast_agents(N)
    return jax.vmap(lambda mi: mi.inertial_parameters(), in_axes=(m.agent_axes(),))(m)


def plant_model(net):
    """The plant's (true) model: the network's model passed through every effect that
    ``replaces_plant`` (:class:`netpbc.effects.ModelError`), else the network's model."""
    model = net.model
    for e in net.effects:
        if getattr(e, "replaces_plant", False):
            model = e.plant_model(model)
    return model


def with_model(net, model):
    """``net`` with another agent model (no validation: used inside traces)."""
    return eqx.tree_at(lambda n: n.model, net, model)


def apply_gamma(G: jax.Array, y: jax.Array) -> jax.Array:
    """``Gamma_i y_i`` for ``y: (N, p, B)``: ``G`` scalar, ``(N,)``, ``(p, p)`` or ``(N, p, p)``."""
    if G.ndim == 0:
        return G * y
    if G.ndim == 1:
        return G[:, None, None] * y
    return jnp.matmul(jnp.broadcast_to(G, (y.shape[0],) + G.shape[-2:]), y)


def gamma_inverse_quadratic(G: jax.Array, y: jax.Array) -> jax.Array:
    """``sum_i y_i^T Gamma_i^-1 y_i`` for ``y: (N, p, B)``, ``(B,)``."""
    if G.ndim <= 1:
        w = 1.0 / (G if G.ndim == 0 else G[:, None, None])
        return (w * y * y).reshape(-1, y.shape[-1]).sum(0)
    Gb = jnp.broadcast_to(G, (y.shape[0],) + G.shape[-2:])
    return (y * jnp.linalg.solve(Gb, y)).reshape(-1, y.shape[-1]).sum(0)


@register
class AdaptiveSlotineLiSync(SlotineLiSync):
    """Adaptive Corollary 1: Slotine-Li synchronized tracking with per-agent parameter estimates.

    Args:
        Pi: tracking gain ``Pi`` (1/s): scalar, ``(N,)``, ``(N, n)`` or ``(N, n, n)``.
        Delta: synchronization weights ``Delta`` (1/s): scalar, ``(E,)``, ``(E, n)`` or ``(E, n, n)``.
        K: damping gain ``K``: scalar, ``(N,)``, ``(N, n)`` or ``(N, n, n)``.
        Gamma: adaptation gain (units of ``theta^2 / (N m rad)`` per s): scalar, ``(N,)`` (one per
            agent), ``(p, p)`` (one symmetric positive definite matrix) or ``(N, p, p)``.
        theta0: the initial estimate, ``(p,)`` or ``(N, p)``; None (default): the network model's
            ``inertial_parameters()``.

    The estimate ``theta_hat (N, p, B)`` is the law's agent state (``State.xi``,
    ``Trajectory.xi``); it is bound to the law by :meth:`with_agent_state`.
    """

    Gamma: jax.Array
    theta0: jax.Array | None
    theta_hat: jax.Array | None

    name = "adaptive_slotine_li_sync"
    title = "Adaptive Cor. 1: Slotine-Li synchronization, estimated parameters"
    node_gains = ("Pi", "K", "Gamma")
    reference_gains = {"Pi": 3.5, "Delta": 1.0, "K": 12.0, "Gamma": 1.0}
    has_agent_state: ClassVar[bool] = True
    covers_plant_error: ClassVar[bool] = True

    def __init__(self, Pi=3.5, Delta=1.0, K=12.0, Gamma=1.0, theta0=None):
        self._set_gains(Pi=Pi, Delta=Delta, K=K, Gamma=Gamma)
        self.theta0 = None if theta0 is None else as_float(theta0, "theta0")
        self.theta_hat = None

    # ------------------------------------------------------------------ gains
    def _check_gain(self, key, value):
        if key != "Gamma":
            return super()._check_gain(key, value)
        arr = as_float(value, "Gamma")
        if arr.ndim not in (0, 1, 2, 3) or (arr.ndim >= 2 and arr.shape[-1] != arr.shape[-2]):
            raise ValueError(f"Gamma has shape {tuple(arr.shape)}; expected a scalar, (N,) (one per agent), "
                             "(p, p) (one symmetric positive definite matrix) or (N, p, p).")
        if arr.ndim >= 2:
            from .base import check_spd

            check_spd(arr.reshape((-1,) + arr.shape[-2:]), "Gamma")
        elif is_concrete(arr) and not np.all(np.asarray(arr) > 0):
            raise ValueError(f"Gamma must be > 0, got {np.asarray(arr)}; the adaptation gain is positive definite.")
        return arr

    def validate(self, graph, n: int) -> None:
        """Cor. 1's checks (with ``Gamma`` left out: its shape is ``p``'s, checked against the model
        by :meth:`init_agent_state`), and ``Gamma (N,)`` or ``(N, p, p)`` against ``N``."""
        G = self.Gamma
        if G.ndim in (1, 3) and G.shape[0] != graph.num_agents:
            raise ValueError(f"Gamma has shape {tuple(G.shape)}; its first axis must be N = {graph.num_agents} "
                             "(one per agent), or pass a scalar or one (p, p) matrix.")
        SlotineLiSync.validate(eqx.tree_at(lambda c: c.Gamma, self, jnp.ones(())), graph, n)

    def is_affine(self) -> bool:
        return False

    def guarantee(self) -> str:
        return NON_INCREASING

    def block_rates(self, net, lam_bar):
        nan = np.full(np.shape(lam_bar)[:1], np.nan)
        return {"beta_paper": nan, "beta_tight": nan}

    # ------------------------------------------------------------------ the agent state
    def initial_estimate(self, net) -> jax.Array:
        """``theta_hat(0)`` per agent, ``(N, p)``: ``theta0`` or the model's parameters."""
        N = net.num_agents
        th = _agent_parameters(net.model, N)
        if self.theta0 is not None:
            if self.theta0.shape not in ((th.shape[1],), th.shape):
                raise ValueError(f"theta0 has shape {tuple(self.theta0.shape)}; expected (p,) = ({th.shape[1]},) or "
                                 f"(N, p) = {tuple(th.shape)} ({type(net.model).__name__}.inertial_parameters()).")
            th = jnp.broadcast_to(self.theta0, th.shape).astype(th.dtype)
        return th

    def init_agent_state(self, net, q0):
        th = self.initial_estimate(net)
        p = th.shape[1]
        if self.Gamma.ndim >= 2 and self.Gamma.shape[-1] != p:
            raise ValueError(f"Gamma has shape {tuple(self.Gamma.shape)} but {type(net.model).__name__} has p = {p} "
                             f"inertial parameters: pass a ({p}, {p}) or (N, {p}, {p}) matrix, or a scalar.")
        return jnp.broadcast_to(th[..., None].astype(q0.dtype), th.shape + (q0.shape[-1],))

    def with_agent_state(self, xi):
        return eqx.tree_at(lambda c: c.theta_hat, self, xi, is_leaf=lambda x: x is None)

    def bound_agent_state(self):
        return self.theta_hat

    def regressor(self, net, q, v, a, w) -> jax.Array:
        """``Y(q, v, a, w)`` of the network's model per agent and sample, ``(N, n, p, B)``."""
        from .base import agent_map

        return agent_map(net, lambda m, qi, vi, ai, wi: m.regressor(qi, vi, ai, wi), q, v, a, w)

    def _adaptive_terms(self, net, t, q, v):
        """``(Aqt, vr, s, vr_dot, Y)``; ``Y`` None when no estimate is bound (the nominal law)."""
        _, Aqt, vr, s, vr_dot = self._errors(net, t, q, v)
        if self.theta_hat is None:
            return Aqt, vr, s, vr_dot, None
        if q.shape[0] != self.theta_hat.shape[0]:
            raise ValueError(f"{type(self).__name__} runs on {q.shape[0]} agents but holds {self.theta_hat.shape[0]} "
                             "estimates: Delay and PacketLoss (one view agent per half-edge) are not supported by "
                             "the adaptive laws yet; drop the effect.")
        return Aqt, vr, s, vr_dot, self.regressor(net, q, v, vr_dot, vr)

    def estimate_torque(self, net, Y) -> jax.Array:
        """``Y (theta_hat - theta_0)``, ``(N, n, B)``: the torque the estimate adds to the nominal law."""
        d = self.theta_hat - _agent_parameters(net.model, net.num_agents)[..., None]
        return (Y * d[:, None]).sum(2)  # Y d

    def feedback(self, Aqt, s) -> jax.Array:
        """The law's feedback without the estimate, ``-K s`` (Cor. 1), ``(N, n, B)``."""
        return -apply_node(self.K, s)

    def computed_torque_and_agent_rate(self, net, t, q, v, zeta):
        """The torque terms and ``theta_hat' = -Gamma Y^T s`` (``(N, p, B)``) from one evaluation of
        the errors and the regressor (the vector field asks for both)."""
        Aqt, vr, s, vr_dot, Y = self._adaptive_terms(net, t, q, v)
        f = self.feedback(Aqt, s)
        if Y is None:
            return (vr_dot, vr, f, None), None
        rate = -apply_gamma(self.Gamma, (Y * s[:, :, None]).sum(1))  # Y^T s: a fused product-sum, not a batched dot
        return (vr_dot, vr, f + self.estimate_torque(net, Y), None), rate

    def computed_torque(self, net, t, q, v, zeta):
        return self.computed_torque_and_agent_rate(net, t, q, v, zeta)[0]

    def agent_state_rate(self, net, t, q, v, zeta):
        """``theta_hat' = -Gamma Y^T s``, ``(N, p, B)``; None when no estimate is bound."""
        return self.computed_torque_and_agent_rate(net, t, q, v, zeta)[1]

    # ------------------------------------------------------------------ storage
    def parameter_storage(self, net) -> jax.Array:
        """``1/2 sum_i theta~_i^T Gamma_i^-1 theta~_i``, ``(B,)``, ``theta~ = theta_hat - theta`` with the
        plant's parameters ``theta`` (:func:`plant_model`); the unbound law's estimate is ``theta_0``."""
        truth = _agent_parameters(plant_model(net), net.num_agents)[..., None]
        est = self.theta_hat if self.theta_hat is not None else self.initial_estimate(net)[..., None]
        return 0.5 * gamma_inverse_quadratic(self.Gamma, est - truth)

    def law_storage(self, net, t, q, v, zeta) -> jax.Array:
        """The non-adaptive part ``1/2 s^T M s`` with the plant's mass matrix, ``(B,)``."""
        _, _, _, s, _ = self._errors(net, t, q, v)
        return kinetic_form(with_model(net, plant_model(net)), q, s)

    def storage(self, net, t, q, v, zeta):
        return self.law_storage(net, t, q, v, zeta) + self.parameter_storage(net)

    def storage_rate(self, net, t, q, v, zeta):
        """``dS/dt = -s^T K s + s^T [f_p(q, v) - f_p(q, v_r)]`` (the plant's passive forces)."""
        _, _, vr, s, _ = self._errors(net, t, q, v)
        return -node_quadratic(self.K, s) + passive_power(with_model(net, plant_model(net)), q, v, vr, s)

    def tuning_storage(self, net, t, q, v, zeta):
        """Cor. 1's cascade storage plus the parameter term (it depends on ``Gamma`` too), ``(B,)``."""
        return SlotineLiSync.tuning_storage(self, net, t, q, v, zeta) + self.parameter_storage(net)
