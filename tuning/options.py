"""The option objects of :func:`tuning.tune`: small frozen dataclasses, each validated when built.

Each object groups the options of one concern, so ``tune`` keeps a short signature::

    tune(net, q0, v0, params=("Pi", "K"), t_final=2.0, dt=2e-3, steps=100,
         optimizer=Optimizer("lbfgs", seed=1),             # the local loop (or a name / an optax transformation)
         bounds=Bounds({"K": (None, 20.0)}, margin=0.4),   # the box (or its raw (low, high) / dict form)
         checkpoint=Checkpoint("run.npz", every=5),        # (or a path)
         rollout=Rollout(save_every=2, refine=False),      # how each rollout of the cost is run and checked
         robust=Robust(draws, risk="cvar", alpha=0.25),    # a cost over model draws
         multistart=Multistart(16),                        # a start design first
         warmup=Warmup(horizon=0.5, steps=20))             # a short-horizon warm-up first

Every constructor checks its own values (a ValueError names the argument, the value and the fix)
before anything is traced; the checks that need the problem (a horizon below ``t_final``, a batch
no larger than ``B``, the draws' risk level) run in :func:`tuning.tune` before its first rollout.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np

from . import bounds as _bounds
from . import robust as _robust

OPTIMIZERS = ("irprop", "lbfgs")  #: the optimisers ``Optimizer(method=...)`` takes by name (``None``: "irprop")
GRAD_MODES = ("auto", "forward", "reverse")


def _is_int(x: Any) -> bool:
    return isinstance(x, (int, np.integer)) and not isinstance(x, bool)


def _is_num(x: Any) -> bool:
    return isinstance(x, (int, float, np.integer, np.floating)) and not isinstance(x, bool)


def _int(owner: str, name: str, val: Any, lo: int | None, hint: str = "") -> None:
    if not _is_int(val) or (lo is not None and val < lo):
        bound = "" if lo is None else f" >= {lo}"
        raise ValueError(f"{owner}({name}=...): {name} must be an integer{bound}{hint}, got {val!r}.")


def _positive(owner: str, name: str, val: Any, hint: str = "") -> None:
    if not (_is_num(val) and 0 < val < math.inf):
        raise ValueError(f"{owner}({name}=...): {name} must be a positive finite number{hint}, got {val!r}.")


@dataclass(frozen=True, eq=False)
class Optimizer:
    """The local loop: which optimiser steps, how far, on which samples, and when it stops.

    Attributes:
        method: ``None`` or ``"irprop"`` (the default, :func:`tuning.default_optimizer`: iRprop-
            on the full batch, ``optax.adam(learning_rate / 4)`` with ``minibatch``), ``"lbfgs"``
            (:func:`tuning.optim.lbfgs`, full batch only), or any ``optax`` gradient
            transformation acting on the unconstrained parameters (``~ log gains``; its ``update``
            also gets ``value=`` the cost, for line searches).
        learning_rate: initial step of a named optimiser, in log-gain (0.2: about 22% per step).
        minibatch: sample this many initial conditions per step (None: the full batch).
        max_failures: consecutive rejected (non-finite) steps before the run stops.
        grad_mode: ``"auto"`` (forward mode for at most ``FORWARD_MAX_PARAMS`` scalar gains,
            reverse mode above), ``"forward"`` or ``"reverse"``; the same gradient to round-off.
        seed: PRNG seed of the minibatch sampling (part of the problem hash).
        callback: called after every step with ``{"step", "cost", "grad_norm", "gains",
            "accepted", "scale"}``; return True to stop.

    ``tune(optimizer=...)`` also takes ``None``, a name or an optax transformation: the same as
    ``Optimizer(method=that)``.
    """

    method: Any = None
    learning_rate: float = 0.2
    minibatch: int | None = None
    max_failures: int = 8
    grad_mode: str = "auto"
    seed: int = 0
    callback: Callable[[dict], Any] | None = None

    def __post_init__(self):
        m = self.method
        if isinstance(m, str):
            if m not in OPTIMIZERS:
                raise ValueError(f"Optimizer(method=...): method must be an optax GradientTransformation (e.g. "
                                 f"optax.adam(0.05)), None (the default, iRprop-) or one of the names "
                                 f"{list(OPTIMIZERS)}; got {m!r}.")
        elif m is not None and not (hasattr(m, "init") and hasattr(m, "update")):
            raise ValueError(f"Optimizer(method=...): method must be an optax GradientTransformation (e.g. "
                             f"optax.adam(0.05)), None or one of {list(OPTIMIZERS)}; got {type(m).__name__}.")
        if self.default:
            _positive("Optimizer", "learning_rate", self.learning_rate, " (a step in log-gain, e.g. 0.2)")
        if self.minibatch is not None:
            _int("Optimizer", "minibatch", self.minibatch, 1, " (initial conditions per step) or None (the full batch)")
        _int("Optimizer", "max_failures", self.max_failures, 1)
        if self.grad_mode not in GRAD_MODES:
            raise ValueError(f"Optimizer(grad_mode=...): grad_mode must be one of {GRAD_MODES}, got {self.grad_mode!r}.")
        _int("Optimizer", "seed", self.seed, None)
        if self.callback is not None and not callable(self.callback):
            raise ValueError(f"Optimizer(callback=...): callback must be callable (row -> True to stop), got "
                             f"{self.callback!r}.")

    @property
    def default(self) -> bool:
        """The optimiser is one of the named defaults (built by :func:`tuning.default_optimizer`)."""
        return self.method is None or isinstance(self.method, str)

    @property
    def name(self) -> str | None:
        """``"irprop"`` or ``"lbfgs"`` for a named optimiser, else None."""
        return (self.method or "irprop") if self.default else None


@dataclass(frozen=True, eq=False)
class Bounds:
    """The box the gains stay in.

    Attributes:
        limits: None (the default rule: ``dt * fastest rate <= margin``), ``(low, high)`` for every
            tuned gain, or ``{gain: (low, high)}``; ``low = None`` or 0: no lower bound,
            ``high = None``: the default rule, ``high = inf``: no upper bound
            (:func:`tuning.resolve_bounds`).
        margin: ``dt * fastest rate`` the default rule allows, in (0, RK4's real-axis limit 2.785).

    ``tune(bounds=...)`` also takes the raw ``limits``: the same as ``Bounds(limits)``.
    """

    limits: Any = None
    margin: float = _bounds.RATE_MARGIN

    def __post_init__(self):
        lim = self.limits
        if not (lim is None or isinstance(lim, dict) or (isinstance(lim, (tuple, list)) and len(lim) == 2)):
            raise ValueError(f"Bounds(limits=...): limits must be None, a pair (low, high) or a dict "
                             f"{{gain: (low, high)}}, got {lim!r}.")
        if not (_is_num(self.margin) and 0 < self.margin < _bounds.RK4_REAL_LIMIT):
            raise ValueError(f"Bounds(margin=...): margin must be in (0, {_bounds.RK4_REAL_LIMIT:.3f}) (RK4's "
                             f"real-axis limit; default {_bounds.RATE_MARGIN}), got {self.margin!r}.")


@dataclass(frozen=True)
class Checkpoint:
    """Where and how often the run's state is saved (resumed when the file exists).

    Attributes:
        path: the checkpoint file: written every ``every`` steps, at the end and on Ctrl-C; an
            existing one of the same problem is resumed (bit-identically), one of another problem
            is refused. A warm-up writes its own ``<path>.warmup``.
        every: steps between writes.

    ``tune(checkpoint=...)`` also takes a path: the same as ``Checkpoint(path)``.
    """

    path: str | Path
    every: int = 10

    def __post_init__(self):
        if not isinstance(self.path, (str, Path)) or not str(self.path):
            raise ValueError(f"Checkpoint(path=...): path must be a file path (str or Path), got {self.path!r}.")
        _int("Checkpoint", "every", self.every, 1, " (steps between writes)")


@dataclass(frozen=True, eq=False)
class Rollout:
    """How each rollout of the cost is run, and the dt/4 check of the result.

    Attributes:
        zeta0: initial edge state for laws with one (``(B, E, n)``; None: the law's default).
        save_every: quadrature points every ``save_every`` steps (a divisor of the horizon's steps).
        tau0: the effort normaliser (N m; default: RMS torque under the law's reference gains,
            :func:`tuning.effort_scale`).
        refine: re-simulate the initial and the tuned networks with ``dt/4`` at the end.
        refine_rtol: tolerance of that check (relative cost difference).
        threads: the training batch in that many equal shares, one thread each, running the one
            compiled gradient program, the shares' costs and gradients added up (the one-thread
            numbers to round-off). None (default): every core when each share pays for its
            thread (arms, or large batches: :func:`tuning.compiled.tuning_threads`); 1: one thread.
    """

    zeta0: Any = None
    save_every: int = 1
    tau0: float | None = None
    refine: bool = True
    refine_rtol: float = 0.01
    threads: int | None = None

    def __post_init__(self):
        _int("Rollout", "save_every", self.save_every, 1)
        if self.threads is not None:
            _int("Rollout", "threads", self.threads, 1)
        if self.tau0 is not None:
            try:
                ok = np.ndim(self.tau0) == 0 and not isinstance(self.tau0, bool) and 0 < float(self.tau0) < math.inf
            except (TypeError, ValueError):
                ok = False
            if not ok:
                raise ValueError(f"Rollout(tau0=...): tau0 must be a positive finite number (a torque scale) or None "
                                 f"(the default normaliser), got {self.tau0!r}.")
        if not isinstance(self.refine, (bool, np.bool_)):
            raise ValueError(f"Rollout(refine=...): refine must be True or False, got {self.refine!r}.")
        _positive("Rollout", "refine_rtol", self.refine_rtol, " (relative cost difference, e.g. 0.01)")


@dataclass(frozen=True, eq=False)
class Robust:
    """A robust cost: ``risk`` over the per-draw costs of model draws (:mod:`tuning.robust`).

    Attributes:
        draws: model draws with a leading axis ``D`` (:func:`tuning.sample_models`; any PyTree
            with ``apply_draw``), all in one vmapped program. The bounds, ``tau0`` and the dt/4
            check use the nominal network.
        risk: ``"mean"``, ``"cvar"`` (the mean of the worst ``ceil(alpha D)`` draws) or ``"worst"``.
        alpha: CVaR's level in (0, 1].
        apply_draw: ``(net, draw) -> Network`` (default: replace the model); the hook for other
            perturbations (effects).
        heldout_draws: draws never trained on: the risk (and per-draw costs) before and after on
            them is reported in ``result.robust``.
    """

    draws: Any
    risk: str = "mean"
    alpha: float = 0.2
    apply_draw: Callable | None = None
    heldout_draws: Any = None

    def __post_init__(self):
        if self.draws is None:
            raise ValueError("Robust(draws=...): draws is None; pass model draws (e.g. tuning.sample_models(...)), "
                             "or leave robust=None for the nominal cost.")
        if self.risk not in _robust.RISKS:
            raise ValueError(f"Robust(risk=...): risk = {self.risk!r} is not available; use 'mean', 'cvar' (with "
                             "alpha) or 'worst'.")
        if self.risk == "cvar" and not (_is_num(self.alpha) and 0 < self.alpha <= 1):
            raise ValueError(f"Robust(alpha=...): alpha = {self.alpha!r}: CVaR's level must be in (0, 1] (0.2: the "
                             "mean of the worst 20% of draws).")
        if self.apply_draw is not None and not callable(self.apply_draw):
            raise ValueError(f"Robust(apply_draw=...): apply_draw must be a callable (net, draw) -> Network, got "
                             f"{self.apply_draw!r}.")

    def args(self) -> dict:
        """``{draws, apply_draw, k_risk}`` of the training draws, as the compiled cost takes them."""
        return robust_args(self.draws, self.risk, self.alpha, self.apply_draw)

    def heldout_args(self) -> dict | None:
        """The same for ``heldout_draws`` (None without them)."""
        if self.heldout_draws is None:
            return None
        return robust_args(self.heldout_draws, self.risk, self.alpha, self.apply_draw)


def robust_args(draws, risk, alpha, apply_draw) -> dict:
    """Validated ``{draws, apply_draw, k_risk}`` for the compiled cost (empty without draws)."""
    if draws is None:
        if risk != "mean":
            raise ValueError(f"risk = {risk!r} needs draws= (model draws, e.g. tuning.sample_models(...)); "
                             "without them the cost is the mean over the initial conditions.")
        return {}
    D = _robust.num_draws(draws)
    k = _robust.check_risk(risk, alpha, D)
    if apply_draw is not None and not callable(apply_draw):
        raise ValueError(f"apply_draw must be a callable (net, draw) -> Network, got {apply_draw!r}.")
    return {"draws": draws, "apply_draw": apply_draw or _robust.replace_model, "k_risk": k}


@dataclass(frozen=True)
class Multistart:
    """A global phase for multimodal costs: a start design evaluated before the optimiser starts.

    The cost is evaluated (forward only, on the full batch) at ``starts`` points, the starting
    gains and ``starts - 1`` points of a scrambled Sobol design in the log-box
    (:func:`tuning.multistart.start_design`), all in one program vmapped over the gain sets; the
    optimiser then starts from the cheapest. With a :class:`Warmup` the design runs on the
    warm-up's horizon. The design is in ``result.starts``, checkpointed and part of the problem hash.

    Attributes:
        starts: design points, the starting gains included (1: no design).
        start_range: each entry ``g0`` of the starting gains spans ``[g0 / start_range, g0 *
            start_range]``, intersected with its bounds.
        seed: the design's scrambling seed.
    """

    starts: int
    start_range: float = 20.0
    seed: int = 0

    def __post_init__(self):
        _int("Multistart", "starts", self.starts, 1, " (1: start at the network's gains only)")
        if not (_is_num(self.start_range) and 1 < self.start_range < math.inf):
            raise ValueError(f"Multistart(start_range=...): start_range must be a finite number > 1 (the design "
                             f"spans g0 / start_range .. g0 * start_range), got {self.start_range!r}.")
        _int("Multistart", "seed", self.seed, None)


@dataclass(frozen=True)
class Warmup:
    """A horizon continuation: first ``steps`` steps of the same tuner on the shorter ``horizon``.

    Its rollouts cost about ``horizon / t_final`` of the full ones (and ``batch / B`` with a
    ``batch``); the main run then starts from its best gains, with the same bounds and ``tau0``.
    Its result is ``result.warmup``; with a checkpoint it has its own file (``<checkpoint>.warmup``).

    Attributes:
        horizon: the warm-up's horizon (s), a whole number of ``dt`` steps below ``t_final``.
        steps: the warm-up's optimiser steps (>= 1).
        batch: the warm-up on this many of the training initial conditions (a subset drawn
            without replacement, seeded by ``seed``; None: all ``B``). The main run always uses
            the whole batch.
        seed: the subset's seed.
    """

    horizon: float
    steps: int
    batch: int | None = None
    seed: int = 0

    def __post_init__(self):
        if not (_is_num(self.horizon) and 0 < self.horizon < math.inf):
            raise ValueError(f"Warmup(horizon=...): the horizon must be a time in (0, t_final) s, got {self.horizon!r}; "
                             "e.g. Warmup(horizon=t_final / 3, steps=...).")
        _int("Warmup", "steps", self.steps, 1, " (pass warmup=None for no warm-up)")
        if self.batch is not None:
            _int("Warmup", "batch", self.batch, 1, " (initial conditions) or None (all)")
        _int("Warmup", "seed", self.seed, None)


TORQUE_MODES = ("penalty", "saturate", "both")  #: how ``TorqueLimit`` enforces its limit
TORQUE_WEIGHT = 1e3  #: the default weight of the torque-limit penalty (relative to the objective, ~0.01..1)
TORQUE_MARGIN = 0.05  #: the penalty acts above ``(1 - margin) * limit``


@dataclass(frozen=True, eq=False)
class TorqueLimit:
    """A torque limit the tuner respects: ``|tau_ik(t)| <= limit_ik`` over the rollout (N m or N).

    Attributes:
        limit: the limit, positive and finite: a scalar (every agent and dof), ``(n,)`` per dof or
            ``(N, n)`` per agent and dof; or None with ``ratio``.
        ratio: instead of ``limit``: the limit is ``ratio`` times the starting gains' peak ``|tau|``
            over the training set (``ratio=1.5``: tuning may raise the peak torque at most 1.5x;
            ``mode="penalty"`` only). :func:`tuning.tune` measures it and sets ``limit`` (which then
            wins); ``result.torque["limit"]`` holds the limit it came to.
        mode: ``"penalty"`` (the default) adds ``weight * sum_b int_0^T sum_ik relu(|tau_bik| /
            ((1 - margin) limit_ik) - 1)^2 dt`` to the cost (:func:`tuning.objectives.torque_penalty`;
            summed over the samples and integrated in time, so a short peak of one sample counts): a smooth (C^1) penalty, so the network
            and its certificate stay the paper's (no clipping), and the gradient tells the tuner how
            far over the limit it is. ``"saturate"`` puts :class:`netpbc.effects.Saturation` (the
            limit) in the loop instead: the applied torque never exceeds the limit by construction,
            but the clipped torque gives no gradient, the tuned ``result.network`` carries the
            effect and the paper's theorems cover only samples it never clipped. ``"both"``: the
            penalty on the law's torque in a saturated loop.
        weight: the penalty's weight (``> 0``, 1/s; the objectives are O(0.01..1)).
        margin: the penalty starts at ``(1 - margin) * limit`` (in [0, 1)), so that the tuned
            peak lands below the limit and not at the balance point just above it.

    ``tune(torque_limit=...)`` also takes the limit alone: the same as ``TorqueLimit(limit)``.
    """

    limit: Any = None
    mode: str = "penalty"
    weight: float = TORQUE_WEIGHT
    margin: float = TORQUE_MARGIN
    ratio: float | None = None

    def __post_init__(self):
        if self.limit is None and self.ratio is None:
            raise ValueError("TorqueLimit: pass limit= (N m or N) or ratio= (times the starting peak torque); got "
                             "neither.")
        if self.ratio is not None:
            if not (_is_num(self.ratio) and 0 < self.ratio < math.inf):
                raise ValueError(f"TorqueLimit(ratio=...): ratio must be a positive finite number (times the starting "
                                 f"gains' peak torque, e.g. 1.5), got {self.ratio!r}.")
            if self.mode != "penalty":
                raise ValueError(f"TorqueLimit(ratio=...) needs mode='penalty' (the limit is measured on the loop "
                                 f"without saturation), got mode={self.mode!r}; pass an absolute limit= instead.")
        if self.limit is not None:
            try:
                a = np.asarray(self.limit, dtype=float)
            except (TypeError, ValueError):
                a = None
            if a is None or isinstance(self.limit, (bool, str)) or a.ndim > 2 or a.size == 0 \
                    or not np.all(np.isfinite(a)) or not np.all(a > 0):
                raise ValueError(f"torque_limit must be a positive finite number (N m or N), or one per dof (n,) or "
                                 f"per agent and dof (N, n), got {self.limit!r}; e.g. torque_limit=50.0.")
        self._check_rest()

    def _check_rest(self) -> None:
        if self.mode not in TORQUE_MODES:
            raise ValueError(f"TorqueLimit(mode=...): mode must be one of {TORQUE_MODES} (default 'penalty'), got "
                             f"{self.mode!r}.")
        _positive("TorqueLimit", "weight", self.weight, " (the penalty's weight, e.g. 1e3)")
        if not (_is_num(self.margin) and 0 <= self.margin < 1):
            raise ValueError(f"TorqueLimit(margin=...): margin must be in [0, 1) (the penalty acts above (1 - margin) "
                             f"* limit; default {TORQUE_MARGIN}), got {self.margin!r}.")

    @property
    def penalised(self) -> bool:
        """The cost carries the penalty (``mode`` ``"penalty"`` or ``"both"``)."""
        return self.mode in ("penalty", "both")

    @property
    def saturated(self) -> bool:
        """The loop carries a :class:`~netpbc.effects.Saturation` (``mode`` ``"saturate"`` or ``"both"``)."""
        return self.mode in ("saturate", "both")

    def resolve(self, N: int, n: int) -> np.ndarray | None:
        """The limit as ``(N, n)`` (a ValueError naming the shapes it takes otherwise; None for a ``ratio``
        not yet measured)."""
        if self.limit is None:
            return None
        a = np.asarray(self.limit, dtype=float)
        if a.ndim == 0 or a.shape in ((n,), (1, n)):
            return np.broadcast_to(a.reshape(-1)[None, :] if a.ndim else a, (N, n)).astype(float)
        if a.shape in ((N, n), (N, 1)):
            return np.broadcast_to(a, (N, n)).astype(float)
        raise ValueError(f"torque_limit has shape {a.shape}; expected a scalar, (n,) = ({n},) per dof or (N, n) = "
                         f"({N}, {n}) per agent and dof.")

    def header(self, N: int, n: int) -> dict:
        """JSON-able ``{"limit": (N, n) lists, "mode", "weight", "margin"}`` (the result and the problem hash)."""
        return {"limit": self.resolve(N, n).tolist(), "mode": self.mode, "weight": float(self.weight),
                "margin": float(self.margin), "ratio": None if self.ratio is None else float(self.ratio)}


def as_torque_limit(x: Any) -> TorqueLimit | None:
    """``tune(torque_limit=...)``: None, a :class:`TorqueLimit`, or its limit."""
    if x is None or isinstance(x, TorqueLimit):
        return x
    return TorqueLimit(limit=x)


def as_optimizer(x: Any) -> Optimizer:
    """``tune(optimizer=...)``: an :class:`Optimizer`, or its ``method`` (None, a name, an optax transformation)."""
    return x if isinstance(x, Optimizer) else Optimizer(method=x)


def as_bounds(x: Any) -> Bounds:
    """``tune(bounds=...)``: a :class:`Bounds`, or its ``limits``."""
    return x if isinstance(x, Bounds) else Bounds(limits=x)


def as_checkpoint(x: Any) -> Checkpoint | None:
    """``tune(checkpoint=...)``: None, a :class:`Checkpoint`, or its path."""
    if x is None or isinstance(x, Checkpoint):
        return x
    return Checkpoint(path=x)


def check_kind(name: str, x: Any, cls: type) -> Any:
    """``x`` is None or a ``cls`` (a ValueError with the fix otherwise)."""
    if x is not None and not isinstance(x, cls):
        raise ValueError(f"{name} must be a tuning.{cls.__name__}(...) or None, got {type(x).__name__}: {x!r}.")
    return x
