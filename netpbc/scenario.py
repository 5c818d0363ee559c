"""Scenario files: one TOML format for a whole experiment.

A scenario names the graph, the agent model (library model or MJCF file, parameters shared or
per agent), one law (``[law]``) or several (``[laws.<name>]``), the reference, the horizon and
the initial conditions (explicit, or a seeded sampler). Paths are relative to the scenario
file. Example (``examples/paper_section5.toml``)::

    title = "Paper Section 5"

    [graph]
    kind = "ring"              # ring | path | star | complete | random_connected | edges
    num_agents = 6             # edges = [[0, 1], [1, 2]] for kind = "edges"

    [model]
    kind = "point_mass"        # point_mass | pendulum | two_link_arm | mjcf
    mass = 1.0                 # a number (all agents) or a list of N numbers
    dim = 1

    [reference]
    kind = "constant"          # constant | sinusoid
    value = 0.36

    [laws.artificial_spring]   # or a single [law] table with kind = "..."
    Pi = 3.5
    K = 12.0                   # or K = { inertia_scaled = 12.0 }: K = k M(q) (netpbc.gains;
    K_zeta = 5.0               # the laws that damp s: slotine_li_sync, backstepping_sync, ...)
    zeta_d = 0.0

    [laws.mine]                # a law of your own: a Controller subclass by import path, from
    class = "mylaws:MyLaw"     # the file's folder or PYTHONPATH (docs/EXTENDING.md); its gains
    K = 4.0                    # are the other keys

    [simulation]
    t_final = 10.0
    dt = 1e-3
    save_every = 10
    check_memory = "raise"     # "warn" | "off": the memory estimate of netpbc.memory

    [initial]
    seed = 0
    num = 1                    # number of sampled initial conditions
    q_range = [-1.0, 1.0]      # or explicit q0: (N, n) = N rows of n numbers, (B, N, n) for
    v_range = [-0.5, 0.5]      # a batch, or N numbers when n = 1 (v0 alike; default: at rest)

Any unknown key or wrong type raises :class:`ScenarioError` naming the key and its line (checked
without JAX first, :mod:`netpbc.scenario_check`, so the ``netpbc`` command answers at once), and so
does an explicit ``q0``/``v0``/``zeta0`` of another shape (it is never reshaped into a batch). A
gain missing from a law's table takes the constructor's default (the paper's Section 5 value for
the built-in laws) with a :class:`ScenarioWarning` that names it.
"""

from __future__ import annotations

import importlib
import sys
import tomllib
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from .scenario_check import (  # noqa: F401  (the checks without JAX; these names are this module's contract)
    EXTRA_SECTIONS,
    NUM,
    NUMS,
    ScenarioError,
    ScenarioWarning,
    _Ctx,
    _is_numeric,
    _line_of,
    check_file,
    check_text,
    law_tables,
    register_section,
)

if TYPE_CHECKING:  # JAX is imported when a file is loaded, not with this module (a fast `netpbc --help`)
    from .controllers import Controller
    from .graph import Graph
    from .network import Network
    from .reference import Reference


