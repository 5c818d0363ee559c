"""Scenario files checked without JAX: TOML syntax, tables, keys, types and plain values.

:func:`check_file` reads and checks a scenario file with the standard library alone (no JAX, no
NumPy), so that the ``netpbc`` command answers a missing file, a TOML syntax error, an unknown
key or a wrong type in well under a second, before it imports JAX. :func:`netpbc.scenario.loads`
runs the same checks first and then builds the objects (graph, model, laws), whose constructors
check the rest (shapes, positivity, connectivity).

The built-in laws' keys are listed here (:data:`LAW_KEYS`) because reading them from the
classes would import JAX; ``tests/test_scenario.py`` checks the list against
:data:`netpbc.controllers.LAWS`. A law named by import path (``class = "mypkg.laws:MyLaw"``) has
its keys checked once the class is imported, in :mod:`netpbc.scenario`.
"""

from __future__ import annotations

import re
import sys
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any


class ScenarioError(ValueError):
    """A scenario file is malformed; the message names the file, key and line."""


class ScenarioWarning(UserWarning):
    """A scenario file leaves something to a default that the reader may not expect (a missing gain)."""


NUM = (int, float)
NUMS = "number or list of numbers"

_GRAPH_KEYS = {"kind": str, "num_agents": int, "edges": list, "p": NUM, "seed": int, "weights": NUMS}
GRAPH_KINDS = ("ring", "path", "star", "complete", "random_connected", "edges")
_MODEL_KEYS = {
    "point_mass": {"mass": NUMS, "dim": int},
    "pendulum": {"mass": NUMS, "length": NUMS, "gravity": NUMS},
    "two_link_arm": {k: NUMS for k in ("m1", "m2", "l1", "l2", "lc1", "lc2", "I1", "I2", "gravity")},
    "mjcf": {"file": str},  # other keys go to from_mjcf
}
_REF_KEYS = {
    "constant": {"value": NUMS},
    "sinusoid": {"amplitude": NUMS, "omega": NUMS, "phase": NUMS, "offset": NUMS},
}
_SIM_KEYS = {"t_final": NUM, "dt": NUM, "save_every": int, "check_dt": str, "plant": str, "check_memory": str}
_INIT_KEYS = {"seed": int, "num": int, "q_range": list, "v_range": list, "q0": list, "v0": list, "zeta0": list}
_TOP_KEYS = {"title": str, "description": str, "graph": dict, "model": dict, "reference": dict, "law": dict,
             "laws": dict, "simulation": dict, "initial": dict, "tuning": dict, "sweep": dict, "effects": dict}
# Sections owned by other subcommands: their keys are validated there (extend with register_section).
EXTRA_SECTIONS: dict[str, dict[str, Any]] = {"tuning": {}, "sweep": {}}

#: ``{law name: (gain and set-point keys, {option: type})}`` of the built-in laws (checked against
#: :data:`netpbc.controllers.LAWS` by the tests).
LAW_KEYS: dict[str, tuple[tuple[str, ...], dict[str, type]]] = {
    "arcak": (("K", "K_z", "z_d"), {}),
    "artificial_spring": (("Pi", "K", "K_zeta", "zeta_d"), {}),
    "slotine_li_sync": (("Pi", "K", "Delta"), {}),
    "backstepping_sync": (("Pi", "K", "Delta"), {}),
    "passive_output_sync": (("Pi", "K", "Gamma", "Delta"), {"backstepping": bool}),
    "adaptive_slotine_li_sync": (("Pi", "K", "Gamma", "Delta"), {}),
    "adaptive_backstepping_sync": (("Pi", "K", "Gamma", "Delta"), {}),
}
#: ``{[effects.<name>]: its keys}`` (checked against :data:`netpbc.effects.scenario.TABLES` by the tests).
EFFECT_KEYS: dict[str, frozenset[str]] = {
    "saturation": frozenset({"limit", "low", "high"}),
    "delay": frozenset({"seconds", "amplitude", "frequency", "max_seconds"}),
    "sampled_data": frozenset({"period"}),
    "measurement_noise": frozenset({"q_std", "v_std", "period"}),
    "packet_loss": frozenset({"p", "period", "recover"}),
    "switching": frozenset({"times", "on"}),
    "model_error": frozenset({"mass_scale"}),
}
_CLASS_PATH = re.compile(r"^[A-Za-z_]\w*(\.[A-Za-z_]\w*)*:[A-Za-z_]\w*(\.[A-Za-z_]\w*)*$")


