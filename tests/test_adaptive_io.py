"""The adaptive laws and ModelError through results files, tuning, sweeps and the CLI (issue 27, item 4).

One small problem throughout: examples/uncertain_ring.toml (three unequal two-link arms on a ring,
the plants 30-60 % heavier than the law's model, adaptive Cor. 1) on a 0.4 s horizon, so every
test shares the rollout's compilation. References: the trajectory itself (a save/load round trip
is bit-exact), per-sample ``simulate`` + ``certify`` (a sweep row), central differences of the
tuning cost (its gradient in ``Gamma``).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import netpbc as npc
from netpbc import io
from netpbc import scenario as scenario_file
from netpbc.cli import main

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "uncertain_ring.toml"
LAW = "adaptive_slotine_li_sync"
KW = dict(t_final=0.4, dt=2e-3, save_every=10)  # the example's dt and save_every


@pytest.fixture(scope="module")
def short(tmp_path_factory):
    """The example with a 0.4 s horizon (same dt and save_every): its path and the Scenario."""
    path = tmp_path_factory.mktemp("adio") / "uncertain_ring.toml"
    path.write_text(EXAMPLE.read_text().replace("t_final = 15.0", "t_final = 0.4"))
    return path, scenario_file.load(path)


@pytest.fixture(scope="module")
def run(short):
    path, sc = short
    net = sc.network(LAW)
    q0, v0 = sc.initial_state()
    return net, q0, v0, npc.simulate(net, q0, v0, **KW)


# ---------------------------------------------------------------------- 1. results files
@pytest.mark.slow
def test_save_load_round_trip_keeps_the_estimate_exactly(run, short, tmp_path):
    net, q0, v0, traj = run
    assert traj.xi is not None and traj.xi.shape == (traj.t.shape[0], 3, 6)  # theta_hat (T, N, p)
    cert = npc.certify(net, traj)
    f = io.save(tmp_path / "r.npz", {LAW: traj}, {LAW: cert}, scenario=short[1])
    back = io.load(f).trajectories[LAW]
    for k in io.TRAJECTORY_FIELDS:
        np.testing.assert_array_equal(np.asarray(getattr(back, k)), np.asarray(getattr(traj, k)), err_msg=k)
    assert back.monitors is None  # xi is read by name, not into the next positional field
    with np.load(f, allow_pickle=False) as z:  # plain arrays, by name
        np.testing.assert_array_equal(z[f"{LAW}/xi"], np.asarray(traj.xi))
    # the saved file reruns to the same estimate (the initial estimate comes from the law's model)
    again = io.load(f).rerun(LAW)
    np.testing.assert_allclose(np.asarray(again.xi), np.asarray(traj.xi), rtol=0, atol=1e-12)


def test_a_file_written_before_xi_was_saved_still_loads_with_xi_none(run, tmp_path):
    _, _, _, traj = run
    old = [k for k in io.TRAJECTORY_FIELDS if k != "xi"]  # the version-1 layout before issue 27
    arrays = {f"old/{k}": np.asarray(getattr(traj, k)) for k in old if getattr(traj, k) is not None}
    f = io.write_npz(tmp_path / "old.npz", {"kind": "trajectory", "trajectories": ["old"], "certificates": {}}, arrays)
    back = io.load(f).trajectories["old"]
    assert back.xi is None and back.monitors is None
    for k in old:
        np.testing.assert_array_equal(np.asarray(getattr(back, k)), np.asarray(getattr(traj, k)), err_msg=k)


# ---------------------------------------------------------------------- 2. tuning
@pytest.mark.slow
def test_gradient_in_Gamma_matches_central_differences(run):
    """The compiled ``value_and_grad`` rollout that ``tune`` steps with, against central differences."""
    from tuning.compiled import cost_and_grad

    net, q0, v0, _ = run
    q0, v0 = q0[None], v0[None]
    opts = dict(params=("Gamma", "K"), t_final=KW["t_final"], dt=KW["dt"], tau0=1.0)
    J, g = cost_and_grad(net, q0, v0, **opts)  # g: dJ/d log gain
    h = 1e-4
    for name in ("Gamma", "K"):
        c = float(getattr(net.controller, name))
        Jp = cost_and_grad(net.replace(**{name: c * np.exp(h)}), q0, v0, **opts)[0]
        Jm = cost_and_grad(net.replace(**{name: c * np.exp(-h)}), q0, v0, **opts)[0]
        central = (Jp - Jm) / (2 * h)
        assert abs(float(g[name])) > 1e-6
        np.testing.assert_allclose(float(g[name]), central, rtol=1e-6, err_msg=name)


@pytest.mark.slow
def test_robust_tuning_over_plant_mass_draws_with_the_law_on_the_nominal_model(run):
    import tuning
    from tuning.robust import scale_plant

    net, q0, v0, _ = run
    draws = np.array([[1.3, 1.45, 1.6], [1.6, 1.3, 1.45]])  # (D, N) plant mass scales
    res = tuning.tune(net, q0[None], v0[None], params=("Gamma", "K"), t_final=KW["t_final"], dt=KW["dt"], steps=2,
                      rollout=tuning.Rollout(tau0=1.0, refine=False), progress=False,
                      robust=tuning.Robust(draws=draws, risk="worst", apply_draw=scale_plant))
    assert np.isfinite(res.final_cost) and res.final_cost <= res.initial_cost and set(res.gains) == {"Gamma", "K"}
    # the worst draw's cost is the robust cost (risk "worst"): the per-draw nominal costs on each plant
    from tuning.compiled import cost_and_grad

    per_draw = [cost_and_grad(scale_plant(net, d), q0[None], v0[None], params=("Gamma", "K"), t_final=KW["t_final"],
                              dt=KW["dt"], tau0=1.0)[0] for d in draws]
    assert res.initial_cost == pytest.approx(max(per_draw), rel=1e-10)


# ---------------------------------------------------------------------- 3., 4. the scenario file: certify and sweep from the CLI
@pytest.mark.slow
def test_cli_certify_on_the_uncertain_ring(short, capsys):
    path, sc = short
    assert set(sc.laws) == {"slotine_li_sync", LAW} and [e.name for e in sc.effects] == ["ModelError"]
    main(["certify", str(path), "--law", LAW])
    out = capsys.readouterr().out
    assert "AdaptiveSlotineLiSync (S non-increasing): holds" in out and "certify: 1/1 certificates hold" in out
    assert "covers the model error" in out
    main(["certify", str(path), "--law", "slotine_li_sync"])
    out = capsys.readouterr().out
    assert "tracking error" in out and "the theorems do not cover" in out


@pytest.mark.slow
def test_sweep_rows_equal_per_sample_simulate_and_certify(short, tmp_path):
    """``netpbc sweep`` (:func:`netpbc.sweep`) on the example's ``[sweep.grid]``, ``Gamma`` x the
    plants' per-agent ``mass_scale``: each row is a ``simulate`` + ``certify`` of that gain on that
    plant (the storage with the parameter error, its certificate, the final error)."""
    path, sc = short
    main(["sweep", str(path), "--samples", "1", "--t-final", str(KW["t_final"]), "--out", str(tmp_path), "--quiet"])
    df = io.load(tmp_path / "sweep.parquet").sweep
    assert len(df) == 4
    assert set(zip(df["Gamma"], df["mass_scale[0]"])) == {(5.0, 1.3), (5.0, 1.6), (15.0, 1.3), (15.0, 1.6)}
    qd = np.asarray(sc.reference(np.full(2, KW["t_final"])))
    for _, row in df.iterrows():
        net = npc.effects.with_mass_scale(sc.network(LAW).replace(Gamma=row["Gamma"]),
                                          np.array([row[f"mass_scale[{i}]"] for i in range(3)]))
        q0, v0 = (np.array([[row[f"{x}[{i},{j}]"] for j in range(2)] for i in range(3)]) for x in ("q0", "v0"))
        tr = npc.simulate(net, q0, v0, **KW)
        cert = npc.certify(net, tr)
        S = np.asarray(tr.storage)  # the storage with the parameter error
        assert bool(row["certificate_holds"]) == bool(np.all(cert.holds)) is True
        np.testing.assert_allclose(row["storage_ratio"], S[-1] / S[0], rtol=1e-10)
        np.testing.assert_allclose(row["final_error"], np.abs(np.asarray(tr.q)[-1] - qd).max(), rtol=1e-10)
    assert np.ptp(df["storage_ratio"]) > 1e-3  # the rows differ
