"""Resuming a tuning run: the loop's state (:class:`State`) and its checkpoint file.

The state is replaced in one assignment per step, so a Ctrl-C never splits it; the checkpoint
(:mod:`tuning.checkpoint`: one ``.npz``, atomic, no pickle) stores it with its exact bits, so a
resumed run continues bit-identically. A checkpoint of another problem (its hash differs) is refused.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import checkpoint as _ckpt


def raw_key(seed: int) -> np.ndarray:
    """``jax.random.PRNGKey(seed)`` (threefry raw key data) built in numpy."""
    return np.array([(seed >> 32) & 0xFFFFFFFF, seed & 0xFFFFFFFF], dtype=np.uint32)


class State(NamedTuple):
    """Everything a step needs; replaced in one assignment per step, so a Ctrl-C never splits it."""

    theta: dict
    opt_state: Any
    grad: dict
    cost: float
    best_theta: dict
    best_cost: float
    best_step: int
    scale: float
    fails: int
    key: Any
    step: int
    rows: tuple
    stop_reason: str | None
    starts: dict | None = None  # the start design: {"cost": (S,), "gains": {k: (S, ...)}, "best": int}


def write_checkpoint(path: Path, st: State, params, problem, problem_hash, options) -> None:
    """Write the state ``st`` of the problem (``problem``: the hash's parts, ``options``: its options) to ``path``."""
    arrays = {f"theta/{k}": np.asarray(v) for k, v in st.theta.items()}
    arrays.update({f"grad/{k}": np.asarray(v) for k, v in st.grad.items()})
    arrays.update({f"best_theta/{k}": np.asarray(v) for k, v in st.best_theta.items()})
    leaves = jax.tree_util.tree_leaves(st.opt_state)
    arrays.update({f"opt/{i}": np.asarray(v) for i, v in enumerate(leaves)})
    arrays["key"] = np.asarray(st.key)
    arrays["scalars"] = np.array([st.scale, st.fails, st.cost, st.best_cost, st.best_step], dtype=np.float64)
    rows = st.rows
    arrays["hist/step"] = np.array([r["step"] for r in rows], dtype=np.int64)
    arrays["hist/cost"] = np.array([r["cost"] for r in rows], dtype=np.float64)
    arrays["hist/grad_norm"] = np.array([r["grad_norm"] for r in rows], dtype=np.float64)
    arrays["hist/accepted"] = np.array([r["accepted"] for r in rows], dtype=bool)
    arrays["hist/scale"] = np.array([r["scale"] for r in rows], dtype=np.float64)
    for k in params:
        arrays[f"hist/gains/{k}"] = np.stack([np.asarray(r["gains"][k]) for r in rows])
    if st.starts is not None:
        arrays["starts/cost"] = np.asarray(st.starts["cost"], dtype=np.float64)
        arrays["starts/best"] = np.asarray(st.starts["best"], dtype=np.int64)
        arrays.update({f"starts/gains/{k}": np.asarray(st.starts["gains"][k]) for k in params})
    meta = {"problem_hash": problem_hash, "problem": problem, "step": int(st.step), "stop_reason": st.stop_reason,
            "params": list(params), "opt_leaves": len(leaves), "options": options}
    _ckpt.save(path, meta, arrays)


def resume(path: Path, problem: dict, problem_hash: str, opt_def, params) -> State:
    """The state saved in ``path`` (``opt_def``: the optimiser state's tree structure).

    Raises:
        ValueError: the checkpoint belongs to another problem (which parts changed, in words), or
            its optimiser state does not fit the optimiser's.
    """
    meta, arrays = _ckpt.load(path)
    if meta.get("problem_hash") != problem_hash:
        raise ValueError(
            f"checkpoint {path} belongs to a different problem: {_ckpt.describe_mismatch(meta.get('problem', {}), problem)} "
            "changed. It was not loaded; delete it, or pass another checkpoint path to start afresh."
        )
    n_opt = int(meta["opt_leaves"])
    if n_opt != opt_def.num_leaves:
        raise ValueError(f"checkpoint {path}: its optimiser state has {n_opt} leaves, the optimiser's has {opt_def.num_leaves}.")
    scale, fails, cur, best, best_step = (float(x) for x in arrays["scalars"])
    hg = _ckpt.group(arrays, "hist/gains")
    rows = tuple(
        {"step": int(arrays["hist/step"][i]), "cost": float(arrays["hist/cost"][i]),
         "grad_norm": float(arrays["hist/grad_norm"][i]), "accepted": bool(arrays["hist/accepted"][i]),
         "scale": float(arrays["hist/scale"][i]), "gains": {k: hg[k][i] for k in params}}
        for i in range(arrays["hist/step"].shape[0])
    )
    reason = meta.get("stop_reason")
    return State(
        theta=_ckpt.group(arrays, "theta"),
        opt_state=jax.tree_util.tree_unflatten(opt_def, [jnp.asarray(arrays[f"opt/{i}"]) for i in range(n_opt)]),
        grad=_ckpt.group(arrays, "grad"),
        cost=cur, best_theta=_ckpt.group(arrays, "best_theta"),
        best_cost=best, best_step=int(best_step), scale=scale, fails=int(fails), key=arrays["key"],
        step=int(meta["step"]), rows=rows,
        stop_reason=reason if reason == "non-finite" else None,  # "completed"/"callback" may continue with more steps
        starts=None if "starts/cost" not in arrays else {
            "cost": arrays["starts/cost"], "best": int(arrays["starts/best"]), "gains": _ckpt.group(arrays, "starts/gains")},
    )
