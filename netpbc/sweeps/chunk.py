"""One chunk of a sweep: the pure, jitted metrics rollout and the task that feeds it.

:func:`_metrics_rollout` runs the one driver (:func:`netpbc.rollout.drive`) with the sweep's
observer: at every step ``k`` it updates the running metric accumulators with the state, the
torque and the status; nothing per time step is stored, so memory is ``O(chunk)``. When gains
or model parameters vary per sample it is ``vmap``-ed over the network's batched leaves and
over groups of samples sharing one network. :func:`_run_task` (a pure function of picklable
arguments) is what a thread, a process or a Dask worker runs.
"""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from .._checks import as_float, float_dtype
from ..effects import certificate as fxc
from ..network import Network, State
from ..rollout import _TRACES, drive
from ..simulation import Status, prepare_state
from ..steppers import RK4, Stepper
from .certificate import _host_metrics
from .fields import _replace_fields
from .metrics import _CACHE_LOCK, _EFFECT_COLUMNS, _NEEDS, _NEEDS_EFFECTS, Metric, Observation, _builtin_metrics
from .problem import _Problem, _pad, _to_jax

def _observe(net: Network, t0, dt, metrics: tuple[Metric, ...], cs, k, t, x, tau, status):
    obs = Observation(net, k, t, t0, dt, x, tau)
    return tuple(m.update(c, obs) for m, c in zip(metrics, cs)), None


def _effect_stepper(net: Network, fx: tuple, ids):
    """The :class:`~netpbc.effects.EffectRK4` of a network with stepper-level effects: ``fx =
    (buffer_len, key_data)``, sample ``b`` drawing from ``fold_in(key, ids[b])``."""
    from ..effects import EffectRK4, sample_keys

    buffer_len, key_data = fx
    keys = None
    if key_data is not None:
        key = jax.random.wrap_key_data(jnp.asarray(np.asarray(key_data, np.uint32)))
        keys = sample_keys(key, ids)
    return EffectRK4(keys=keys, buffer_len=buffer_len)


def _rollout_core(net: Network, x0: State, t0, dt, num_steps: int, metrics: tuple[Metric, ...],
                  stepper: Stepper | None = None, fx=None, ids=None):
    """The metrics of one batch-last chunk: ``(status (B,), failure_time (B,), {name: (B,)})``.

    The one driver (:func:`netpbc.rollout.drive`) with blocks of one step, so the metrics see
    every time point ``t_k = t0 + k dt``; ``stepper`` defaults to :class:`~netpbc.steppers.RK4`
    (:class:`~netpbc.effects.EffectRK4` for a network with stepper-level effects, ``fx``).
    """
    if stepper is None:
        stepper = RK4() if fx is None else _effect_stepper(net, fx, ids)
    B = x0.q.shape[-1]
    if x0.zeta is None and net.controller.has_edge_state:
        from ..effects.field import edge_state_copies

        x0 = State(x0.q, x0.v, edge_state_copies(net, net.controller.init_edge_state(net, x0.q, None)))
    tau0 = net.applied_torque(t0, x0)
    k0 = jnp.zeros((), jnp.int32)
    carries = tuple(m.init(Observation(net, k0, t0, t0, dt, x0, tau0)) for m in metrics)
    xT, tT, status, tfail, cs, _ = drive(stepper, net, x0, t0, dt, num_steps, 1,
                                         partial(_observe, net, t0, dt, metrics), carries)
    kT = jnp.asarray(num_steps, jnp.int32)
    tauT = net.applied_torque(tT, xT)
    obs = Observation(net, kT, tT, t0, dt, xT, tauT)
    outs = {}
    for m, c in zip(metrics, cs):
        res = m.finalize(m.update(c, obs), obs)
        res = res if isinstance(res, dict) else {m.name: res}
        for name, val in res.items():
            val = jnp.broadcast_to(jnp.asarray(val), (B,))
            if jnp.issubdtype(val.dtype, jnp.floating):
                val = jnp.where(status == Status.OK, val, jnp.nan)
            outs[name] = val
    return status, tfail, outs


@partial(jax.jit, static_argnames=("num_steps", "metrics", "batched", "group", "fx"))
def _metrics_rollout(net: Network, x0: State, t0, dt, num_steps: int, metrics: tuple[Metric, ...], batched, group: int,
                     stepper: Stepper | None = None, fx=None, ids=None):
    """One chunk: ``(status (B,), failure_time (B,), {metric: (B,)})``; no trajectory is kept.

    ``batched`` is None (every sample shares ``net``; state ``(N, n, B)``) or a tuple of bools,
    one per leaf of ``net``, marking the leaves with a leading axis of ``G = B / group`` network
    values; then the rollout is vmapped over those leaves and over groups of ``group``
    consecutive samples, each group a batch-last ``(N, n, group)`` state that shares one network.
    ``stepper`` (a PyTree: its class and static fields are part of the compiled program) defaults
    to RK4 (or, with ``fx``, the effects' stepper). ``fx``: ``(buffer_len, key_data)`` of
    stepper-level effects (static), ``ids (B,)`` the samples' random-stream indices.
    """
    _TRACES["rollout"] += 1
    if ids is None:
        ids = jnp.zeros(x0.q.shape[-1], jnp.int32)
    if batched is None:
        return _rollout_core(net, x0, t0, dt, num_steps, metrics, stepper, fx=fx, ids=ids)
    B = x0.q.shape[-1]
    G = B // group
    treedef = jax.tree_util.tree_structure(net)
    axes = jax.tree_util.tree_unflatten(treedef, [0 if b else None for b in batched])
    # (..., B) -> (..., group, G): sample G_idx * group + j sits at [..., j, G_idx]
    split = lambda a: jnp.swapaxes(a.reshape(a.shape[:-1] + (G, group)), -1, -2)  # noqa: E731
    run = jax.vmap(lambda nn, xx, ii: _rollout_core(nn, xx, t0, dt, num_steps, metrics, stepper, fx=fx, ids=ii),
                   in_axes=(axes, -1, -1), out_axes=-1)
    out = run(net, jax.tree_util.tree_map(split, x0), split(ids))
    return jax.tree_util.tree_map(lambda a: jnp.swapaxes(a, -1, -2).reshape(a.shape[:-2] + (B,)), out)

