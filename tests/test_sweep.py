"""Monte Carlo sweeps (issue 5): sample sets, metrics equal to simulate + certify, chunking and
executor invariance, divergent rows, resumable output (a killed process, a killed Dask worker),
the CLI and the package exports.

Kept light (2-core machine): short horizons, a handful of samples, shapes shared between tests
so that compiled rollouts are reused, and one real Dask LocalCluster for the module.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import threading
import time

import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd
import pytest

import netpbc as npc
from netpbc import sampling
from netpbc.sweeps import DEFAULT_METRICS, Metric

T, DT = 1.0, 1e-2  # 100 RK4 steps: every test below shares this horizon
RTOL = 1e-12


def ring_net(N=6, **gains):
    law = npc.controllers.ArtificialSpring(**gains)
    return npc.Network(npc.Graph.ring(N), npc.models.PointMass(1.0), law, 0.36)


NET = ring_net()


def ics(num=8, seed=0, net=NET):
    return sampling.initial_conditions(net, num=num, q_range=(-1, 1), v_range=(-0.5, 0.5), seed=seed)


def assert_same_table(a: pd.DataFrame, b: pd.DataFrame, rtol=RTOL):
    pd.testing.assert_frame_equal(a, b, check_exact=False, rtol=rtol, atol=1e-15)


def reference_metrics(net, traj, cert, rtol=1e-6):
    """The sweep's metrics recomputed from a saved trajectory (save_every=1) and its certificate."""
    t = np.asarray(traj.t)
    qd = np.asarray(net.reference.derivatives(jnp.asarray(0.0), net.dim)[0])  # constant reference
    err = np.abs(np.asarray(traj.q) - qd).reshape(traj.q.shape[0], t.size, -1).max(-1)  # (B, T)
    outside = err > 0.02 * err[:, :1]
    last = np.where(outside.any(1), t.size - 1 - np.argmax(outside[:, ::-1], axis=1), -1)
    settle = np.where(last == t.size - 1, np.inf, t[np.minimum(last + 1, t.size - 1)] - t[0])
    settle = np.where(last == -1, 0.0, settle)
    tau = np.asarray(traj.tau).reshape(traj.tau.shape[0], t.size, -1)
    S = np.asarray(traj.storage)
    rel = S / S[:, :1]
    with np.errstate(divide="ignore"):
        r = np.where((rel[:, 1:] > rtol), -np.log(rel[:, 1:]) / (t[1:] - t[0]), np.inf)
    return {
        "final_error": err[:, -1],
        "settling_time": settle,
        "peak_torque": np.abs(tau).max((1, 2)),
        "effort": np.trapezoid((tau**2).sum(-1), t, axis=1),
        "storage_ratio": S[:, -1] / S[:, 0],
        "measured_rate": cert.measured_rate,
        "beta_paper": cert.beta_paper,
        "beta_tight": cert.beta_tight,
        "lambda_max_M": cert.lambda_max_M,
        "min_decay_rate": r.min(1),
        "rate_residual": cert.rate_residual,
        "certificate_holds": cert.holds,
    }


def check_against_reference(row_block: pd.DataFrame, ref: dict):
    for name, want in ref.items():
        got = row_block[name].to_numpy()
        if name == "certificate_holds":
            np.testing.assert_array_equal(got, np.asarray(want, bool), err_msg=name)
        elif name == "rate_residual":  # a round-off-sized number: same scale, both far below rate_rtol
            assert np.all(got < 1e-12) and np.all(np.asarray(want) < 1e-12), name
        else:
            tol = 1e-10 if name == "measured_rate" else 1e-11
            np.testing.assert_allclose(got, want, rtol=tol, atol=0, err_msg=name)


