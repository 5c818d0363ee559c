"""The default optimiser: iRprop- (resilient propagation) as an optax gradient transformation.

Rprop fits full-batch tuning: the gradient is exact and deterministic, the parameters are few,
and their scales differ (log-gains). Each parameter has its own step size ``Delta_i``; per step::

    s_i = g_i * g_prev_i
    Delta_i <- clip(Delta_i * eta_plus, max)   if s_i > 0     (same sign: accelerate)
               clip(Delta_i * eta_minus, min)  if s_i < 0     (sign flip: overshoot, slow down)
               Delta_i                         otherwise
    update_i = -sign(g_i) * Delta_i,  and g_prev_i = g_i      if s_i >= 0
    update_i = 0,                      and g_prev_i = 0       if s_i < 0   (iRprop-: skip once)

(Igel & Huesken 2003, "iRprop-"). ``optax.rprop`` (optax 0.2.9) returns the previous step's
update, so its first update is zero and each one lags a gradient behind; this one acts on the
current gradient. The state holds only arrays, so checkpoints store it exactly.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import optax


class IRpropState(NamedTuple):
    step_sizes: optax.Updates
    prev_grads: optax.Updates


def irprop_minus(learning_rate: float = 0.2, eta_minus: float = 0.5, eta_plus: float = 1.2,
                 min_step_size: float = 1e-6, max_step_size: float = 1.0) -> optax.GradientTransformation:
    """iRprop- on the parameters (module docstring); ``learning_rate`` is the initial step size."""

    def init_fn(params):
        return IRpropState(jax.tree.map(lambda p: jnp.full_like(p, learning_rate), params),
                           jax.tree.map(jnp.zeros_like, params))

    def update_fn(grads, state, params=None):
        del params
        s = jax.tree.map(lambda g, gp: g * gp, grads, state.prev_grads)
        steps = jax.tree.map(
            lambda si, d: jnp.where(si > 0, jnp.minimum(d * eta_plus, max_step_size),
                                    jnp.where(si < 0, jnp.maximum(d * eta_minus, min_step_size), d)),
            s, state.step_sizes)
        g_eff = jax.tree.map(lambda si, g: jnp.where(si < 0, jnp.zeros_like(g), g), s, grads)
        updates = jax.tree.map(lambda g, d: -jnp.sign(g) * d, g_eff, steps)
        return updates, IRpropState(steps, g_eff)

    return optax.GradientTransformation(init_fn, update_fn)


class LBFGSState(NamedTuple):
    """L-BFGS with a backtracking line search, as arrays only (checkpointed exactly).

    ``anchor_*``: the last accepted iterate, its cost and gradient (flat); ``direction``: the
    search direction from it; ``S``, ``Y``: the last ``memory`` pairs ``s = x' - x``,
    ``y = g' - g`` (newest at ``head``), ``count`` of them stored; ``started``: an anchor exists.
    """

    anchor_x: jax.Array
    anchor_f: jax.Array
    anchor_g: jax.Array
    direction: jax.Array
    S: jax.Array
    Y: jax.Array
    head: jax.Array
    count: jax.Array
    started: jax.Array


def lbfgs(learning_rate: float = 0.2, memory: int = 10, c1: float = 1e-4, max_step: float = 1.0,
          curvature_eps: float = 1e-10) -> optax.GradientTransformationExtraArgs:
    """L-BFGS on the parameters with a backtracking (Armijo) line search, one evaluation per step.

    Unlike ``optax.lbfgs`` (whose zoom line search calls the cost inside ``update``), every trial
    point here is a step of :func:`tuning.tune`'s loop: ``update(grads, state, params, value=J)``
    gets the cost ``J`` and gradient at the point just evaluated and returns the move to the next
    trial point, so each rollout is counted, checkpointed and shown. Per call::

        x on the line anchor + t d:  J(x) <= J_a + c1 t g_a'd  (Armijo)?
          yes: x becomes the anchor; store (s, y) if s'y > eps |s||y|; d = -H g (two-loop
               recursion, H0 = s'y/y'y); next trial t = 1, capped so max|t d| <= max_step
               (the first step, or without curvature pairs: max|t d| = learning_rate)
          no:  backtrack: t <- the minimiser of the quadratic through J_a, g_a'd, J(x),
               clipped to [0.1 t, 0.5 t]

    A point not on the line (the loop halved a step after a non-finite cost) is judged by its
    projection ``t = (x - anchor)'d / d'd``, which is exact for points on the line.

    Args:
        learning_rate: largest entry of the first step (log-gain units).
        memory: curvature pairs kept.
        c1: Armijo's sufficient-decrease constant.
        max_step: cap on the largest entry of a full quasi-Newton step.
        curvature_eps: a pair is stored only when ``s'y > curvature_eps |s| |y|``.
    """
    from jax.flatten_util import ravel_pytree

    def init_fn(params):
        x, _ = ravel_pytree(params)
        d = x.shape[0]
        z = jnp.zeros((memory, d), x.dtype)
        return LBFGSState(jnp.zeros_like(x), jnp.zeros((), x.dtype), jnp.zeros_like(x), jnp.zeros_like(x), z, z,
                          jnp.zeros((), jnp.int32), jnp.zeros((), jnp.int32), jnp.zeros((), bool))

    def two_loop(g, S, Y, head, count):
        q = g
        alphas = []
        idx = [(head - i) % memory for i in range(memory)]
        for i in range(memory):  # newest to oldest
            s, y, live = S[idx[i]], Y[idx[i]], i < count
            rho = jnp.where(live, 1.0 / jnp.where(live, s @ y, 1.0), 0.0)
            a = rho * (s @ q)
            q = q - a * y
            alphas.append((a, rho))
        s0, y0 = S[head], Y[head]
        gamma = jnp.where(count > 0, (s0 @ y0) / jnp.where(count > 0, y0 @ y0, 1.0), 1.0)
        r = gamma * q
        for i in reversed(range(memory)):  # oldest to newest
            s, y = S[idx[i]], Y[idx[i]]
            a, rho = alphas[i]
            b = rho * (y @ r)
            r = r + s * (a - b)
        return -r

    def first_step(g, d):
        return learning_rate / jnp.maximum(jnp.max(jnp.abs(d)), jnp.finfo(g.dtype).tiny)

    def update_fn(grads, state, params=None, *, value=None, **_):
        if params is None or value is None:
            raise ValueError("tuning.optim.lbfgs needs update(grads, state, params, value=cost); tuning.tune passes them.")
        x, unravel = ravel_pytree(params)
        g, _ = ravel_pytree(grads)
        f = jnp.asarray(value, x.dtype)
        d_old = state.direction
        dd = jnp.maximum(d_old @ d_old, jnp.finfo(x.dtype).tiny)
        t = (x - state.anchor_x) @ d_old / dd
        gd = state.anchor_g @ d_old
        armijo = (f <= state.anchor_f + c1 * t * gd) | ~state.started

        # accepted: a new anchor, a curvature pair, a new direction
        s, y = x - state.anchor_x, g - state.anchor_g
        sy = s @ y
        store = state.started & (sy > curvature_eps * jnp.sqrt((s @ s) * (y @ y)))
        head = jnp.where(store, (state.head + 1) % memory, state.head)
        S = jnp.where(store, state.S.at[head].set(s), state.S)
        Y = jnp.where(store, state.Y.at[head].set(y), state.Y)
        count = jnp.where(store, jnp.minimum(state.count + 1, memory), state.count)
        d_new = two_loop(g, S, Y, head, count)
        descent = (g @ d_new) < 0
        d_new = jnp.where(descent, d_new, -g)
        count = jnp.where(descent, count, 0)
        t_new = jnp.where(count > 0, jnp.minimum(1.0, max_step / jnp.maximum(jnp.max(jnp.abs(d_new)), jnp.finfo(x.dtype).tiny)),
                          first_step(g, d_new))

        # rejected: backtrack along the old direction from the old anchor
        denom = 2.0 * (f - state.anchor_f - gd * t)
        t_quad = jnp.where(denom > 0, -gd * t * t / jnp.where(denom > 0, denom, 1.0), 0.5 * t)
        t_back = jnp.clip(t_quad, 0.1 * t, 0.5 * t)

        anchor_x = jnp.where(armijo, x, state.anchor_x)
        direction = jnp.where(armijo, d_new, d_old)
        target = anchor_x + jnp.where(armijo, t_new, t_back) * direction
        new_state = LBFGSState(
            anchor_x=anchor_x, anchor_f=jnp.where(armijo, f, state.anchor_f), anchor_g=jnp.where(armijo, g, state.anchor_g),
            direction=direction, S=jnp.where(armijo, S, state.S), Y=jnp.where(armijo, Y, state.Y),
            head=jnp.where(armijo, head, state.head), count=jnp.where(armijo, count, state.count),
            started=jnp.ones((), bool))
        return unravel(target - x), new_state

    return optax.GradientTransformationExtraArgs(init_fn, update_fn)
