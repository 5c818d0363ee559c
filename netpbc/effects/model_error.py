""":class:`ModelError`: the plant is another model than the law's (docs/THEORY.md, "Model error").

Every law in netpbc cancels its model's ``M``, ``C``, ``g`` exactly. Under
``ModelError(plant=true_model)`` the law keeps the network's model (its *nominal* model) and the
agents follow ``true_model``::

    tau = M(q) a_r + C(q, v) w + g(q) - f_p(q, w) + f      (the law, on the nominal model)
    M_p(q) dv/dt + C_p(q, v) v + g_p(q) = tau_applied + f_p,p(q, v)   (the plant)

with ``tau_applied`` the law's torque after the effects on the actuators (:class:`Saturation`).
Two ways to give the plant, both traced (new values reuse the compiled rollout, and
``jax.grad`` flows through them):

* ``ModelError(plant=TwoLinkArm(m1=1.4, m2=jnp.array([...])))``: any model of the network's
  ``n`` (another class too: a Lagrangian or MJCF model), parameters shared or per agent
  ``(N, ...)`` like the network's model;
* ``ModelError(mass_scale=1.4)`` (scalar or ``(N,)``): the network's model (or ``plant``) with
  every mass and inertia times ``s`` and the geometry kept (:class:`MassScaled`): ``M``,
  ``C``, ``g`` times ``s``, exact for any rigid-body or Lagrangian model since inverse dynamics
  is linear in the inertial parameters; passive forces (dampers, springs, armature-free) are
  not scaled. This is the parameter a sweep samples (``mass_scale``, ``(S,)`` or ``(S, N)``)
  and robust tuning draws (:func:`tuning.robust.scale_plant`).

A payload is a model with other parameters: pass the loaded model as ``plant=`` (for
:class:`~netpbc.models.TwoLinkArm`, ``m2``, ``lc2`` and ``I2`` of link 2 with the payload; for
MJCF arms a model with other ``body_mass`` / ``body_inertia``); a sweep samples a plant's own
parameters as ``plant_<field>`` (``plant_m2``, ``plant_body_mass``).

It declares ``replaces_plant``: :mod:`netpbc.effects.field` asks for :meth:`ModelError.plant_model`
and gives up the fused computed-torque pass (law torque from the nominal terms, acceleration from
the plant's ``forward_dynamics``); it is a field effect, so every stepper that evaluates the
vector field runs it (RK4, EffectRK4 with the other effects, the diffrax solvers, Rosenbrock-W).
``plant="mjx"`` refuses it (MJX steps the network's own MJCF model). It voids the theorems:
the certificate claims no rate, checks ``S`` non-increasing (which model error can break) and
measures the tracking error.
"""

from __future__ import annotations

from typing import Any, ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._checks import as_float, is_concrete
from ..models.base import Model, solve_spd
from .base import Effect


