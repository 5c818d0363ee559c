"""A horizon continuation (``tune(warmup=Warmup(horizon, steps, batch))``): the same tuner on a shorter
horizon first (and on a seeded subset of the batch), whose best gains the main run starts from."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Callable

import jax
import numpy as np

from .options import Bounds, Checkpoint, Optimizer, Robust, Rollout, Warmup


def check_warmup(warmup: Warmup, t_final: float, dt: float, save_every: int, B: int) -> int | None:
    """Validate ``warmup`` against the problem (before tracing); returns its batch (None: all ``B``).

    Raises:
        ValueError: a horizon not below ``t_final`` or not a whole number of ``dt`` steps divisible
            by ``save_every``, or a batch larger than ``B``.
    """
    from .objectives import check_save_every, horizon_steps

    if not 0 < warmup.horizon < t_final:
        raise ValueError(f"Warmup(horizon=...): the horizon must be a time in (0, t_final = {t_final:g}) s, got "
                         f"{warmup.horizon!r}; e.g. Warmup(horizon=t_final / 3, steps=...).")
    check_save_every(save_every, horizon_steps(warmup.horizon, dt))  # whole steps of dt, divisible by save_every
    if warmup.batch is not None and not warmup.batch <= B:
        raise ValueError(f"Warmup(batch=...): batch must be an integer in 1..{B} (the batch size) or None (all), got "
                         f"{warmup.batch!r}.")
    return None if warmup.batch in (None, B) else int(warmup.batch)


def run_warmup(tune: Callable, net, q0, v0, zeta0, *, warmup: Warmup, batch: int | None, params, dt: float,
               objective: Any, effort_weight: float, optimizer: Any, opt: Optimizer, minibatch: int | None, box: dict,
               margin: float, checkpoint: Checkpoint | None, progress: bool, tau0: float, save_every: int,
               robust: Robust | None, multistart, torque_limit=None):
    """The warm-up's :class:`~tuning.TuneResult`: ``tune`` on ``warmup.horizon`` with ``warmup.steps`` steps.

    The same optimiser (``optimizer``: the built transformation; ``opt``: the loop's options), bounds
    ``box``, ``tau0`` and draws as the main run; no dt/4 check; its checkpoint is
    ``<checkpoint>.warmup``; the same ``torque_limit`` (a :class:`~tuning.TorqueLimit` or None). With ``batch``: on a seeded subset of ``q0, v0`` (in their order).
    """
    wq0, wv0, wz0 = q0, v0, zeta0
    if batch is not None:
        pick = np.sort(np.random.default_rng(warmup.seed).choice(int(q0.shape[0]), batch, replace=False))
        wq0, wv0 = q0[pick], v0[pick]
        wz0 = None if zeta0 is None else jax.tree_util.tree_map(lambda z: z[pick], zeta0)
    inner = Optimizer(method=optimizer, minibatch=None if minibatch is None else min(minibatch, len(wq0)),
                      max_failures=opt.max_failures, grad_mode=opt.grad_mode, seed=opt.seed)
    ckpt = None if checkpoint is None else Checkpoint(Path(str(checkpoint.path) + ".warmup"), every=checkpoint.every)
    rob = None if robust is None else Robust(robust.draws, robust.risk, robust.alpha, robust.apply_draw)
    return tune(net, wq0, wv0, params, warmup.horizon, dt, objective, effort_weight, warmup.steps, inner,
                Bounds(box, margin), ckpt, progress, rollout=Rollout(zeta0=wz0, save_every=save_every, tau0=tau0,
                                                                     refine=False),
                robust=rob, multistart=multistart, torque_limit=torque_limit)
