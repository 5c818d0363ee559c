"""The effect objects: what happens off the theorems' assumptions (docs/THEORY.md#effects).

Every effect is an :class:`equinox.Module`: its numbers (limits, standard deviations, periods,
delays, probabilities, schedules) are traced leaves, so new values reuse the compiled rollout;
its class and the few static fields named below are part of the compiled program.

* :class:`Saturation`: per agent and dof torque limits ``low <= tau <= high`` (N m or N);
* :class:`MeasurementNoise`: white noise on the ``q, v`` the law measures, held over a period;
* :class:`SampledData`: the law runs every ``period`` s, zero-order hold in between;
* :class:`Delay`: per edge, each endpoint uses its neighbour's state as sent ``T_k(t)`` s earlier;
* :class:`PacketLoss`: each edge message (per direction) is lost with probability ``p`` per period;
* :class:`Switching`: edges on and off over time.

The three random or stateful effects between the law and the plant (noise, sampling, delay,
loss) run in the stepper :class:`netpbc.effects.stepper.EffectRK4`; saturation and switching act
in :meth:`netpbc.Network.vector_field` and so in every stepper that evaluates it.
"""

from __future__ import annotations

import math
import warnings
from typing import Any, ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._checks import as_float, is_concrete


class Effect(eqx.Module):
    """Base class. What an effect needs is declared, never inferred from its class:

    * ``stepper_level``: under fixed-step RK4 it runs on :class:`~netpbc.effects.stepper.EffectRK4`
      (a state in the scan carry, or a value held over each step);
    * ``carried``: it keeps a state between steps (sample-and-hold, a delay buffer, held messages),
      so an adaptive stepper cannot run it (a Switching schedule is not: an adaptive solver reads
      it at every evaluation);
    * ``random``: it draws random numbers and needs ``simulate(..., key=...)``;
    * ``acts_on_torque``: it maps the law's torque to the plant's (:meth:`torque`);
    * ``voids_theorem``: the certificate claims no theorem under it (default True);
    * ``replaces_plant``: the plant follows another model than the law's (:meth:`plant_model`;
      :class:`~netpbc.effects.ModelError`): the field then evaluates the law's torque on the
      network's model and the acceleration by the plant's ``forward_dynamics``, never the fused
      computed-torque pass.
    """

    stepper_level: ClassVar[bool] = False
    carried: ClassVar[bool] = False
    random: ClassVar[bool] = False
    acts_on_torque: ClassVar[bool] = False
    # the certificate: True (default, and for any effect of a user's own) claims no theorem on any
    # sample; False: netpbc.effects.certificate decides per sample (Saturation, Switching)
    voids_theorem: ClassVar[bool] = True
    replaces_plant: ClassVar[bool] = False

    def resolve(self, graph, model) -> "Effect":
        """This effect checked against the network (shapes; defaults taken from the model)."""
        return self

    def torque(self, t, q: jax.Array, v: jax.Array, tau: jax.Array) -> jax.Array:
        """The torque the plant receives when the law asks ``tau`` at ``(t, q, v)``, all
        ``(N, n, B)`` (N m or N); only called when ``acts_on_torque`` is True. Every stepper that
        evaluates the network's vector field applies it (the fused acceleration of a
        computed-torque law is corrected by ``M^{-1}`` of the difference), so a new effect on the
        actuators is this one method (docs/EXTENDING.md)."""
        return tau

    def plant_model(self, model):
        """The model the plant follows when the law's model is ``model`` (a one-agent
        :class:`~netpbc.models.base.Model`, parameters shared or ``(N, ...)``); only called when
        ``replaces_plant`` is True. Default: ``model``."""
        return model

    def certificate_note(self) -> str | None:
        """What the certificate says about this effect (one sentence; None: the generic note of
        an effect that voids the theorems)."""
        return None

    @property
    def name(self) -> str:
        return type(self).__name__


def _nonneg(x, name: str, allow_inf: bool = False) -> jax.Array:
    arr = as_float(x, name)
    if is_concrete(arr):
        a = np.asarray(arr)
        if np.any(np.isnan(a)) or (not allow_inf and not np.all(np.isfinite(a))):
            raise ValueError(f"{name} must be finite, got {a}.")
        if np.any(a < 0):
            raise ValueError(f"{name} must be >= 0, got {a}; pass non-negative values.")
    return arr