# ---------------------------------------------------------------------- the scenario
@dataclass
class Scenario:
    """A loaded scenario. Build networks with :meth:`network`, initial states with :meth:`initial_state`.

    Attributes:
        path: the file it came from.
        title: free text.
        graph: the :class:`~netpbc.Graph`.
        model: the agent model.
        reference: the :class:`~netpbc.reference.Reference`.
        laws: ``{law name: controller}`` in file order.
        t_final: simulation horizon (s).
        dt: simulation step (s).
        save_every: steps between saved points.
        check_dt: the step-size check (``simulate(check_dt=...)``).
        plant: ``"model"``, or ``"mjx"`` to let MuJoCo MJX step the physics of an MJCF model.
        initial: the ``[initial]`` table.
        raw: the parsed TOML (for subcommands' own sections such as ``[tuning]``).
        source: the TOML text it was parsed from (what :mod:`netpbc.io` embeds in a result).
    """

    path: Path
    title: str
    graph: Graph
    model: Any
    reference: Reference
    laws: dict[str, Controller]
    t_final: float
    dt: float
    save_every: int
    check_dt: str
    initial: dict
    raw: dict = field(repr=False, default_factory=dict)
    plant: str = "model"
    source: str = field(repr=False, default="")
    effects: tuple = ()  #: from ``[effects]`` (:mod:`netpbc.effects.scenario`)
    effects_seed: int = 0

    def network(self, law: str | None = None) -> Network:
        """The :class:`~netpbc.Network` for ``law`` (default: the first law of the file)."""
        if law is None:
            law = next(iter(self.laws))
        if law not in self.laws:
            raise ScenarioError(f"{self.path}: no law {law!r}; the file has {list(self.laws)}")
        from .network import Network

        return Network(graph=self.graph, model=self.model, controller=self.laws[law], reference=self.reference,
                       effects=self.effects)

    def networks(self) -> dict[str, Network]:
        """One network per law of the file."""
        return {name: self.network(name) for name in self.laws}

    def initial_state(self, num: int | None = None, seed: int | None = None) -> tuple[np.ndarray, np.ndarray]:
        """``(q0, v0)``: explicit ``(N, n)`` arrays, or ``(num, N, n)`` samples from ``q_range``/``v_range``.

        Args:
            num: number of samples (default ``initial.num``). With neither, one unbatched ``(N, n)`` pair.
            seed: overrides ``initial.seed``.
        """
        N, n = self.graph.num_agents, self.model.dim
        init = self.initial
        if "q0" in init:  # shapes checked by load(): (N, n), (B, N, n), or (N,) when n = 1
            q0 = _states(init["q0"], N, n)
            v0 = np.zeros_like(q0) if "v0" not in init else np.broadcast_to(_states(init["v0"], N, n), q0.shape).copy()
            return q0, v0
        batched = num is not None or "num" in init
        num = int(init.get("num", 1)) if num is None else int(num)
        seed = int(init.get("seed", 0)) if seed is None else int(seed)
        rng = np.random.default_rng(seed)
        qlo, qhi = init.get("q_range", [-1.0, 1.0])
        vlo, vhi = init.get("v_range", [-0.5, 0.5])
        q0 = rng.uniform(qlo, qhi, (num, N, n))
        v0 = rng.uniform(vlo, vhi, (num, N, n))
        return (q0, v0) if batched else (q0[0], v0[0])

    def zeta0(self):
        """Explicit initial edge state from ``initial.zeta0`` or None."""
        z = self.initial.get("zeta0")
        return None if z is None else _states(z, self.graph.num_edges, self.model.dim)

    def simulate(self, law: str | None = None, q0=None, v0=None, **kwargs):
        """Simulate ``law`` with the file's horizon and initial conditions (overridable)."""
        from .simulation import simulate

        net = self.network(law)
        if q0 is None or v0 is None:
            q0s, v0s = self.initial_state()
            q0 = q0s if q0 is None else q0
            v0 = v0s if v0 is None else v0
        opts = dict(t_final=self.t_final, dt=self.dt, save_every=self.save_every, check_dt=self.check_dt, plant=self.plant,
                    check_memory=self.raw.get("simulation", {}).get("check_memory", "raise"))
        opts.update(kwargs)
        if net.controller.has_edge_state and "zeta0" not in opts and self.zeta0() is not None:
            opts["zeta0"] = self.zeta0()
        from .effects import is_random

        if is_random(net) and "key" not in opts:
            import jax

            opts["key"] = jax.random.key(self.effects_seed)
        return simulate(net, q0, v0, **opts)


def load(path: str | Path) -> Scenario:
    """Load and validate a scenario file.

    Raises:
        ScenarioError: missing file, TOML syntax error, unknown key, wrong type, or a value the
            library refuses (the library's message is kept, with the key's line).
    """
    text, _ = check_file(path)  # without JAX (netpbc.scenario_check); loads checks again, cheaply
    return loads(text, path)


