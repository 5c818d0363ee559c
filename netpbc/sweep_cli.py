"""``netpbc sweep SCENARIO``: a Monte Carlo sweep of a scenario from the command line.

::

    netpbc sweep examples/paper_section5.toml --samples 10000 --out sweep/
    netpbc sweep FILE --samples 10000 --scheduler tcp://head-node:8786 --out sweep/

Samples ``--samples`` initial conditions uniformly from the scenario's ``[initial]`` ranges (or
``[sweep]``'s), crossed with the optional gain / model-parameter grid of ``[sweep.grid]``, runs
:func:`netpbc.sweep` for each law of the file (or ``--law``; the same samples for every law) on
all cores of this machine (or, with ``--scheduler``, on that Dask cluster), and writes to
``--out``: ``sweep.parquet`` and ``sweep.csv`` (the table, a ``law`` column first),
``sweep.png`` (histograms of settling time and effort; the certified rate against the
measured one, one dot per sample; a colour per law) and one resumable chunk store per law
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
    p.add_argument("--samples", type=int, default=None,
                   help="number of sampled initial conditions per law (default: [sweep].samples or 1000)")
    p.add_argument("--scheduler", default=None, metavar="ADDRESS",
                   help="Dask scheduler address (e.g. tcp://host:8786); default: all cores of this machine")
    p.add_argument("--law", default=None, help="one law of the file (default: [sweep].law / laws, else all)")
    p.add_argument("--t-final", type=float, default=None, help="horizon in s (default: [sweep] or [simulation])")
    p.add_argument("--dt", type=float, default=None, help="RK4 step in s (default: [sweep] or [simulation])")
    p.add_argument("--chunk-size", type=int, default=None, help="samples per jitted chunk (default 1024)")
    p.add_argument("--workers", type=int, default=None, help="threads of a local sweep (default: all cores)")
    p.add_argument("--cpu-devices", type=int, default=None, metavar="N",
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
        from distributed import Client

        client = Client(st["scheduler"])
    tables, titles = [], {}
    try:
        for law in st["laws"]:
            net = sc.network(law)
            titles[law] = plotting.law_title(net)
            if not args.quiet and len(st["laws"]) > 1:
                print(f"{law}:")
            df = sweep(net, samples, t_final=st["t_final"], dt=st["dt"], chunk_size=st["chunk_size"], executor=client,
                       out=out / law, progress=not args.quiet, num_workers=args.workers,
                       key=sc.effects_seed if net.effects else None)
            if not args.quiet:
                print(summary_text(df))
            df.insert(0, "law", law)
            tables.append(df)
    finally:
        if client is not None:
            client.close()
    df = pd.concat(tables, axis=0) if len(tables) > 1 else tables[0]
    df["law"] = pd.Categorical(df["law"], categories=st["laws"])
    df.to_parquet(out / "sweep.parquet", engine="pyarrow")
    df.to_csv(out / "sweep.csv")
    files = plotting.save(plot_sweep(df, title=sc.title, law_titles=titles), out / "sweep.png", pdf=args.pdf)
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


def plot_sweep(df, title: str = "", law_titles: dict | None = None):
    """Histograms of settling time and effort; the certified rate against the measured one, one dot
    per sample; one colour per law (``df["law"]``, if present)."""
    from .plotting import _plt

    plt = _plt()
    fig, axes = plt.subplots(1, 3, figsize=(14.5, 4.2), constrained_layout=True)
    laws = list(df["law"].cat.categories if hasattr(df["law"], "cat") else dict.fromkeys(df["law"])) if "law" in df else [None]
    law_titles = law_titles or {}
    groups = [(law, df if law is None else df[df["law"] == law]) for law in laws]
    many = len(groups) > 1

    def label(law, extra=""):
        name = law_titles.get(law, law) if law is not None else "samples"
        return f"{name}{extra}"

    ok_all = df[df["status"] == "ok"]
    n_bad = len(df) - len(ok_all)

    ax = axes[0]
    ts = ok_all["settling_time"].to_numpy(dtype=float)
    fin = ts[np.isfinite(ts)]
    bins = np.linspace(fin.min(), fin.max(), min(60, max(10, int(np.sqrt(fin.size)))) + 1) if fin.size else None
    unsettled = 0
    for i, (law, g) in enumerate(groups):
        x = g.loc[g["status"] == "ok", "settling_time"].to_numpy(dtype=float)
        unsettled += int(np.sum(~np.isfinite(x)))
        x = x[np.isfinite(x)]
        if x.size and bins is not None:
            ax.hist(x, bins=bins, histtype="step" if many else "stepfilled", lw=1.5, color=f"C{i}",
                    alpha=1.0 if many else 0.85)
    if fin.size == 0:
        ax.text(0.5, 0.5, "no sample settled within the horizon", ha="center", va="center", transform=ax.transAxes)
    ax.set_xlabel(r"settling time to 2 % of $\max|\tilde q(0)|$ (s)")
    ax.set_ylabel("samples")
    ax.set_title("settling time" + (f" ({unsettled} not settled)" if unsettled else ""))

    ax = axes[1]
    eff = ok_all["effort"].to_numpy(dtype=float)
    eff = eff[np.isfinite(eff) & (eff > 0)]
    if eff.size:
        nb = min(60, max(10, int(np.sqrt(eff.size))))
        if eff.max() / eff.min() > 100:
            bins = np.geomspace(eff.min(), eff.max(), nb + 1)
            ax.set_xscale("log")
        else:
            bins = np.linspace(eff.min(), eff.max(), nb + 1)
        for i, (law, g) in enumerate(groups):
            x = g.loc[g["status"] == "ok", "effort"].to_numpy(dtype=float)
            x = x[np.isfinite(x) & (x > 0)]
            if x.size:
                ax.hist(x, bins=bins, histtype="step" if many else "stepfilled", lw=1.5, color=f"C{i}",
                        alpha=1.0 if many else 0.85, label=label(law))
    ax.set_xlabel(r"effort $\int_0^T |\tau|^2\,dt$")
    ax.set_ylabel("samples")
    ax.set_title("control effort")
    if many and eff.size:
        ax.legend(fontsize=7)

    ax = axes[2]
    hi, none = 0.0, []
    for i, (law, g) in enumerate(groups):
        g = g[g["status"] == "ok"]
        b = g["beta_tight"].to_numpy(dtype=float)
        m = g["measured_rate"].to_numpy(dtype=float)
        good = np.isfinite(b) & np.isfinite(m)
        if not good.any():
            none.append(label(law))
            continue
        holds = g["certificate_holds"].to_numpy(dtype=bool)
        ax.scatter(b[good & holds], m[good & holds], s=8, alpha=0.4, color=f"C{i}", edgecolors="none",
                   label=label(law, f": holds {int((good & holds).sum())}"))
        if (good & ~holds).any():
            ax.scatter(b[good & ~holds], m[good & ~holds], s=18, marker="x", color=f"C{i}",
                       label=label(law, f": fails {int((good & ~holds).sum())}"))
        hi = max(hi, np.max(b[good]), np.max(m[good]))
    if hi > 0:
        hi *= 1.05
        ax.plot([0, hi], [0, hi], "k--", lw=1, label=r"measured = certified $\beta^*$")
        ax.set_xlim(0, hi)
        ax.set_ylim(0, hi)
        ax.legend(loc="lower right", fontsize=7)
    if none:
        ax.text(0.03, 0.97, "no certified rate: " + ", ".join(none), ha="left", va="top", fontsize=7,
                transform=ax.transAxes)
    ax.set_xlabel(r"certified rate $\beta^*$ (1/s)")
    ax.set_ylabel(r"measured decay rate of $S$ (1/s)")
    ax.set_title("certified vs measured rate (one dot per sample)")
    n = len(df) // max(1, len(groups))
    sup = (title or "sweep") + f" - {n} samples" + (f" x {len(groups)} laws" if many else "")
    if not many and laws[0] is not None:
        sup += f", {label(laws[0])}"
    if n_bad:
        sup += f"; {n_bad} diverged/non-finite (not shown)"
    fig.suptitle(sup)
    return fig
