"""Agent models from a Lagrangian ``L = T(q, v) - P(q)``, by automatic differentiation.

* ``M(q) = d^2 T / dv^2`` (exact for the kinetic energy ``T = 1/2 v^T M(q) v``),
* ``C(q, v) w = 1/2 [DM(q)[v] w + DM(q)[w] v - grad_q (v^T M(q) w)]`` (Christoffel form,
  symmetric in ``v, w``, so ``Mdot - 2C`` is skew), computed with JVPs, never forming ``C``,
* ``g(q) = grad P(q)``.

The regressor (:meth:`~netpbc.models.base.Model.regressor`) exists only for energies declared
linear in their parameters (``from_lagrangian(..., linear_params=True)``): then the inverse
dynamics is linear in them and ``Y`` is its exact Jacobian in ``theta`` (``params`` flattened).
Otherwise the regressor methods raise :class:`NotImplementedError`.
"""

from __future__ import annotations

import warnings
from typing import Any, Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._checks import float_dtype
from .base import Model


class LagrangianModel(Model):
    """A model given by user energies; see :func:`from_lagrangian`.

    Attributes:
        params: pytree of parameter arrays (empty dict when none).
        per_agent: whether every leaf of ``params`` has a leading axis ``N`` (static).
        linear_params: the energies are declared linear in ``params`` (static): the model then
            gives a regressor with ``theta`` = ``params`` flattened.
    """

    params: Any
    kinetic: Callable = eqx.field(static=True)
    potential: Callable = eqx.field(static=True)
    dim: int = eqx.field(static=True)
    per_agent: bool = eqx.field(static=True)
    linear_params: bool = eqx.field(static=True, default=False)

    def _T(self, q, v):
        return self.kinetic(q, v, self.params) if self._with_params else self.kinetic(q, v)

    def _P(self, q):
        return self.potential(q, self.params) if self._with_params else self.potential(q)

    @property
    def _with_params(self) -> bool:
        return self.params is not None

    def kinetic_energy(self, q, v):
        return self._T(q, v)

    def potential_energy(self, q):
        return self._P(q)

    def mass(self, q):
        zero = jnp.zeros((self.dim,), dtype=q.dtype)
        return jax.hessian(self._T, argnums=1)(q, zero)

    def coriolis_times(self, q, v, w):
        DMv = jax.jvp(self.mass, (q,), (v,))[1]
        DMw = jax.jvp(self.mass, (q,), (w,))[1]
        grad = jax.grad(lambda x: v @ (self.mass(x) @ w))(q)
        return 0.5 * (DMv @ w + DMw @ v - grad)

    def gravity(self, q):
        return jax.grad(self._P)(q)

    # inertial parameters: params flattened, when the energies are declared linear in them
    def _flat(self):
        if not self.linear_params or self.params is None:
            from .base import no_regressor

            raise no_regressor(self, "inertial_parameters")
        from jax.flatten_util import ravel_pytree

        if self.per_agent:
            return jax.vmap(lambda p: ravel_pytree(p)[0])(self.params), None
        return ravel_pytree(self.params)

    def inertial_parameters(self):
        """``params`` flattened (``jax.flatten_util.ravel_pytree``'s order), ``(p,)`` or ``(N, p)``
        per agent; only with ``linear_params``."""
        return self._flat()[0]

    def inertial_parameter_names(self):
        """``"params<path>[k]"`` per entry of :meth:`inertial_parameters` (one agent's leaves)."""
        self._flat()
        names = []
        for path, leaf in jax.tree_util.tree_flatten_with_path(self.params)[0]:
            shape = np.shape(leaf)[1:] if self.per_agent else np.shape(leaf)
            base = "params" + jax.tree_util.keystr(path)
            names += [base] if shape == () else [f"{base}[{', '.join(map(str, i))}]" for i in np.ndindex(shape)]
        return tuple(names)

    def with_inertial_parameters(self, theta):
        """This model with ``params`` unflattened from ``theta`` (``(p,)`` or ``(N, p)``, may be traced)."""
        from jax.flatten_util import ravel_pytree

        theta = self._check_theta(theta)
        one = self.agent(0) if self.per_agent else self
        unravel = ravel_pytree(one.params)[1]
        params = jax.vmap(unravel)(theta) if theta.ndim == 2 else unravel(theta)
        return eqx.tree_at(lambda m: m.params, self, params)

    def regressor(self, q, v, a, w):
        """``Y (n, p)``: the Jacobian of :meth:`inverse_dynamics` in ``theta`` (exact: the energies are
        declared linear in ``params``); ``Y theta = M a + C(q, v) w + g``. One agent."""
        theta = self._flat()[0]
        return jax.jacfwd(lambda t: self.with_inertial_parameters(t).inverse_dynamics(q, v, a, w))(theta)

    # per-agent parameters: all leaves of ``params`` share the leading axis N when per_agent
    def _param_fields(self):
        return []

    def num_agents_given(self):
        if not self.per_agent or self.params is None:
            return None
        ns = {int(np.shape(x)[0]) for x in jax.tree_util.tree_leaves(self.params)}
        if len(ns) > 1:
            raise ValueError(f"from_lagrangian: per-agent params disagree on N: {sorted(ns)}.")
        return ns.pop() if ns else None

    def validate_agents(self, N):
        n = self.num_agents_given()
        if n is not None and n != N:
            raise ValueError(f"from_lagrangian params have leading axis {n} but the graph has N = {N} agents.")

    def broadcast_agents(self, N):
        return self

    def agent_axes(self):
        return 0 if self.per_agent else None

    def agent(self, i):
        if not self.per_agent:
            return self
        return eqx.tree_at(lambda m: m.params, self, jax.tree_util.tree_map(lambda x: x[i], self.params))