# ---------------------------------------------------------------------- sample sets
def test_sampling_constructors_and_combinators():
    s = ics(5, seed=3)
    assert len(s) == 5 and s.names == ("q0", "v0") and s.sample_shape("q0") == (6, 1)
    rng = np.random.default_rng(3)  # the Scenario.initial_state convention: q0 then v0
    np.testing.assert_array_equal(s.values["q0"], rng.uniform(-1, 1, (5, 6, 1)))
    np.testing.assert_array_equal(s.values["v0"], rng.uniform(-0.5, 0.5, (5, 6, 1)))
    np.testing.assert_array_equal(ics(5, seed=3).values["q0"], s.values["q0"])

    g = sampling.grid(Pi=[1, 2, 4], K=[5, 10])
    assert len(g) == 6
    np.testing.assert_array_equal(g.values["Pi"], [1, 1, 2, 2, 4, 4])  # first keyword slowest
    np.testing.assert_array_equal(g.values["K"], [5, 10, 5, 10, 5, 10])
    p = sampling.product(g, s)
    assert len(p) == 30 and p.names == ("Pi", "K", "q0", "v0")
    np.testing.assert_array_equal(p.values["Pi"][:5], 1.0)
    np.testing.assert_array_equal(p.values["q0"][5:10], s.values["q0"])
    j = sampling.join(sampling.from_arrays(K=np.arange(1.0, 6.0)), s)
    assert len(j) == 5 and j.names == ("K", "q0", "v0")
    c = sampling.concat(s, ics(2, seed=9))
    assert len(c) == 7 and c[5:].values["q0"].shape == (2, 6, 1)
    u = sampling.uniform(4, seed=1, shape=(6,), mass=(0.5, 2.0))
    assert u.sample_shape("mass") == (6,) and np.all((u.values["mass"] >= 0.5) & (u.values["mass"] <= 2.0))
    cols = p.to_frame().columns
    assert list(cols[:3]) == ["Pi", "K", "q0[0,0]"] and len(cols) == 2 + 12
    assert jax.tree_util.tree_leaves(s)[0] is s.values["q0"]

    with pytest.raises(ValueError, match="appears in sample sets"):
        sampling.product(s, s)
    with pytest.raises(ValueError, match="equal length"):
        sampling.join(s, sampling.from_arrays(K=[1.0, 2.0]))
    with pytest.raises(ValueError, match="must be a list"):
        sampling.grid(K=5.0)
    with pytest.raises(ValueError, match="non-finite"):
        sampling.from_arrays(K=[1.0, np.nan])
    with pytest.raises(ValueError, match="disagree on the number of samples"):
        sampling.from_arrays(K=[1.0, 2.0], Pi=[1.0])
    with pytest.raises(ValueError, match="num must be a positive integer"):
        sampling.initial_conditions(NET, num=0)


def test_sweep_refuses_bad_samples_before_running():
    with pytest.raises(ValueError, match="'Kp' is neither"):
        npc.sweep(NET, sampling.product(sampling.grid(Kp=[1.0]), ics(2)), t_final=T, dt=DT, progress=False)
    with pytest.raises(ValueError, match="must be positive"):
        npc.sweep(NET, sampling.product(sampling.grid(K=[1.0, -2.0]), ics(2)), t_final=T, dt=DT, progress=False)
    with pytest.raises(ValueError, match="no initial positions q0"):
        npc.sweep(NET, sampling.grid(K=[1.0]), t_final=T, dt=DT, progress=False)
    with pytest.raises(ValueError, match=r"per-sample shape \(4, 1\)"):
        npc.sweep(NET, ics(2, net=ring_net(4)), t_final=T, dt=DT, progress=False)
    with pytest.raises(ValueError, match="whole number of steps"):
        npc.sweep(NET, ics(2), t_final=1.0, dt=0.3, progress=False)
    with pytest.raises(ValueError, match="unknown metric"):
        npc.sweep(NET, ics(2), t_final=T, dt=DT, metrics=["settle"], progress=False)
    with pytest.raises(ValueError, match="pass a Client"):
        class LocalCluster:  # noqa: D401 (a stand-in with the name a user might pass by mistake)
            pass

        npc.sweep(NET, ics(2), t_final=T, dt=DT, executor=LocalCluster(), progress=False)


# ---------------------------------------------------------------------- metrics = simulate + certify
@pytest.fixture(scope="module")
def traj8():
    s = ics(8)
    return s, npc.simulate(NET, s.values["q0"], s.values["v0"], t_final=T, dt=DT, save_every=1, check_dt="off")


