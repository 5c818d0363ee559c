"""Scenario files: the paper example loads into the paper's parameters; bad files name key and line."""

from pathlib import Path

import numpy as np
import pytest

import netpbc as npc
from netpbc.scenario import ScenarioError, load, replace_law_gains

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"

BASE = """\
title = "t"
[graph]
kind = "ring"
num_agents = 4
[model]
kind = "point_mass"
mass = 1.0
[reference]
kind = "constant"
value = 0.5
[law]
kind = "backstepping_sync"
Pi = 2.0
Delta = 1.0
K = 5.0
[simulation]
t_final = 1.0
dt = 0.001
[initial]
seed = 3
num = 5
"""


def write(tmp_path, text):
    p = tmp_path / "s.toml"
    p.write_text(text)
    return p


def test_paper_scenario_matches_the_paper_table():
    sc = load(EXAMPLES / "paper_section5.toml")
    assert sc.graph.num_agents == 6 and sc.graph.num_edges == 6 and sc.graph.is_connected()
    c = sc.laws["artificial_spring"]
    assert (float(c.Pi), float(c.K), float(c.K_zeta), float(c.zeta_d)) == (3.5, 12.0, 5.0, 0.0)
    assert float(sc.reference.value) == 0.36
    assert list(sc.laws) == ["arcak", "artificial_spring", "slotine_li_sync", "backstepping_sync"]
    q0, v0 = sc.initial_state()
    rng = np.random.default_rng(0)  # the documented sampler: seed, U(q_range), U(v_range)
    np.testing.assert_array_equal(q0, rng.uniform(-1, 1, (1, 6, 1))[0])
    np.testing.assert_array_equal(v0, rng.uniform(-0.5, 0.5, (1, 6, 1))[0])


def test_loaded_scenario_builds_the_network_it_says(tmp_path):
    sc = load(write(tmp_path, BASE))
    net = sc.network()
    assert isinstance(net.controller, npc.controllers.BacksteppingSync)
    q0, v0 = sc.initial_state()
    assert q0.shape == (5, 4, 1)
    np.testing.assert_array_equal(q0, np.random.default_rng(3).uniform(-1, 1, (5, 4, 1)))
    assert (sc.t_final, sc.dt) == (1.0, 0.001)


def test_per_agent_parameters_and_explicit_edges(tmp_path):
    text = BASE.replace('kind = "ring"\nnum_agents = 4', 'kind = "edges"\nnum_agents = 3\nedges = [[0, 1], [1, 2]]')
    text = text.replace("mass = 1.0", "mass = [1.0, 2.0, 3.0]").replace("Pi = 2.0", "Pi = [1.0, 2.0, 3.0]")
    sc = load(write(tmp_path, text))
    np.testing.assert_array_equal(np.asarray(sc.model.m), [1.0, 2.0, 3.0])
    np.testing.assert_array_equal(sc.graph.edges, [[0, 1], [1, 2]])
    np.testing.assert_array_equal(np.asarray(sc.laws["backstepping_sync"].Pi), [1.0, 2.0, 3.0])


@pytest.mark.parametrize(
    "old, new, key, line",
    [
        ("Pi = 2.0", "Pii = 2.0", "law.Pii", 13),
        ("num_agents = 4", 'num_agents = "four"', "graph.num_agents", 4),
        ("mass = 1.0", "masss = 1.0", "model.masss", 7),
        ('value = 0.5', 'value = "x"', "reference.value", 10),
        ("dt = 0.001", "dt = [1]", "simulation.dt", 18),
        ("seed = 3", "sed = 3", "initial.sed", 20),
    ],
)
def test_bad_key_or_type_names_key_and_line(tmp_path, old, new, key, line):
    p = write(tmp_path, BASE.replace(old, new))
    with pytest.raises(ScenarioError) as err:
        load(p)
    msg = str(err.value)
    assert f"'{key}'" in msg and f"{p}:{line}:" in msg, msg


def test_library_refusals_are_reported_with_the_table(tmp_path):
    p = write(tmp_path, BASE.replace("K = 5.0", "K = -5.0"))
    with pytest.raises(ScenarioError, match=r"s.toml:\d+: 'law'.*K must be positive"):
        load(p)
    # (Arcak: Cor. 1 and Prop. 2 accept a disconnected graph since issue 24, with a warning)
    p = write(tmp_path, BASE.replace('kind = "ring"\nnum_agents = 4', 'kind = "edges"\nnum_agents = 4\nedges = [[0, 1], [2, 3]]')
              .replace('kind = "backstepping_sync"\nPi = 2.0\nDelta = 1.0\nK = 5.0', 'kind = "arcak"\nK = 5.0\nK_z = 5.0'))
    with pytest.raises(ScenarioError, match="connected graph.*2 components"):
        load(p)


def test_syntax_error_and_missing_file(tmp_path):
    with pytest.raises(ScenarioError, match="TOML syntax error"):
        load(write(tmp_path, BASE + "\n[broken\n"))
    with pytest.raises(ScenarioError, match="not found"):
        load(tmp_path / "nope.toml")


def test_replace_law_gains_roundtrip(tmp_path):
    p = write(tmp_path, BASE)
    out = replace_law_gains(p, tmp_path / "tuned.toml", "backstepping_sync", {"Pi": [1.5, 2.5, 3.5, 4.5], "K": 7.25})
    sc = load(out)
    np.testing.assert_array_equal(np.asarray(sc.laws["backstepping_sync"].Pi), [1.5, 2.5, 3.5, 4.5])
    assert float(sc.laws["backstepping_sync"].K) == 7.25 and float(sc.laws["backstepping_sync"].Delta) == 1.0
