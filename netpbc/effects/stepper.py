""":class:`EffectRK4`: RK4 with the effects that keep a state between steps (sampled data,
measurement noise, delays, packet loss), carried in the rollout's ``lax.scan``.

At step ``k`` (``t_k = t0 + k dt``), before the RK4 step:

1. Delay: ``x_k`` is written into a ring buffer of the last ``L`` states (``L`` static); a
   neighbour value at ``t - T`` is read at buffer position ``k + c - T / dt`` (``c`` the RK4
   stage's fraction of the step), exact on the grid and linearly interpolated between points;
2. PacketLoss: at every message instant each half-edge's message (the neighbour's state, or its
   delayed one) arrives with probability ``1 - p`` and replaces the held value;
3. SampledData / MeasurementNoise: at every sample instant the law runs on the measured state
   (``q + q_std w``, ``v + v_std w``) and its saturated torque and edge-state rate are held.

Then one RK4 step of the plant (forward dynamics of the held torque, or the law at every stage).
Random draws use ``fold_in(fold_in(keys[b], tag), k)`` with one key per sample
(:func:`sample_keys`): the same key gives the same rollout (on a given platform and JAX
version), and samples are independent.
"""

from __future__ import annotations

from typing import Any, ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp

from ..steppers import FixedStep, rk4_tableau
from . import field
from .base import Delay, MeasurementNoise, PacketLoss, SampledData, Switching, find

_NOISE_Q, _NOISE_V, _LOSS, _RECOVER = 0, 1, 2, 3


def _draw(keys, tag, k, shape, kind="normal"):
    """``(*shape, B)`` draws, one independent stream per sample (``keys (B,)``)."""
    def one(kb):
        kk = jax.random.fold_in(jax.random.fold_in(kb, tag), k)
        return jax.random.normal(kk, shape) if kind == "normal" else jax.random.uniform(kk, shape)

    return jnp.moveaxis(jax.vmap(one)(keys), 0, -1)


def sample_keys(key, ids):
    """One key per sample: ``fold_in(key, ids[b])``, re-keyed for XLA's counter-based generator
    (``impl="rbg"``: about 4x faster draws on CPU than threefry, the stream still a pure function
    of ``(key, ids[b], step)``)."""
    kb = jax.vmap(jax.random.fold_in, in_axes=(None, 0))(key, ids)
    data = jax.vmap(lambda k: jax.random.bits(k, (4,), jnp.uint32))(kb)
    return jax.vmap(lambda d: jax.random.wrap_key_data(d, impl="rbg"))(data)


def _steps(period, dt):
    return jnp.maximum(jnp.round(period / dt), 1).astype(jnp.int32)