def register_section(name: str, keys: dict[str, Any]) -> None:
    """Declare the allowed keys (name -> type) of an optional top-level table such as ``[tuning]``."""
    EXTRA_SECTIONS.setdefault(name, {}).update(keys)
    _TOP_KEYS.setdefault(name, dict)


# ---------------------------------------------------------------------- line lookup
def _line_of(text: str, table: str, key: str | None) -> int | None:
    """1-based line of ``key`` inside ``[table]`` (or of the table header when ``key`` is None)."""
    current = ""
    header = re.compile(r"^\s*\[+\s*([^\]]+?)\s*\]+\s*(#.*)?$")
    for i, line in enumerate(text.splitlines(), 1):
        m = header.match(line)
        if m:
            current = m.group(1).replace('"', "").replace(" ", "")
            if key is None and current == table:
                return i
            continue
        if key is not None and current == table and re.match(rf"^\s*\"?{re.escape(key)}\"?\s*=", line):
            return i
    return None


@dataclass
class _Ctx:
    path: Path
    text: str

    def loc(self, table: str, key: str | None) -> str:
        """``path:line`` of ``key`` in ``[table]`` (the path alone when the line is unknown)."""
        line = _line_of(self.text, table, key)
        return f"{self.path}:{line}" if line else str(self.path)

    def fail(self, table: str, key: str | None, msg: str) -> ScenarioError:
        where = f"{table}.{key}" if key and table else (key or table)
        return ScenarioError(f"{self.loc(table, key)}: '{where}': {msg}")

    def check(self, table: str, data: dict, allowed: dict, passthrough: bool = False) -> None:
        for key, value in data.items():
            if key not in allowed:
                if passthrough:
                    continue
                raise self.fail(table, key, f"unknown key; allowed keys are {sorted(allowed)}")
            self.check_type(table, key, value, allowed[key])

    def check_type(self, table: str, key: str, value: Any, kind: Any) -> None:
        want, test = _TYPE_TESTS.get(kind, (str(kind), lambda v: True))
        if kind == NUMS and isinstance(value, dict) and not test(value):
            want = "a gain form { inertia_scaled = k } (K = k M(q), k a number or a list)"
        if not test(value):
            raise self.fail(table, key, f"expected {want}, got {value!r}")


def _is_numeric(x: Any) -> bool:
    if isinstance(x, bool):
        return False
    if isinstance(x, NUM):
        return True
    return isinstance(x, list) and len(x) > 0 and all(_is_numeric(e) for e in x)


def _is_gain_form(x: Any) -> bool:
    """``{ inertia_scaled = k }``: the damping gain ``K = k M(q)`` (netpbc.gains.InertiaScaled)."""
    return isinstance(x, dict) and list(x) == ["inertia_scaled"] and _is_numeric(x["inertia_scaled"])


_TYPE_TESTS = {
    NUMS: ("a number or a (nested) list of numbers", lambda v: _is_numeric(v) or _is_gain_form(v)),
    int: ("an integer", lambda v: isinstance(v, int) and not isinstance(v, bool)),
    NUM: ("a number", lambda v: isinstance(v, NUM) and not isinstance(v, bool)),
    str: ("a string", lambda v: isinstance(v, str)),
    list: ("a list", lambda v: isinstance(v, list)),
    dict: ("a table", lambda v: isinstance(v, dict)),
    bool: ("true or false", lambda v: isinstance(v, bool)),
}


# ---------------------------------------------------------------------- the checks
def check_file(path: str | Path) -> tuple[str, dict]:
    """Read and check a scenario file without importing JAX; returns ``(text, parsed TOML)``.

    Raises:
        ScenarioError: missing file, TOML syntax error, unknown table or key, wrong type, a bad
            plain value (``dt = 0``), or an MJCF ``file`` that does not exist.
    """
    path = Path(path)
    if not path.is_file():
        raise ScenarioError(f"{path}: scenario file not found")
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as err:
        raise ScenarioError(f"{path}: cannot read the scenario file ({err})") from err
    return text, check_text(text, path)