def loads(text: str, path: str | Path = "<scenario>") -> Scenario:
    """Load and validate a scenario from its TOML ``text``, as if read from ``path`` (files it
    names, such as an MJCF model, are relative to ``path``'s folder, and so is a law's
    ``class = "module:Class"``; error messages name it). :mod:`netpbc.io` rebuilds the scenario
    embedded in a saved result with it.

    Raises:
        ScenarioError: as :func:`load`.
    """
    path = Path(path)
    data = check_text(text, path)  # syntax, tables, keys, types, plain values: no JAX needed
    ctx = _Ctx(path, text)
    graph = _graph(ctx, data["graph"])
    model = _model(ctx, data["model"])
    reference = _reference(ctx, data["reference"])
    laws = _laws(ctx, data)
    sim = data.get("simulation", {})
    init = data.get("initial", {})
    from .effects.scenario import from_table

    effects, seed = from_table(data.get("effects", {}), ctx.fail)
    sc = Scenario(
        path=path,
        title=str(data.get("title", path.stem)),
        graph=graph,
        model=model,
        reference=reference,
        laws=laws,
        t_final=float(sim.get("t_final", 10.0)),
        dt=float(sim.get("dt", 1e-3)),
        save_every=int(sim.get("save_every", 10)),
        check_dt=str(sim.get("check_dt", "raise")),
        initial=init,
        raw=data,
        plant=str(sim.get("plant", "model")),
        source=text,
        effects=effects,
        effects_seed=seed,
    )
    _check_initial(ctx, init, graph.num_agents, graph.num_edges, model.dim)
    tables = dict(zip(laws, law_tables(data)))
    for name in sc.laws:  # validates shapes, connectivity, reference dimension
        try:
            sc.network(name)
        except ValueError as err:
            table = tables[name]
            if sc.effects and any(e.name in str(err) for e in sc.effects):
                table = "effects"
            raise ctx.fail(table, None, str(err)) from err
    return sc


def _states(x: Any, rows: int, n: int) -> np.ndarray | None:
    """``x`` as ``(rows, n)`` or ``(B, rows, n)`` floats; a list of ``rows`` numbers when ``n = 1``;
    None for any other shape (never reshaped: 12 numbers for 6 one-dof agents is refused, not a batch of 2)."""
    try:
        a = np.asarray(x, dtype=float)
    except (TypeError, ValueError):  # a ragged list
        return None
    if n == 1 and a.shape == (rows,):
        return a[:, None]
    if a.shape == (rows, n) or (a.ndim == 3 and a.shape[1:] == (rows, n) and a.shape[0] >= 1):
        return a
    return None


def _check_initial(ctx: _Ctx, init: dict, N: int, E: int, n: int) -> None:
    """Refuse explicit initial states of a shape other than ``(N, n)``, ``(B, N, n)`` (``(N,)`` for ``n = 1``)."""
    for key, rows, sym in (("q0", N, "N"), ("v0", N, "N"), ("zeta0", E, "E")):
        if key not in init:
            continue
        a = _states(init[key], rows, n)
        if a is None:
            try:
                shape = f"shape {np.asarray(init[key], dtype=float).shape}"
            except (TypeError, ValueError):
                shape = "rows of different lengths"
            flat = f", or for n = 1 a list of {sym} = {rows} numbers" if n == 1 else ""
            batch = "" if key == "zeta0" else f", ({'B'}, {sym}, n) = (B, {rows}, {n}) for a batch of B"
            raise ctx.fail("initial", key, f"has {shape}; expected ({sym}, n) = ({rows}, {n}) (one row per "
                           f"{'agent' if sym == 'N' else 'edge'}){batch}{flat}")
        if key == "zeta0" and a.ndim == 3:
            raise ctx.fail("initial", key, f"has shape {a.shape}; expected (E, n) = ({E}, {n}) (one row per edge)")
    if "v0" in init and "q0" not in init:
        raise ctx.fail("initial", "v0", "v0 needs q0 as well (sampled initial conditions use q_range and v_range)")
    if "q0" in init and "v0" in init:
        q, v = _states(init["q0"], N, n), _states(init["v0"], N, n)
        if v.shape != q.shape and v.shape != (N, n):
            raise ctx.fail("initial", "v0", f"has shape {v.shape} but q0 has {q.shape}; give v0 the shape of q0, or (N, n)")