@pytest.mark.slow
def test_sweep_metrics_equal_simulate_and_certify(traj8):
    s, traj = traj8
    df = npc.sweep(NET, s, t_final=T, dt=DT, progress=False)
    assert list(df.columns[:12]) == [f"{k}[{i},0]" for k in ("q0", "v0") for i in range(6)]
    assert list(df.columns[12:]) == ["status", "failure_time", *DEFAULT_METRICS]
    assert df.index.name == "sample" and len(df) == 8 and (df.status == "ok").all()
    np.testing.assert_array_equal(df["q0[2,0]"], s.values["q0"][:, 2, 0])
    cert = npc.certify(NET, traj)
    check_against_reference(df, reference_metrics(NET, traj, cert))
    assert df.certificate_holds.all() and np.isinf(df.failure_time).all()


@pytest.mark.slow
def test_per_sample_gains_and_masses_match_simulate_on_two_link_arms():
    """Gains and per-agent model parameters vary per sample (vmapped network leaves); the arm's
    configuration-dependent M exercises the running lambda_max(M) of the certified rate."""
    net = npc.Network(npc.Graph.ring(3), npc.models.TwoLinkArm(), npc.controllers.BacksteppingSync(Pi=2.0, K=10.0), 0.3)
    rng = np.random.default_rng(5)
    S = 5
    s = sampling.join(
        sampling.from_arrays(K=rng.uniform(6.0, 14.0, S)),
        sampling.model_params(m2=rng.uniform(0.6, 1.4, (S, 3))),
        sampling.initial_conditions(net, num=S, q_range=(-0.4, 0.8), v_range=(-0.3, 0.3), seed=2),
    )
    # the certificate's JVP columns (tested above on the same code path) are left out: they double
    # the compilation time of this vmapped two-link-arm rollout
    cols = [m for m in DEFAULT_METRICS if m not in ("min_decay_rate", "rate_residual", "certificate_holds")]
    df = npc.sweep(net, s, t_final=T, dt=DT, metrics=cols, progress=False)
    assert (df.status == "ok").all()
    assert list(df.columns[:4]) == ["K", "m2[0]", "m2[1]", "m2[2]"] and list(df.columns[-len(cols):]) == cols
    for i in range(S):
        net_i = net.replace(K=s.values["K"][i], model=npc.models.TwoLinkArm(m2=s.values["m2"][i]))
        traj = npc.simulate(net_i, s.values["q0"][i:i + 1], s.values["v0"][i:i + 1], t_final=T, dt=DT, check_dt="off")
        ref = reference_metrics(net_i, traj, npc.certify(net_i, traj))
        check_against_reference(df.iloc[i:i + 1], {k: v for k, v in ref.items() if k in cols})
    assert df.lambda_max_M.nunique() == S  # per sample, from its own trajectory


def test_custom_metric(traj8):
    mean_err = Metric("mean_error", init=lambda o: jnp.zeros_like(o.error), update=lambda c, o: c + o.error,
                      finalize=lambda c, o: c / (o.k + 1))
    s, traj = traj8
    df = npc.sweep(NET, s, t_final=T, dt=DT, metrics=["final_error", mean_err], progress=False)
    assert list(df.columns[-3:]) == ["failure_time", "final_error", "mean_error"]
    err = np.abs(np.asarray(traj.q) - 0.36).max((2, 3))
    np.testing.assert_allclose(df.mean_error, err.mean(1), rtol=1e-12)
    np.testing.assert_allclose(df.final_error, err[:, -1], rtol=1e-12)


# ---------------------------------------------------------------------- same answer in any chunking
def test_same_table_in_any_chunking_and_thread_count():
    s = ics(8)
    ref = npc.sweep(NET, s, t_final=T, dt=DT, progress=False)  # one chunk, split over the cores
    for chunk_size, workers in ((8, 1), (4, 1)):  # other chunk boundaries, other jitted widths
        df = npc.sweep(NET, s, t_final=T, dt=DT, chunk_size=chunk_size, num_workers=workers, progress=False)
        assert_same_table(df, ref)