def node_array(x: jax.Array, name: str, N: int, n: int, what: str) -> jax.Array:
    """A per agent / dof value (scalar, ``(n,)`` per dof, ``(N,)`` or ``(N, 1)`` per agent,
    ``(N, n)``) as a scalar or ``(N, n)``; a length ``n`` vector is per dof when ``N = n``."""
    shape = tuple(x.shape)
    if shape in ((), (N, n)):
        return x
    if shape == (N, 1):
        return jnp.broadcast_to(x, (N, n))
    if shape == (n,):
        return jnp.broadcast_to(x[None, :], (N, n))
    if shape == (N,):
        return jnp.broadcast_to(x[:, None], (N, n))
    raise ValueError(f"{what}: {name} has shape {shape}; expected a scalar, (n,) = ({n},) per dof, "
                     f"(N,) or (N, 1) = ({N}, 1) per agent, or (N, n) = ({N}, {n}).")


def node_value(x: jax.Array) -> jax.Array:
    """A resolved per agent / dof value (scalar or ``(N, n)``) shaped to broadcast on ``(N, n, B)``."""
    return x if x.ndim == 0 else x[:, :, None]


def _seed(seed):
    if seed is None:
        return None
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)):
        raise ValueError(f"seed must be an integer or None, got {seed!r}.")
    return int(seed)


def _edge_shape(x: jax.Array, name: str, E: int, what: str) -> None:
    if tuple(x.shape) not in ((), (E,)):
        raise ValueError(f"{what}: {name} has shape {tuple(x.shape)}; expected a scalar or (E,) = ({E},), one per edge.")


# ---------------------------------------------------------------------- torque limits
class Saturation(Effect):
    """Torque limits ``low <= tau_i <= high`` per agent and dof: the plant receives the clipped
    torque, and ``Trajectory.tau`` is that applied torque.

    Args:
        limit: symmetric limit ``|tau| <= limit`` (N m or N): scalar, ``(n,)`` per dof, ``(N,)`` or
            ``(N, 1)`` per agent (``(n,)`` wins when ``N = n``), or ``(N, n)``.
        low, high: asymmetric limits instead (same shapes; ``low < high``).
        With none given, an MJCF agent's force ranges are used (:func:`actuator_limits`:
        ``forcerange``, a motor's ``gear * gain * ctrlrange``, the joint's ``actuatorfrcrange``;
        unlimited dofs get ``inf``); a position servo's ``ctrlrange`` (``kp * ctrlrange`` is
        no torque limit) is refused or warned about, naming the actuator.

    With a computed-torque law the acceleration of the fused pass is corrected by
    ``M^{-1} (tau_sat - tau)`` (one more solve with the agent's ``M``), the same as the forward
    dynamics of the clipped torque.
    """

    low: Any = None
    high: Any = None
    # on fixed-step RK4 it runs on EffectRK4, whose carry records at every step whether it acted
    # (Trajectory.monitors); an adaptive solver applies it in the field, unrecorded
    stepper_level: ClassVar[bool] = True
    carried: ClassVar[bool] = False
    voids_theorem: ClassVar[bool] = False  # covered on the samples it never clipped

    def __init__(self, limit=None, low=None, high=None):
        if limit is not None and (low is not None or high is not None):
            raise ValueError("Saturation: pass limit= (symmetric) or low=/high=, not both.")
        if limit is not None:
            limit = as_float(limit, "limit")
            if is_concrete(limit) and np.any(np.asarray(limit) <= 0):
                raise ValueError(f"Saturation: limit must be > 0, got {np.asarray(limit)}.")
            low, high = -limit, limit
        self.low = None if low is None else as_float(low, "low")
        self.high = None if high is None else as_float(high, "high")
        if (self.low is None) != (self.high is None):
            raise ValueError("Saturation: pass both low= and high= (or limit=).")
        if self.low is not None and is_concrete((self.low, self.high)) and np.any(np.asarray(self.low) >= np.asarray(self.high)):
            raise ValueError(f"Saturation: low must be < high, got low={np.asarray(self.low)}, high={np.asarray(self.high)}.")

    def resolve(self, graph, model):
        N, n = graph.num_agents, model.dim
        if self.low is None:
            low, high = actuator_limits(model)
            return Saturation(low=low, high=high).resolve(graph, model)
        low, high = (node_array(jnp.asarray(getattr(self, k)), k, N, n, "Saturation") for k in ("low", "high"))
        return eqx.tree_at(lambda s: (s.low, s.high), self, (low, high))

    acts_on_torque: ClassVar[bool] = True

    def apply(self, tau: jax.Array) -> jax.Array:
        """``clip(tau, low, high)`` for ``tau: (N, n, B)``."""
        return jnp.clip(tau, node_value(self.low), node_value(self.high))

    def torque(self, t, q, v, tau):
        return self.apply(tau)

    def excess(self, tau: jax.Array) -> tuple[jax.Array, jax.Array]:
        """For the law's own torque ``tau (N, n, B)``: ``(outside (B,), ratio (B,))``, whether any dof
        asks beyond the limits, and the largest ``tau / high`` or ``tau / low`` (1: at a limit)."""
        lo, hi = node_value(self.low), node_value(self.high)
        outside = ((tau > hi) | (tau < lo)).reshape(-1, tau.shape[-1]).any(0)
        r = jnp.maximum(jnp.where(hi > 0, tau / jnp.where(hi > 0, hi, 1.0), 0.0),
                        jnp.where(lo < 0, tau / jnp.where(lo < 0, lo, -1.0), 0.0))
        return outside, jnp.where(jnp.isinf(r), 0.0, r).reshape(-1, tau.shape[-1]).max(0)


