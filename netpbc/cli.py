"""The ``netpbc`` command line: ``paper``, ``simulate``, ``certify``, ``tune``, ``sweep``.

Every subcommand takes the common flags ``--out DIR``, ``--seed N``, ``--float64/--float32``
(float64 by default: JAX's precision is set here, never on import), ``--quiet`` and
``--no-compilation-cache``; bad input exits with status 2 and a one-line error. The scenario
file, the flags and the paths are checked before JAX is imported (:func:`check_before_jax`), so
such an error answers in well under a second. Compiled programs are kept in JAX's persistent
compilation cache (:mod:`netpbc.compile_cache`: ``~/.cache/netpbc/jax`` or ``$NETPBC_CACHE_DIR``;
off with ``--no-compilation-cache`` or ``NETPBC_COMPILATION_CACHE=0``), so a second run of a
command loads what the first compiled. Subcommands in other packages register themselves with
:func:`register` (see ``SUBCOMMAND_MODULES``).
"""

from __future__ import annotations

import argparse
import importlib
import sys
from pathlib import Path

SUBCOMMAND_MODULES = ("tuning.cli", "netpbc.sweep_cli", "netpbc.io_cli")


def _number(kind, low: float, strict: bool, what: str):
    """An argparse ``type``: ``kind`` (int or float) with ``> low`` (``strict``) or ``>= low``;
    argparse names the flag in its error and exits with status 2."""

    def parse(text: str):
        try:
            x = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}") from None
        if not (x > low if strict else x >= low) or x != x or x in (float("inf"), float("-inf")):
            raise argparse.ArgumentTypeError(f"expected {what}, got {text}")
        return x

    parse.__name__ = kind.__name__  # argparse's "invalid <name> value" wording
    return parse


positive_int = _number(int, 0, True, "an integer >= 1")
nonnegative_int = _number(int, 0, False, "an integer >= 0")
positive_float = _number(float, 0.0, True, "a finite number > 0")
nonnegative_float = _number(float, 0.0, False, "a finite number >= 0")


def one_line(err: BaseException) -> str:
    """An exception's message on one line (a multi-line message, such as MuJoCo's, joined by ' | ')."""
    lines = [line.strip() for line in str(err).strip().splitlines() if line.strip()]
    return " | ".join(lines) if lines else type(err).__name__


def _format_warning(message, category, filename, lineno, line=None) -> str:
    return f"netpbc: warning: {one_line(message) if isinstance(message, Warning) else message}\n"


def add_common(p: argparse.ArgumentParser, out_default: str = ".") -> None:
    """The flags every subcommand shares."""
    g = p.add_argument_group("common options")
    g.add_argument("--out", default=out_default, metavar="DIR", help=f"output directory (default: {out_default})")
    g.add_argument("--seed", type=nonnegative_int, default=None, help="seed for sampled initial conditions (default: the scenario's)")
    prec = g.add_mutually_exclusive_group()
    prec.add_argument("--float64", dest="float64", action="store_true", default=True, help="double precision (default)")
    prec.add_argument("--float32", dest="float64", action="store_false", help="single precision (faster, ~1e-6 accuracy)")
    g.add_argument("--quiet", action="store_true", help="print only the one-line summary")
    g.add_argument("--pdf", action="store_true", help="write vector PDF figures beside the PNGs")
    add_cache_flag(g)


def add_cache_flag(p) -> None:
    """``--no-compilation-cache``: compile afresh and write nothing to the compilation cache."""
    p.add_argument("--no-compilation-cache", action="store_true",
                   help="do not load or store compiled programs (default: the cache in ~/.cache/netpbc/jax or "
                        "$NETPBC_CACHE_DIR; NETPBC_COMPILATION_CACHE=0 turns it off too)")


def add_figure_options(p: argparse.ArgumentParser) -> None:
    """``--sample K`` and ``--dofs 0,2``: which sample of a batch and which dofs the figures draw."""
    g = p.add_argument_group("figure options")
    g.add_argument("--sample", type=int, default=0, metavar="K",
                   help="the sample of the batch drawn in positions.png and storage.png (default 0; titles say 'sample K of B')")
    g.add_argument("--dofs", default=None, metavar="LIST",
                   help="comma-separated dofs drawn in positions.png, one panel each (default: every dof)")