def test_divergent_samples_are_rows_not_crashes():
    s = ics(8)
    grid = sampling.grid(K=[12.0, 1e5])  # K = 1e5 with dt = 0.01 is far outside RK4's region
    with pytest.raises(ValueError, match="stability region"):
        npc.simulate(NET.replace(K=1e5), s.values["q0"], s.values["v0"], t_final=T, dt=DT)
    df = npc.sweep(NET, sampling.product(grid, s), t_final=T, dt=DT, chunk_size=8, num_workers=1, progress=False)
    bad, good = df[df.K == 1e5], df[df.K == 12.0]
    assert set(bad.status) <= {"diverged", "nonfinite"} and len(bad) == 8
    assert (bad.failure_time < T).all() and bad.final_error.isna().all() and not bad.certificate_holds.any()
    alone = npc.sweep(NET, s, t_final=T, dt=DT, progress=False)
    assert_same_table(good.drop(columns="K").reset_index(drop=True), alone.reset_index(drop=True))


# ---------------------------------------------------------------------- nothing lost
def test_out_dir_reuses_finished_chunks_and_refuses_another_problem(tmp_path):
    s = ics(8)
    out = tmp_path / "sweep"
    first = npc.sweep(NET, s, t_final=T, dt=DT, chunk_size=4, num_workers=1, out=out, progress=False)
    files = sorted((out / "chunks").glob("chunk-*.parquet"))
    assert [f.name for f in files] == ["chunk-000000.parquet", "chunk-000001.parquet"]
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["problem_hash"] == first.attrs["problem_hash"] and manifest["num_chunks"] == 2
    assert pd.read_parquet(files[1]).index[0] == 4
    mtime = files[0].stat().st_mtime_ns
    files[1].unlink()
    (out / "chunks" / ".chunk-000001.parquet.dead.tmp").write_bytes(b"partial")  # left by a killed writer
    again = npc.sweep(NET, s, t_final=T, dt=DT, chunk_size=4, num_workers=1, out=out, progress=False)
    assert again.attrs["chunks_reused"] == 1 and again.attrs["chunks_computed"] == 1
    assert files[0].stat().st_mtime_ns == mtime and not list((out / "chunks").glob("*.tmp"))
    pd.testing.assert_frame_equal(again, first)
    third = npc.sweep(NET, s, t_final=T, dt=DT, chunk_size=4, num_workers=1, out=out, progress=False)
    assert third.attrs["chunks_computed"] == 0
    pd.testing.assert_frame_equal(third, first)
    for kwargs in ({"t_final": 2 * T}, {"chunk_size": 2}):
        opts = dict(t_final=T, dt=DT, chunk_size=4) | kwargs
        with pytest.raises(ValueError, match="holds a different sweep"):
            npc.sweep(NET, s, out=out, progress=False, **opts)
    with pytest.raises(ValueError, match="holds a different sweep"):
        npc.sweep(NET.replace(K=13.0), s, t_final=T, dt=DT, chunk_size=4, out=out, progress=False)
    with pytest.raises(ValueError, match="holds a different sweep"):
        npc.sweep(NET, ics(8, seed=1), t_final=T, dt=DT, chunk_size=4, out=out, progress=False)


KILL_SCRIPT = """
import sys, jax
jax.config.update("jax_enable_x64", True)
import netpbc as npc
from netpbc import sampling
net = npc.Network(npc.Graph.ring(6), npc.models.PointMass(1.0), npc.controllers.ArtificialSpring(), 0.36)
s = sampling.initial_conditions(net, num={num}, q_range=(-1, 1), v_range=(-0.5, 0.5), seed=4)
print("start", flush=True)
npc.sweep(net, s, t_final={T}, dt={DT}, chunk_size=8, num_workers=1, out=sys.argv[1], progress=False)
print("finished", flush=True)
"""