def actuator_limits(model) -> tuple[np.ndarray, np.ndarray]:
    """``(low, high)`` per dof ``(n,)`` (N m or N) from an MJCF model's actuators and joints
    (:func:`netpbc.actuators.force_limits`: ``gear * forcerange``, a motor's ``gear * gain *
    ctrlrange``, the joint's ``actuatorfrcrange``; ``inf`` where unlimited).

    A position or velocity servo's ``ctrlrange`` is a set-point range, not a torque limit: a dof
    limited by nothing else is left unlimited with a warning naming the actuator, and a model
    whose every range is such a servo's is refused.

    Raises:
        ValueError: the model is not an MJCF model, or nothing in it limits a torque.
    """
    from ..actuators import force_limits, servo_message
    from ..models.mjcf import MJCFModel

    if not isinstance(model, MJCFModel) or model.mjx_model.model is None:
        raise ValueError(f"Saturation() without limits takes an MJCF model's actuator ranges, but the model is "
                         f"{type(model).__name__}; pass Saturation(limit=...) (N m or N per dof).")
    lim = force_limits(model.mjx_model.model)
    if not lim.any:
        why = (f" ({servo_message(lim.servos)})" if lim.servos else "")
        raise ValueError(f"Saturation(): MJCF model {model.name!r} gives no torque limit{why}; give its actuators "
                         "forcerange (forcelimited='true') or its joints actuatorfrcrange, or pass "
                         "Saturation(limit=...) (N m or N per dof).")
    if lim.servos:
        warnings.warn(f"Saturation(): MJCF model {model.name!r}: {servo_message(lim.servos)}; "
                      "those dofs are left unlimited (give them forcerange or actuatorfrcrange, or pass "
                      "Saturation(limit=...)).", stacklevel=4)
    return lim.low, lim.high


# ---------------------------------------------------------------------- sampling and noise
class SampledData(Effect):
    """The law runs at ``t0 + j period`` on the state measured then and its torque (and an edge
    state's rate) is held constant until the next sample (zero-order hold). ``period`` (s) must
    be a whole number of steps ``dt`` (checked by ``simulate``); traced."""

    period: jax.Array
    stepper_level: ClassVar[bool] = True
    carried: ClassVar[bool] = True

    def __init__(self, period):
        self.period = as_float(period, "period")
        if is_concrete(self.period) and not float(self.period) > 0:
            raise ValueError(f"SampledData: period must be > 0 (s), got {float(self.period)}.")


