"""Saving and loading results in open formats: ``.npz`` of plain arrays with a JSON header, and
Parquet for sweeps. Nothing is ever pickled, and nothing pickled is ever loaded.

Trajectories, certificates and tuning results go to one ``.npz`` file (``numpy.savez``; every entry
a plain numeric or string array, so ``np.load(path, allow_pickle=False)`` reads it with numpy alone)::

    __header__                  JSON text: the header below
    t                           (T,) saved times (s), when every trajectory of the file shares them
    <law>/t                     (T,) saved times (s)
    <law>/q, <law>/v, <law>/tau (..., T, N, n) positions, velocities, torques (units in the header)
    <law>/zeta                  (..., T, E, n) edge state (laws with one)
    <law>/xi                    (..., T, N, p) the law's agent state (the adaptive laws' theta_hat)
    <law>/storage               (..., T) the law's storage S (J)
    <law>/status                (...,) 0 ok, 1 diverged, 2 non-finite
    <law>/failure_time, <law>/dt
    <law>/certificate/<field>   each array of the law's :class:`~netpbc.certify.Certificate`
    tuning/...                  a tuning result (``tuning.TuneResult.save``, which writes through
                                :func:`write_npz`): history, gains, initial gains, bounds

The header: ``format`` (``"netpbc-result"``), ``version``, ``netpbc_version``, ``kind``
(``"trajectory"``, ``"tuning"`` or ``"sweep"``), ``created`` (UTC), ``scenario`` (``{"text": the
TOML, "path": where it was read}`` or null), ``laws`` (``{name: {"class", "gains", "options"}}``,
gains as nested lists), ``simulation`` (the keyword arguments of :func:`netpbc.simulate` that
:meth:`Saved.rerun` passes), ``shapes`` and ``dtypes`` of every array, ``units`` of every field,
``certificates`` (their scalars: ``rtol``, ``rate_rtol``, ``guarantee``, notes) and ``tuning`` (a
tuning result's costs, options and messages).

A sweep goes to Parquet (``pyarrow``, as :mod:`netpbc.sweeps.store` writes its chunks): the
table, with the same JSON header in the file's key-value metadata under ``netpbc``.

A saved result carries the scenario text it came from, so the scenario reproduces it::

    res = netpbc.io.load("results.npz")
    res.scenario                    # the Scenario, rebuilt from the embedded TOML
    again = res.rerun("artificial_spring")   # simulate from the saved initial state and settings
    np.abs(again.q - res.trajectories["artificial_spring"].q).max()   # 0 (the same computation)

Files named in the scenario (an MJCF model) are read again from their path relative to the
scenario's original location.
"""

from __future__ import annotations

import dataclasses
import datetime
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

import numpy as np

FORMAT = "netpbc-result"
VERSION = 1
HEADER = "__header__"
PARQUET_KEY = b"netpbc"
#: the saved :class:`~netpbc.Trajectory` fields, each under its own name (read back by name, so a
#: file written before a field existed loads with that field None: ``xi`` joined in issue 27)
TRAJECTORY_FIELDS = ("t", "q", "v", "zeta", "tau", "storage", "status", "failure_time", "dt", "xi")


class ResultFormatError(ValueError):
    """A file is not a netpbc result this version reads (the message names the file and the fix)."""


# ---------------------------------------------------------------------- header parts
def _version() -> str:
    from . import __version__

    return __version__


def _jsonable(x: Any) -> Any:
    """Plain JSON values: arrays as nested lists, numpy scalars as Python numbers, inf/nan kept."""
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, (np.ndarray, np.generic)) or hasattr(x, "__array__"):
        a = np.asarray(x)
        return a.tolist() if a.ndim else a.item()
    if isinstance(x, Path):
        return str(x)
    return x


def scenario_header(scenario) -> dict | None:
    """``{"text", "path"}`` of a :class:`~netpbc.scenario.Scenario` (or a scenario file's path)."""
    if scenario is None:
        return None
    from .scenario import Scenario

    if isinstance(scenario, Scenario):
        text = scenario.source or Path(scenario.path).read_text()
        path = Path(scenario.path)
    else:
        path = Path(scenario)
        text = path.read_text()
    return {"text": text, "path": str(path.resolve())}


