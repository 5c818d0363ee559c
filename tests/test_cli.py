"""The command line: `netpbc paper` writes the table and figures; errors are one line, exit 2."""

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from netpbc.cli import main

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"


@pytest.mark.slow
def test_paper_runs_all_four_laws_and_writes_figures(tmp_path, capsys):
    assert main(["paper", "--no-tune", "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    for name in ("Arcak", "Prop. 1", "Cor. 1", "Prop. 2"):
        assert name in out
    assert "FAIL" not in out
    for f in ("positions.png", "storage.png", "torques.png"):
        assert (tmp_path / f).stat().st_size > 10_000
    # the table's beta columns are the closed forms of docs/THEORY.md for the paper's gains
    row = next(line for line in out.splitlines() if line.startswith("| Prop. 1"))
    cells = [c.strip() for c in row.strip("|").split("|")]
    assert float(cells[3]) == pytest.approx(min(3.5**2, 12, 5**2) / max(3.5, 1, 5))  # 2.4
    assert float(cells[4]) == pytest.approx(2 * min(3.5, 12 / 1, 5))  # 7
    assert float(cells[1]) < 1e-10  # q_i(10) = q_d


@pytest.mark.slow
def test_simulate_writes_npz(tmp_path, capsys):
    sc = tmp_path / "s.toml"
    text = (EXAMPLES / "paper_section5.toml").read_text().replace("t_final = 10.0", "t_final = 1.0")
    sc.write_text(text)
    gif = tmp_path / "ring.gif"
    assert main(["simulate", str(sc), "--law", "backstepping_sync", "--out", str(tmp_path), "--quiet",
                 "--animate", str(gif)]) == 0
    data = np.load(tmp_path / "trajectory.npz")
    assert data["backstepping_sync/q"].shape == (101, 6, 1)
    assert data["t"][-1] == pytest.approx(1.0)
    assert "certificates hold" in capsys.readouterr().out
    assert (tmp_path / "torques.png").stat().st_size > 10_000
    from PIL import Image

    with Image.open(gif) as im:  # one frame per saved point (101 <= max_frames), and the agents move
        assert im.n_frames == 101
        first = np.asarray(im.convert("RGB"))
        im.seek(50)
        assert np.abs(np.asarray(im.convert("RGB")).astype(int) - first).sum() > 0


def test_bad_input_is_one_line_and_exit_2(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text((EXAMPLES / "paper_section5.toml").read_text().replace("num_agents = 6", "num_agentz = 6"))
    assert main(["certify", str(bad)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "num_agentz" in err[0] and "bad.toml:" in err[0]


def test_python_m_netpbc_help():
    r = subprocess.run([sys.executable, "-m", "netpbc", "--help"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0
    for sub in ("paper", "simulate", "certify"):
        assert sub in r.stdout


# ---------------------------------------------------------------------- flags and messages (issue 15)
REPO = Path(__file__).resolve().parent.parent
ENV = {**os.environ, "PYTHONPATH": str(REPO)}


@pytest.mark.parametrize("argv,flag,why", [
    (["simulate", "S", "--samples", "0"], "--samples", "an integer >= 1, got 0"),
    (["certify", "S", "--samples", "-3"], "--samples", "an integer >= 1, got -3"),
    (["simulate", "S", "--seed", "-1"], "--seed", "an integer >= 0, got -1"),
    (["tune", "S", "--steps", "0"], "--steps", "an integer >= 1, got 0"),
    (["tune", "S", "--dt", "-0.1"], "--dt", "a finite number > 0, got -0.1"),
    (["sweep", "S", "--t-final", "nan"], "--t-final", "a finite number > 0, got nan"),
    (["sweep", "S", "--chunk-size", "x"], "--chunk-size", "an integer >= 1, got 'x'"),
    (["paper", "--tune-steps", "0"], "--tune-steps", "an integer >= 1, got 0"),
    (["tune", "S", "--torque-limit", "-5"], "--torque-limit", "a finite number > 0, got -5"),
    (["tune", "S", "--torque-ratio", "0"], "--torque-ratio", "a finite number > 0, got 0"),
    (["paper", "--torque-limit", "inf"], "--torque-limit", "a finite number > 0, got inf"),
])
def test_bad_flags_are_argparse_errors_naming_the_flag(argv, flag, why, capsys):
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert err == f"netpbc {argv[0]}: error: argument {flag}: expected {why}"


def test_malformed_mjcf_is_one_line_with_mujocos_message(tmp_path, capsys):
    """MuJoCo's whole message (error, element, line) on one line, with both files named."""
    xml = (EXAMPLES / "two_link_arm.xml").read_text()
    k = xml.index("</worldbody>")
    (tmp_path / "two_link_arm.xml").write_text(xml[:k] + "<bogus>" + xml[k:])
    line = xml[:k].count("\n") + 1
    (tmp_path / "ring.toml").write_text((EXAMPLES / "mjcf_ring.toml").read_text())
    assert main(["certify", str(tmp_path / "ring.toml"), "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1
    assert "ring.toml:" in err[0] and str(tmp_path / "two_link_arm.xml") in err[0]
    assert "XML_ERROR_MISMATCHED_ELEMENT" in err[0] and f"Line number={line}" in err[0]
    assert f"line {line}: <bogus></worldbody>" in err[0]


def test_memory_refusal_is_one_line_exit_2(tmp_path, capsys, monkeypatch):
    """A run that cannot fit (here: NETPBC_MEMORY_LIMIT = 1k) exits with status 2 and one line, before it starts."""
    sc = tmp_path / "s.toml"
    sc.write_text((EXAMPLES / "paper_section5.toml").read_text())
    monkeypatch.setenv("NETPBC_MEMORY_LIMIT", "1k")
    assert main(["simulate", str(sc), "--law", "arcak", "--out", str(tmp_path), "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("netpbc simulate: error: this run needs at least ")
    assert not (tmp_path / "trajectory.npz").exists()


def _imported(argv):
    """Modules imported by ``python -m netpbc ARGV`` (``-X importtime``) and the exit status."""
    r = subprocess.run([sys.executable, "-X", "importtime", "-m", "netpbc", *argv], capture_output=True, text=True,
                       timeout=120, env=ENV)
    mods = {line.split("|")[-1].strip() for line in r.stderr.splitlines() if line.startswith("import time:")}
    return mods, r


@pytest.mark.parametrize("sub", [None, "paper", "simulate", "certify", "tune", "sweep"])
def test_help_imports_no_jax(sub):
    """`netpbc --help` and every subcommand's --help answer without importing JAX (benchmarks/cli_startup.py
    times them)."""
    mods, r = _imported(([sub] if sub else []) + ["--help"])
    assert r.returncode == 0, r.stderr[-2000:]
    assert "usage: netpbc" in r.stdout
    assert "netpbc.cli" in mods and "numpy" in mods
    assert not {m for m in mods if m.split(".")[0] in ("jax", "jaxlib", "mujoco", "equinox", "matplotlib")}


def test_lazy_start_then_subcommand(tmp_path):
    """After the lazy start a subcommand imports the library (JAX, the laws): here it loads the paper's
    scenario and refuses, in one line with exit 2, a run over the memory limit, before compiling anything."""
    r = subprocess.run([sys.executable, "-m", "netpbc", "simulate", str(EXAMPLES / "paper_section5.toml"), "--law",
                        "arcak", "--out", str(tmp_path)], capture_output=True, text=True, timeout=300,
                       env={**ENV, "NETPBC_MEMORY_LIMIT": "1k"})
    assert r.returncode == 2, r.stderr[-2000:]
    err = r.stderr.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("netpbc simulate: error: this run needs at least ")
    assert "(NETPBC_MEMORY_LIMIT)" in err[0]


# ---------------------------------------------------------------------- errors before JAX (issue 26, item 2)
HEAVY = ("jax", "jaxlib", "equinox", "mujoco", "matplotlib")


def _bad_file(tmp_path, case):
    """A scenario file broken in one way, and the message its error must contain."""
    text = (EXAMPLES / "paper_section5.toml").read_text()
    p = tmp_path / "bad.toml"
    if case == "missing":
        return p, "bad.toml: scenario file not found"
    edits = {
        "syntax": (text + "\n[broken\n", "bad.toml: TOML syntax error"),
        "unknown key": (text.replace("num_agents = 6", "num_agentz = 6"), "'graph.num_agentz': unknown key"),
        "wrong type": (text.replace("Pi = 3.5", 'Pi = "3.5"', 1), "expected a number or a (nested) list of numbers, got '3.5'"),
        "unknown law": (text.replace("[laws.arcak]", "[laws.arcakk]"), "'laws.arcakk': expected a law in ["),
        "bad class path": (text.replace("[laws.arcak]", '[laws.arcak]\nclass = "not a path"'), "'laws.arcak.class': expected \"module:Class\""),
        "bad dt": (text.replace("dt = 1e-3", "dt = 0.0"), "'simulation.dt': must be > 0 (s), got 0.0"),
        "unknown effect key": (text + "\n[effects.delay]\nsecond = 0.1\n", "'effects.delay.second': unknown key 'second'; Delay takes"),
    }
    body, says = edits[case]
    p.write_text(body)
    return p, says


@pytest.mark.parametrize("case", ["missing", "syntax", "unknown key", "wrong type", "unknown law", "bad class path",
                                  "bad dt", "unknown effect key"])
def test_bad_scenario_exits_2_before_importing_jax(tmp_path, case):
    """A bad file answers with its one-line message and status 2 without importing JAX (the `-X importtime`
    log lists every module imported; benchmarks/cli_startup.py times it)."""
    p, says = _bad_file(tmp_path, case)
    mods, r = _imported(["certify", str(p), "--out", str(tmp_path / "out")])
    assert r.returncode == 2, r.stderr[-2000:]
    err = [line for line in r.stderr.splitlines() if not line.startswith("import time:")]
    assert len(err) == 1 and err[0].startswith("netpbc certify: error: ") and says in err[0], err
    assert "netpbc.scenario_check" in mods
    assert not {m for m in mods if m.split(".")[0] in HEAVY}


@pytest.mark.parametrize("argv,says", [
    (["simulate", str(EXAMPLES / "paper_section5.toml"), "--law", "nope"],
     "--law 'nope': SC has no such law; it has ['arcak', 'artificial_spring', 'slotine_li_sync', 'backstepping_sync']"),
    (["rerun", "no_such_result.npz"], "no_such_result.npz: no such result file"),
    (["tune", str(EXAMPLES / "paper_section5.toml"), "--out", "OUT/sub"], "--out OUT/sub: cannot create the output directory"),
])
def test_bad_flags_and_paths_exit_2_before_importing_jax(tmp_path, argv, says):
    (tmp_path / "file").write_text("")  # --out under a file cannot be created
    argv = [a.replace("OUT", str(tmp_path / "file")) for a in argv]
    says = says.replace("SC", argv[1]).replace("OUT", str(tmp_path / "file"))
    mods, r = _imported(argv)
    assert r.returncode == 2, r.stderr[-2000:]
    err = [line for line in r.stderr.splitlines() if not line.startswith("import time:")]
    assert len(err) == 1 and says in err[0], err
    assert not {m for m in mods if m.split(".")[0] in HEAVY}


# ---------------------------------------------------------------------- a user's law from the command line (item 7)
@pytest.mark.slow
def test_user_law_through_netpbc_simulate_and_the_cache_flag(tmp_path):
    """`netpbc simulate` runs a law defined in a module beside the scenario file (not on PYTHONPATH):
    the trajectory equals the one of the network built in Python. The run fills the compilation cache
    ($NETPBC_CACHE_DIR); `netpbc certify --no-compilation-cache` writes nothing to its cache."""
    from test_scenario import USER_Q0, USER_V0, python_built_user_network, user_law_files

    from netpbc.compile_cache import cache_entries

    p, module = user_law_files(tmp_path)
    out = tmp_path / "out"
    env = {**ENV, "NETPBC_CACHE_DIR": str(tmp_path / "cache")}
    r = subprocess.run([sys.executable, "-m", "netpbc", "simulate", str(p), "--out", str(out), "--quiet"],
                       capture_output=True, text=True, timeout=600, env=env, cwd=tmp_path.parent)
    assert r.returncode == 0, r.stderr[-3000:]
    assert "certificates hold" in r.stdout
    data = np.load(out / "trajectory.npz")
    import netpbc as npc

    want = npc.simulate(python_built_user_network(tmp_path, module), USER_Q0, USER_V0, t_final=0.2, dt=1e-3, save_every=20)
    np.testing.assert_array_equal(data["mine/q"], np.asarray(want.q))
    np.testing.assert_array_equal(data["mine/tau"], np.asarray(want.tau))
    assert cache_entries(tmp_path / "cache") > 0
    env["NETPBC_CACHE_DIR"] = str(tmp_path / "cache2")
    r = subprocess.run([sys.executable, "-m", "netpbc", "certify", str(p), "--no-compilation-cache"],
                       capture_output=True, text=True, timeout=600, env=env, cwd=tmp_path.parent)
    assert r.returncode == 0, r.stderr[-3000:]
    assert "certify: 1/1 certificates hold" in r.stdout
    assert cache_entries(tmp_path / "cache2") == 0