def _paper(args) -> str:
    from .paper import run_paper

    from .plotting import parse_dofs

    res = run_paper(args.scenario, out=args.out, pdf=args.pdf, tune=not args.no_tune, tune_steps=args.tune_steps,
                    quiet=args.quiet, seed=args.seed, sample=args.sample, dofs=parse_dofs(args.dofs),
                    torque_limit=args.torque_limit)
    ok = all(r.certificate.all_hold for r in res["results"].values())
    return f"paper: {len(res['results'])} laws simulated, certificates {'hold' if ok else 'FAIL'}; wrote {len(res['files'])} files to {args.out}"


def _simulate(args) -> str:
    import numpy as np

    from . import plotting
    from .certify import certify
    from .scenario import load

    sc = load(args.scenario)
    laws = [args.law] if args.law else list(sc.laws)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    animate_to = None
    if args.animate is not None:
        from .animation import check_path

        animate_to = check_path(args.animate or out / "animation.gif")  # a bad suffix fails before simulating
    q0, v0 = sc.initial_state(num=args.samples, seed=args.seed)
    runs, trajs, certs = {}, {}, {}
    samples = 1 if np.ndim(q0) == 2 else int(np.shape(q0)[0])
    plotting.check_sample(samples, args.sample)
    dofs = plotting.select_dofs(sc.model.dim, plotting.parse_dofs(args.dofs))
    for name in laws:
        net = sc.network(name)
        if not args.quiet:
            print(f"{name}: simulating {samples} sample(s), {sc.t_final:g} s at dt = {sc.dt:g} s ...", flush=True)
        traj = sc.simulate(name, q0=q0, v0=v0)
        cert = certify(net, traj)
        runs[plotting.law_title(net)] = (net, traj, cert)
        trajs[name], certs[name] = traj, cert
        if not args.quiet:
            print(f"{name}: {cert.summary()}")
    from . import io

    io.save(out / "trajectory.npz", trajs, certs, scenario=sc)  # plain arrays + JSON header with the scenario
    files = plotting.save(plotting.plot_positions(runs, sample=args.sample, dofs=dofs), out / "positions.png", pdf=args.pdf)
    files += plotting.save(plotting.plot_storage(runs, sample=args.sample), out / "storage.png", pdf=args.pdf)
    files += plotting.save(plotting.plot_torques(runs, sample=args.sample, dofs=dofs), out / "torques.png", pdf=args.pdf)
    if animate_to is not None:
        for name in laws:
            path = animate_to if len(laws) == 1 else animate_to.with_name(f"{animate_to.stem}_{name}{animate_to.suffix}")
            files.append(plotting.animate(sc.network(name), trajs[name], path, sample=args.sample, renderer=args.renderer))
    holds = all(c.all_hold for *_, c in runs.values())
    return f"simulate: {len(laws)} law(s), certificates {'hold' if holds else 'FAIL'}; wrote {out / 'trajectory.npz'} and {len(files)} figures"


def _certify(args) -> str:
    from .certify import certify
    from .scenario import load

    sc = load(args.scenario)
    laws = [args.law] if args.law else list(sc.laws)
    q0, v0 = sc.initial_state(num=args.samples, seed=args.seed)
    bad = 0
    for name in laws:
        net = sc.network(name)
        cert = certify(net, sc.simulate(name, q0=q0, v0=v0))
        bad += not cert.all_hold
        if not args.quiet:
            print(cert.summary())
    return f"certify: {len(laws) - bad}/{len(laws)} certificates hold"


def build_parser() -> argparse.ArgumentParser:
    """The full argument parser (subcommands from other packages included when importable)."""
    from . import __version__

    parser = argparse.ArgumentParser(
        prog="netpbc",
        description="Simulate, certify and tune networks of Euler-Lagrange agents under passivity-based distributed laws.",
    )
    parser.add_argument("--version", action="version", version=f"netpbc {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")

    p = sub.add_parser("paper", help="the paper's Section 5 example under all four laws (table + figures + tuning)")
    p.add_argument("--scenario", default=None, help="scenario file (default: examples/paper_section5.toml)")
    p.add_argument("--no-tune", action="store_true", help="skip the closing tuning run")
    p.add_argument("--tune-steps", type=positive_int, default=30, help="optimiser steps of the closing tuning run (default 30)")
    p.add_argument("--torque-limit", type=positive_float, default=None, metavar="TAU",
                   help="torque limit of the closing tuning run, N m or N (default: 1.5x the paper gains' peak torque)")
    add_common(p, out_default="netpbc-paper")
    add_figure_options(p)
    p.set_defaults(func=_paper)

    for name, func, text in (
        ("simulate", _simulate, "simulate a scenario; writes trajectory.npz (netpbc.io) and the standard figures"),
        ("certify", _certify, "simulate a scenario and print each law's certificate"),
    ):
        p = sub.add_parser(name, help=text)
        p.add_argument("scenario", help="scenario TOML file")
        p.add_argument("--law", default=None, help="one law of the file (default: all)")
        p.add_argument("--samples", type=positive_int, default=None, help="number of sampled initial conditions (>= 1)")
        add_common(p)
        if name == "simulate":
            add_figure_options(p)
            p.add_argument("--animate", nargs="?", const="", default=None, metavar="PATH",
                           help="also write an animation of the network moving, of --sample K (.gif; .mp4 where ffmpeg "
                                "is installed; default OUT/animation.gif; one file PATH_<law> per law when several)")
            p.add_argument("--renderer", choices=("auto", "matplotlib", "mujoco"), default="auto",
                           help="who draws --animate: MuJoCo's OpenGL renderer (MJCF/URDF models; EGL, OSMesa or a "
                                "display), matplotlib (every model), or auto (default: MuJoCo where it works)")
        p.set_defaults(func=func)

    for mod in SUBCOMMAND_MODULES:
        try:
            module = importlib.import_module(mod)
        except ImportError:
            continue
        module.register(sub, add_common)
    return parser