def from_lagrangian(
    kinetic: Callable,
    potential: Callable | None,
    dim: int,
    params: Any = None,
    per_agent: bool = False,
    linear_params: bool = False,
) -> LagrangianModel:
    """An agent model from its kinetic and potential energy.

    Args:
        kinetic: ``T(q, v) -> scalar`` (J), quadratic in ``v``; ``T(q, v, params)`` when
            ``params`` is given. ``q, v``: ``(dim,)``.
        potential: ``P(q) -> scalar`` (J), or ``P(q, params)``; None for no potential.
        dim: ``n``, degrees of freedom.
        params: optional pytree of arrays passed to both energies (traced, differentiable).
        per_agent: every leaf of ``params`` has leading axis ``N`` (one value per agent).
        linear_params: declare ``T`` and ``P`` linear in ``params`` (e.g. ``T = 1/2 v^T (sum_k
            p_k M_k(q)) v``): the model then gives a regressor (``theta`` = ``params`` flattened);
            checked at a random state (``tau(2 theta) = 2 tau(theta) - tau(0)``).

    Returns:
        A :class:`LagrangianModel` with ``mass``, ``coriolis``, ``coriolis_times``, ``gravity``.

    Raises:
        ValueError: if the energies do not return scalars for ``(dim,)`` inputs, or
            ``linear_params`` is given without ``params`` or for energies not linear in them.
    """
    if not isinstance(dim, int) or dim < 1:
        raise ValueError(f"dim must be a positive integer, got {dim!r}.")
    if not callable(kinetic):
        raise ValueError(f"kinetic must be a function T(q, v) -> scalar, got {kinetic!r}.")
    if potential is None:
        potential = (lambda q, p: jnp.zeros((), q.dtype)) if params is not None else (lambda q: jnp.zeros((), q.dtype))
    elif not callable(potential):
        raise ValueError(f"potential must be a function P(q) -> scalar or None, got {potential!r}.")
    if params is not None:
        params = jax.tree_util.tree_map(lambda x: jnp.asarray(x, dtype=float_dtype()), params)
    with warnings.catch_warnings():  # a bound method of an equinox Module is a fine static callable
        warnings.filterwarnings("ignore", message="A JAX array is being set as static")
        model = LagrangianModel(params=params, kinetic=kinetic, potential=potential, dim=dim, per_agent=per_agent,
                                linear_params=bool(linear_params))
    probe = model.agent(0) if per_agent and params is not None else model
    z = jnp.zeros((dim,), dtype=float_dtype())
    try:
        t_shape = jax.eval_shape(probe._T, z, z).shape
        p_shape = jax.eval_shape(probe._P, z).shape
    except Exception as err:  # noqa: BLE001 - re-raised with context
        raise ValueError(f"from_lagrangian: evaluating the energies at q = v = zeros({dim}) failed: {err}") from err
    if t_shape != () or p_shape != ():
        raise ValueError(
            f"from_lagrangian: kinetic must return a scalar (got shape {t_shape}) and potential a scalar "
            f"(got shape {p_shape}) for q, v of shape ({dim},)."
        )
    if linear_params:
        _check_linear(probe)
    return model


def _check_linear(model: LagrangianModel) -> None:
    """Refuse ``linear_params=True`` when the inverse dynamics is not linear in ``params`` at one
    random state (``tau(2 theta) = 2 tau(theta) - tau(0)``)."""
    if model.params is None:
        raise ValueError("from_lagrangian: linear_params=True needs params (the energies' parameters).")
    theta = model.inertial_parameters()
    x = [jnp.asarray(np.random.default_rng(0).normal(size=model.dim), theta.dtype) for _ in range(4)]
    taus = jax.jit(lambda m, ts, x: jax.vmap(lambda t: m.with_inertial_parameters(t).inverse_dynamics(*x))(ts))
    t1, t2, t0 = taus(model, jnp.stack([theta, 2 * theta, 0 * theta]), x)  # one compile, not eager op by op
    scale = 1.0 + float(jnp.abs(t1).max())
    if not bool(jnp.all(jnp.abs(t2 - 2 * t1 + t0) <= 1e-9 * scale)):
        raise ValueError(
            "from_lagrangian: linear_params=True, but the inverse dynamics is not linear in params (at a random "
            f"state tau(2 theta) - 2 tau(theta) + tau(0) = {np.asarray(t2 - 2 * t1 + t0)}); pass linear_params=False "
            "(no regressor), or parametrize the energies linearly (e.g. masses and inertias, not lengths)."
        )