class MassScaled(Model):
    """``base`` with every mass and inertia times ``scale`` and its geometry kept: ``M = s M_b``,
    ``C = s C_b``, ``g = s g_b``; the passive force is ``base``'s (not scaled).

    Args:
        base: a one-agent model (parameters shared or per agent).
        scale: ``s > 0``, scalar or ``(N,)`` per agent (dimensionless).
    """

    base: Model
    scale: jax.Array
    dim: int = eqx.field(static=True)

    def __init__(self, base: Model, scale):
        self.base = base
        self.scale = as_float(scale, "mass_scale")
        self.dim = base.dim

    # -------------------------------------------------------------- dynamics (one agent)
    def mass(self, q):
        return self.scale * self.base.mass(q)

    def coriolis(self, q, v):
        return self.scale * self.base.coriolis(q, v)

    def coriolis_times(self, q, v, w):
        return self.scale * self.base.coriolis_times(q, v, w)

    def gravity(self, q):
        return self.scale * self.base.gravity(q)

    def passive(self, q, v):
        return self.base.passive(q, v)

    def has_passive_forces(self) -> bool:
        return self.base.has_passive_forces()

    def inverse_dynamics(self, q, v, a, w):
        return self.scale * self.base.inverse_dynamics(q, v, a, w)

    def forward_dynamics(self, q, v, tau):
        """``(s M_b)^{-1} (tau + f_p - s (C_b v + g_b))`` as the base's forward dynamics of
        ``(tau + (1 - s) f_p) / s`` (the base's closed form or kernel, one solve)."""
        s = self.scale
        u = tau if not self.base.has_passive_forces() else tau + (1 - s) * self.base.passive(q, v)
        return self.base.forward_dynamics(q, v, u / s)

    def computed_torque_dynamics(self, q, v, a_r, w, f):
        tau = self.inverse_dynamics(q, v, a_r, w) + f
        return tau, self.forward_dynamics(q, v, tau)

    def affine_dynamics(self) -> bool:
        return self.base.affine_dynamics()

    def damping_matrix(self, q):
        return self.base.damping_matrix(q)

    def uncompensated_forces(self):
        return self.base.uncompensated_forces()

    def mass_upper_bound(self):
        b = self.base.mass_upper_bound()
        return None if b is None else self.scale * b

    # -------------------------------------------------------------- agents
    def num_agents_given(self):
        ns = {n for n in (self.base.num_agents_given(), None if self.scale.ndim == 0 else int(self.scale.shape[0]))
              if n is not None}
        if len(ns) > 1:
            raise ValueError(f"ModelError: mass_scale has {int(self.scale.shape[0])} entries but the plant's per-agent "
                             f"parameters have N = {self.base.num_agents_given()}; give one value per agent.")
        return ns.pop() if ns else None

    def validate_agents(self, N: int) -> None:
        self.base.validate_agents(N)
        if tuple(self.scale.shape) not in ((), (N,)):
            raise ValueError(f"ModelError: mass_scale has shape {tuple(self.scale.shape)}; expected a scalar or "
                             f"(N,) = ({N},), one per agent.")

    def inertial_parameters(self):
        """``s theta_b`` (the base's parameters scaled: ``Y`` is the base's), ``(p,)`` or ``(N, p)``."""
        th = self.base.inertial_parameters()
        return (self.scale if self.scale.ndim == 0 else self.scale.reshape(self.scale.shape + (1,) * (th.ndim - 1))) * th

    def inertial_parameter_names(self):
        return self.base.inertial_parameter_names()

    def regressor(self, q, v, a, w):
        return self.base.regressor(q, v, a, w)

    def broadcast_agents(self, N: int) -> "MassScaled":
        return eqx.tree_at(lambda m: (m.base, m.scale), self,
                           (self.base.broadcast_agents(N), jnp.broadcast_to(self.scale, (N,))))

    def agent_axes(self):
        axes = jax.tree_util.tree_map(lambda _: 0, self)
        return eqx.tree_at(lambda m: m.base, axes, self.base.agent_axes())

    def agent(self, i: int) -> "MassScaled":
        s = self.scale if self.scale.ndim == 0 else self.scale[i]
        return eqx.tree_at(lambda m: (m.base, m.scale), self, (self.base.agent(i), s))

    def __repr__(self) -> str:
        s = self.scale
        return f"MassScaled({self.base!r}, scale={float(s):g})" if is_concrete(s) and s.size == 1 else \
            f"MassScaled({self.base!r}, scale=<{tuple(s.shape)}>)"


def _check_finite_params(model: Model, what: str) -> None:
    for name in model._param_fields():
        x = getattr(model, name)
        if is_concrete(x) and not np.all(np.isfinite(np.asarray(x))):
            label = model.arg_names.get(name, name)
            raise ValueError(f"ModelError: {what}.{label} is not finite ({np.asarray(x)}); give the true model finite "
                             "parameters.")