@pytest.mark.slow
def test_killed_process_resumes_to_the_uninterrupted_table(tmp_path):
    num = 400  # 50 chunks: the process is killed right after its first chunk is on disk
    script = tmp_path / "run.py"
    script.write_text(textwrap.dedent(KILL_SCRIPT.format(num=num, T=T, DT=DT)))
    out = tmp_path / "out"
    proc = subprocess.Popen([sys.executable, str(script), str(out)], stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    deadline = time.time() + 90
    try:
        while not list((out / "chunks").glob("chunk-*.parquet")):
            assert proc.poll() is None, proc.stdout.read().decode()
            assert time.time() < deadline, "the sweep subprocess wrote no chunk in 90 s"
            time.sleep(0.01)
        proc.send_signal(signal.SIGKILL)
    finally:
        proc.wait(timeout=30)
    done = len(list((out / "chunks").glob("chunk-*.parquet")))
    assert 1 <= done < num // 8, done
    s = sampling.initial_conditions(NET, num=num, q_range=(-1, 1), v_range=(-0.5, 0.5), seed=4)
    resumed = npc.sweep(NET, s, t_final=T, dt=DT, chunk_size=8, num_workers=1, out=out, progress=False)
    assert resumed.attrs["chunks_reused"] == done and resumed.attrs["chunks_computed"] == num // 8 - done
    whole = npc.sweep(NET, s, t_final=T, dt=DT, chunk_size=8, num_workers=1, progress=False)
    pd.testing.assert_frame_equal(resumed, whole)


# ---------------------------------------------------------------------- Dask
@pytest.fixture(scope="module")
def dask_client():
    distributed = pytest.importorskip("distributed")
    cluster = distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None)
    client = distributed.Client(cluster)
    yield client
    client.close()
    cluster.close()


SCENARIO = """
title = "sweep test"
[graph]
kind = "ring"
num_agents = 6
[model]
kind = "point_mass"
mass = 1.0
[reference]
kind = "constant"
value = 0.36
[law]
kind = "artificial_spring"
[simulation]
t_final = 10.0
dt = 1e-3
[initial]
seed = 3
q_range = [-1.0, 1.0]
v_range = [-0.5, 0.5]
[sweep]
samples = 8
t_final = {T}
dt = {DT}
chunk_size = 8
"""


@pytest.mark.slow
def test_dask_cluster_same_table_and_a_killed_worker_is_retried(dask_client, tmp_path):
    """One real LocalCluster (2 worker processes). A worker killed while it holds a chunk (its
    first task also compiles, so it is busy for seconds) costs nothing but time: the chunk is
    rescheduled and the table is complete and equal to this process's. Also the CLI's --scheduler."""
    s = ics(32, seed=7)
    got: dict = {}

    def run():
        got["df"] = npc.sweep(NET, s, t_final=T, dt=DT, chunk_size=4, executor=dask_client, out=tmp_path / "dask",
                              progress=False)

    pids = dask_client.run(os.getpid)
    runner = threading.Thread(target=run)
    runner.start()
    deadline = time.time() + 60
    while True:  # a worker holding one of our chunks
        busy = [w for w, keys in dask_client.processing().items() if any(str(k).startswith("netpbc-sweep") for k in keys)]
        if busy or time.time() > deadline:
            break
        time.sleep(0.01)
    assert busy, "no chunk reached a worker"
    os.kill(pids[busy[0]], signal.SIGKILL)
    runner.join(timeout=120)
    assert "df" in got, "the sweep did not finish after a worker was killed"
    df = got["df"]
    assert len(df) == 32 and (df.status == "ok").all()
    assert len(list((tmp_path / "dask" / "chunks").glob("chunk-*.parquet"))) == 8
    local = npc.sweep(NET, s, t_final=T, dt=DT, chunk_size=4, num_workers=1, progress=False)
    assert_same_table(df, local)  # (same compiled width here as on the workers)
    assert_same_table(npc.sweep(NET, s[:8], t_final=T, dt=DT, chunk_size=4, executor=dask_client, progress=False),
                      npc.sweep(NET, s[:8], t_final=T, dt=DT, progress=False))  # chunks of 4 there, one of 8 here

    scen = tmp_path / "s.toml"
    scen.write_text(SCENARIO.format(T=T, DT=DT))
    from netpbc.cli import main

    addr = dask_client.scheduler.address
    assert main(["sweep", str(scen), "--scheduler", addr, "--chunk-size", "4", "--out", str(tmp_path / "cli"), "--quiet"]) == 0
    table = pd.read_parquet(tmp_path / "cli" / "sweep.parquet")
    assert len(table) == 8 and (table.status == "ok").all()


