"""Plants other than the model's own ODE: ``simulate(..., plant="mjx")`` steps MuJoCo MJX.

``plant="model"`` (the default, :func:`netpbc.steppers.rk4_step`) integrates
``M(q) v' + C(q, v) v + g(q) = tau + f_passive`` with RK4, re-evaluating the law at every
stage. ``plant="mjx"`` makes MJX the physics: every step of length ``dt``

1. evaluates the law at ``(t_k, x_k)`` (its ``M``, ``C(q, v) w``, ``g`` come from the same
   :class:`~netpbc.models.MJCFModel`),
2. holds the torque over the step as a generalized force (``qfrc_applied``; a sample-and-hold
   digital controller at rate ``1/dt``) and calls ``mjx.step`` once per agent, with the MJCF's
   integrator (``<option integrator="RK4"/>``, ``"Euler"`` (semi-implicit, MuJoCo's default) or
   ``"implicitfast"``; ``"implicit"``, which MJX lacks, steps as ``"implicitfast"``), its passive
   forces and its constraints (joint limits, contacts), at
   ``opt.timestep = dt`` (``dt`` replaces the MJCF's timestep so the saved times are those of
   ``plant="model"``),
3. advances a law's edge state (``zeta``, Arcak's ``z``) by forward Euler with the held rate.

Agreement with ``plant="model"``: with no contacts or limits the physics are the same (with
``integrator="RK4"``, ``mjx.step`` equals RK4 of the model's ODE under the held torque to
round-off, ~1e-16 rad; tested), and the plants differ by the torque hold, a first-order effect:
``O(dt)`` in the trajectory, halving when ``dt`` halves (measured ratio 2.00-2.02; tested to
10%). For six ``examples/two_link_arm.xml`` arms under ``BacksteppingSync(K=12)`` from ``|q0| <= 1`` it peaks
at about 2e-3 rad at ``dt = 1e-3``. Semi-implicit Euler (MuJoCo's default integrator) adds its
own ``O(dt)`` error; prefer ``<option integrator="RK4"/>`` for comparisons.

A model MJX cannot step (a collision pair MJX lacks, such as cylinder-box, ...) is refused by
:func:`check_plant` before anything is traced, with MJX's message and the fix
(:meth:`~netpbc.models.MJCFModel.require_mjx`); ``plant="model"`` and the laws do not need MJX.

An effect that makes the plant another model than the law's (:class:`~netpbc.effects.ModelError`)
is refused with ``plant="mjx"`` (MJX steps the network's own MJCF model): use ``plant="model"``,
which integrates the true model's ODE.

The ``dt`` stability check of :func:`~netpbc.simulate` uses RK4's region, which is slightly
wider than semi-implicit Euler's; with ``integrator="Euler"`` keep ``dt`` well inside it.
"""

from __future__ import annotations

import numpy as np

from .controllers.base import model_map
from .network import Network, State

PLANTS = ("model", "mjx")


def check_plant(net: Network, plant: str) -> None:
    """Refuse an unknown plant, or ``"mjx"`` for a model that is not an MJCF model or that MJX
    cannot step (:class:`~netpbc.models.MJCFError`, MJX's message kept)."""
    if plant not in PLANTS:
        raise ValueError(f"plant = {plant!r} is not available; use one of {PLANTS}.")
    if plant == "mjx":
        from .models.mjcf import MJX_INTEGRATORS, MJCFModel

        if not isinstance(net.model, MJCFModel):
            raise ValueError(
                f"plant = 'mjx' needs an MJCF model (netpbc.models.from_mjcf), but the network's model is "
                f"{type(net.model).__name__}; use plant='model'."
            )
        for _, sub in net.model.plant_groups(net.num_agents):  # each robot kind's MJX model
            sub.require_mjx("plant='mjx'")  # MJX's own refusal (collision pairs, ...), kept
            if sub.integrator not in MJX_INTEGRATORS:
                raise ValueError(
                    f"plant = 'mjx': MJX cannot step integrator {sub.integrator!r} of MJCF model "
                    f"{sub.name!r}; set <option integrator=\"RK4\"/> (or Euler, implicitfast) in the MJCF."
                )


def mjx_step(net: Network, t, x: State, dt) -> tuple[State, object]:
    """One step of the MJX plant; returns ``(x(t + dt), tau(t, x))`` with ``tau: (N, n, B)``.

    The model's :meth:`~netpbc.models.MJCFModel.plant_groups` say which MJX model steps which
    agents: one group for one MJCF model, one per robot kind for stacked models (each kind's
    agents gathered, stepped by its own vmapped ``mjx.step`` and scattered back)."""
    tau, zeta_dot = net.controller.closed_loop(net, t, x.q, x.v, x.zeta)
    step = lambda m, q, v, u: m.plant_step(q, v, u, dt)  # noqa: E731
    q, v = x.q, x.v
    for idx, sub in net.model.plant_groups(net.num_agents):
        if idx is None:
            q, v = model_map(sub, net.num_agents, step, x.q, x.v, tau)
            continue
        ia = np.asarray(idx)
        qi, vi = model_map(sub, len(idx), step, x.q[ia], x.v[ia], tau[ia])
        q, v = q.at[ia].set(qi), v.at[ia].set(vi)
    zeta = None if x.zeta is None else x.zeta + dt * zeta_dot
    return State(q, v, zeta), tau


def step_for(plant: str):
    """The one-step function ``(net, t, x, dt) -> (x_next, tau)`` of a plant other than ``"model"``."""
    return {"mjx": mjx_step}[plant]
