"""The paper's Section 5 example: every law of a scenario simulated, certified and plotted.

``netpbc paper`` runs :func:`run_paper` on ``examples/paper_section5.toml``: prints a table
(final tracking error, agreement, beta, beta*, measured rate, certificate), writes
``positions.png``, ``storage.png``, ``torques.png`` and ``results.npz`` (trajectories, certificates and the
scenario, :mod:`netpbc.io`) to ``--out`` (default ``netpbc-paper/``; nothing is written to the
current directory), and (unless ``--no-tune``) ends with a short gain-tuning run and its
before/after line (``tuning.png``, ``tuning.npz`` and the tuned scenario, in the same folder), under a
torque limit (``--torque-limit``; default 1.5x the paper gains' peak torque, :mod:`tuning.paper`).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import jax.numpy as jnp
import numpy as np

from . import plotting
from .certify import Certificate, certify
from .network import Network
from .scenario import Scenario, load
from .simulation import Trajectory


def default_scenario() -> Path:
    """``examples/paper_section5.toml`` of the source checkout."""
    here = Path(__file__).resolve().parent.parent / "examples" / "paper_section5.toml"
    if not here.is_file():
        raise FileNotFoundError(
            f"the paper scenario {here} is not there (netpbc was not installed from a source checkout); "
            "pass --scenario PATH to a scenario file."
        )
    return here


@dataclass
class LawResult:
    """One law's run: network, trajectory, certificate and the table's numbers."""

    name: str
    network: Network
    trajectory: Trajectory
    certificate: Certificate
    final_error: float
    final_spread: float


def final_errors(net: Network, traj: Trajectory) -> tuple[np.ndarray, np.ndarray]:
    """``max_i |q_i(T) - q_d(T)|`` and ``max_{i,j} |q_i(T) - q_j(T)|`` per sample."""
    qd = np.asarray(net.reference.derivatives(jnp.asarray(traj.t[-1]), net.dim)[0])
    qT = np.asarray(traj.q)[..., -1, :, :]  # (..., N, n)
    err = np.abs(qT - qd).max(axis=(-2, -1))
    spread = (qT.max(axis=-2) - qT.min(axis=-2)).max(axis=-1)
    return err, spread


def run_laws(sc: Scenario, q0=None, v0=None) -> dict[str, LawResult]:
    """Simulate and certify every law of the scenario from the same initial condition."""
    if q0 is None:
        q0, v0 = sc.initial_state()
    out = {}
    for name in sc.laws:
        net = sc.network(name)
        traj = sc.simulate(name, q0=q0, v0=v0)
        cert = certify(net, traj)
        err, spread = final_errors(net, traj)
        out[name] = LawResult(name, net, traj, cert, float(np.max(err)), float(np.max(spread)))
    return out


def table(results: dict[str, LawResult], t_final: float) -> str:
    """The Markdown-style results table."""
    head = (f"| law | max_i abs(q_i - q_d) at t={t_final:g} s | max_ij abs(q_i - q_j) | beta (paper) | "
            "beta* (tight) | measured rate | certificate |")
    lines = [head, "|" + "---|" * 7]
    f = lambda x: "-" if not np.isfinite(x) else f"{x:.3g}"  # noqa: E731
    for r in results.values():
        c = r.certificate
        # what was checked (no rate claimed where an effect voids the theorem), and k of B samples
        kind = " / ".join(sorted({str(k).replace("S(0) exp(-beta* t)", "S0 e^(-beta* t)") for k in c.checked.ravel()}))
        count = f" ({int(np.sum(c.holds))} of {np.size(c.holds)} samples)" if np.size(c.holds) > 1 else ""
        verdict = f"{kind}: {'holds' if c.all_hold else 'FAILS'}{count}"
        lines.append(
            f"| {plotting.law_title(r.network)} | {r.final_error:.2e} | {r.final_spread:.2e} | "
            f"{f(float(np.min(c.beta_paper)))} | {f(float(np.min(c.beta_tight)))} | "
            f"{f(float(np.min(c.measured_rate)))} | {verdict} |"
        )
    return "\n".join(lines)


DEFAULT_OUT = "netpbc-paper"  #: ``netpbc paper``'s output folder (relative to the current directory)


def run_paper(scenario: str | Path | None = None, out: str | Path = DEFAULT_OUT, pdf: bool = False,
              tune: bool = True, tune_steps: int = 30, quiet: bool = False, seed: int | None = None,
              sample: int = 0, dofs=None, torque_limit=None) -> dict[str, Any]:
    """Run the paper's example: simulate, certify, plot, and (optionally) tune.

    Args:
        scenario: scenario file (default :func:`default_scenario`).
        out: output directory for ``positions.png``, ``storage.png``, ``torques.png``, ``results.npz`` (and
            ``tuning.png``, ``tuning.npz``, the tuned scenario); created when missing.
        pdf: also write vector PDFs.
        tune: end with a short tuning run (needs the ``tuning`` package).
        tune_steps: optimiser steps of that run.
        quiet: print nothing.
        seed: overrides the scenario's initial-condition seed.
        sample: the sample the figures draw (when the scenario samples several).
        dofs: the dofs ``positions.png`` and ``torques.png`` draw (0-based indices; default: every dof).
        torque_limit: the tuning run's torque limit (N m or N; default 1.5x the starting peak torque,
            :data:`tuning.paper.PAPER_TORQUE_RATIO`).

    Returns:
        ``{"results": {law: LawResult}, "table": str, "files": [paths], "tuning": result or None}``.
    """
    sc = load(scenario or default_scenario())
    out = Path(out)
    q0, v0 = sc.initial_state(seed=seed)
    plotting.check_sample(1 if np.ndim(q0) == 2 else int(np.shape(q0)[0]), sample)
    dofs = plotting.select_dofs(sc.model.dim, dofs)
    results = run_laws(sc, q0, v0)
    text = table(results, sc.t_final)
    runs = {plotting.law_title(r.network): (r.network, r.trajectory, r.certificate) for r in results.values()}
    files = plotting.save(plotting.plot_positions(runs, sample=sample, dofs=dofs), out / "positions.png", pdf=pdf)
    files += plotting.save(plotting.plot_storage(runs, sample=sample), out / "storage.png", pdf=pdf)
    files += plotting.save(plotting.plot_torques(runs, sample=sample, dofs=dofs), out / "torques.png", pdf=pdf)
    from . import io

    files.append(io.save(out / "results.npz", {k: r.trajectory for k, r in results.items()},
                         {k: r.certificate for k, r in results.items()}, scenario=sc))
    if not quiet:
        print(sc.title)
        print(text)
        print("wrote " + ", ".join(str(f) for f in files))
    tuned = None
    if tune:
        tuned = _tune_line(sc, out, tune_steps, quiet, pdf, torque_limit)
        if tuned is not None:
            files += tuned.get("files", [])
    return {"results": results, "table": text, "files": files, "tuning": tuned}


def _tune_line(sc: Scenario, out: Path, steps: int, quiet: bool, pdf: bool, torque_limit=None):
    """A short tuning run of the scenario's Prop. 1 law (or the first law) with a before/after line."""
    try:
        from tuning.paper import paper_tuning_line
    except ImportError:
        if not quiet:
            print("tuning: the tuning package is not available; skipped.")
        return None
    return paper_tuning_line(sc, out=out, steps=steps, quiet=quiet, pdf=pdf, torque_limit=torque_limit)