class MeasurementNoise(Effect):
    """A noisy sensor: what the law measures is ``q + q_std w_q``, ``v + v_std w_v``, one
    independent Gaussian draw per agent, dof and sample at every sensor sample, held until the
    next one. The law runs at the sensor's samples (its torque held in between), and the
    neighbours receive the same measured values (through :class:`Delay` and :class:`PacketLoss`
    too), so every value a law reads from a sensor carries that sensor's noise.

    The sample period is the sensor's, never the integrator's: the statistics of the closed
    loop do not change with ``dt`` (a ``dt`` must divide the period), and with the same key the
    draws at a given sample instant are the same whatever ``dt``.

    Args:
        q_std, v_std: per-sample standard deviations (rad or m, rad/s or m/s): scalar, ``(n,)``,
            ``(N,)``, ``(N, n)``.
        period: the sensor's sample period (s). Required unless the network has
            :class:`SampledData`, whose period it then shares.
        seed: the stream used when ``simulate`` gets no ``key`` (static: a new seed recompiles;
            lets rollouts without a key argument, such as tuning's cost, draw common random numbers).
        q_density, v_density: the noise as a density instead (rad/sqrt(Hz) or m/sqrt(Hz), ...):
            ``std = density / sqrt(period)``, the per-sample deviation of a white noise of that
            density averaged over one sample (needs ``period``).

    Random: ``simulate(..., key=...)``.
    """

    q_std: jax.Array
    v_std: jax.Array
    period: Any = None
    seed: int | None = eqx.field(static=True, default=None)
    stepper_level: ClassVar[bool] = True
    carried: ClassVar[bool] = True
    random: ClassVar[bool] = True

    def __init__(self, q_std=0.0, v_std=0.0, period=None, seed=None, *, q_density=None, v_density=None):
        self.period = None if period is None else SampledData(period).period
        if (q_density is not None or v_density is not None) and self.period is None:
            raise ValueError("MeasurementNoise: a noise density needs the sensor's period= (s): "
                             "std = density / sqrt(period).")
        for name, std, dens in (("q", q_std, q_density), ("v", v_std, v_density)):
            if dens is not None and np.any(np.asarray(std) != 0):
                raise ValueError(f"MeasurementNoise: pass {name}_std or {name}_density, not both.")
        self.q_std = (_nonneg(q_std, "q_std") if q_density is None
                      else _nonneg(q_density, "q_density") / jnp.sqrt(self.period))
        self.v_std = (_nonneg(v_std, "v_std") if v_density is None
                      else _nonneg(v_density, "v_density") / jnp.sqrt(self.period))
        self.seed = _seed(seed)

    def resolve(self, graph, model):
        N, n = graph.num_agents, model.dim
        q, v = (node_array(getattr(self, k), k, N, n, "MeasurementNoise") for k in ("q_std", "v_std"))
        return eqx.tree_at(lambda s: (s.q_std, s.v_std), self, (q, v))


