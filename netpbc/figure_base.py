"""What the figures and the animations share: matplotlib without global state, samples of a
batch, the units of a model's dofs, agent colours, the reference along a time grid.

:mod:`netpbc.plotting` re-exports every public name here.
"""

from __future__ import annotations

import numpy as np


def _plt():
    import matplotlib

    if matplotlib.get_backend().lower() not in ("agg", "pdf", "svg") and not _interactive():
        matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _interactive() -> bool:
    try:
        from IPython import get_ipython

        return get_ipython() is not None
    except Exception:  # noqa: BLE001
        return False


def law_title(net) -> str:
    """The paper's name for the network's law (its ``title``, else its class name)."""
    return type(net.controller).title or type(net.controller).__name__


def num_samples(traj) -> int:
    """Number of samples in a trajectory (1 for an unbatched run)."""
    return int(np.prod(traj.batch_shape)) if traj.batch_shape else 1


def check_sample(traj, sample: int) -> int:
    """``sample`` as a flat index into the batch of ``traj`` (a trajectory, or the number of samples);
    a ValueError names the argument, the value and the range."""
    B = int(traj) if isinstance(traj, (int, np.integer)) else num_samples(traj)
    if isinstance(sample, bool) or not isinstance(sample, (int, np.integer)) or not -B <= int(sample) < B:
        raise ValueError(f"sample = {sample!r}: expected an integer in 0..{B - 1} (the trajectory has {B} "
                         f"sample{'s' if B != 1 else ''}); pass --sample K / sample=K with K in that range.")
    return int(sample) % B


def _sample(traj, x, sample: int = 0):
    """Sample ``sample`` (flat index over the batch axes) of a batched field ``(..., *rest)``."""
    a = np.asarray(x)
    nb = len(traj.batch_shape)
    if nb == 0:
        return a
    return a.reshape((-1,) + a.shape[nb:])[check_sample(traj, sample)]


def sample_label(traj, sample: int = 0) -> str:
    """``"sample k of B"`` (``"single run"`` for an unbatched trajectory): what a figure shows."""
    B = num_samples(traj)
    return "single run" if not traj.batch_shape else f"sample {check_sample(traj, sample)} of {B}"


def dof_units(model) -> list[str]:
    """Position unit of each dof of an agent model: ``"m"`` (point masses, MJCF slides) or ``"rad"``
    (pendulums, arms, MJCF hinges); ``"rad or m"`` where the model does not say."""
    n = int(model.dim)
    name = type(model).__name__
    if name == "PointMass":
        return ["m"] * n
    if name in ("Pendulum", "TwoLinkArm"):
        return ["rad"] * n
    tree = getattr(model, "tree", None)
    hinge = getattr(tree, "hinge", None)
    if hinge is not None and len(hinge) == n:
        return ["rad" if h else "m" for h in hinge]
    mx = getattr(getattr(model, "mjx_model", None), "model", None)
    jt = getattr(mx, "jnt_type", None)
    if jt is not None and len(jt) == n:  # mjtJoint: 2 slide, 3 hinge
        return ["m" if int(t) == 2 else "rad" for t in np.asarray(jt)]
    return ["rad or m"] * n


def torque_unit(position_unit: str) -> str:
    """``"N m"`` for a rotational dof, ``"N"`` for a translational one."""
    return {"rad": "N m", "m": "N"}.get(position_unit, "N m or N")


MAX_LEGEND_AGENTS = 10  #: up to this many agents: tab10 colours and a legend; beyond: a colour map and a colour bar


def agent_colors(N: int) -> list:
    """``N`` RGBA colours, one per agent: the distinct ``tab10`` colours for ``N <= 10``, else
    ``viridis`` sampled evenly (drawn with :func:`agent_colorbar`)."""
    plt = _plt()
    if N <= MAX_LEGEND_AGENTS:
        return [plt.get_cmap("tab10")(i) for i in range(N)]
    cmap = plt.get_cmap("viridis")
    return [cmap(i / (N - 1)) for i in range(N)]


def agent_colorbar(fig, N: int, ax=None):
    """The colour bar of agents ``1..N`` beside ``ax`` (all of ``fig``'s axes by default), for
    ``N > 10`` (no legend then); returns it, or None for ``N <= 10``."""
    if N <= MAX_LEGEND_AGENTS:
        return None
    import matplotlib as mpl

    sm = mpl.cm.ScalarMappable(norm=mpl.colors.Normalize(1, N), cmap="viridis")
    cb = fig.colorbar(sm, ax=ax if ax is not None else [a for a in fig.axes if a.get_visible()], shrink=0.8)
    cb.set_label(f"agent $i$ (1..{N})")
    cb.locator = mpl.ticker.MaxNLocator(integer=True)
    cb.update_ticks()
    return cb


def reference_path(net, t) -> np.ndarray:
    """``q_d(t)`` at the times ``t (T,)`` (s): ``(T, n)`` in the dofs' units."""
    import jax
    import jax.numpy as jnp

    n = int(net.dim)
    t = jnp.asarray(np.asarray(t, dtype=float))
    return np.asarray(jax.vmap(lambda s: net.reference.derivatives(s, n)[0])(t)).reshape(len(t), n)
