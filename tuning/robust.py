"""Robust tuning: the cost as a risk measure over draws of the model (masses, lengths, payloads).

``tune(..., draws=D, risk="mean" | "cvar" | "worst", alpha=0.2)`` minimises, over ``d = 1..D``
draws of the plant (each a full :class:`~netpbc.models.base.Model` with per-agent parameters),
a risk measure of the per-draw costs ``J_d`` (:func:`tuning.cost` of the network with draw ``d``)::

    mean:   (1/D) sum_d J_d
    cvar:   the mean of the ceil(alpha D) largest J_d   (conditional value at risk at level alpha)
    worst:  max_d J_d

All draws run in one program (``jax.vmap`` over the draws' leading axis, inside the jitted
``value_and_grad`` rollout), so the gradient is exact for the risk measure (``cvar`` and
``worst`` are differentiable almost everywhere: the gradient of the selected draws).
``tau0`` stays the nominal network's (gain- and draw-independent).

``draws`` is any PyTree whose array leaves carry a leading draw axis, and ``apply_draw(net, draw)
-> Network`` installs one draw (default :func:`replace_model`: ``net.replace(model=draw)``, so the
law knows each draw's model exactly). A robust gain for a law whose model is wrong is tuned over
plant draws with the law kept on the nominal model: ``apply_draw=replace_plant`` (model draws
as the plant, :class:`netpbc.effects.ModelError`) or ``apply_draw=scale_plant`` with ``draws``
the plant's mass scales, ``(D,)`` or ``(D, N)``. That
is the hook for perturbations other than model parameters (the effects of issue 13: pass their
parameters as ``draws`` and a function that builds the perturbed network as ``apply_draw``; a
module-level function, so that it hashes the same in every call).
"""

from __future__ import annotations

import math
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

RISKS = ("mean", "cvar", "worst")


def replace_model(net, draw):
    """The default ``apply_draw``: ``net`` with its model replaced by ``draw`` (one draw of :func:`sample_models`)."""
    return net.replace(model=draw)


def replace_plant(net, draw):
    """``apply_draw`` for robust tuning with a fixed nominal law: the plant follows ``draw`` (one
    draw of :func:`sample_models`), the law keeps the network's model
    (:func:`netpbc.effects.with_plant`, a :class:`~netpbc.effects.ModelError`)."""
    from netpbc.effects import with_plant

    return with_plant(net, draw)


def scale_plant(net, draw):
    """``apply_draw`` over plant mass scales: ``draws`` ``(D,)`` or ``(D, N)``, the plant's masses and
    inertias times ``draw`` (:func:`netpbc.effects.with_mass_scale`), the law on the nominal model."""
    from netpbc.effects import with_mass_scale

    return with_mass_scale(net, draw)