class EffectRK4(FixedStep):
    """Classical RK4 with the stepper-level effects of the network (module docstring); a
    :class:`Switching` schedule is read at each step's start and held over the step.

    Attributes:
        keys: ``(B,)`` PRNG keys, one per sample (None without random effects); traced.
        buffer_len: the delay ring buffer's length ``L`` in steps (static; 0 without Delay).
    """

    rk4_region: ClassVar[bool] = True
    carries_effects: ClassVar[bool] = True
    keys: Any = None
    buffer_len: int = eqx.field(static=True, default=0)

    def _sample_period(self, net):
        sd = find(net.effects, SampledData)
        if sd is not None:
            return sd.period
        nz = find(net.effects, MeasurementNoise)
        if nz is not None:
            return nz.period  # None: every step
        return False

    def init(self, net, x0, t0, dt, block):
        aux = {"k": jnp.zeros((), jnp.int32)}
        if find(net.effects, Delay) is not None:
            aux["hq"] = jnp.broadcast_to(x0.q[None], (self.buffer_len,) + x0.q.shape)
            aux["hv"] = jnp.broadcast_to(x0.v[None], (self.buffer_len,) + x0.v.shape)
        loss = find(net.effects, PacketLoss)
        if loss is not None:
            aux["rq"], aux["rv"] = field.current_views(net, x0.q, x0.v)
            if loss.recover is not None:
                aux["bad"] = jnp.zeros((2 * net.num_edges, x0.q.shape[-1]), bool)
        if self._sample_period(net) is not False:
            aux["tau"] = jnp.zeros_like(x0.q)
            aux["zdot"] = None if x0.zeta is None else jnp.zeros_like(x0.zeta)
        return aux

    # ------------------------------------------------------------------ neighbour values
    def _delayed(self, net, aux, t, dt, c, xx=None):
        """Neighbour values ``(q, v)`` ``(2E, n, B)`` sent ``T`` before ``t_k + c dt``; ``xx`` the RK4
        stage state at ``t_k + c dt`` (a delay below ``c dt`` interpolates between ``x_k`` and it,
        so ``Delay(0)`` is the undelayed loop)."""
        delay = find(net.effects, Delay)
        E = net.num_edges
        _, nb = field.half_edges(net.graph)
        T = jnp.broadcast_to(delay.at(t + c * dt), (E,))
        T = jnp.concatenate([T, T])
        k = aux["k"].astype(dt.dtype)
        raw = k + c - T / dt
        pos = jnp.clip(raw, 0.0, k)
        i0 = jnp.floor(pos)
        frac = (pos - i0)[:, None, None]
        i0 = i0.astype(jnp.int32)
        i1 = jnp.minimum(i0 + 1, aux["k"])
        L = self.buffer_len

        def read(h, now):
            past = (1 - frac) * h[i0 % L, nb] + frac * h[i1 % L, nb]
            if now is None or c == 0.0:
                return past
            w = (jnp.clip(raw - k, 0.0, c) / c)[:, None, None]  # > 0: the delay is below c dt
            return jnp.where(w > 0, (1 - w) * h[aux["k"] % L, nb] + w * now[nb], past)

        return (read(aux["hq"], None if xx is None else xx.q), read(aux["hv"], None if xx is None else xx.v))

    def _views(self, net, aux, t, x, dt, c):
        if "rq" in aux:
            return aux["rq"], aux["rv"]
        if "hq" in aux:
            return self._delayed(net, aux, t, dt, c, x)
        return None

    # ------------------------------------------------------------------ the step
    def _prepare(self, net, aux, t, x, dt):
        """The updates at ``t_k`` before the step: buffer write, arrivals, a new sample."""
        aux = dict(aux)
        k = aux["k"]
        if "hq" in aux:
            slot = k % self.buffer_len
            aux["hq"] = aux["hq"].at[slot].set(x.q)
            aux["hv"] = aux["hv"].at[slot].set(x.v)
        loss = find(net.effects, PacketLoss)
        if loss is not None:
            src = self._delayed(net, aux, t, dt, 0.0) if "hq" in aux else field.current_views(net, x.q, x.v)
            E2 = 2 * net.num_edges
            now = (k % _steps(loss.period, dt)) == 0
            p = jnp.broadcast_to(loss.p, (net.num_edges,))
            p = jnp.concatenate([p, p])[:, None]
            u = _draw(self.keys, _LOSS, k, (E2,), "uniform")
            if loss.recover is None:
                lost = u < p
            else:
                r = jnp.broadcast_to(loss.recover, (net.num_edges,))
                r = jnp.concatenate([r, r])[:, None]
                ur = _draw(self.keys, _RECOVER, k, (E2,), "uniform")
                lost = jnp.where(aux["bad"], ur >= r, u < p)
                aux["bad"] = jnp.where(now, lost, aux["bad"])
            take = (now & ~lost)[:, None, :]
            aux["rq"] = jnp.where(take, src[0], aux["rq"])
            aux["rv"] = jnp.where(take, src[1], aux["rv"])
        period = self._sample_period(net)
        if period is not False:
            m = jnp.ones((), jnp.int32) if period is None else _steps(period, dt)
            noise = find(net.effects, MeasurementNoise)

            def sample(_):
                xm = x
                if noise is not None:
                    from .base import node_value

                    shape = x.q.shape[:-1]
                    xm = x._replace(q=x.q + node_value(noise.q_std) * _draw(self.keys, _NOISE_Q, k, shape),
                                    v=x.v + node_value(noise.v_std) * _draw(self.keys, _NOISE_V, k, shape))
                return field.law_output(net, t, xm, self._views(net, aux, t, x, dt, 0.0), self._gate(net, t))

            held = (aux["tau"], aux["zdot"])
            aux["tau"], aux["zdot"] = jax.lax.cond((k % m) == 0, sample, lambda _: held, None)
        return aux

    def _held(self, aux):
        return (aux["tau"], aux["zdot"]) if "tau" in aux else None

    def _gate(self, net, t):
        sw = find(net.effects, Switching)
        return None if sw is None else sw.gate(t)  # held over the step: exact for switch times on the grid

    def _rk4(self, net, aux, t, x, dt):
        held = self._held(aux)
        gate = self._gate(net, t)

        def f(c, xx):
            return field.vector_field(net, t + c * dt, xx, self._views(net, aux, t, xx, dt, c), held, gate)

        incr, tau = rk4_tableau(f, x, dt)
        return jax.tree_util.tree_map(lambda y, d: y + d, x, incr), tau

    def final_torque(self, net, aux, t, x, dt):
        aux = self._prepare(net, aux, t, x, dt)
        held = self._held(aux)
        if held is not None:
            return held[0]
        return field.vector_field(net, t, x, self._views(net, aux, t, x, dt, 0.0), None, self._gate(net, t))[1]

    def step_aux(self, net, aux, t, x, dt):
        aux = self._prepare(net, aux, t, x, dt)
        x_new, tau = self._rk4(net, aux, t, x, dt)
        aux["k"] = aux["k"] + 1
        return x_new, tau, aux