def as_scenario(scenario):
    """A :class:`~netpbc.scenario.Scenario`: ``scenario`` itself, or the one read from its file (None: None)."""
    if scenario is None:
        return None
    from .scenario import Scenario

    if isinstance(scenario, Scenario):
        return scenario
    from .scenario import load as load_scenario

    return load_scenario(scenario)


def law_header(net) -> dict:
    """The law of a network: class, gains (nested lists) and options."""
    c = net.controller
    names = tuple(c.node_gains) + tuple(c.edge_gains) + tuple(c.setpoints)
    return {"class": type(c).__name__, "name": getattr(type(c), "name", type(c).__name__),
            "gains": {k: _jsonable(getattr(c, k)) for k in names if getattr(c, k, None) is not None},
            "options": {k: _jsonable(getattr(c, k)) for k in getattr(c, "options", {}) if hasattr(c, k)}}


def units(model) -> dict[str, Any]:
    """Units of every saved field for an agent model (positions per dof: ``rad`` or ``m``)."""
    from .plotting import dof_units, torque_unit

    pos = dof_units(model)
    return {"t": "s", "dt": "s", "failure_time": "s", "q": pos, "v": [f"{u}/s" for u in pos],
            "tau": [torque_unit(u) for u in pos], "zeta": pos, "storage": "J", "status": "0 ok, 1 diverged, 2 non-finite",
            "beta_paper": "1/s", "beta_tight": "1/s", "measured_rate": "1/s", "min_decay_rate": "1/s",
            "max_violation": "1 (relative to S(0))", "lambda_max_M": "kg or kg m^2"}


def simulation_header(scenario=None, **overrides: Any) -> dict:
    """The keyword arguments of :func:`netpbc.simulate` a result was made with: the scenario's
    ``[simulation]`` settings, updated by ``overrides`` (``method=``, ``t_final=``, ...)."""
    sim = {}
    if scenario is not None and hasattr(scenario, "t_final"):
        sim = {"t_final": scenario.t_final, "dt": scenario.dt, "save_every": scenario.save_every,
               "check_dt": scenario.check_dt, "plant": scenario.plant}
    bad = [k for k, v in overrides.items() if not isinstance(v, (int, float, str, bool, type(None)))]
    if bad:
        raise ValueError(f"simulation = {{{', '.join(bad)}: ...}}: only numbers and strings are saved; pass method "
                         "by name (e.g. 'rk4', 'tsit5') and leave stepper objects out.")
    sim.update(overrides)
    return _jsonable(sim)


# ---------------------------------------------------------------------- writing
def write_npz(path: str | Path, header: dict, arrays: Mapping[str, Any]) -> Path:
    """Write ``header`` (JSON-able; numpy values become lists) and plain ``arrays`` to ``path`` atomically.

    The primitive every ``.npz`` result goes through (:func:`save`, ``tuning.TuneResult.save``):
    ``header`` needs a ``"kind"``; ``format``, ``version``, ``netpbc_version``, ``created``,
    ``shapes`` and ``dtypes`` are added. Object arrays are refused (nothing is pickled).
    :func:`load` reads the file back (``Saved.header``, ``Saved.arrays``).
    """
    import os

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    arrays = {k: np.asarray(v) for k, v in arrays.items()}
    for k, a in arrays.items():
        if a.dtype == object:
            raise ValueError(f"netpbc.io: entry {k!r} is an object array; only plain arrays are saved (never pickles).")
    header = dict(header, format=FORMAT, version=VERSION, netpbc_version=_version(),
                  created=datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
                  shapes={k: list(a.shape) for k, a in arrays.items()}, dtypes={k: str(a.dtype) for k, a in arrays.items()})
    payload = {HEADER: np.array(json.dumps(_jsonable(header)))}
    payload.update(arrays)
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as f:
        np.savez_compressed(f, **payload)
    os.replace(tmp, path)
    return path


