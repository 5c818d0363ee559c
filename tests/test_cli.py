"""The command line: `netpbc paper` writes the table and figures; errors are one line, exit 2."""

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from netpbc.cli import main

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"


def test_paper_runs_all_four_laws_and_writes_figures(tmp_path, capsys):
    assert main(["paper", "--no-tune", "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    for name in ("Arcak", "Prop. 1", "Cor. 1", "Prop. 2"):
        assert name in out
    assert "FAIL" not in out
    for f in ("positions.png", "storage.png"):
        assert (tmp_path / f).stat().st_size > 10_000
    # the table's beta columns are the closed forms of docs/THEORY.md for the paper's gains
    row = next(line for line in out.splitlines() if line.startswith("| Prop. 1"))
    cells = [c.strip() for c in row.strip("|").split("|")]
    assert float(cells[3]) == pytest.approx(min(3.5**2, 12, 5**2) / max(3.5, 1, 5))  # 2.4
    assert float(cells[4]) == pytest.approx(2 * min(3.5, 12 / 1, 5))  # 7
    assert float(cells[1]) < 1e-10  # q_i(10) = q_d


def test_simulate_writes_npz(tmp_path, capsys):
    sc = tmp_path / "s.toml"
    text = (EXAMPLES / "paper_section5.toml").read_text().replace("t_final = 10.0", "t_final = 1.0")
    sc.write_text(text)
    assert main(["simulate", str(sc), "--law", "backstepping_sync", "--out", str(tmp_path), "--quiet"]) == 0
    data = np.load(tmp_path / "trajectory.npz")
    assert data["backstepping_sync/q"].shape == (101, 6, 1)
    assert data["t"][-1] == pytest.approx(1.0)
    assert "certificates hold" in capsys.readouterr().out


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