# ---------------------------------------------------------------------- CLI and exports
def test_cli_sweep_writes_table_and_figure_and_resumes(tmp_path, capsys):
    from netpbc.cli import main

    scen = tmp_path / "s.toml"
    scen.write_text(SCENARIO.format(T=T, DT=DT) + "[sweep.grid]\nK = [12.0, 1e5]\n")
    out = tmp_path / "out"
    assert main(["sweep", str(scen), "--out", str(out), "--samples", "4", "--quiet"]) == 0
    line = capsys.readouterr().out.strip().splitlines()[-1]
    assert line.startswith("sweep: 8 samples x 1 law(s) on this machine: artificial_spring 4/8 ok, certificate holds for 4")
    for name in ("sweep.parquet", "sweep.csv", "sweep.png", "artificial_spring/manifest.json"):
        assert (out / name).stat().st_size > 0, name
    table = pd.read_parquet(out / "sweep.parquet")
    assert len(table) == 8 and table.status.astype(str).tolist() == ["ok"] * 4 + ["diverged"] * 4
    assert list(table.columns[:2]) == ["law", "K"] and (table.law == "artificial_spring").all()
    csv = pd.read_csv(out / "sweep.csv", index_col="sample")
    np.testing.assert_allclose(csv.effort, table.effort, rtol=1e-12)
    from netpbc.scenario import load

    sc = load(scen)
    q0, _ = sc.initial_state(num=4, seed=3)
    np.testing.assert_allclose(table["q0[0,0]"].to_numpy()[:4], q0[:, 0, 0])  # the scenario's sampler
    assert main(["sweep", str(scen), "--out", str(out), "--samples", "4"]) == 0
    assert "chunks computed 0, reused 1" in capsys.readouterr().out
    bad = tmp_path / "bad.toml"
    bad.write_text(SCENARIO.format(T=T, DT=DT).replace("chunk_size = 8", "chunks = 8"))
    assert main(["sweep", str(bad), "--out", str(tmp_path / "bad")]) == 2
    assert "sweep.chunks" in capsys.readouterr().err


def test_package_exports():
    assert callable(npc.sweep) and npc.sweep.__module__ == "netpbc.sweeps.api"
    assert npc.sampling.grid is sampling.grid and npc.sampling.product is sampling.product
    assert npc.sampling.initial_conditions is sampling.initial_conditions
    assert "sweep" in npc.__all__ and "sampling" in npc.__all__
    # importing netpbc configured nothing: the tests' conftest is what enabled float64
    assert "xla_force_host_platform_device_count" not in os.environ.get("XLA_FLAGS", "")


@pytest.mark.slow
def test_dask_and_networkx_are_not_core_dependencies(tmp_path, capsys, monkeypatch):
    """Dask is the extra ``netpbc[dask]`` and networkx is for the tests: importing every module
    of netpbc and tuning imports neither, and ``--scheduler`` without Dask names the extra."""
    import pkgutil

    import tuning

    code = ("import importlib, pkgutil, sys, netpbc, tuning\n"
            "for pkg in (netpbc, tuning):\n"
            "    for m in pkgutil.walk_packages(pkg.__path__, pkg.__name__ + '.'):\n"
            "        if m.name.rpartition('.')[2] not in ('__main__', '_procworker'):\n"
            "            importlib.import_module(m.name)\n"
            "print(sorted(m for m in ('dask', 'distributed', 'networkx') if m in sys.modules))\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300,
                       env=dict(os.environ, PYTHONPATH=os.pathsep.join([os.path.dirname(os.path.dirname(npc.__file__)),
                                                                        os.environ.get("PYTHONPATH", "")])))
    assert r.returncode == 0, r.stderr[-2000:]
    assert r.stdout.strip().splitlines()[-1] == "[]"
    assert len(list(pkgutil.walk_packages(tuning.__path__))) > 3  # the walk saw the modules

    from netpbc.cli import main

    monkeypatch.setitem(sys.modules, "distributed", None)  # `from distributed import ...` raises ImportError
    scen = tmp_path / "s.toml"
    scen.write_text(SCENARIO.format(T=T, DT=DT))
    assert main(["sweep", str(scen), "--scheduler", "tcp://127.0.0.1:8786", "--out", str(tmp_path / "o"), "--quiet"]) == 2
    assert "pip install 'netpbc[dask]'" in capsys.readouterr().err