def trajectory_arrays(traj, prefix: str = "") -> dict[str, np.ndarray]:
    """``{prefix + field: array}`` of a :class:`~netpbc.Trajectory` (no ``zeta`` without an edge state,
    no ``xi`` without an agent state)."""
    return {prefix + k: np.asarray(getattr(traj, k)) for k in TRAJECTORY_FIELDS if getattr(traj, k) is not None}


def certificate_parts(cert, prefix: str = "") -> tuple[dict, dict[str, np.ndarray]]:
    """A :class:`~netpbc.certify.Certificate` as (header scalars, ``{prefix + field: array}``)."""
    head, arrays = {}, {}
    for f in dataclasses.fields(cert):
        v = getattr(cert, f.name)
        if isinstance(v, (str, tuple, float, int, bool)) or v is None:
            head[f.name] = _jsonable(v)
        else:
            arrays[prefix + f.name] = np.asarray(v)
    return head, arrays


def save(path: str | Path, trajectories, certificates: Mapping | None = None, scenario=None,
         networks: Mapping | None = None, simulation: Mapping | None = None, law: str | None = None) -> Path:
    """Write trajectories (and their certificates) to ``path`` (``.npz``, layout in the module docstring).

    Args:
        path: the file (folders are created).
        trajectories: ``{law: Trajectory}``, or one :class:`~netpbc.Trajectory` (named ``law``).
        certificates: ``{law: Certificate}`` for some or all of them, or one certificate.
        scenario: the :class:`~netpbc.scenario.Scenario` (or its file) the runs came from: its
            text is embedded, so :meth:`Saved.rerun` reproduces the arrays.
        networks: ``{law: Network}``: their gains go to the header (default: the scenario's).
        simulation: keyword arguments given to :func:`netpbc.simulate` beyond the scenario's
            ``[simulation]`` (e.g. ``{"method": "tsit5"}``; numbers and strings only).
        law: the name of a single trajectory (default: the scenario's first law, else ``"run"``).

    Returns:
        ``path``.
    """
    sc = as_scenario(scenario)
    if not isinstance(trajectories, Mapping):
        name = law or (next(iter(sc.laws)) if sc is not None else "run")
        trajectories = {name: trajectories}
        if certificates is not None and not isinstance(certificates, Mapping):
            certificates = {name: certificates}
    certificates = dict(certificates or {})
    for name in list(trajectories) + list(certificates):
        if not isinstance(name, str) or not name or "/" in name or name in (HEADER, "t", "tuning"):
            raise ValueError(f"law name {name!r}: expected a non-empty name without '/' (not 't', 'tuning').")
    unknown = set(certificates) - set(trajectories)
    if unknown:
        raise ValueError(f"certificates for {sorted(unknown)} have no trajectory; pass both for each law.")
    nets = dict(networks or {})
    if sc is not None:
        for name in trajectories:
            if name not in nets and name in sc.laws:
                nets[name] = sc.network(name)
    arrays: dict[str, np.ndarray] = {}
    ts = [np.asarray(tr.t) for tr in trajectories.values()]
    if all(t.shape == ts[0].shape and np.array_equal(t, ts[0]) for t in ts):
        arrays["t"] = ts[0]
    cert_head = {}
    for name, traj in trajectories.items():
        arrays.update(trajectory_arrays(traj, f"{name}/"))
        if name in certificates:
            head, arr = certificate_parts(certificates[name], f"{name}/certificate/")
            cert_head[name] = head
            arrays.update(arr)
    model = next(iter(nets.values())).model if nets else (sc.model if sc is not None else None)
    header = {"kind": "trajectory", "scenario": scenario_header(sc), "laws": {k: law_header(v) for k, v in nets.items()},
              "trajectories": list(trajectories), "certificates": cert_head,
              "simulation": simulation_header(sc, **dict(simulation or {})),
              "units": units(model) if model is not None else {}}
    return write_npz(Path(path), header, arrays)


