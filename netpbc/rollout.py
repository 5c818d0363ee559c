"""The one rollout driver: graph -> model -> law -> **rollout** -> certificate / cost.

:func:`drive` advances a batch-last state ``x: State`` (``q, v: (N, n, B)``) over
``num_blocks`` blocks of ``block`` steps of ``dt`` seconds with a stepper
(:mod:`netpbc.steppers`), and hands the state at the start of every block to an observer:

``observe(acc, k, t, x, tau, status) -> (acc, out)``

``k`` the step index (``t = t0 + k dt``), ``tau`` the law's torque at ``(t, x)`` ``(N, n, B)``
(from the stepper when it computes it, else evaluated), ``status (B,)`` the samples' status
before the block; ``acc`` is a running accumulator (the sweep's metrics) and ``out`` what the
``lax.scan`` stacks (``simulate``'s saved points). Both are plain pure JAX: ``jit``, ``grad``
and ``vmap`` apply to everything built on it, at every batch size.

:func:`trajectory` is ``simulate``'s observer and finish: the saved states, torques, storage
and status ``(T, ..., B)`` with NaN after a sample's failure.
"""

from __future__ import annotations

import dataclasses
from functools import partial

import jax
import jax.numpy as jnp

from .network import Network, State
from .steppers import Stepper

_TRACES = {"rollout": 0}


def trace_count() -> int:
    """How many times a rollout (``simulate``'s, the sweep's chunk) has been traced (compiled) in
    this process: pins which changes recompile (sizes, step counts, the stepper) and which do
    not (gains, masses, ``dt``, initial states)."""
    return _TRACES["rollout"]


def drive(stepper: Stepper, net: Network, x0: State, t0, dt, num_blocks: int, block: int, observe, acc0=None,
          need_tau: bool = True, with_aux: bool = False):
    """Run ``num_blocks`` blocks of ``block`` steps; returns ``(xT, tT, status, tfail, acc, outs)``.

    Args:
        stepper: a :class:`~netpbc.steppers.Stepper`.
        net: the network.
        x0: initial state, batch axis last.
        t0, dt: initial time and step (s), traced scalars.
        num_blocks, block: static counts (``num_steps = num_blocks * block``).
        observe: the observer (module docstring).
        acc0: its initial accumulator.
        need_tau: evaluate ``tau`` at block starts when the stepper does not return it.
        with_aux: also return the stepper's final ``aux`` (last element).

    ``status (B,)`` int32 (0 ok, 1 diverged, 2 non-finite), ``tfail (B,)`` the failure time
    (``inf`` when ok), ``outs`` the stacked observer outputs ``(num_blocks, ...)``.
    """
    B = x0.q.shape[-1]
    if stepper.whole_horizon:
        return _observe_solved(stepper, net, x0, t0, dt, num_blocks, block, observe, acc0, need_tau, with_aux)
    aux = stepper.init(net, x0, t0, dt, block)

    def one_block(carry, _):
        x, aux, status, tfail, k, acc = carry
        t = t0 + k.astype(dt.dtype) * dt
        x_new, tau, aux, status_new, tfail = stepper.advance(net, aux, t, x, dt, block, status, tfail)
        if tau is None and need_tau:
            tau = net.applied_torque(t, x)
        acc, out = observe(acc, k, t, x, tau, status)
        return (x_new, aux, status_new, tfail, k + block, acc), out

    if stepper.remat_block:
        # remat: under reverse-mode AD only the block-start states are stored (with FixedStep's
        # per-step remat: memory O(T + block), about 3 forward passes plus one backward)
        one_block = jax.checkpoint(one_block)
    status0 = jnp.zeros((B,), jnp.int32)
    tfail0 = jnp.full((B,), jnp.inf, x0.q.dtype)
    carry = (x0, aux, status0, tfail0, jnp.zeros((), jnp.int32), acc0)
    (xT, auxT, status, tfail, k, acc), outs = jax.lax.scan(one_block, carry, None, length=num_blocks)
    out = (xT, t0 + k.astype(dt.dtype) * dt, status, tfail, acc, outs)
    return out + (auxT,) if with_aux else out


def _observe_solved(stepper, net, x0, t0, dt, num_blocks, block, observe, acc0, need_tau, with_aux):
    """:func:`drive` for a stepper that solves the whole horizon at once (``stepper.solve``):
    the observer runs over the block-start states it returns."""
    xs, sts, tfail = stepper.solve(net, x0, t0, dt, num_blocks, block)

    def one_block(carry, inp):
        k, acc = carry
        x, status = inp
        t = t0 + k.astype(dt.dtype) * dt
        tau = net.applied_torque(t, x) if need_tau else None
        acc, out = observe(acc, k, t, x, tau, status)
        return (k + block, acc), out

    head = jax.tree_util.tree_map(lambda a: a[:-1], xs)
    (k, acc), outs = jax.lax.scan(one_block, (jnp.zeros((), jnp.int32), acc0), (head, sts[:-1]))
    xT = jax.tree_util.tree_map(lambda a: a[-1], xs)
    out = (xT, t0 + k.astype(dt.dtype) * dt, sts[-1], tfail, acc, outs)
    return out + (None,) if with_aux else out