def sample_models(model, num_agents: int, num: int, seed: int = 0, scale: dict[str, float] | None = None,
                  add: dict[str, tuple[float, float]] | None = None):
    """``num`` draws of ``model`` with per-agent parameters, stacked on a leading draw axis.

    Args:
        model: the nominal model (parameters shared or per agent).
        num_agents: ``N``; every sampled parameter gets a per-agent value.
        num: number of draws ``D``.
        seed: numpy seed (the draws are reproducible).
        scale: ``{field: r}``: multiply the field by ``U(1 - r, 1 + r)`` per agent (and per entry of a
            vector field, e.g. ``body_mass (N, nb)``), e.g. ``{"m1": 0.2, "l1": 0.1}`` (``0 <= r < 1``).
        add: ``{field: (lo, hi)}``: add ``U(lo, hi)`` per agent (a payload mass: ``{"m2": (0, 0.5)}``;
            for a vector field the last entry, e.g. the last body of ``body_mass``).

    Returns:
        The model with every array leaf given a leading axis ``D`` (``(D, N, ...)`` for sampled fields,
        the rest repeated), for ``tune(..., draws=...)``.

    Raises:
        ValueError: an unknown field, a relative spread outside ``[0, 1)``, a sample that makes a
            parameter non-positive, or ``num < 1``.
    """
    import equinox as eqx

    scale, add = dict(scale or {}), dict(add or {})
    if isinstance(num, bool) or not isinstance(num, (int, np.integer)) or num < 1:
        raise ValueError(f"num must be a positive integer (number of model draws), got {num!r}.")
    fields = model._param_fields()
    for name in list(scale) + list(add):
        if name not in fields:
            raise ValueError(f"{type(model).__name__} has no parameter {name!r}; its parameters are {fields}.")
    for name, r in scale.items():
        if not (isinstance(r, (int, float)) and 0 <= r < 1):
            raise ValueError(f"scale[{name!r}] = {r!r}: a relative spread must be in [0, 1) (0.2 = +-20%).")
    for name, lohi in add.items():
        if not (isinstance(lohi, (tuple, list)) and len(lohi) == 2 and float(lohi[0]) <= float(lohi[1])):
            raise ValueError(f"add[{name!r}] = {lohi!r}: give a range (lo, hi) with lo <= hi.")
    rng = np.random.default_rng(seed)
    base = model.broadcast_agents(num_agents)
    out = base
    for name in fields:
        x = np.asarray(getattr(base, name), dtype=float)
        xs = np.broadcast_to(x, (num,) + x.shape).copy()
        if name in scale:
            xs = xs * rng.uniform(1 - scale[name], 1 + scale[name], xs.shape)
        if name in add:
            lo, hi = (float(v) for v in add[name])
            if xs.ndim > 2:
                xs[..., -1] += rng.uniform(lo, hi, xs.shape[:-1])
            else:
                xs += rng.uniform(lo, hi, xs.shape)
        if name in scale or name in add:
            if np.any(xs <= 0) and np.all(x > 0):
                raise ValueError(f"a draw of {name!r} is not positive ({xs.min():.3g}); narrow its spread.")
        out = eqx.tree_at(lambda m, name=name: getattr(m, name), out, jnp.asarray(xs))

    # every other array leaf (e.g. an MJCF model's geometry) repeated on the draw axis
    sampled = {id(getattr(out, n)) for n in fields}  # every parameter field now has the draw axis
    return jax.tree_util.tree_map(
        lambda leaf: leaf if (not isinstance(leaf, (jax.Array, np.ndarray)) or id(leaf) in sampled)
        else jnp.broadcast_to(leaf, (num,) + np.shape(leaf)), out)


def num_draws(draws) -> int:
    """``D``: the common leading axis of the draws' array leaves (a clear error when they disagree)."""
    leaves = [x for x in jax.tree_util.tree_leaves(draws) if hasattr(x, "shape")]
    sizes = {int(x.shape[0]) for x in leaves if len(x.shape) > 0}
    if not leaves or len(sizes) != 1 or any(len(x.shape) == 0 for x in leaves):
        raise ValueError(
            "draws must be a PyTree whose array leaves all carry the same leading draw axis D "
            f"(e.g. tuning.sample_models(...)); got leading sizes {sorted(sizes)}."
        )
    return sizes.pop()


def check_risk(risk: Any, alpha: Any, D: int) -> int:
    """Validate ``risk`` and ``alpha``; return ``k``, the number of draws the risk averages (static)."""
    if risk not in RISKS:
        raise ValueError(f"risk = {risk!r} is not available; use 'mean', 'cvar' (with alpha) or 'worst'.")
    if risk == "mean":
        return D
    if risk == "worst":
        return 1
    if not (isinstance(alpha, (int, float)) and not isinstance(alpha, bool) and 0 < alpha <= 1):
        raise ValueError(f"alpha = {alpha!r}: CVaR's level must be in (0, 1] (0.2: the mean of the worst 20% of draws).")
    return max(1, math.ceil(float(alpha) * D - 1e-12))


def risk_measure(Jd: jax.Array, k: int) -> jax.Array:
    """The mean of the ``k`` largest per-draw costs ``Jd (D,)`` (``k = D``: the mean; ``k = 1``: the worst)."""
    D = Jd.shape[0]
    if k >= D:
        return jnp.mean(Jd)
    if k == 1:
        return jnp.max(Jd)
    return jnp.mean(jnp.sort(Jd)[D - k:])


def risk_of(Jd, k: int) -> float:
    """:func:`risk_measure` of concrete per-draw costs, in numpy."""
    J = np.sort(np.asarray(Jd, dtype=float))
    return float(np.mean(J[J.shape[0] - k:]))


def describe(risk: str, alpha: float, D: int, k: int) -> str:
    return {"mean": f"mean over {D} model draws", "worst": f"worst of {D} model draws",
            "cvar": f"CVaR_{alpha:g} over {D} model draws (mean of the worst {k})"}[risk]


ApplyDraw = Callable[[Any, Any], Any]