def save_sweep(path: str | Path, df, scenario=None, laws: Mapping | None = None) -> Path:
    """Write a sweep table (:func:`netpbc.sweep`'s DataFrame) to ``path`` (Parquet), with the JSON
    header (scenario text, laws, units) in the file's metadata under ``netpbc``."""
    import os

    import pyarrow as pa
    import pyarrow.parquet as pq

    sc = as_scenario(scenario)
    nets = dict(laws or {})
    if sc is not None and not nets:
        nets = sc.networks()
    header = {"kind": "sweep", "scenario": scenario_header(sc), "laws": {k: law_header(v) for k, v in nets.items()},
              "attrs": _jsonable({k: v for k, v in df.attrs.items() if isinstance(v, (int, float, str, bool))}),
              "units": dict(units(sc.model) if sc is not None else {}, settling_time="s", effort="(N m)^2 s or N^2 s",
                            peak_torque="N m or N", final_error="rad or m"),
              "format": FORMAT, "version": VERSION, "netpbc_version": _version(),
              "created": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")}
    table = pa.Table.from_pandas(df)
    meta = dict(table.schema.metadata or {})
    meta[PARQUET_KEY] = json.dumps(_jsonable(header)).encode()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    pq.write_table(table.replace_schema_metadata(meta), tmp)
    os.replace(tmp, path)
    return path


# ---------------------------------------------------------------------- reading
@dataclass
class Saved:
    """A result read by :func:`load`.

    Attributes:
        path: the file.
        header: the JSON header (module docstring).
        arrays: every array of an ``.npz`` by its key (empty for a sweep).
        trajectories: ``{law: Trajectory}`` (numpy leaves, the saved bits).
        certificates: ``{law: Certificate}``.
        sweep: the sweep's DataFrame (Parquet files), else None.
    """

    path: Path
    header: dict
    arrays: dict[str, np.ndarray] = field(repr=False, default_factory=dict)
    trajectories: dict = field(default_factory=dict)
    certificates: dict = field(default_factory=dict)
    sweep: Any = field(repr=False, default=None)

    @property
    def kind(self) -> str:
        """``"trajectory"``, ``"tuning"`` or ``"sweep"``."""
        return self.header["kind"]

    @property
    def scenario(self):
        """The :class:`~netpbc.scenario.Scenario` rebuilt from the embedded TOML (None without one)."""
        sc = self.header.get("scenario")
        if not sc:
            return None
        from .scenario import loads

        return loads(sc["text"], sc["path"])

    @property
    def trajectory(self):
        """The trajectory of a file that holds one (a ValueError lists them otherwise)."""
        if len(self.trajectories) != 1:
            raise ValueError(f"{self.path} holds {len(self.trajectories)} trajectories {list(self.trajectories)}; "
                             "pick one: .trajectories[law].")
        return next(iter(self.trajectories.values()))

    def network(self, law: str | None = None):
        """The network of ``law`` (default: the first saved): the embedded scenario's, with the
        saved gains (a tuning result's tuned gains)."""
        sc = self.scenario
        if sc is None:
            raise ValueError(f"{self.path} embeds no scenario; build the network yourself (its gains are in "
                             ".header['laws']).")
        laws = self.header.get("laws", {})
        law = law or self.header.get("tuning", {}).get("law") or next(iter(self.trajectories or laws), None)
        net = sc.network(law)
        saved = laws.get(law, {}).get("gains", {})
        if self.kind == "tuning":
            saved = {k: self.arrays[f"tuning/gains/{k}"] for k in self.header["tuning"]["gain_names"]}
        return net.replace(**{k: np.asarray(v, dtype=float) for k, v in saved.items()}) if saved else net

    def rerun(self, law: str | None = None, **overrides: Any):
        """Simulate ``law`` again from the saved initial state (``q``, ``v``, ``zeta`` at the first
        saved time), on the saved time grid (``t0``, ``dt``, steps, ``save_every`` from the arrays),
        with the saved settings (method, plant, ...; ``overrides`` win): the embedded scenario
        reproduces the saved arrays."""
        from .simulation import simulate

        if not self.trajectories:
            raise ValueError(f"{self.path} holds no trajectory to rerun (it is a {self.kind} result).")
        law = law or next(iter(self.trajectories))
        if law not in self.trajectories:
            raise ValueError(f"law = {law!r}: {self.path} holds {list(self.trajectories)}.")
        tr = self.trajectories[law]
        opts = dict(self.header.get("simulation", {}))
        # the grid comes from the saved arrays themselves: t0, dt, the steps and save_every
        t, dt = np.asarray(tr.t), float(np.asarray(tr.dt))
        every = max(1, int(round(float(t[1] - t[0]) / dt))) if t.size > 1 else 1
        opts.pop("t_final", None)
        opts.update(t0=float(t[0]), dt=dt, save_every=every, num_steps=every * (t.size - 1))
        if tr.zeta is not None:
            opts["zeta0"] = np.asarray(tr.zeta)[..., 0, :, :]
        opts.update(overrides)
        return simulate(self.network(law), np.asarray(tr.q)[..., 0, :, :], np.asarray(tr.v)[..., 0, :, :], **opts)


def _read_npz(path: Path) -> tuple[dict, dict[str, np.ndarray]]:
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except FileNotFoundError:
        raise
    except ValueError as err:
        if "pickle" in str(err).lower():
            raise ResultFormatError(f"{path} holds pickled objects, which netpbc never loads (unpickling runs "
                                    "arbitrary code); re-create it with netpbc.io.save.") from err
        raise ResultFormatError(f"{path} could not be read as a netpbc result ({err}).") from err
    except Exception as err:  # noqa: BLE001  (a damaged or foreign file)
        raise ResultFormatError(f"{path} could not be read as a netpbc result ({type(err).__name__}: {err}).") from err
    if "network_pickle" in arrays:
        raise ResultFormatError(
            f"{path} is a tuning result of an older netpbc that embeds a pickled network; netpbc no longer loads "
            "pickles (unpickling an untrusted file runs code). Re-run the tuning (`netpbc tune`, or tune() and "
            "TuneResult.save) to write the plain-array format."
        )
    if HEADER not in arrays:
        raise ResultFormatError(f"{path} is not a netpbc result (no {HEADER} entry); write results with netpbc.io.save.")
    header = json.loads(str(arrays.pop(HEADER)))
    if header.get("format") != FORMAT:
        raise ResultFormatError(f"{path} is not a netpbc result (format {header.get('format')!r}).")
    if header.get("version") != VERSION:
        raise ResultFormatError(f"{path} has format version {header.get('version')}; this netpbc reads version {VERSION}.")
    return header, arrays


def load(path: str | Path) -> Saved:
    """Read a result written by :func:`save`, :func:`write_npz` (``.npz``; a tuning result's
    ``tuning.TuneResult.save``, which ``tuning.load`` turns back into a result) or :func:`save_sweep`
    (``.parquet``). Never unpickles.

    Raises:
        FileNotFoundError: no such file.
        ResultFormatError: not a netpbc result, a version this netpbc does not read, or a file
            with pickled objects (named, with the fix).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such result file")
    if path.suffix == ".parquet":
        import pyarrow.parquet as pq

        table = pq.read_table(path)
        raw = (table.schema.metadata or {}).get(PARQUET_KEY)
        if raw is None:
            raise ResultFormatError(f"{path} is a Parquet file without a netpbc header; write sweeps with netpbc.io.save_sweep.")
        return Saved(path, json.loads(raw), sweep=table.to_pandas())
    header, arrays = _read_npz(path)
    out = Saved(path, header, arrays)
    if header["kind"] == "trajectory":
        from .certify import Certificate
        from .simulation import Trajectory

        for name in header["trajectories"]:
            p = f"{name}/"
            out.trajectories[name] = Trajectory(**{k: arrays.get(p + k) for k in TRAJECTORY_FIELDS})
            if name in header.get("certificates", {}):
                head = dict(header["certificates"][name])
                fields = {f.name for f in dataclasses.fields(Certificate)}
                vals = {k: arrays[f"{p}certificate/{k}"] for k in fields if f"{p}certificate/{k}" in arrays}
                vals.update({k: (tuple(v) if k == "notes" else v) for k, v in head.items()})
                out.certificates[name] = Certificate(**vals)
    return out