def _graph(ctx: _Ctx, g: dict) -> Graph:
    from .graph import Graph

    kind = g.get("kind", "edges" if "edges" in g else None)  # keys and kind checked by check_text
    try:
        if kind == "edges":
            return Graph(g["num_agents"], g["edges"], weights=g.get("weights"))
        N = g["num_agents"]
        if kind == "random_connected":
            return Graph.random_connected(N, p=float(g.get("p", 0.3)), seed=int(g.get("seed", 0)))
        built = getattr(Graph, kind)(N)
        if "weights" in g:
            built = Graph(N, built.edges, weights=g["weights"])
        return built
    except ValueError as err:
        raise ctx.fail("graph", None, str(err)) from err


def _model(ctx: _Ctx, m: dict):
    from . import models

    kind = m["kind"]  # keys, kind and an MJCF file's existence checked by check_text
    params = {k: v for k, v in m.items() if k != "kind"}
    try:
        if kind == "point_mass":
            return models.PointMass(mass=_arr(params.get("mass", 1.0)), dim=params.get("dim", 1))
        if kind == "pendulum":
            return models.Pendulum(**{k: _arr(v) for k, v in params.items()})
        if kind == "two_link_arm":
            return models.TwoLinkArm(**{k: _arr(v) for k, v in params.items()})
        file = (ctx.path.parent / params.pop("file")).resolve()
        from_mjcf = getattr(models, "from_mjcf", None)
        if from_mjcf is None:
            raise ctx.fail("model", "kind", "MJCF models need netpbc.models.from_mjcf, which is unavailable")
        return from_mjcf(str(file), **{k: _arr(v) if _is_numeric(v) else v for k, v in params.items()})
    except ScenarioError:
        raise
    except (ValueError, TypeError) as err:
        raise ctx.fail("model", None, str(err)) from err


def _reference(ctx: _Ctx, r: dict) -> Reference:
    from .reference import Constant, Sinusoid

    kind = r.get("kind", "constant")  # keys and kind checked by check_text
    params = {k: v for k, v in r.items() if k != "kind"}
    try:
        if kind == "constant":
            return Constant(_arr(params.get("value", 0.0)))
        return Sinusoid(**{k: _arr(v) for k, v in params.items()})
    except ValueError as err:
        raise ctx.fail("reference", None, str(err)) from err


def law_from_path(spec: str, folder: str | Path | None = None) -> type:
    """The law class named by ``"module:Class"`` (``class = ...`` in a scenario's law table).

    The module is imported with ``folder`` (the scenario's folder) first on ``sys.path`` for the
    import, then from ``PYTHONPATH`` and the installed packages.

    Raises:
        ValueError: the module cannot be imported, has no such class, or the class is not a
            subclass of :class:`netpbc.controllers.Controller`.
    """
    from .controllers import Controller

    module_name, _, qualname = spec.strip().partition(":")
    added = folder is not None and str(folder) not in sys.path
    if added:
        sys.path.insert(0, str(folder))
    try:
        module = importlib.import_module(module_name)
    except ModuleNotFoundError as err:
        where = f"the scenario's folder {folder} or " if folder is not None else ""
        raise ValueError(f"cannot import module {module_name!r} ({err}); put {module_name.replace('.', '/')}.py in "
                         f"{where}a folder on PYTHONPATH") from err
    except Exception as err:  # the user's module raised while importing
        raise ValueError(f"importing module {module_name!r} failed: {type(err).__name__}: {err}") from err
    finally:
        if added:
            sys.path.remove(str(folder))
    obj: Any = module
    for part in qualname.split("."):
        obj = getattr(obj, part, None)
        if obj is None:
            laws = sorted(k for k, v in vars(module).items() if isinstance(v, type) and issubclass(v, Controller)
                          and v is not Controller)
            raise ValueError(f"module {module_name!r} has no {qualname!r}; its laws (Controller subclasses) are {laws}")
    if not (isinstance(obj, type) and issubclass(obj, Controller)):
        raise ValueError(f"{spec!r} is {obj!r}, not a law: derive it from netpbc.controllers.Controller "
                         "(docs/EXTENDING.md, 'A law in your own module')")
    return obj


