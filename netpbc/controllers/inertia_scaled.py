"""Inertia-scaled damping gains ``K_i(q) = k_i M_i(q)`` and the damping helpers every law that damps ``s`` uses.

A law whose closed loop is ``M s' + C s + K s = ...`` (Cor. 1, Prop. 2, the fifth law, the adaptive
laws) lists its damping gain in ``inertia_gains`` (a ClassVar of
:class:`~netpbc.controllers.base.Controller`); that gain then accepts :class:`InertiaScaled` as
well as a constant (diagonal or matrix) gain, and the law calls the helpers below instead of
``apply_node(K, s)`` (docs/THEORY.md, "Inertia-scaled gains"):

==========================  ====================================================================
:func:`damp`                 the computed-torque pieces with ``-K s``: a constant gain adds
                             ``-K s`` to ``f``; ``k M`` (scalar or per-agent ``k``) subtracts
                             ``k s`` from the reference acceleration ``a_r`` (no mass product)
:func:`damping_power`        ``s^T K(q) s`` summed over agents, ``(B,)`` (the storage rate's term)
:func:`damping_rates`        the ``s`` block's certified rate per sample, ``(B,)``
:func:`damping_rate_max`     its share of the step-size rule's fastest rate
:func:`damping_cap`          its cap in tuning's default bounds
==========================  ====================================================================

Forms of ``k`` (1/s): a scalar, ``(N,)`` (per agent), ``(N, n)`` or ``(n,)`` (per dof). A per-dof
``k`` means ``K_i(q) = D_i^{1/2} M_i(q) D_i^{1/2}`` with ``D_i = diag(k_i)`` (symmetric positive
definite; ``k_i M_i`` when the dofs share one value), which costs one mass matrix per agent and
certifies only what the model's damping adds (``S`` is still non-increasing): per-agent ``k`` is
the form with the exact rate ``2 k``.
"""

from __future__ import annotations

import functools
from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._checks import as_float, is_concrete
from .base import agent_map, apply_node, damped_gain_min, damping_matrices, gain_max, kinetic_form, min_over_agents, node


class InertiaScaled(eqx.Module):
    """The damping gain ``K(q) = k M(q)`` (1/s times the inertia): the ``s`` block decays at ``k``
    on every joint, light wrists included (docs/THEORY.md, "Inertia-scaled gains").

    Args:
        k: the rate (1/s), positive and finite: a scalar, ``(N,)`` (per agent), ``(N, n)`` or
            ``(n,)`` (per dof; module docstring for what that means).

    Pass it wherever the law takes ``K`` (``SlotineLiSync(K=InertiaScaled(12.0))``); tuning,
    sampling and ``Controller.gains`` see ``k``.
    """

    k: jax.Array
    inertia_scaled: ClassVar[bool] = True  #: what the law interface asks (no isinstance on this class)

    def __init__(self, k=12.0):
        arr = as_float(k, "InertiaScaled(k)")
        if arr.ndim > 2:
            raise ValueError(f"InertiaScaled(k): k has shape {tuple(arr.shape)}; expected a scalar, (N,) (per agent), "
                             "(N, n) or (n,) (per dof): k M(q) is already a matrix.")
        if is_concrete(arr):
            a = np.asarray(arr)
            if not np.all(np.isfinite(a)) or np.any(a <= 0):
                bad = a.flat[int(np.argmin(np.where(np.isfinite(a), a, -np.inf)))]
                raise ValueError(f"InertiaScaled(k): k must be positive and finite (a rate in 1/s), got {bad}; "
                                 "pass e.g. InertiaScaled(12.0) (or netpbc.gains.suggest(model, rate=...)).")
        self.k = arr

    # the array face tuning, sampling and io read (``Controller.gains`` gives ``k``)
    @property
    def shape(self) -> tuple[int, ...]:
        return tuple(self.k.shape)

    @property
    def ndim(self) -> int:
        return self.k.ndim

    @property
    def size(self) -> int:
        return int(self.k.size)

    @property
    def dtype(self):
        return self.k.dtype

    def __array__(self, dtype=None, copy=None):
        return np.asarray(self.k, dtype=dtype)

    def __jax_array__(self):
        return self.k

    def __float__(self) -> float:
        return float(self.k)

    def __repr__(self) -> str:
        k = self.k
        return f"InertiaScaled({float(k):g})" if is_concrete(k) and k.size == 1 else f"InertiaScaled(<{tuple(k.shape)}>)"

    def per_dof(self, N: int, n: int) -> jax.Array:
        """``k`` shaped to broadcast against ``(N, n, B)`` (an ``(n,)`` ``k`` with ``n != N`` is per dof)."""
        k = self.k
        if k.ndim == 1 and k.shape[0] != N:
            return k[None, :, None]
        return node(k)

    def uniform_per_agent(self, N: int) -> bool:
        """One ``k`` per agent (scalar, ``(N,)``, or a concrete per-dof ``k`` constant over each agent's
        dofs): the folded form ``a_r - k s`` and the exact rate ``2 k`` apply."""
        k = self.k
        if k.ndim == 0 or (k.ndim == 1 and k.shape[0] == N):
            return True
        if not is_concrete(k):
            return False
        a = np.asarray(k).reshape(-1, k.shape[-1])
        return bool(np.all(a == a[:, :1]))

    def check_shape(self, name: str, N: int, n: int) -> None:
        """Refuse ``k`` of a shape other than scalar, ``(N,)``, ``(N, n)``, ``(n,)`` (``Controller.validate``)."""
        shape = tuple(self.k.shape)
        if shape not in ((), (N,), (N, n), (n,)):
            raise ValueError(f"{name} = InertiaScaled(k) with k of shape {shape}; expected a scalar, (N,) = ({N},) "
                             f"(per agent), (N, n) = ({N}, {n}) or (n,) = ({n},) (per dof).")

    def agent_values(self, N: int, n: int) -> np.ndarray:
        """Concrete ``k`` as ``(N, n)`` numpy."""
        return np.broadcast_to(np.asarray(self.per_dof(N, n), dtype=float)[..., 0] if self.k.ndim else float(self.k),
                               (N, n))


