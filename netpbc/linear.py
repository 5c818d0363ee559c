"""Affine closed loops: RK4's exact transition matrix, and exact discretisation.

When the agents are linear (``M`` constant, ``C = 0``, ``g = 0``, the passive force affine, e.g.
:class:`~netpbc.models.PointMass`; declared by the class that defines the dynamics, see
:func:`is_affine`) and the law is affine in the state (all four laws with the
quadratic edge potential), the closed loop is ``x' = A x + b(t)`` with the forcing ``b`` coming
from the reference. Then, exactly:

* one RK4 step is affine, ``x_{k+1} = x_k + (Phi - I) x_k + c(t_k)`` with ``Phi = R(dt A)``,
  ``R(z) = 1 + z + z^2/2 + z^3/6 + z^4/24`` and ``c(t)`` the increment from ``x = 0``.
  :func:`rk4_transition` gets ``Phi - I`` as the Jacobian (``jax.jacfwd``) of the network's own
  RK4 increment, so the trajectory
  is the sparse rollout's to round-off, computed as one small dense matmul per step for the whole
  batch (a BLAS kernel instead of dozens of memory-bound XLA loops);
* with a constant reference, ``x(t + h) = E x(t) + F`` with
  ``[[E, F], [0, 1]] = expm(h [[A, b], [0, 0]])``: :func:`exact_transition`, the solution at the
  saved times to round-off, whatever the step (``simulate(..., method="exact")``).

``Phi`` and ``E`` are dense ``S x S`` for the per-sample state size ``S = 2 N n (+ E n)``: used
for small networks only (``simulate`` picks the sparse rollout above ``LINEAR_MAX_STATE``).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from .effects.field import plant_model
from .network import Network, State
from .reference import Constant

LINEAR_MAX_STATE = 96  # above this the dense S x S matmul costs more than the sparse step


def is_affine(net: Network) -> bool:
    """The whole closed loop is affine in the state: agents declared linear by the class that defines
    their dynamics (:meth:`Model.affine_dynamics`: a ``PointMass`` subclass that overrides
    ``passive``, ``mass``, ``inverse_dynamics``, ... is not, unless its own body says
    ``is_linear = True``) and an affine law (:meth:`Controller.is_affine`). With an effect that
    replaces the plant (:class:`~netpbc.effects.ModelError`) the plant's model must be linear too:
    the closed loop is then still affine (its Jacobian is taken of the network's own field)."""
    models = (net.model, plant_model(net))
    affine = all(getattr(m, "affine_dynamics", None) is not None and m.affine_dynamics() for m in models)
    return affine and net.controller.is_affine()


def flatten(x: State) -> jax.Array:
    """``(N, n, B)`` / ``(E, n, B)`` leaves stacked into ``(S, B)`` (q, then v, then zeta)."""
    return jnp.concatenate([leaf.reshape(-1, leaf.shape[-1]) for leaf in jax.tree_util.tree_leaves(x)], axis=0)


def unflatten(z: jax.Array, like: State) -> State:
    """Inverse of :func:`flatten` for states shaped like ``like`` (any batch size)."""
    leaves, treedef = jax.tree_util.tree_flatten(like)
    out, i = [], 0
    for leaf in leaves:
        k = int(np.prod(leaf.shape[:-1]))
        out.append(z[i : i + k].reshape(leaf.shape[:-1] + (z.shape[-1],)))
        i += k
    return jax.tree_util.tree_unflatten(treedef, out)


def _zero_state(x0: State) -> State:
    return jax.tree_util.tree_map(lambda a: jnp.zeros(a.shape[:-1] + (1,), a.dtype), x0)


def rk4_transition(net: Network, t, dt, like: State, increment) -> tuple[jax.Array, jax.Array]:
    """``(D (S, S), c(t) (S,))`` of one RK4 step ``x -> x + D x + c(t)`` of an affine closed loop.

    ``D = Phi - I`` is the Jacobian of the step's *increment*, so ``x + D x`` keeps the
    precision of the sparse step (``Phi x`` would round ``Phi = I + O(dt)`` to the working
    precision, visible in float32).

    Args:
        increment: the network's RK4 increment ``(net, t, State, dt) -> (dx, tau)``.
    """
    zero = _zero_state(like)
    S = flatten(zero).shape[0]

    def inc(z):
        return flatten(increment(net, t, unflatten(z[:, None], zero), dt)[0])[:, 0]

    z0 = jnp.zeros((S,), zero.q.dtype)
    return jax.jacfwd(inc)(z0), inc(z0)


def rk4_offset(net: Network, t, dt, like: State, increment) -> jax.Array:
    """``c(t)``, ``(S,)``: the RK4 increment from ``x = 0``, the forcing of an affine closed loop's step."""
    zero = _zero_state(like)
    return flatten(increment(net, t, zero, dt)[0])[:, 0]


def exact_transition(net: Network, t0, h, like: State) -> tuple[jax.Array, jax.Array]:
    """``(E - I (S, S), F (S,))`` with ``x(t + h) = x(t) + (E - I) x(t) + F`` for an affine loop
    with a constant reference (``E = expm(h A)``)."""
    zero = _zero_state(like)
    S = flatten(zero).shape[0]

    def f(z):
        return flatten(net.vector_field(t0, unflatten(z[:, None], zero))[0])[:, 0]

    z0 = jnp.zeros((S,), zero.q.dtype)
    A, b = jax.jacfwd(f)(z0), f(z0)
    aug = jnp.zeros((S + 1, S + 1), A.dtype).at[:S, :S].set(A).at[:S, S].set(b)
    Ea = jax.scipy.linalg.expm(h * aug)
    return Ea[:S, :S] - jnp.eye(S, dtype=A.dtype), Ea[:S, S]


def check_exact(net: Network) -> None:
    """Refuse ``method="exact"`` where it is not exact."""
    if not is_affine(net):
        raise ValueError(
            f"method='exact' needs an affine closed loop (linear agents such as PointMass and a law with a "
            f"quadratic potential); {type(net.model).__name__} under {type(net.controller).__name__} is not. "
            "Use method='rk4' or an adaptive method ('tsit5', 'dopri8')."
        )
    if not isinstance(net.reference, Constant):
        raise ValueError(
            f"method='exact' needs a constant reference (the forcing must be time-invariant); got "
            f"{type(net.reference).__name__}. Use method='rk4' or 'dopri8'."
        )
