"""``netpbc sweep SCENARIO``: a Monte Carlo sweep of a scenario from the command line.

::

    netpbc sweep examples/paper_section5.toml --samples 10000 --out sweep/
    netpbc sweep FILE --samples 10000 --scheduler tcp://head-node:8786 --out sweep/

Samples ``--samples`` initial conditions uniformly from the scenario's ``[initial]`` ranges (or
``[sweep]``'s), crossed with the optional gain / model-parameter grid of ``[sweep.grid]``, runs
:func:`netpbc.sweep` for each law of the file (or ``--law``; the same samples for every law; each
``[laws.<name>]`` table with its own options, and the ``[simulation]`` plant) on
all cores of this machine (or, with ``--scheduler``, on that Dask cluster), and writes to
``--out``: ``sweep.parquet`` and ``sweep.csv`` (the table, a ``law`` column first),
``sweep.png`` (a row per law: histograms of settling time and effort, one colour per gain
set of ``[sweep.grid]``; the certified rate against the measured one, one dot per sample) and one resumable chunk store per law
(``LAW/manifest.json``, ``LAW/chunks/``): rerunning the same command after an interruption
computes only what is missing.

The ``[sweep]`` table of a scenario sets the defaults (the flags override them)::

    [sweep]
    law = "artificial_spring"   # or laws = ["...", "..."]; default: every law of the file
    samples = 1000              # initial conditions
    t_final = 5.0               # default: [simulation].t_final
    dt = 1e-3                   # default: [simulation].dt
    chunk_size = 1024
    seed = 0                    # default: [initial].seed
    q_range = [-1.0, 1.0]       # default: [initial].q_range
    v_range = [-0.5, 0.5]       # default: [initial].v_range
    scheduler = "tcp://host:8786"   # default: this machine
    [sweep.grid]                # optional: a grid of gains / model parameters (every pairing)
    K = [6.0, 12.0, 24.0]
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .cli import positive_float, positive_int
from .scenario import NUM, register_section

SWEEP_KEYS = {
    "law": str,
    "laws": list,
    "samples": int,
    "t_final": NUM,
    "dt": NUM,
    "chunk_size": int,
    "seed": int,
    "q_range": list,
    "v_range": list,
    "scheduler": str,
    "grid": dict,
}
register_section("sweep", SWEEP_KEYS)


def register(subparsers, add_common) -> None:
    """Add the ``sweep`` subcommand to the ``netpbc`` parser."""
    p = subparsers.add_parser(
        "sweep",
        help="Monte Carlo sweep of a scenario (all cores or a Dask cluster); writes sweep.parquet/.csv/.png",
        description="Monte Carlo sweep of a scenario: sampled initial conditions (x an optional [sweep.grid] of gains "
                    "or model parameters) for each law of the file, on all cores of this machine or on a Dask "
                    "cluster; writes sweep.parquet, sweep.csv, sweep.png and a resumable chunk store to --out.",
    )
    p.add_argument("scenario", help="scenario TOML file")
    p.add_argument("--samples", type=positive_int, default=None,
                   help="number of sampled initial conditions per law (default: [sweep].samples or 1000)")
    p.add_argument("--scheduler", default=None, metavar="ADDRESS",
                   help="Dask scheduler address (e.g. tcp://host:8786); default: all cores of this machine")
    p.add_argument("--law", default=None, help="one law of the file (default: [sweep].law / laws, else all)")
    p.add_argument("--t-final", type=positive_float, default=None, help="horizon in s (default: [sweep] or [simulation])")
    p.add_argument("--dt", type=positive_float, default=None, help="RK4 step in s (default: [sweep] or [simulation])")
    p.add_argument("--chunk-size", type=positive_int, default=None, help="samples per jitted chunk (default 1024)")
    p.add_argument("--workers", type=positive_int, default=None, help="threads of a local sweep (default: all cores)")
    p.add_argument("--cpu-devices", type=positive_int, default=None, metavar="N",
                   help="give this process N CPU devices before JAX starts (netpbc.parallel.use_cpu_devices); "
                        "the local sweep's threads spread over them")
    add_common(p, out_default="sweep")
    p.set_defaults(func=run)


def _settings(sc, args) -> dict:
    from .scenario import ScenarioError

    cfg = dict(sc.raw.get("sweep", {}))
    init = sc.initial
    if args.law:
        laws = [args.law]
    elif "law" in cfg:
        laws = [cfg["law"]]
    elif "laws" in cfg:
        laws = list(cfg["laws"])
    else:
        laws = list(sc.laws)
    for law in laws:
        if law not in sc.laws:
            raise ScenarioError(f"{sc.path}: law {law!r} is not in the file; it has {list(sc.laws)}")
    if not laws:
        raise ScenarioError(f"{sc.path}: 'sweep.laws' is empty; name at least one law of {list(sc.laws)}")
    for key in ("q_range", "v_range"):
        r = cfg.get(key)
        if r is not None and not (len(r) == 2 and all(isinstance(x, NUM) and not isinstance(x, bool) for x in r) and r[0] <= r[1]):
            raise ScenarioError(f"{sc.path}: 'sweep.{key}': expected [low, high] with low <= high, got {r!r}")
    grid = cfg.get("grid", {})
    for key, vals in grid.items():
        if not isinstance(vals, list) or not vals:
            raise ScenarioError(f"{sc.path}: 'sweep.grid.{key}': expected a non-empty list of values, got {vals!r}")
    samples = args.samples if args.samples is not None else cfg.get("samples", 1000)
    if samples < 1:
        raise ScenarioError(f"--samples must be >= 1, got {samples}")
    return {
        "laws": laws,
        "samples": int(samples),
        "t_final": float(args.t_final if args.t_final is not None else cfg.get("t_final", sc.t_final)),
        "dt": float(args.dt if args.dt is not None else cfg.get("dt", sc.dt)),
        "chunk_size": int(args.chunk_size if args.chunk_size is not None else cfg.get("chunk_size", 1024)),
        "seed": int(args.seed if args.seed is not None else cfg.get("seed", init.get("seed", 0))),
        "q_range": tuple(cfg.get("q_range", init.get("q_range", [-1.0, 1.0]))),
        "v_range": tuple(cfg.get("v_range", init.get("v_range", [-0.5, 0.5]))),
        "scheduler": args.scheduler or cfg.get("scheduler"),
        "grid": grid,
    }


def run(args) -> str:
    """The ``sweep`` subcommand; returns the one-line summary."""
    import pandas as pd

    from . import plotting, sampling
    from .scenario import load
    from .sweeps import sweep

    if getattr(args, "cpu_devices", None):
        from .parallel import use_cpu_devices

        use_cpu_devices(args.cpu_devices)
    sc = load(args.scenario)
    st = _settings(sc, args)
    out = Path(args.out)
    first = sc.network(st["laws"][0])
    samples = sampling.initial_conditions(first, num=st["samples"], q_range=st["q_range"], v_range=st["v_range"],
                                          seed=st["seed"])
    if st["grid"]:
        samples = sampling.product(sampling.grid(**st["grid"]), samples)
    client = None
    if st["scheduler"]:
        try:
            from distributed import Client
        except ImportError as err:
            raise ValueError(f"--scheduler {st['scheduler']!r} sends the sweep to a Dask cluster, which needs Dask: "
                             "pip install 'netpbc[dask]' (or run without --scheduler, on this machine's cores).") from err
        client = Client(st["scheduler"])
    tables, titles = [], {}
    try:
        for law in st["laws"]:
            net = sc.network(law)
            titles[law] = plotting.law_title(net)
            if not args.quiet and len(st["laws"]) > 1:
                print(f"{law}:")
            df = sweep(net, samples, t_final=st["t_final"], dt=st["dt"], chunk_size=st["chunk_size"], executor=client,
                       out=out / law, progress=not args.quiet, num_workers=args.workers, plant=sc.plant,
                       key=sc.effects_seed)  # used only by a network with random effects
            if not args.quiet:
                print(summary_text(df))
            df.insert(0, "law", law)
            tables.append(df)
    finally:
        if client is not None:
            client.close()
    df = pd.concat(tables, axis=0) if len(tables) > 1 else tables[0]
    df["law"] = pd.Categorical(df["law"], categories=st["laws"])
    from .io import save_sweep

    save_sweep(out / "sweep.parquet", df, scenario=sc, laws={law: sc.network(law) for law in st["laws"]})
    df.to_csv(out / "sweep.csv")
    fig = plot_sweep(df, title=sc.title, law_titles=titles, group_by=list(st["grid"]) or None,
                     effort_unit=plotting.effort_unit(plotting.dof_units(sc.model)))
    files = plotting.save(fig, out / "sweep.png", pdf=args.pdf)
    where = f"on {st['scheduler']}" if st["scheduler"] else "on this machine"
    parts = []
    for law, t in zip(st["laws"], tables):
        ok = int((t["status"] == "ok").sum())
        parts.append(f"{law} {ok}/{len(t)} ok, certificate holds for {int(t['certificate_holds'].sum())}")
    return (
        f"sweep: {len(samples)} samples x {len(st['laws'])} law(s) {where}: {'; '.join(parts)}; "
        f"wrote {out / 'sweep.parquet'}, sweep.csv and {len(files)} figure(s)"
    )


def summary_text(df) -> str:
    """A few lines: medians and ranges of the main metrics over the samples that finished."""
    ok = df[df["status"] == "ok"]
    lines = [f"  {len(ok)}/{len(df)} samples finished (chunks computed {df.attrs.get('chunks_computed')}, "
             f"reused {df.attrs.get('chunks_reused')})"]
    for col, unit in (("settling_time", "s"), ("effort", ""), ("peak_torque", ""), ("measured_rate", "1/s"),
                      ("beta_tight", "1/s")):
        if col in ok and len(ok):
            x = ok[col].to_numpy(dtype=float)
            x = x[np.isfinite(x)]
            if x.size:
                lines.append(f"  {col:14s} median {np.median(x):.4g}  [{x.min():.4g}, {x.max():.4g}] {unit}".rstrip())
    return "\n".join(lines)


STATE_COLUMN = ("q0[", "v0[", "zeta0[")  #: sample columns of initial states (not gain sets)
NON_GAIN_COLUMNS = {"law", "status", "failure_time", "final_error", "settling_time", "peak_torque", "effort",
                    "storage_ratio", "measured_rate", "beta_paper", "beta_tight", "min_decay_rate", "rate_residual",
                    "lambda_max_M", "certificate_holds"}


def gain_columns(df) -> list[str]:
    """The sampled gain / model-parameter columns of a sweep table that take more than one value
    (what :func:`plot_sweep` groups by when ``group_by`` is not given)."""
    return [c for c in df.columns if c not in NON_GAIN_COLUMNS and not str(c).startswith(STATE_COLUMN)
            and df[c].map(lambda x: tuple(np.ravel(x))).nunique() > 1]


def _set_label(key, cols) -> str:
    return ", ".join(f"{c}={float(np.mean(v)):.3g}" for c, v in zip(cols, key))


def plot_sweep(df, title: str = "", law_titles: dict | None = None, group_by=None, effort_unit: str = "(N m)$^2$ s"):
    """The sweep figure: one row per law (``df["law"]``, if present), one colour per gain set.

    Columns: the settling-time histogram (s), the effort histogram (``int |tau|^2 dt``), and the
    certified rate against the measured one (1/s, one dot per sample; crosses where the
    certificate fails). Samples that diverged or turned non-finite are counted in the title,
    not drawn.

    Args:
        df: the table of :func:`netpbc.sweep` (or ``netpbc sweep``'s ``sweep.parquet``).
        title: figure title.
        law_titles: ``{law: title}`` for the row labels.
        group_by: the columns whose distinct values make a gain set, one histogram each (default
            :func:`gain_columns`: every sampled gain or model parameter with several values).
        effort_unit: the unit of the effort axis (``(N m)^2 s`` for rotational dofs, ``N^2 s``
            for translational ones, :func:`netpbc.plotting.effort_unit`).
    """
    from .plotting import _plt

    plt = _plt()
    laws = list(df["law"].cat.categories if hasattr(df["law"], "cat") else dict.fromkeys(df["law"])) if "law" in df else [None]
    law_titles = law_titles or {}
    cols = gain_columns(df) if group_by is None else [c for c in group_by if c in df.columns]
    # one gain set per row (positional: a table of several laws repeats the sample index)
    keys = [tuple(float(np.mean(x)) for x in row) for row in df[cols].itertuples(index=False)] if cols else [()] * len(df)
    sets = sorted(set(keys))
    key_of = np.empty(len(df), dtype=object)
    key_of[:] = keys
    cmap = plt.get_cmap("tab10" if len(sets) <= 10 else "viridis")
    colour = {k: (cmap(i) if len(sets) <= 10 else cmap(i / max(len(sets) - 1, 1))) for i, k in enumerate(sets)}

    ok_all = df[df["status"] == "ok"]
    n_bad = len(df) - len(ok_all)
    ts = ok_all["settling_time"].to_numpy(dtype=float)
    fin = ts[np.isfinite(ts)]
    t_bins = np.linspace(fin.min(), fin.max(), min(60, max(10, int(np.sqrt(fin.size)))) + 1) if fin.size else None
    eff = ok_all["effort"].to_numpy(dtype=float)
    eff = eff[np.isfinite(eff) & (eff > 0)]
    e_log = bool(eff.size and eff.max() / eff.min() > 100)
    if eff.size:
        nb = min(60, max(10, int(np.sqrt(eff.size))))
        e_bins = np.geomspace(eff.min(), eff.max(), nb + 1) if e_log else np.linspace(eff.min(), eff.max(), nb + 1)
    rows = len(laws)
    fig, axes = plt.subplots(rows, 3, figsize=(14.5 + (2.2 if cols else 0), 3.6 * rows + 0.6), squeeze=False,
                             constrained_layout=True)
    hi = 0.0
    for r, law in enumerate(laws):
        in_law = np.ones(len(df), bool) if law is None else (df["law"] == law).to_numpy()
        g = df[in_law]
        name = law_titles.get(law, law) if law is not None else ""
        pre = f"{name}: " if name and rows > 1 else ""
        members = [(k, df[in_law & np.array([kk == k for kk in key_of])]) for k in sets]
        ax_t, ax_e, ax_r = axes[r]
        unsettled = 0
        for k, m in members:
            m = m[m["status"] == "ok"]
            x = m["settling_time"].to_numpy(dtype=float)
            unsettled += int(np.sum(~np.isfinite(x)))
            x = x[np.isfinite(x)]
            if x.size and t_bins is not None:
                ax_t.hist(x, bins=t_bins, histtype="step" if cols else "stepfilled", lw=1.5, color=colour[k],
                          alpha=1.0 if cols else 0.85, label=_set_label(k, cols) if cols else None)
            y = m["effort"].to_numpy(dtype=float)
            y = y[np.isfinite(y) & (y > 0)]
            if y.size:
                ax_e.hist(y, bins=e_bins, histtype="step" if cols else "stepfilled", lw=1.5, color=colour[k],
                          alpha=1.0 if cols else 0.85)
            b = m["beta_tight"].to_numpy(dtype=float)
            mr = m["measured_rate"].to_numpy(dtype=float)
            good = np.isfinite(b) & np.isfinite(mr)
            holds = m["certificate_holds"].to_numpy(dtype=bool)
            ax_r.scatter(b[good & holds], mr[good & holds], s=8, alpha=0.4, color=colour[k], edgecolors="none")
            if (good & ~holds).any():
                ax_r.scatter(b[good & ~holds], mr[good & ~holds], s=18, marker="x", color=colour[k])
            if good.any():
                hi = max(hi, np.max(b[good]), np.max(mr[good]))
        if fin.size == 0:
            ax_t.text(0.5, 0.5, "no sample settled within the horizon", ha="center", va="center", transform=ax_t.transAxes)
        ax_t.set_xlabel(r"settling time to 2 % of $\max|\tilde q(0)|$ [s]")
        ax_t.set_ylabel("samples")
        ax_t.set_title(pre + "settling time" + (f" ({unsettled} not settled)" if unsettled else ""), fontsize=10)
        if e_log:
            ax_e.set_xscale("log")
        ax_e.set_xlabel(rf"effort $\int_0^T |\tau|^2\,dt$ [{effort_unit}]")
        ax_e.set_ylabel("samples")
        ax_e.set_title("control effort", fontsize=10)
        gok = g[g["status"] == "ok"]
        bt = gok["beta_tight"].to_numpy(dtype=float)
        nh, nf = int(gok["certificate_holds"].sum()), int((~gok["certificate_holds"].astype(bool)).sum())
        ax_r.set_title(f"certified vs measured rate (holds {nh}, fails {nf})", fontsize=10)
        if not np.isfinite(bt).any():
            ax_r.text(0.03, 0.97, "no certified rate for this law", ha="left", va="top", fontsize=8, transform=ax_r.transAxes)
        ax_r.set_xlabel(r"certified rate $\beta^*$ [1/s]")
        ax_r.set_ylabel(r"measured decay rate of $S$ [1/s]")
    for ax_r in axes[:, 2]:
        if hi > 0:
            ax_r.plot([0, hi * 1.05], [0, hi * 1.05], "k--", lw=1, label=r"measured = certified $\beta^*$")
            ax_r.set_xlim(0, hi * 1.05)
            ax_r.set_ylim(0, hi * 1.05)
            ax_r.legend(loc="lower right", fontsize=7)
    if cols:
        handles, labels = axes[0, 0].get_legend_handles_labels()
        fig.legend(handles, labels, loc="outside right center", fontsize=8, title="gain set", title_fontsize=8)
    n_sets = len(sets) if cols else 1
    per = len(df) // max(1, len(laws) * n_sets)
    sup = (title or "sweep") + f": {per} samples" + (f" x {n_sets} gain sets" if cols else "") + \
        (f" x {len(laws)} laws" if len(laws) > 1 else "")
    if len(laws) == 1 and laws[0] is not None:
        sup += f", {law_titles.get(laws[0], laws[0])}"
    if n_bad:
        sup += f"; {n_bad} diverged/non-finite (not shown)"
    fig.suptitle(sup)
    return fig