def _group_size(rows: np.ndarray) -> int:
    """The largest ``g`` in (B, 64, 8, 1) such that each aligned block of ``g`` rows is one network."""
    B = rows.shape[0]
    for g in (B, 64, 8):
        if g <= B and B % g == 0:
            blocks = rows.reshape(B // g, g, -1)
            if np.array_equal(blocks, np.broadcast_to(blocks[:, :1], blocks.shape)):
                return g
    return 1

_PROBLEMS: dict = {}

def _run_task(problem: _Problem, values: dict[str, np.ndarray], width: int, digest: str | None = None) -> dict[str, np.ndarray]:
    """Compute one chunk (or sub-batch): ``{column: (b,) array}`` for its ``b`` samples, in
    jitted calls of ``width`` samples (the last one padded).

    A pure function of its arguments: what a thread, a process or a Dask worker runs. With the
    problem's ``digest`` a worker process keeps the first copy it unpickles and reuses it for the
    later chunks, so that static parts (a custom potential, a user's callables) stay the same
    objects and the compiled rollout is reused.
    """
    if digest is not None:
        with _CACHE_LOCK:
            if digest not in _PROBLEMS and len(_PROBLEMS) >= 8:
                _PROBLEMS.pop(next(iter(_PROBLEMS)))
            problem = _PROBLEMS.setdefault(digest, problem)
    b = next(iter(values.values())).shape[0]
    with jax.enable_x64(problem.x64):
        if b <= width:
            return _run_piece(problem, values, width)
        parts = [(lo, _run_piece(problem, {k: v[lo:lo + width] for k, v in values.items()}, width))
                 for lo in range(0, b, width)]
        return _merge(parts)

def _run_piece(problem: _Problem, values: dict[str, np.ndarray], width: int) -> dict[str, np.ndarray]:
    b = next(iter(values.values())).shape[0]
    padded = {k: _pad(np.asarray(v), width) for k, v in values.items()}
    net = _to_jax(problem.net)
    q0 = padded["q0"]
    v0 = padded.get("v0", np.zeros_like(q0))
    # without zeta0 the law's own edge state is computed per sample inside the rollout
    x0, _ = prepare_state(net, q0, v0, padded.get("zeta0"), init_edge_state=False)
    net_keys = {k: kv for k, kv in problem.kinds.items() if kv[0] not in ("initial", "stream")}
    batched, group = None, width
    if net_keys:
        rows = np.concatenate([padded[k].reshape(width, -1) for k in net_keys], axis=1)
        group = _group_size(rows)
        pick = (lambda a: a[0]) if group == width else (lambda a: a[::group])  # noqa: E731
        net = _replace_fields(net, net_keys, {k: as_float(pick(padded[k]), k) for k in net_keys})
        if group < width:
            mask = _replace_fields(jax.tree_util.tree_map(lambda _: False, net), net_keys, {k: True for k in net_keys})
            batched = tuple(bool(m) for m in jax.tree_util.tree_leaves(mask))
    dtype = float_dtype()
    metrics = _metric_objects(problem)
    fx = _effect_plan(problem, net)
    ids = jnp.asarray(padded["stream"], jnp.int32) if "stream" in padded else None
    status, tfail, outs = _metrics_rollout(
        net, x0, jnp.asarray(problem.t0, dtype), jnp.asarray(problem.dt, dtype), problem.num_steps, metrics, batched,
        group, problem.stepper, fx, ids,
    )
    status = np.asarray(status)[:b]
    res = {"status": status, "failure_time": np.asarray(tfail, dtype=float)[:b]}
    outs = {k: np.asarray(v)[:b] for k, v in outs.items()}
    _host_metrics(problem, values, status, outs)
    for name in problem.columns:
        res[name] = outs[name]
    for m in problem.custom:
        if m.name not in outs:
            raise ValueError(f"custom metric {m.name!r}: finalize must return one (B,) array, not a dict.")
        res[m.name] = outs[m.name]
    return res

def _effect_plan(problem: _Problem, net: Network):
    """``(buffer_len, key_data)`` (static) for a network with stepper-level effects, else None."""
    from ..effects import configure, stepper_level

    if not stepper_level(net):
        return None
    key = None if problem.key_data is None else jax.random.wrap_key_data(jnp.asarray(np.asarray(problem.key_data, np.uint32)))
    st = configure(net, RK4(), problem.dt, key, 1)
    return (int(st.buffer_len), problem.key_data)


def _metric_objects(problem: _Problem) -> tuple[Metric, ...]:
    builtin = _builtin_metrics(problem.rtol, problem.floor)
    needed = []
    effects = bool(fxc.names(problem.net))
    for col in problem.columns:
        for acc in _NEEDS[col] + (_NEEDS_EFFECTS if effects and col in _EFFECT_COLUMNS else ()):
            if builtin[acc] not in needed:
                needed.append(builtin[acc])
    return tuple(needed) + tuple(problem.custom)

def _merge(parts: list) -> dict[str, np.ndarray]:
    parts = [p for _, p in sorted(parts, key=lambda x: x[0])]
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