# ---------------------------------------------------------------------- communication
class Delay(Effect):
    """Communication delay per edge: agent ``i``'s coupling terms use its own current state and
    each neighbour's state ``(q, v)`` as sent ``T_k(t)`` seconds earlier, with

    ``T_k(t) = seconds_k + amplitude_k sin(2 pi frequency_k t)`` (bounded time-varying; constant by default).

    Each endpoint keeps its own copy of an edge state (``zeta``, Arcak's ``z``): with a delay the
    rollout's edge state is ``(2E, n)``, rows ``0..E-1`` the tails' copies, ``E..2E-1`` the heads'.
    Before ``t0`` the history is the initial state. The history is a ring buffer of past states
    in the scan carry: exact when ``T`` is a multiple of ``dt``, linear interpolation otherwise
    (and at RK4's half-step stages); a delay below one step uses the latest stored state.

    Args:
        seconds: ``T_k >= 0`` (s), scalar or ``(E,)``; traced.
        amplitude, frequency: the time-varying part (s, Hz), scalar or ``(E,)``; ``amplitude <= seconds``.
        max_seconds: the bound of ``T_k(t)`` that sizes the buffer (static: a larger one
            recompiles); default ``max(seconds + amplitude)`` at construction.
        buffer_steps: the buffer's length in steps (static); default
            ``ceil(max_seconds / dt) + 2`` from a concrete ``dt``. Give it when ``dt`` is traced.
        history: the past before ``t0``: ``"rest"``, ``"hold"`` or a function (above; static).
    """

    seconds: jax.Array
    amplitude: jax.Array
    frequency: jax.Array
    max_seconds: float = eqx.field(static=True)
    buffer_steps: int | None = eqx.field(static=True, default=None)
    history: Any = eqx.field(static=True, default="rest")
    stepper_level: ClassVar[bool] = True
    carried: ClassVar[bool] = True

    def __init__(self, seconds, amplitude=0.0, frequency=0.0, max_seconds=None, buffer_steps=None, history="rest"):
        if not (history in ("rest", "hold") or callable(history)):
            raise ValueError(f"Delay: history must be 'rest', 'hold' or a function t -> (q, v), got {history!r}.")
        self.history = history
        if buffer_steps is not None and (isinstance(buffer_steps, bool) or not isinstance(buffer_steps, (int, np.integer))
                                         or buffer_steps < 2):
            raise ValueError(f"Delay: buffer_steps must be an integer >= 2, got {buffer_steps!r}.")
        self.buffer_steps = None if buffer_steps is None else int(buffer_steps)
        self.seconds = _nonneg(seconds, "seconds")
        self.amplitude = _nonneg(amplitude, "amplitude")
        self.frequency = _nonneg(frequency, "frequency")
        if max_seconds is None:
            if not is_concrete((self.seconds, self.amplitude)):
                raise ValueError("Delay: seconds is traced; pass max_seconds= (static buffer bound, s).")
            max_seconds = float(np.max(np.asarray(self.seconds) + np.asarray(self.amplitude)))
        self.max_seconds = float(max_seconds)
        if is_concrete((self.seconds, self.amplitude)):
            s, a = np.asarray(self.seconds), np.asarray(self.amplitude)
            if np.any(a > s + 1e-15):
                raise ValueError(f"Delay: amplitude {a} exceeds seconds {s}; a delay cannot be negative.")
            if np.max(s + a) > self.max_seconds * (1 + 1e-12) + 1e-15:
                raise ValueError(f"Delay: seconds + amplitude = {np.max(s + a):g} s exceeds max_seconds = "
                                 f"{self.max_seconds:g} s; pass a larger max_seconds.")

    def resolve(self, graph, model):
        for name in ("seconds", "amplitude", "frequency"):
            _edge_shape(getattr(self, name), name, graph.num_edges, "Delay")
        return self

    def at(self, t) -> jax.Array:
        """``T_k(t)`` (s), scalar or ``(E,)``."""
        return self.seconds + self.amplitude * jnp.sin(2 * math.pi * self.frequency * t)


class PacketLoss(Effect):
    """Lossy links: every ``period`` s each edge message (each direction separately) is lost with
    probability ``p``; the receiver keeps the last value it received (held in the scan carry).

    Args:
        p: loss probability in ``[0, 1)``, scalar or ``(E,)``; traced.
        period: message period (s), a whole number of steps ``dt``; traced.
        recover: None (independent losses), or Gilbert-Elliott bursts: a link in the good state
            goes bad with probability ``p`` per period and back to good with probability
            ``recover``; messages are lost while it is bad (mean burst ``1 / recover`` periods).
        seed: the stream used when ``simulate`` gets no ``key`` (static), as for :class:`MeasurementNoise`.

    Random: ``simulate(..., key=...)``. Combined with :class:`Delay`, the message that arrives
    is the delayed one.
    """

    p: jax.Array
    period: jax.Array
    recover: Any = None
    seed: int | None = eqx.field(static=True, default=None)
    stepper_level: ClassVar[bool] = True
    carried: ClassVar[bool] = True
    random: ClassVar[bool] = True

    def __init__(self, p, period, recover=None, seed=None):
        self.seed = _seed(seed)
        self.p = _nonneg(p, "p")
        if is_concrete(self.p) and np.any(np.asarray(self.p) >= 1):
            raise ValueError(f"PacketLoss: p must be < 1 (1 loses every message), got {np.asarray(self.p)}.")
        self.period = SampledData(period).period
        self.recover = None if recover is None else _nonneg(recover, "recover")
        if self.recover is not None and is_concrete(self.recover) and np.any(np.asarray(self.recover) <= 0):
            raise ValueError(f"PacketLoss: recover must be in (0, 1], got {np.asarray(self.recover)}.")

    def resolve(self, graph, model):
        for name in ("p",) + (("recover",) if self.recover is not None else ()):
            _edge_shape(getattr(self, name), name, graph.num_edges, "PacketLoss")
        return self