def _save(acc, k, t, x, tau, status):
    return acc, (x, tau, status)


def pad_batch(a: jax.Array, pad: int) -> jax.Array:
    """``a (..., B)`` with ``pad`` copies of its sample 0 appended along the last (batch) axis, so
    that a batch splits into equal shares or sub-batches (the copies are cut off afterwards)."""
    if not pad:
        return a
    return jnp.concatenate([a, jnp.repeat(a[..., :1], pad, axis=-1)], axis=-1)


def sub_batched(fn, x, size: int):
    """``fn(x)`` computed on consecutive sub-batches of ``size`` samples, one after the other
    (``lax.map``), and joined: ``x`` and every output leaf have the batch axis last; a last
    partial sub-batch is padded with copies of sample 0 and cut off again. The same numbers as
    ``fn(x)`` for a per-sample ``fn`` (every sample's rollout alone); the working set is that of
    ``size`` samples, which keeps a light model's rollout in cache (``benchmarks/pure_core.py``).
    ``size`` is static; ``size >= B``: ``fn(x)`` itself."""
    B = jax.tree_util.tree_leaves(x)[0].shape[-1]
    if not size or size >= B:
        return fn(x)
    nc = -(-B // size)
    pad = nc * size - B

    def split(a):
        a = pad_batch(a, pad)
        return jnp.moveaxis(a.reshape(a.shape[:-1] + (nc, size)), -2, 0)

    def join(a):
        a = jnp.moveaxis(a, 0, -2)
        return a.reshape(a.shape[:-2] + (nc * size,))[..., :B]

    return jax.tree_util.tree_map(join, jax.lax.map(fn, jax.tree_util.tree_map(split, x)))


@partial(jax.jit, static_argnames=("num_steps", "save_every", "sub_batch"))
def trajectory(stepper: Stepper, net: Network, x0: State, t0, dt, num_steps: int, save_every: int, sub_batch: int = 0):
    """``simulate``'s rollout: ``(xs, taus (T, N, n, B), S (T, B), status (B,), tfail (B,), monitors)``
    at the ``T = num_steps / save_every + 1`` saved points, NaN after a sample's failure;
    ``monitors`` the stepper's per-step records ``{name: (B,)}`` or None.
    ``sub_batch > 0`` (static): the batch in sub-batches of that many samples (:func:`sub_batched`;
    only for a stepper that acts on each sample alone)."""
    _TRACES["rollout"] += 1
    return sub_batched(lambda x: _trajectory(stepper, net, x, t0, dt, num_steps, save_every), x0, sub_batch)


def _trajectory(stepper: Stepper, net: Network, x0: State, t0, dt, num_steps: int, save_every: int):
    num_blocks = num_steps // save_every
    xT, tT, status, tfail, _, (xs, taus, sts), auxT = drive(
        stepper, net, x0, t0, dt, num_blocks, save_every, _save, with_aux=True)
    tauT = stepper.final_torque(net, auxT, tT, xT, dt)
    monitors = None if auxT is None else stepper.monitors(auxT)
    cat = lambda a, b: jnp.concatenate([a, b[None]], axis=0)  # noqa: E731
    xs = jax.tree_util.tree_map(cat, xs, xT)
    taus, sts = cat(taus, tauT), cat(sts, status)
    # the storage at every saved point after the rollout, one point at a time (lax.map): one
    # copy of it in the program (not one in the loop and one for the last point); the times
    # are the driver's, t0 + k dt with the step index k
    ks = jnp.arange(num_blocks + 1, dtype=jnp.int32) * save_every
    Ss = jax.lax.map(lambda a: net.storage(*a), (t0 + ks.astype(dt.dtype) * dt, xs))
    # NaN after a failure: the frozen state is not a solution
    failed = sts != 0  # (T, B): status as it was when the point was saved
    nanify = lambda a: jnp.where(failed.reshape(failed.shape[:1] + (1,) * (a.ndim - 2) + failed.shape[1:]), jnp.nan, a)  # noqa: E731
    return jax.tree_util.tree_map(nanify, xs), nanify(taus), jnp.where(failed, jnp.nan, Ss), status, tfail, monitors


@partial(jax.jit, static_argnames=("num_steps", "save_every"))
def trajectory_with_fallback(stepper: Stepper, net: Network, x0: State, t0, dt, num_steps: int, save_every: int):
    """:func:`trajectory` of a shared-step adaptive solve; when a sample failed in it (the
    shared step size was driven down by one sample, or the budget ran out), the batch is solved
    again sample by sample (``lax.cond``: traced, so pure), so a failure stays with its sample."""
    shared = trajectory(stepper, net, x0, t0, dt, num_steps, save_every)
    alone = dataclasses.replace(stepper, per_sample=True)
    return jax.lax.cond(jnp.all(shared[3] == 0), lambda: shared,
                        lambda: trajectory(alone, net, x0, t0, dt, num_steps, save_every))