def is_inertia_scaled(x) -> bool:
    """``x`` is an inertia-scaled gain (asks the object)."""
    return bool(getattr(x, "inertia_scaled", False))


# ---------------------------------------------------------------------- the helpers of the laws
def damp(net, K, q, s, a_r, f):
    """``(a_r, f)`` of a computed-torque law with the damping ``-K s`` put in: a constant ``K`` adds
    ``-K s`` to ``f``; ``InertiaScaled`` with one ``k`` per agent gives ``a_r - k s`` (``M (a_r - k s)
    = M a_r - k M s``: no mass product); per dof ``f - D^{1/2} M D^{1/2} s``. ``q, s, a_r, f: (N, n, B)``."""
    if not is_inertia_scaled(K):
        return a_r, f - apply_node(K, s)
    k = K.per_dof(net.num_agents, net.dim)
    if K.uniform_per_agent(net.num_agents):
        return a_r - k * s, f
    r = jnp.sqrt(k)
    Ms = agent_map(net, lambda m, qi, yi: m.mass(qi) @ yi, q, r * s)
    return a_r, f - r * Ms


def damping_power(net, K, q, s) -> jax.Array:
    """``sum_i s_i^T K_i(q_i) s_i``, ``(B,)``: ``2 kinetic_form(q, k^{1/2} s)`` for inertia-scaled gains."""
    if not is_inertia_scaled(K):
        return (s * apply_node(K, s)).reshape(-1, s.shape[-1]).sum(0)
    return 2.0 * kinetic_form(net, q, jnp.sqrt(K.per_dof(net.num_agents, net.dim)) * s)


def damping_rates(net, K, lam_bar: np.ndarray) -> np.ndarray:
    """The ``s`` block's certified rate (1/s) per sample, ``(B,)``, given ``lam_bar (B, N)`` (an upper
    bound of ``lambda_max(M_i)``): ``min_i 2 lmin(K_i + D_i) / lam_bar_i`` for a constant gain;
    ``min_i 2 k_i + 2 lmin(D_i) / lam_bar_i`` for ``k M`` (per agent ``k``; per dof only the damping's
    part: docs/THEORY.md, "Inertia-scaled gains")."""
    if not is_inertia_scaled(K):
        return min_over_agents(damped_gain_min(net, K), lam_bar)
    N, n = net.num_agents, net.dim
    D = damping_matrices(net)
    dmin = np.zeros(N) if D is None else np.linalg.eigvalsh(D)[:, 0]
    k = K.agent_values(N, n)
    k = np.where(np.all(k == k[:, :1], axis=1), k[:, 0], 0.0)  # per dof: no rate from k (module docstring)
    return np.min(2.0 * k[None, :] + 2.0 * dmin[None, :] / lam_bar, axis=1)


