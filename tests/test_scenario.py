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


# ---------------------------------------------------------------------- checks without JAX (issue 26)
def test_static_key_lists_match_the_classes():
    """netpbc.scenario_check lists the built-in laws' and effects' keys (reading the classes would
    import JAX): the lists are the classes' own."""
    from netpbc.controllers import LAWS
    from netpbc.effects.scenario import TABLES
    from netpbc.scenario_check import EFFECT_KEYS, LAW_KEYS

    assert set(LAW_KEYS) == set(LAWS)
    for name, cls in LAWS.items():
        gains, options = LAW_KEYS[name]
        assert set(gains) == set(cls.node_gains + cls.edge_gains + cls.setpoints), name
        assert options == dict(cls.options), name
    assert {k: set(v) for k, v in EFFECT_KEYS.items()} == {k: set(keys) for k, (_, keys) in TABLES.items()}


# ---------------------------------------------------------------------- a law in the user's own module (issue 26, item 7)
USER_LAW = '''\
"""A law outside netpbc: Cor. 1 closed by the passive map alpha(s) = Gamma s / (1 + |s|)."""
import jax.numpy as jnp

from netpbc.controllers import PassiveOutputSync
from netpbc.controllers.base import node


class RationalOutputSync(PassiveOutputSync):
    name = "rational_output_sync"
    title = "Cor. 1 with a rational passive output feedback"

    def alpha(self, s):
        return node(self.Gamma) * s / (1.0 + jnp.abs(s))


class NotALaw:
    pass
'''

USER_SCENARIO = """\
[graph]
kind = "ring"
num_agents = 4
[model]
kind = "point_mass"
mass = [1.0, 2.0, 1.0, 2.0]
[reference]
kind = "constant"
value = 0.3
[laws.mine]
class = "MODULE:RationalOutputSync"
Pi = 3.0
Delta = 1.0
K = 4.0
Gamma = 2.5
[simulation]
t_final = 0.2
dt = 0.001
save_every = 20
[initial]
q0 = [0.1, -0.4, 0.7, 0.2]
v0 = [0.0, 0.3, -0.2, 0.1]
"""


def user_law_files(tmp_path, text=USER_SCENARIO, module=None):
    """A module with RationalOutputSync beside a scenario naming it; returns (scenario, module name)."""
    module = module or f"userlaws_{abs(hash(str(tmp_path)))}"  # a fresh name: sys.modules keeps imports
    (tmp_path / f"{module}.py").write_text(USER_LAW)
    p = tmp_path / "user.toml"
    p.write_text(text.replace("MODULE", module))
    return p, module