def check_text(text: str, path: str | Path = "<scenario>") -> dict:
    """Parse and check scenario ``text`` (as if read from ``path``) without importing JAX; returns the parsed TOML.

    Raises:
        ScenarioError: as :func:`check_file`.
    """
    path = Path(path)
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise ScenarioError(f"{path}: TOML syntax error: {err}") from err
    ctx = _Ctx(path, text)
    ctx.check("", data, _TOP_KEYS)
    for name, keys in EXTRA_SECTIONS.items():
        if name in data and keys:
            ctx.check(name, data[name], keys)
    for name in ("graph", "model", "reference"):
        if name not in data:
            raise ScenarioError(f"{path}: missing table [{name}]")
    if ("law" in data) == ("laws" in data):
        raise ScenarioError(f"{path}: give exactly one of a [law] table or [laws.<name>] tables")
    _check_graph(ctx, data["graph"])
    _check_model(ctx, data["model"])
    _check_reference(ctx, data["reference"])
    for name, t in data.get("laws", {}).items():
        if not isinstance(t, dict):
            raise ctx.fail("laws", name, f"expected a table [laws.{name}] of a law's kind (or class) and gains, got {t!r}")
    for table, t in law_tables(data).items():
        _check_law(ctx, table, t)
    _check_simulation(ctx, data.get("simulation", {}), data.get("initial", {}))
    _check_effects(ctx, data.get("effects", {}))
    return data


def law_tables(data: dict) -> dict[str, dict]:
    """``{table name: its keys}``: ``{"law": ...}`` for a single ``[law]``, else ``{"laws.<name>": ...}``
    with ``kind`` defaulting to ``<name>`` unless the table names a ``class``."""
    if "law" in data:
        return {"law": dict(data["law"])}
    return {f"laws.{name}": dict(t) if "class" in t else dict(t) | {"kind": t.get("kind", name)}
            for name, t in data["laws"].items()}


def law_names(data: dict) -> list[str] | None:
    """The law names of a checked scenario (``[laws.<name>]``, or a single ``[law]``'s ``kind``), in
    file order; None when a single ``[law]`` names a ``class`` (its name comes from the class)."""
    if "law" in data:
        kind = data["law"].get("kind")
        return [kind] if "class" not in data["law"] or kind else None
    return list(data["laws"])


def _registered_laws() -> dict[str, type]:
    """Laws added with ``@register`` in this process (only when the laws are imported already)."""
    base = sys.modules.get("netpbc.controllers.base")
    return dict(getattr(base, "LAWS", {})) if base is not None else {}


def _check_law(ctx: _Ctx, table: str, t: dict) -> None:
    if "class" in t:
        value = t["class"]
        if not isinstance(value, str) or not _CLASS_PATH.match(value.strip()):
            raise ctx.fail(table, "class", f"expected \"module:Class\", a law class by import path importable from the "
                           f"scenario's folder or PYTHONPATH, e.g. class = \"mylaws:RationalOutputSync\"; got {value!r}")
        if "kind" in t and table != "law":
            raise ctx.fail(table, "kind", f"give kind (a built-in law) or class (your own), not both; got kind = "
                           f"{t['kind']!r} and class = {value!r}")
        return  # its keys are the class's: checked in netpbc.scenario once it is imported
    kind = t.get("kind")
    registered = _registered_laws()
    if kind not in LAW_KEYS and kind not in registered:
        known = list(dict.fromkeys([*registered, *LAW_KEYS]))
        raise ctx.fail(table, "kind" if table == "law" else None,
                       f"expected a law in {known}, got {kind!r}; or name your own law's class: "
                       f"class = \"module:Class\"")
    if kind in LAW_KEYS:
        gains, options = LAW_KEYS[kind]
        ctx.check(table, {k: v for k, v in t.items() if k != "kind"}, {k: NUMS for k in gains} | options)


def _check_graph(ctx: _Ctx, g: dict) -> None:
    ctx.check("graph", g, _GRAPH_KEYS)
    kind = g.get("kind", "edges" if "edges" in g else None)
    if kind not in GRAPH_KINDS:
        raise ctx.fail("graph", "kind", f"expected one of {list(GRAPH_KINDS)}, got {kind!r}")
    if kind == "edges" and ("edges" not in g or "num_agents" not in g):
        raise ctx.fail("graph", None, "kind = 'edges' needs num_agents and edges = [[tail, head], ...]")
    if "num_agents" not in g:
        raise ctx.fail("graph", None, f"kind = {kind!r} needs num_agents")


