"""netpbc.io: results as plain arrays + a JSON header (npz) and Parquet, round trips, the embedded
scenario reproducing the saved arrays, and no pickle anywhere (old pickled files refused)."""

import json
import pickle
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from netpbc import io
from netpbc.certify import certify
from netpbc.cli import main
from netpbc.scenario import load as load_scenario

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"


@pytest.fixture(scope="module")
def simulated(tmp_path_factory):
    """`netpbc simulate` of the paper's scenario (0.5 s, 3 samples, two laws) writing trajectory.npz."""
    d = tmp_path_factory.mktemp("io")
    sc = d / "s.toml"
    sc.write_text((EXAMPLES / "paper_section5.toml").read_text().replace("t_final = 10.0", "t_final = 0.5"))
    for law in ("artificial_spring", "slotine_li_sync"):
        assert main(["simulate", str(sc), "--law", law, "--samples", "3", "--out", str(d / law), "--quiet"]) == 0
    return d, sc


@pytest.mark.slow
def test_trajectory_file_is_plain_arrays_with_a_json_header(simulated):
    d, sc = simulated
    path = d / "artificial_spring" / "trajectory.npz"
    with np.load(path, allow_pickle=False) as z:  # numpy alone reads it, no pickle
        kinds = {z[k].dtype.kind for k in z.files}
        header = json.loads(str(z["__header__"]))
        q = z["artificial_spring/q"]
    assert kinds <= set("biufU")
    assert header["format"] == "netpbc-result" and header["version"] == 1 and header["netpbc_version"]
    assert header["scenario"]["text"] == sc.read_text()
    assert header["laws"]["artificial_spring"]["gains"] == {"Pi": 3.5, "K": 12.0, "K_zeta": 5.0, "zeta_d": 0.0}
    assert header["shapes"]["artificial_spring/q"] == [3, 51, 6, 1] == list(q.shape)
    assert header["units"]["q"] == ["m"] and header["units"]["storage"] == "J" and header["units"]["t"] == "s"
    assert header["simulation"] == {"t_final": 0.5, "dt": 0.001, "save_every": 10, "check_dt": "raise", "plant": "model"}


@pytest.mark.parametrize("law", ["artificial_spring", "slotine_li_sync"])
def test_round_trip_and_rerun_from_the_embedded_scenario(simulated, law):
    d, sc = simulated
    res = io.load(d / law / "trajectory.npz")
    assert res.kind == "trajectory" and list(res.trajectories) == [law]
    traj, cert = res.trajectory, res.certificates[law]
    # the embedded scenario reproduces the saved arrays: same computation, the same bits
    again = res.rerun()
    for f in ("t", "q", "v", "tau", "storage", "status"):
        np.testing.assert_array_equal(np.asarray(getattr(again, f)), np.asarray(getattr(traj, f)), err_msg=f)
    assert (traj.zeta is None) == (law == "slotine_li_sync")
    if traj.zeta is not None:
        np.testing.assert_array_equal(np.asarray(again.zeta), traj.zeta)
    # ... and the initial conditions are the scenario's seeded samples
    q0, v0 = load_scenario(sc).initial_state(num=3)
    np.testing.assert_array_equal(traj.q[:, 0], q0)
    np.testing.assert_array_equal(traj.v[:, 0], v0)
    # the certificate round-trips and equals a fresh one of the reloaded trajectory
    fresh = certify(res.network(), traj)
    assert cert.law == fresh.law and cert.guarantee == fresh.guarantee and cert.rtol == fresh.rtol
    for f in ("beta_paper", "beta_tight", "measured_rate", "max_violation", "holds"):
        np.testing.assert_array_equal(getattr(cert, f), getattr(fresh, f), err_msg=f)
    assert res.scenario.title == load_scenario(sc).title


def test_save_several_laws_with_settings_and_rerun(tmp_path):
    sc = load_scenario(EXAMPLES / "paper_section5.toml")
    q0, v0 = sc.initial_state(num=2)
    trajs = {law: sc.simulate(law, q0=q0, v0=v0, t_final=0.2, method="exact") for law in ("arcak", "backstepping_sync")}
    path = io.save(tmp_path / "r.npz", trajs, scenario=sc, simulation={"t_final": 0.2, "method": "exact"})
    res = io.load(path)
    assert set(res.trajectories) == set(trajs) and not res.certificates
    assert np.array_equal(res.arrays["t"], np.asarray(trajs["arcak"].t))
    for law, tr in trajs.items():
        np.testing.assert_array_equal(res.rerun(law).q, np.asarray(tr.q))
    with pytest.raises(ValueError, match="holds 2 trajectories"):
        res.trajectory
    with pytest.raises(ValueError, match="stepper objects"):
        io.save(tmp_path / "x.npz", trajs, scenario=sc, simulation={"stepper": object()})