class Switching(Effect):
    """Edges on and off over time: edge ``k`` has weight ``on[j, k]`` from ``times[j]`` until the
    next switch (``on[0]`` before ``times[0]``); the weight multiplies the edge's terms in both
    directions (``B^T x`` and ``B y``), so an edge that is off carries nothing. Its edge state
    then evolves by the law's own dynamics with the edge's input removed: Arcak's ``z`` (whose
    rate is the gated ``B^T v``) stays frozen while the agents move, so after the edge returns
    ``z`` no longer equals ``B^T q`` and the relative positions settle at an offset from ``z_d``
    (the formation is lost; the certificate says so); Prop. 1's spring state ``zeta`` keeps its
    own ``-grad P`` term and moves. With ``method="rk4"`` the weights are read at each step's start and held
    over the step (exact for switch times on the step grid; others act from the next step); an
    adaptive solver reads them at every evaluation.

    Args:
        times: ``(S,)`` increasing switch times (s).
        on: ``(S, E)`` weights, 1 on and 0 off (values in between scale the coupling).

    Build from a schedule of graphs over the same agents with :meth:`from_graphs`.
    """

    times: jax.Array
    on: jax.Array
    stepper_level: ClassVar[bool] = True  # under RK4 the schedule is held over each step
    carried: ClassVar[bool] = False
    voids_theorem: ClassVar[bool] = False  # covered where the storage does not depend on the graph

    def __init__(self, times, on):
        self.times = as_float(times, "times")
        self.on = _nonneg(on, "on")
        if self.times.ndim != 1 or self.on.ndim != 2 or self.on.shape[0] != self.times.shape[0]:
            raise ValueError(f"Switching: times must be (S,) and on (S, E); got {tuple(self.times.shape)} and "
                             f"{tuple(self.on.shape)}.")
        if is_concrete(self.times) and np.any(np.diff(np.asarray(self.times)) <= 0):
            raise ValueError(f"Switching: times must increase, got {np.asarray(self.times)}.")

    @classmethod
    def from_graphs(cls, graph, graphs, times) -> "Switching":
        """The schedule ``graphs[j]`` from ``times[j]`` on: each a :class:`~netpbc.Graph` (or edge
        list) whose edges are edges of ``graph`` (either orientation)."""
        base = {tuple(sorted(e)): k for k, e in enumerate(graph.edges.tolist())}
        on = np.zeros((len(graphs), graph.num_edges))
        for j, g in enumerate(graphs):
            edges = g.edges.tolist() if hasattr(g, "edges") else list(g)
            for e in edges:
                key = tuple(sorted(int(i) for i in e))
                if key not in base:
                    raise ValueError(f"Switching.from_graphs: graphs[{j}] has edge {tuple(e)}, which is not an edge of "
                                     "the network's graph; every scheduled graph must use the network's edges.")
                on[j, base[key]] = 1.0
        return cls(times, on)

    def resolve(self, graph, model):
        if self.on.shape[1] != graph.num_edges:
            raise ValueError(f"Switching: on has {self.on.shape[1]} columns; the graph has E = {graph.num_edges} edges.")
        return self

    def gate(self, t) -> jax.Array:
        """Edge weights ``(E,)`` at time ``t``."""
        tt = t * (1 + 1e-12) + 1e-12  # a switch time on the step grid counts as reached
        j = jnp.clip(jnp.searchsorted(self.times, tt, side="right") - 1, 0, self.times.shape[0] - 1)
        return self.on[j]


EFFECTS = (Saturation, MeasurementNoise, SampledData, Delay, PacketLoss, Switching)


def resolve_effects(effects, graph, model) -> tuple:
    """Validate a network's ``effects`` (a tuple, at most one of each kind) and resolve defaults."""
    if effects is None:
        return ()
    if isinstance(effects, Effect):
        effects = (effects,)
    effects = tuple(effects)
    seen = set()
    out = []
    for e in effects:
        if not isinstance(e, Effect):
            raise ValueError(f"effects must hold netpbc.effects objects (Saturation, Delay, ...), got {type(e).__name__}.")
        if type(e) in seen:
            raise ValueError(f"effects has two {type(e).__name__} entries; combine them into one.")
        seen.add(type(e))
        out.append(e.resolve(graph, model))
    return tuple(out)


def find(effects, cls):
    """The effect of class ``cls`` in ``effects``, or None."""
    for e in effects:
        if isinstance(e, cls):
            return e
    return None