class ModelError(Effect):
    """The plant follows another model than the law's (module docstring).

    Args:
        plant: the true one-agent model (a :mod:`netpbc.models` object of the network's ``n``;
            parameters shared or ``(N, ...)``); None: the network's model.
        mass_scale: every mass and inertia of the plant times this (scalar or ``(N,)``, > 0;
            :class:`MassScaled`); None: unscaled.

    ``ModelError(plant=net.model)`` (or ``mass_scale=1``) is the network without it, to round-off
    (the unfused evaluation). Traced: the plant's parameters and ``mass_scale``.
    """

    plant: Any = None
    mass_scale: Any = None
    replaces_plant: ClassVar[bool] = True
    voids_theorem: ClassVar[bool] = True

    def __init__(self, plant=None, mass_scale=None):
        if plant is None and mass_scale is None:
            raise ValueError("ModelError: pass the true model, ModelError(plant=TwoLinkArm(m1=1.4)), or a scale of "
                             "the network's masses and inertias, ModelError(mass_scale=1.4).")
        if plant is not None and not isinstance(plant, Model):
            raise ValueError(f"ModelError: plant must be a netpbc model (netpbc.models.*, e.g. TwoLinkArm(m1=1.4)), "
                             f"got {type(plant).__name__}; pass ModelError(plant=<the true one-agent model>).")
        if plant is not None:
            _check_finite_params(plant, "plant")
        if mass_scale is not None:
            mass_scale = as_float(mass_scale, "mass_scale")
            if mass_scale.ndim > 1:
                raise ValueError(f"ModelError: mass_scale has shape {tuple(mass_scale.shape)}; expected a scalar or "
                                 "(N,), one per agent.")
            if is_concrete(mass_scale):
                a = np.asarray(mass_scale)
                if not np.all(np.isfinite(a)) or np.any(a <= 0):
                    raise ValueError(f"ModelError: mass_scale must be finite and > 0, got {a}; pass e.g. "
                                     "mass_scale=1.4 (40 % heavier than the law's model).")
        self.plant = plant
        self.mass_scale = mass_scale

    def resolve(self, graph, model):
        N, n = graph.num_agents, model.dim
        true = self.plant_model(model)
        if true.dim != n:
            raise ValueError(f"ModelError: the plant {type(true).__name__} has n = {true.dim} dofs but the network's "
                             f"model {type(model).__name__} has n = {n}; give a true model of the same robot.")
        try:
            true.validate_agents(N)
        except ValueError as err:
            msg = str(err)
            raise ValueError(msg if msg.startswith("ModelError") else f"ModelError: plant: {msg}") from err
        return self

    def plant_model(self, model):
        base = model if self.plant is None else self.plant
        return base if self.mass_scale is None else MassScaled(base, self.mass_scale)

    def certificate_note(self) -> str:
        return ("ModelError: the law cancels its nominal model's M, C, g, not the plant's, so the closed loop carries "
                "the mismatch torque (M - M_p) dv/dt + (C - C_p) v + (g - g_p) that the theorems do not cover: no "
                "rate is claimed, S non-increasing is checked (model error can break it), and tracking_error (max "
                "|q - q_d| over the last quarter of the run) is a measurement, not a bound.")


def with_plant(net, plant):
    """``net`` with its plant set to ``plant`` (a model), keeping the law's model: its
    :class:`ModelError`'s plant replaced (its ``mass_scale`` kept), or a ``ModelError(plant=plant)``
    added. Traced ``plant`` leaves are fine (robust tuning, :func:`tuning.robust.replace_plant`)."""
    return _set(net, "plant", plant)


def with_mass_scale(net, scale):
    """``net`` with its plant's ``mass_scale`` set (``()`` or ``(N,)``): its :class:`ModelError`'s,
    or a ``ModelError(mass_scale=scale)`` added (:func:`tuning.robust.scale_plant`)."""
    return _set(net, "mass_scale", scale)


def _set(net, field: str, value):
    effects = list(net.effects)
    for i, e in enumerate(effects):
        if isinstance(e, ModelError):
            effects[i] = eqx.tree_at(lambda m: getattr(m, field), e, value, is_leaf=lambda x: x is None)
            break
    else:
        effects.append(ModelError(**{field: value}))
    return net.replace(effects=tuple(effects))


__all__ = ["MassScaled", "ModelError", "with_mass_scale", "with_plant"]