def check_before_jax(args) -> None:
    """Check what can be checked without JAX: the scenario file (syntax, tables, keys, types, plain
    values: :func:`netpbc.scenario_check.check_file`), ``--law`` against its laws, a result file's
    existence, and create ``--out``.

    Raises:
        ValueError, OSError: with the one-line message the command prints (exit status 2).
    """
    from .scenario_check import check_file, law_names

    scenario = getattr(args, "scenario", None)
    if scenario is not None:
        _, data = check_file(scenario)
        names = law_names(data)
        law = getattr(args, "law", None)
        if law is not None and names is not None and law not in names:
            raise ValueError(f"--law {law!r}: {scenario} has no such law; it has {names}")
    file = getattr(args, "file", None)
    if isinstance(file, str) and not Path(file).is_file():
        raise FileNotFoundError(f"{file}: no such result file")
    out = getattr(args, "out", None)
    if out:
        try:
            Path(out).mkdir(parents=True, exist_ok=True)
        except OSError as err:
            raise OSError(f"--out {out}: cannot create the output directory ({err.strerror or err})") from err


def _start_jax(args) -> bool | None:
    """Import JAX and the library, set the precision and the compilation cache (before the first
    compilation). Returns the previous ``jax_enable_compilation_cache`` when this call turned
    the cache off (:func:`main` restores it), else None."""
    import jax

    import netpbc

    from .compile_cache import disabled_by_env, enable_compilation_cache

    jax.config.update("jax_enable_x64", bool(getattr(args, "float64", True)))
    previous = None
    if getattr(args, "no_compilation_cache", False) or disabled_by_env():
        previous = bool(jax.config.jax_enable_compilation_cache)
        jax.config.update("jax_enable_compilation_cache", False)  # also a JAX_COMPILATION_CACHE_DIR of the user's
    elif jax.config.jax_compilation_cache_dir is None:  # one set already (JAX_COMPILATION_CACHE_DIR, a caller) stays
        enable_compilation_cache()
    netpbc._import_all()  # the lazy start of `netpbc --help` ends here
    return previous


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``netpbc`` and ``python -m netpbc``; returns the exit status."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        check_before_jax(args)  # a bad file, flag or path answers without importing JAX
    except (ValueError, OSError) as err:
        print(f"netpbc {args.command}: error: {one_line(err)}", file=sys.stderr)
        return 2
    import warnings

    cache_was = _start_jax(args)
    formatwarning, warnings.formatwarning = warnings.formatwarning, _format_warning  # one line per warning
    try:
        summary = args.func(args)
    except KeyboardInterrupt:
        print("netpbc: interrupted", file=sys.stderr)
        return 130
    except (ValueError, FileNotFoundError, OSError) as err:
        print(f"netpbc {args.command}: error: {one_line(err)}", file=sys.stderr)
        return 2
    except Exception as err:  # XLA's out-of-memory error, a run larger than the memory estimate foresaw
        if not isinstance(err, MemoryError) and "RESOURCE_EXHAUSTED" not in str(err):
            raise
        print(f"netpbc {args.command}: error: out of memory ({one_line(err)[:200]}); use fewer agents or samples, "
              "or save fewer points (a larger [simulation].save_every)", file=sys.stderr)
        return 2
    finally:
        warnings.formatwarning = formatwarning
        if cache_was is not None:
            import jax

            jax.config.update("jax_enable_compilation_cache", cache_was)
    if summary:
        print(summary)
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