def _laws(ctx: _Ctx, data: dict) -> dict[str, Controller]:
    from .controllers import LAWS

    out = {}  # keyed by the table's name ([laws.<name>]; kind for a single [law]), so two
    for table, t in law_tables(data).items():  # tables of one kind with different options both stay
        spec = t.pop("class", None)
        kind = t.pop("kind", None)
        if spec is not None:
            try:
                cls = law_from_path(spec, ctx.path.parent.resolve())
            except ValueError as err:
                raise ctx.fail(table, "class", str(err)) from err
        elif kind in LAWS:  # check_text refused unknown kinds
            cls = LAWS[kind]
        else:
            raise ctx.fail(table, "kind" if table == "law" else None, f"expected a law in {list(LAWS)}, got {kind!r}")
        allowed = {k: NUMS for k in cls.node_gains + cls.edge_gains + cls.setpoints} | dict(cls.options)
        ctx.check(table, t, allowed)
        if table != "law":
            name = table[len("laws."):]
        else:
            name = kind or cls.name or cls.__name__
        try:
            out[name] = cls(**{k: (v if k in cls.options else _arr(v)) for k, v in t.items()})
        except (ValueError, TypeError) as err:
            raise ctx.fail(table, None, str(err)) from err
        missing = [k for k in cls.node_gains + cls.edge_gains if k not in t]
        if missing:  # the constructor's default (the paper's Section 5 value for the built-in laws)
            given = ", ".join(f"{k} = {_fmt(getattr(out[name], k))}" for k in missing)
            warnings.warn(ScenarioWarning(
                f"{ctx.loc(table, None)}: [{table}] gives no {', '.join(missing)}; using "
                f"the default {given}; write the value{'s' if len(missing) > 1 else ''} in [{table}] to choose "
                f"{'them' if len(missing) > 1 else 'it'}"), stacklevel=3)
    return out


def _arr(x: Any):
    if isinstance(x, dict):  # a gain form, { inertia_scaled = k } (scenario_check allows no other)
        from .gains import InertiaScaled

        return InertiaScaled(_arr(x["inertia_scaled"]))
    return float(x) if isinstance(x, NUM) else np.asarray(x, dtype=float)


# ---------------------------------------------------------------------- writing
def _fmt(x: Any) -> str:
    a = np.asarray(x, dtype=float)
    if a.ndim == 0:
        return repr(float(a))
    return "[" + ", ".join(_fmt(e) for e in a) + "]"


def replace_law_gains(path: str | Path, out: str | Path, law: str, gains: dict[str, Any], note: str = "") -> Path:
    """Write a copy of scenario ``path`` to ``out`` with ``law``'s gains replaced.

    Keeps every other line (comments included); only the gain lines of the law's table are
    rewritten (added when missing).
    """
    text = Path(path).read_text()
    data = tomllib.loads(text)
    table = "law" if "law" in data else f"laws.{law}"
    lines = text.splitlines()
    done = set()
    for key, value in gains.items():
        ln = _line_of(text, table, key)
        if ln is not None:
            lines[ln - 1] = f"{key} = {_fmt(value)}"
            done.add(key)
    missing = [k for k in gains if k not in done]
    if missing:
        hl = _line_of(text, table, None)
        if hl is None:
            raise ScenarioError(f"{path}: no [{table}] table to update")
        for key in reversed(missing):
            lines.insert(hl, f"{key} = {_fmt(gains[key])}")
    if note:
        lines.insert(0, f"# {note}")
    Path(out).write_text("\n".join(lines) + "\n")
    return Path(out)