def _check_model(ctx: _Ctx, m: dict) -> None:
    kind = m.get("kind")
    if kind not in _MODEL_KEYS:
        raise ctx.fail("model", "kind", f"expected one of {list(_MODEL_KEYS)}, got {kind!r}")
    params = {k: v for k, v in m.items() if k != "kind"}
    ctx.check("model", params, _MODEL_KEYS[kind], passthrough=(kind == "mjcf"))
    if kind == "mjcf":
        if "file" not in params:
            raise ctx.fail("model", None, "kind = 'mjcf' needs file = 'path/to/model.xml'")
        file = (ctx.path.parent / params["file"]).resolve()
        if not file.is_file():
            raise ctx.fail("model", "file", f"MJCF file not found: {file} (paths are relative to the scenario's folder)")


def _check_reference(ctx: _Ctx, r: dict) -> None:
    kind = r.get("kind", "constant")
    if kind not in _REF_KEYS:
        raise ctx.fail("reference", "kind", f"expected one of {list(_REF_KEYS)}, got {kind!r}")
    ctx.check("reference", {k: v for k, v in r.items() if k != "kind"}, _REF_KEYS[kind])


def _check_simulation(ctx: _Ctx, sim: dict, init: dict) -> None:
    ctx.check("simulation", sim, _SIM_KEYS)
    ctx.check("initial", init, _INIT_KEYS)
    if sim.get("check_dt", "raise") not in ("raise", "warn", "off"):
        raise ctx.fail("simulation", "check_dt", f"expected 'raise', 'warn' or 'off', got {sim['check_dt']!r}")
    if sim.get("plant", "model") not in ("model", "mjx"):
        raise ctx.fail("simulation", "plant", f"expected 'model' or 'mjx', got {sim['plant']!r}")
    if sim.get("check_memory", "raise") not in ("raise", "warn", "off"):
        raise ctx.fail("simulation", "check_memory", f"expected 'raise', 'warn' or 'off', got {sim['check_memory']!r}")
    for key in ("t_final", "dt"):
        if key in sim and not sim[key] > 0:
            raise ctx.fail("simulation", key, f"must be > 0 (s), got {sim[key]!r}")
    for table, key, low in (("initial", "seed", 0), ("initial", "num", 1), ("simulation", "save_every", 1)):
        value = (init if table == "initial" else sim).get(key)
        if value is not None and value < low:
            raise ctx.fail(table, key, f"must be an integer >= {low}, got {value!r}")
    for key in ("q_range", "v_range"):
        if key in init and not (len(init[key]) == 2 and all(isinstance(x, NUM) for x in init[key]) and init[key][0] <= init[key][1]):
            raise ctx.fail("initial", key, f"expected [low, high] with low <= high, got {init[key]!r}")


def _check_effects(ctx: _Ctx, table: dict) -> None:
    """The keys of ``[effects]`` (messages as :func:`netpbc.effects.scenario.from_table`'s)."""
    for name, value in table.items():
        if name == "seed":
            if not isinstance(value, int) or isinstance(value, bool):
                raise ctx.fail("effects", "seed", f"expected an integer, got {value!r}")
            continue
        if name not in EFFECT_KEYS or not isinstance(value, dict):
            raise ctx.fail("effects", name, f"unknown effect {name!r}; use tables [effects.<name>] with <name> one of "
                                            f"{sorted(EFFECT_KEYS)} (and seed = <int>)")
        for key in value:
            if key not in EFFECT_KEYS[name]:
                cls = "".join(w.title() for w in name.split("_"))  # the effect's class: sampled_data -> SampledData
                raise ctx.fail(f"effects.{name}", key, f"unknown key {key!r}; {cls} takes {sorted(EFFECT_KEYS[name])}")
        if name == "model_error":
            _check_mass_scale(ctx, value)


def _check_mass_scale(ctx: _Ctx, table: dict) -> None:
    """``[effects.model_error]``: ``mass_scale`` a number > 0 or a list of them (one per agent)."""
    if "mass_scale" not in table:
        raise ctx.fail("effects.model_error", None, "give mass_scale = <number> (the plant's masses and inertias "
                                                    "times it) or a list, one per agent")
    val = table["mass_scale"]
    vals = val if isinstance(val, list) else [val]
    if not vals or not all(isinstance(x, NUM) and not isinstance(x, bool) and x > 0 and x < float("inf") for x in vals):
        raise ctx.fail("effects.model_error", "mass_scale", f"expected a finite number > 0 or a list of them (one per "
                                                            f"agent), got {val!r}")
