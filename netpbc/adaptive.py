"""Adaptive integration with diffrax: the whole batch as one system, one shared step size.

``simulate(..., method="tsit5" | "dopri5" | "dopri8", rtol=..., atol=...)`` integrates the same
closed loop (:meth:`Network.vector_field`, batch axis last) with a diffrax Runge-Kutta pair and
a PID step-size controller, and saves at the fixed grid ``t0 + j * save_every * dt``. Sharing
one step size over the batch keeps every solver operation a wide vector operation (the layout
XLA runs best); its cost is that the stiffest sample sets the step for all. When the shared
solve fails (a divergent sample drives the step to zero, or ``max_steps`` is reached), the batch
is solved again sample by sample (``vmap``), so a divergent sample is flagged in ``status``
and never costs the others their result.

Every core: :func:`netpbc.simulate` splits a large batch over threads (``workers``), which XLA
runs concurrently, except programs holding a host callback, which it runs one after the other.
diffrax checks the save grid at run time with ``equinox.error_if``, whose default mode compiles
to such a callback; with equinox's documented switch ``EQX_ON_ERROR=nan`` (set in the
environment before Python starts) the check compiles to a plain ``cond`` and the parts run
on separate cores. netpbc does not set it for you (it is process-wide).
"""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from .network import Network, State

SOLVERS = ("tsit5", "dopri5", "dopri8")


def _solver(name: str):
    import diffrax

    return {"tsit5": diffrax.Tsit5, "dopri5": diffrax.Dopri5, "dopri8": diffrax.Dopri8}[name]()


def _solve(net: Network, x0: State, t0, h, n_saves: int, method: str, rtol, atol, max_steps: int):
    """Solve in the output-grid time ``s = (t - t0) / h``, saving at ``s = 0, 1, ..., n_saves``.

    The rescaling leaves the solution and the error control unchanged (errors are measured in
    state units) and makes ``t0``, ``t1`` and ``dt0`` Python constants, so diffrax checks them
    while tracing. Its runtime checks of the save grid remain; see the module docstring.
    """
    import diffrax

    def field(s, y, args):
        dy = net.vector_field(t0 + h * s, y)[0]
        return jax.tree_util.tree_map(lambda a: h * a, dy)

    ts = np.arange(n_saves + 1, dtype=np.dtype(x0.q.dtype))
    sol = diffrax.diffeqsolve(
        diffrax.ODETerm(field), _solver(method), 0.0, float(n_saves), 1.0, x0,
        saveat=diffrax.SaveAt(ts=ts),
        stepsize_controller=diffrax.PIDController(rtol=rtol, atol=atol),
        max_steps=max_steps, throw=False,
    )
    return sol.ys, sol.result == diffrax.RESULTS.successful, sol.stats["num_steps"]


@partial(jax.jit, static_argnames=("n_saves", "method", "max_steps", "per_sample"))
def rollout_adaptive(net: Network, x0: State, t0, h, n_saves: int, method: str, rtol, atol, max_steps: int,
                     per_sample: bool = False):
    """States ``(T, ..., B)`` at ``t0 + j h`` (``j = 0..n_saves``), success ``(B,)``, steps taken.

    ``per_sample=False``: one solve for the whole batch (shared step size); ``True``: every
    sample solved on its own (``vmap``), so one failure stays one failure.
    """
    if not per_sample:
        ys, ok, steps = _solve(net, x0, t0, h, n_saves, method, rtol, atol, max_steps)
        return ys, jnp.broadcast_to(ok, x0.q.shape[-1:]), steps

    def one(x):
        x = jax.tree_util.tree_map(lambda a: a[..., None], x)
        return _solve(net, x, t0, h, n_saves, method, rtol, atol, max_steps)

    ys, ok, steps = jax.vmap(one, in_axes=-1, out_axes=-1)(x0)
    return jax.tree_util.tree_map(lambda a: a[..., 0, :], ys), ok, jnp.max(steps)