def test_tuning_result_round_trip_without_pickle(tmp_path):
    from tuning import load
    from tuning import History, TuneResult

    sc = load_scenario(EXAMPLES / "paper_section5.toml")
    net = sc.network("artificial_spring")
    gains = {"Pi": np.array(4.25), "K": np.array([11.0, 12.5, 13.0, 9.0, 8.0, 10.0]), "K_zeta": np.array(5.5)}
    hist = History(np.arange(3), np.array([1.0, 0.7, 0.6]), np.array([0.3, 0.2, 0.1]), np.array([True, True, False]),
                   np.array([1.0, 1.0, 0.5]), {k: np.stack([np.asarray(v)] * 3) for k, v in gains.items()})
    res = TuneResult(network=net.replace(**gains), gains=gains, initial_gains={k: np.asarray(net.controller.gains[k])
                     for k in gains}, history=hist, initial_cost=1.0, final_cost=0.6, heldout_initial_cost=1.1,
                     heldout_final_cost=0.65, refinement=None, refinement_ok=None, tau0=2.5,
                     bounds={k: (np.array(0.1), np.array(np.inf)) for k in gains}, stop_reason="completed",
                     message="tuned", options={"objective": "storage", "dt": 2e-3})
    path = res.save(tmp_path / "tuning.npz", scenario=sc)
    with np.load(path, allow_pickle=False) as z:
        assert {z[k].dtype.kind for k in z.files} <= set("biufU")
    back = load(path)  # the network comes from the embedded scenario with the tuned gains
    for k, v in gains.items():
        np.testing.assert_array_equal(back.gains[k], v)
        np.testing.assert_array_equal(np.asarray(back.network.controller.gains[k]), np.broadcast_to(v, np.shape(
            np.asarray(res.network.controller.gains[k]))))
    assert back.options == res.options and back.tau0 == 2.5 and back.message == "tuned"
    assert np.array_equal(back.history.accepted, hist.accepted) and back.bounds["K"][1] == np.inf
    assert io.load(path).header["tuning"]["law"] == "artificial_spring"
    # without an embedded scenario the network must be given
    bare = res.save(tmp_path / "bare.npz")
    with pytest.raises(ValueError, match="embeds no scenario.*net="):
        load(bare)
    assert np.array_equal(load(bare, net=net).network.controller.gains["K"], net.replace(**gains).controller.gains["K"])


class _Boom:
    def __reduce__(self):  # unpickling this would run code
        return (Path("/nonexistent-netpbc-dir/pwned").mkdir, ())


def test_old_pickled_tuning_file_and_object_arrays_are_refused(tmp_path):
    from tuning import load

    old = tmp_path / "old.npz"
    np.savez(old, __meta__=np.array(json.dumps({"format": "netpbc-tuning-result", "version": 1})),
             network_pickle=np.frombuffer(pickle.dumps(_Boom()), dtype=np.uint8))
    with pytest.raises(io.ResultFormatError, match="pickled network.*no longer loads pickles.*Re-run"):
        load(old)
    obj = tmp_path / "obj.npz"
    np.savez(obj, __header__=np.array("{}"), x=np.array([_Boom()], dtype=object))
    with pytest.raises(io.ResultFormatError, match="pickled objects, which netpbc never loads"):
        io.load(obj)
    with pytest.raises(io.ResultFormatError, match="not a netpbc result"):
        io.load(_plain(tmp_path))
    with pytest.raises(FileNotFoundError, match="no such result file"):
        io.load(tmp_path / "missing.npz")


def _plain(tmp_path):
    p = tmp_path / "plain.npz"
    np.savez(p, a=np.zeros(3))
    return p


def test_sweep_parquet_round_trip_with_header(tmp_path):
    sc = load_scenario(EXAMPLES / "monte_carlo.toml")
    df = pd.DataFrame({"Pi": [1.0, 3.5], "q0[0,0]": [0.1, -0.2], "status": ["ok", "diverged"],
                       "settling_time": [1.5, np.inf], "certificate_holds": [True, False]})
    df.index.name = "sample"
    path = io.save_sweep(tmp_path / "sweep.parquet", df, scenario=sc)
    pd.testing.assert_frame_equal(pd.read_parquet(path), df)  # an ordinary Parquet file
    res = io.load(path)
    assert res.kind == "sweep"
    pd.testing.assert_frame_equal(res.sweep, df)
    assert res.scenario.title == sc.title and set(res.header["laws"]) == set(sc.laws)
    assert res.header["units"]["settling_time"] == "s"
    with pytest.raises(ValueError, match="no trajectory to rerun"):
        res.rerun()


def test_netpbc_rerun_command(simulated, tmp_path, capsys):
    import equinox as eqx

    d, sc = simulated
    path = d / "artificial_spring" / "trajectory.npz"
    assert main(["rerun", str(path)]) == 0
    out = capsys.readouterr().out
    assert "artificial_spring/q: max |rerun - saved| / max |saved| = 0" in out and "reproduced to rtol 1e-12" in out
    # an edited result is not reproduced by its scenario: exit status 1
    res = io.load(path)
    tr = res.trajectory
    edited = eqx.tree_at(lambda t: t.q, tr, np.asarray(tr.q) + np.where(np.arange(tr.q.shape[1]) == 20, 1e-6, 0)[:, None, None])
    bad = io.save(tmp_path / "edited.npz", {"artificial_spring": edited}, scenario=res.scenario)
    with pytest.raises(SystemExit) as exc:
        main(["rerun", str(bad), "--quiet"])
    assert exc.value.code == 1 and "NOT reproduced" in capsys.readouterr().out
    assert main(["rerun", str(path), "--law", "nope"]) == 2
    assert "--law 'nope'" in capsys.readouterr().err