def python_built_user_network(folder, module):
    """The same network built in Python, the module loaded from its file (not through the scenario loader)."""
    import importlib.util

    spec = importlib.util.spec_from_file_location(f"{module}_by_file", Path(folder) / f"{module}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    cls = mod.RationalOutputSync
    return npc.Network(npc.Graph.ring(4), npc.models.PointMass([1.0, 2.0, 1.0, 2.0]),
                       cls(Pi=3.0, Delta=1.0, K=4.0, Gamma=2.5), npc.reference.Constant(0.3))


USER_Q0 = np.array([0.1, -0.4, 0.7, 0.2])[:, None]
USER_V0 = np.array([0.0, 0.3, -0.2, 0.1])[:, None]


@pytest.mark.slow
def test_user_law_by_class_path_loads_and_simulates_as_in_python(tmp_path):
    """`[laws.mine] class = "module:Class"` imports the class from the scenario's folder (not on
    sys.path) and builds the same network as Python does: equal gains, equal trajectory."""
    import sys

    p, module = user_law_files(tmp_path)
    assert str(tmp_path) not in sys.path
    sc = load(p)
    assert str(tmp_path) not in sys.path  # on sys.path only for the import
    law = sc.laws["mine"]
    assert type(law).__name__ == "RationalOutputSync" and type(law).__module__ == module
    assert (float(law.Pi), float(law.Delta), float(law.K), float(law.Gamma)) == (3.0, 1.0, 4.0, 2.5)
    got = sc.simulate("mine")
    want = npc.simulate(python_built_user_network(tmp_path, module), USER_Q0, USER_V0, t_final=0.2, dt=1e-3, save_every=20)
    np.testing.assert_array_equal(np.asarray(got.q), np.asarray(want.q))
    np.testing.assert_array_equal(np.asarray(got.tau), np.asarray(want.tau))
    # the law does what it says: alpha(s) = Gamma s / (1 + |s|), not PassiveOutputSync's tanh
    tanh_law = npc.controllers.PassiveOutputSync(Pi=3.0, Delta=1.0, K=4.0, Gamma=2.5)
    other = npc.simulate(python_built_user_network(tmp_path, module).replace(controller=tanh_law), USER_Q0, USER_V0,
                         t_final=0.2, dt=1e-3, save_every=20)
    assert np.abs(np.asarray(other.q) - np.asarray(got.q)).max() > 1e-6
    assert npc.certify(sc.network("mine"), got).all_hold


@pytest.mark.parametrize("old,new,key,says", [
    ("RationalOutputSync", "NotALaw", "laws.mine.class", "not a law: derive it from netpbc.controllers.Controller"),
    ("RationalOutputSync", "Missing", "laws.mine.class", "has no 'Missing'; its laws (Controller subclasses) are ["),
    ('"MODULE:', '"no_such_module_26:', "laws.mine.class", "cannot import module 'no_such_module_26'"),
    (":RationalOutputSync", ".RationalOutputSync", "laws.mine.class", 'expected "module:Class"'),
    ("Gamma = 2.5", "Gama = 2.5", "laws.mine.Gama", "unknown key; allowed keys are ['Delta', 'Gamma', 'K', 'Pi', "),
    ('class = "', 'kind = "mine"\nclass = "', "laws.mine.kind", "give kind (a built-in law) or class"),
])
def test_user_law_errors_name_key_value_and_fix(tmp_path, old, new, key, says):
    p, module = user_law_files(tmp_path, USER_SCENARIO.replace(old, new))
    with pytest.raises(ScenarioError) as err:
        load(p)
    msg = str(err.value)
    assert f"'{key}'" in msg and says in msg and f"{p}:" in msg, msg
    if "cannot import" in says:
        assert str(tmp_path) in msg and "PYTHONPATH" in msg


def test_unknown_kind_suggests_a_class(tmp_path):
    with pytest.raises(ScenarioError, match=r"'laws.my_law': expected a law in \[.*\], got 'my_law'; or name your own "
                                            r"law's class: class = \"module:Class\""):
        load(write(tmp_path, BASE.replace("[law]\nkind = \"backstepping_sync\"", "[laws.my_law]")))


# ---------------------------------------------------------------------- silent acceptances (issue 26, item 8)
@pytest.mark.parametrize("value,says", [
    ("3.5", "got the string '3.5'; pass the number itself: Pi=3.5, not Pi='3.5'"),
    (True, "got the bool True"),
    (["3.5", "1"], "got strings in"),
    (np.array([True, False]), "got the bools"),
])
def test_gains_refuse_strings_and_bools(value, says):
    """NumPy would turn "3.5" into 3.5 and True into 1.0; a gain from Python refuses both, naming it."""
    with pytest.raises(ValueError, match="^Pi must be a number or an array of numbers") as err:
        npc.controllers.ArtificialSpring(Pi=value)
    assert says in str(err.value)
    with pytest.raises(ValueError, match="^mass must be a number"):
        npc.models.PointMass(mass=value)
    assert float(npc.controllers.ArtificialSpring(Pi=3.5).Pi) == 3.5  # numbers still pass
    assert float(npc.controllers.ArtificialSpring(Pi=np.float32(3.5)).Pi) == 3.5
