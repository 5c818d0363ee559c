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
from .base import Delay, MeasurementNoise, PacketLoss, SampledData, Saturation, Switching, find, node_value

_NOISE_Q, _NOISE_V, _LOSS, _RECOVER = 0, 1, 2, 3


def _draw(keys, tag, k, shape, kind="normal"):
    """``(*shape, B)`` draws, one independent stream per sample (``keys (B,)``)."""
    def one(kb):
        kk = jax.random.fold_in(jax.random.fold_in(kb, tag), k)
        return jax.random.normal(kk, shape) if kind == "normal" else jax.random.uniform(kk, shape)

    return jnp.moveaxis(jax.vmap(one)(keys), 0, -1)


def sample_keys(key, ids):
    """One key per sample: ``fold_in(key, ids[b])`` as a threefry key. Threefry's draws are a
    pure function of each key under ``vmap`` too, so sample ``b`` draws the same numbers in any
    batch (split over threads or not, alone or with others); XLA's counter-based ``rbg``
    generator, about 4x faster on CPU, gives a batched draw that depends on the key's place in
    the batch, so it is not used."""
    kb = jax.vmap(jax.random.fold_in, in_axes=(None, 0))(key, ids)
    data = jax.vmap(lambda k: jax.random.bits(k, (2,), jnp.uint32))(kb)
    return jax.vmap(lambda d: jax.random.wrap_key_data(d, impl="threefry2x32"))(data)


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

    def for_samples(self, ids):
        """This stepper for the samples ``ids`` of its batch: their keys (each sample's stream is
        its own, so a share of the batch draws what it draws in the whole batch)."""
        return self if self.keys is None else eqx.tree_at(lambda s: s.keys, self, self.keys[ids])

    def _sample_period(self, net):
        """The law's sample period (s): :class:`SampledData`'s, else the sensor's; False: the law
        runs at every stage."""
        sd = find(net.effects, SampledData)
        if sd is not None:
            return sd.period
        nz = find(net.effects, MeasurementNoise)
        return False if nz is None else nz.period

    def init(self, net, x0, t0, dt, block):
        aux = {"k": jnp.zeros((), jnp.int32)}
        delay = find(net.effects, Delay)
        if delay is not None:
            aux["hq"], aux["hv"], aux["h0"] = self._history(delay, x0, t0, dt)
        loss = find(net.effects, PacketLoss)
        if loss is not None:
            aux["rq"], aux["rv"] = field.current_views(net, x0.q, x0.v)
            if loss.recover is not None:
                aux["bad"] = jnp.zeros((2 * net.num_edges, x0.q.shape[-1]), bool)
        if self._sample_period(net) is not False:
            aux["tau"] = jnp.zeros_like(x0.q)
            aux["asked"] = jnp.zeros_like(x0.q)
            aux["zdot"] = None if x0.zeta is None else jnp.zeros_like(x0.zeta)
        aux["mon"] = self._monitors0(net, x0)
        return aux

    def _history(self, delay, x0, t0, dt):
        """The ring buffer ``(L, N, n, B)`` of ``q`` and ``v``: slot ``i mod L`` holds step ``i``,
        for ``i = -(L-1) .. -1`` the history before ``t0`` (:class:`Delay`'s ``history``) and for
        ``i = 0`` ``x0``; and the history's limit at ``t0`` from the left (a jump to ``x0`` at
        ``t0`` is read as a jump, not smeared over the step before it)."""
        L = self.buffer_len
        q0, v0 = x0.q, x0.v
        steps = jnp.arange(L)
        idx = jnp.where(steps == 0, 0, steps - L)  # the step each slot holds: 0, -(L-1), ..., -1
        first = (idx == 0)[:, None, None, None]
        if delay.history == "hold":
            pq, pv, left = q0[None], v0[None], (q0, v0)
        elif delay.history == "rest":
            pq, pv, left = q0[None], jnp.zeros_like(v0)[None], (q0, jnp.zeros_like(v0))
        else:
            ts = t0 + idx.astype(dt.dtype) * dt
            past = lambda t: tuple(jnp.asarray(a, q0.dtype) for a in delay.history(t))  # noqa: E731
            pq, pv = jax.vmap(past)(ts)  # (L, N, n) each
            pq, pv = (jnp.broadcast_to(a[..., None], (L,) + q0.shape) for a in (pq, pv))
            lq, lv = past(t0)
            left = (jnp.broadcast_to(lq[..., None], q0.shape), jnp.broadcast_to(lv[..., None], v0.shape))
        hq = jnp.where(first, q0[None], jnp.broadcast_to(pq, (L,) + q0.shape))
        hv = jnp.where(first, v0[None], jnp.broadcast_to(pv, (L,) + v0.shape))
        return hq, hv, left

    # ------------------------------------------------------------------ monitors
    def _monitors0(self, net, x0):
        """What the certificate needs to know between saved points, accumulated at every step
        (``(B,)`` each): steps on which the law asked more than a :class:`Saturation` limit and the
        largest ``tau / limit``; messages due and lost under :class:`PacketLoss`."""
        B = x0.q.shape[-1]
        mon = {}
        if find(net.effects, Saturation) is not None:
            mon["saturated_steps"] = jnp.zeros((B,), jnp.int32)
            mon["max_torque_ratio"] = jnp.zeros((B,), x0.q.dtype)
        if find(net.effects, PacketLoss) is not None:
            mon["messages"] = jnp.zeros((B,), jnp.int32)
            mon["messages_lost"] = jnp.zeros((B,), jnp.int32)
        return mon

    def monitors(self, aux):
        return aux["mon"] or None

    def _record_torque(self, net, aux, asked):
        sat = find(net.effects, Saturation)
        if sat is None:
            return aux
        outside, ratio = sat.excess(asked)
        mon = dict(aux["mon"])
        mon["saturated_steps"] = mon["saturated_steps"] + outside.astype(jnp.int32)
        mon["max_torque_ratio"] = jnp.maximum(mon["max_torque_ratio"], ratio)
        return dict(aux, mon=mon)

    # ------------------------------------------------------------------ what the law measures
    def _measured(self, net, aux, x, dt):
        """``x`` as the sensors report it at step ``k``: with :class:`MeasurementNoise`, plus the
        draw of the sensor sample that covers step ``k`` (sample ``j = k // m``, ``m`` the period in
        steps: the same draws at the same instants whatever ``dt``)."""
        noise = find(net.effects, MeasurementNoise)
        if noise is None:
            return x
        j = aux["k"] // _steps(self._sample_period(net), dt)
        shape = x.q.shape[:-1]
        return x._replace(q=x.q + node_value(noise.q_std) * _draw(self.keys, _NOISE_Q, j, shape),
                          v=x.v + node_value(noise.v_std) * _draw(self.keys, _NOISE_V, j, shape))

    # ------------------------------------------------------------------ neighbour values
    def _delayed(self, net, aux, t, dt, c, xx=None):
        """Neighbour values ``(q, v)`` ``(2E, n, B)`` sent ``T`` before ``t_k + c dt``; ``xx`` the RK4
        stage state at ``t_k + c dt`` (a delay below ``c dt`` interpolates between ``x_k`` and it,
        so ``Delay(0)`` is the undelayed loop). Before ``t0`` the buffer holds the history."""
        delay = find(net.effects, Delay)
        E = net.num_edges
        _, nb = field.half_edges(net.graph)
        T = jnp.broadcast_to(delay.at(t + c * dt), (E,))
        T = jnp.concatenate([T, T])
        L = self.buffer_len
        k = aux["k"].astype(dt.dtype)
        raw = k + c - T / dt
        pos = jnp.clip(raw, 1.0 - L, k)
        i0 = jnp.floor(pos)
        frac = (pos - i0)[:, None, None]
        i0 = i0.astype(jnp.int32)
        i1 = jnp.minimum(i0 + 1, aux["k"])

        # a step that began before t0 on the delayed clock reads the history up to t0 from the left
        # (its last stage included): a jump from the history to x0 at t0 is seen after the step, as in the DDE
        left = ((k - T / dt < 0) & (pos > -1.0))[:, None, None]
        f_left = (pos + 1.0)[:, None, None]

        def read(h, h0, now):
            past = (1 - frac) * h[i0 % L, nb] + frac * h[i1 % L, nb]
            past = jnp.where(left, (1 - f_left) * h[(L - 1) % L, nb] + f_left * h0[nb], past)
            if now is None or c == 0.0:
                return past
            w = (jnp.clip(raw - k, 0.0, c) / c)[:, None, None]  # > 0: the delay is below c dt
            return jnp.where(w > 0, (1 - w) * h[aux["k"] % L, nb] + w * now[nb], past)

        return (read(aux["hq"], aux["h0"][0], None if xx is None else xx.q),
                read(aux["hv"], aux["h0"][1], None if xx is None else xx.v))

    def _views(self, net, aux, t, x, dt, c):
        if "rq" in aux:
            return aux["rq"], aux["rv"]
        if "hq" in aux:
            return self._delayed(net, aux, t, dt, c, x)
        return None

    # ------------------------------------------------------------------ the step
    def _prepare(self, net, aux, t, x, dt):
        """The updates at ``t_k`` before the step: buffer write (what the sensors report), arrivals,
        a new sample of the law."""
        aux = dict(aux)
        k = aux["k"]
        xm = self._measured(net, aux, x, dt)
        if "hq" in aux:
            slot = k % self.buffer_len
            aux["hq"] = aux["hq"].at[slot].set(xm.q)
            aux["hv"] = aux["hv"].at[slot].set(xm.v)
        loss = find(net.effects, PacketLoss)
        if loss is not None:
            src = self._delayed(net, aux, t, dt, 0.0) if "hq" in aux else field.current_views(net, xm.q, xm.v)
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
            mon = dict(aux["mon"])
            mon["messages"] = mon["messages"] + jnp.where(now, E2, 0).astype(jnp.int32)
            mon["messages_lost"] = mon["messages_lost"] + (now & lost).sum(0).astype(jnp.int32)
            aux["mon"] = mon
        period = self._sample_period(net)
        if period is not False:
            m = _steps(period, dt)

            def sample(_):
                return field.law_output(net, t, xm, self._views(net, aux, t, x, dt, 0.0), self._gate(net, t), asked=True)

            held = (aux["tau"], aux["zdot"], aux["asked"])
            aux["tau"], aux["zdot"], aux["asked"] = jax.lax.cond((k % m) == 0, sample, lambda _: held, None)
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
        if find(net.effects, Saturation) is not None:  # the monitor: what the law asked at t_k
            asked = aux["asked"] if "asked" in aux else field.law_output(
                net, t, x, self._views(net, aux, t, x, dt, 0.0), self._gate(net, t), asked=True)[2]
            aux = self._record_torque(net, aux, asked)
        x_new, tau = self._rk4(net, aux, t, x, dt)
        aux["k"] = aux["k"] + 1
        return x_new, tau, aux