def damping_rate_max(K, m: float) -> float:
    """The ``s`` block's share of the step-size rule's fastest rate: ``max K / m`` (constant gain,
    ``m = lambda_min(M)``) or ``max k`` (inertia-scaled: the block's eigenvalues are ``-k``)."""
    return gain_max(K.k) if is_inertia_scaled(K) else gain_max(K) / m


def damping_cap(K, r: float, m: float, share: float = 2.0) -> float:
    """The damping gain's cap in tuning's default bounds: ``r m / share`` (constant gain) or ``r / share``
    (``k`` of an inertia-scaled gain), ``r = margin / dt``."""
    return r / share if is_inertia_scaled(K) else r * m / share


def equilibrium_spectrum(net, K, A: np.ndarray, coupled: bool) -> np.ndarray | None:
    """Eigenvalues (1/s) of the closed loop linearized at the equilibrium ``(q_d(0), q_d'(0))`` for
    ``q~' = -(A (x) I) q~ + s``, ``s' = -K_s s - M^{-1} C(q_d, q_d') s [- M^{-1} (A (x) I) q~]`` (``coupled``:
    Prop. 2's feed-forward), ``K_s = k I`` (per agent ``k``) or ``M^{-1} D^{1/2} M D^{1/2}`` (per dof),
    in the coordinates ``(q~, s)`` (similar to the field's ``(q, v)`` Jacobian). ``A: (N n, N n)``
    dense. None (the caller then forms the Jacobian) for a constant ``K`` or a model with passive
    forces (their slope is not what :meth:`Model.damping_matrix` states)."""
    if not is_inertia_scaled(K) or net.model.has_passive_forces() or not is_concrete((net, K)):
        return None
    N, n = net.num_agents, net.dim
    M, C = reference_mass_coriolis(net)
    Minv = np.linalg.inv(M)
    r = np.sqrt(K.agent_values(N, n))  # (N, n)
    Ks = np.einsum("iab,ib,ibc,ic->iac", Minv, r, M, r)  # M^{-1} D^{1/2} M D^{1/2}: k I when k is per agent
    S = np.einsum("iab,ibc->iac", Minv, C) + Ks
    J = np.zeros((2, N, n, 2, N, n))
    A4 = A.reshape(N, n, N, n)
    J[0, :, :, 0] = -A4
    J[0, :, :, 1] = np.eye(N * n).reshape(N, n, N, n)
    idx = np.arange(N)
    J[1, idx, :, 1, idx, :] = -S
    if coupled:
        J[1, :, :, 0] = -np.einsum("iab,ibjc->iajc", Minv, A4)
    return np.linalg.eigvals(J.reshape(2 * N * n, 2 * N * n))


def reference_mass_coriolis(net) -> tuple[np.ndarray, np.ndarray]:
    """``(M_i(q_d(0)), C_i(q_d(0), q_d'(0)))`` per agent, each ``(N, n, n)`` numpy (one small jitted
    program without backend optimisation; ``C = 0`` without computing it when ``q_d'(0) = 0``)."""
    N, n = net.num_agents, net.dim
    qd, dqd, _ = (np.asarray(x) for x in net.reference.derivatives(jnp.zeros((), jnp.result_type(float)), n))
    q = jnp.asarray(np.broadcast_to(qd[None, :, None], (N, n, 1)))
    v = jnp.asarray(np.broadcast_to(dqd[None, :, None], (N, n, 1)))
    moving = bool(np.any(dqd != 0))
    M, C = _mass_coriolis(net, q, v, moving)
    M = np.asarray(M, dtype=float)[..., 0].reshape(N, n, n)
    C = np.asarray(C, dtype=float)[..., 0].reshape(N, n, n) if moving else np.zeros((N, n, n))
    return M, C


@functools.partial(jax.jit, static_argnames="moving", compiler_options={"xla_backend_optimization_level": 0})
def _mass_coriolis(net, q, v, moving: bool):
    def one(m, qi, vi):
        Mi = m.mass(qi)
        if not moving:
            return Mi.reshape(-1), jnp.zeros(())
        Ci = jax.vmap(lambda w: m.coriolis_times(qi, vi, w), out_axes=1)(jnp.eye(qi.shape[0], dtype=qi.dtype))
        return Mi.reshape(-1), Ci.reshape(-1)

    return agent_map(net, one, q, v)
