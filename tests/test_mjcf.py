"""MJCF agents (``netpbc.models.from_mjcf``) and the MJX plant (``simulate(..., plant="mjx")``).

References, all float64 (tests/conftest.py enables x64; MJX computes in float64 then):
* ``TwoLinkArm``'s closed forms (Spong) for ``examples/two_link_arm.xml``;
* the MuJoCo C API: ``mj_fullM`` after ``mj_forward`` for ``M``, ``mj_rne(flg_acc=0)`` at zero
  velocity for ``g``, the polarisation ``1/4 [rne(v + w) - rne(v - w)]`` for ``C(q, v) w`` and
  ``qfrc_passive`` for springs and dampers, for ``examples/three_link_arm.xml`` and a model with
  slides, several joints per body, ``ref``, rotated frames and a full inertia (``TORTURE``);
* for the MJX plant, RK4 of the model's own ODE with the law's torque held over each step (what
  ``mjx.step`` with ``integrator="RK4"`` computes): equal to round-off.

Tolerances: 1e-12 absolute for ``M``, ``g``, ``C w`` (entries are O(1-10); round-off is ~1e-15).
``plant="mjx"`` against ``plant="model"``: the MJX plant holds the torque over each step
(sample-and-hold at ``1/dt``), a first-order effect: the difference is ``O(dt)`` (about 2e-3 rad
here at ``dt = 1e-3``) and halves with ``dt`` (checked: ratio 2 +- 0.1).

Compile time dominates: every rollout uses the same shapes (six agents, ring, ``NUM_STEPS``
steps saved every ``SAVE_EVERY``), so a worker compiles it once.
"""

from __future__ import annotations

from pathlib import Path

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

import netpbc as npc
from netpbc.controllers.base import agent_map

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"
TWO_LINK = str(EXAMPLES / "two_link_arm.xml")
THREE_LINK = str(EXAMPLES / "three_link_arm.xml")
N_STATES = 120
N = 6
NUM_STEPS = 1000
SAVE_EVERY = 10
MASSES = np.array([[1.0, 1.0], [1.2, 0.9], [0.8, 1.1], [1.5, 1.0], [1.0, 0.7], [0.9, 1.3]])

TORTURE = """
<mujoco model="torture">
  <compiler angle="radian" inertiafromgeom="false"/>
  <option gravity="0.3 -2 -9.81"/>
  <worldbody>
    <body name="cart" pos="0.1 0.2 0.3" quat="0.9 0.1 0.3 0.2">
      <joint name="rail" type="slide" axis="1 0.2 0" damping="0.3" stiffness="2" springref="0.1" armature="0.05"/>
      <inertial pos="0.01 0.02 -0.03" quat="0.8 0.2 0.1 0.4" mass="2" diaginertia="0.05 0.07 0.09"/>
      <body name="pole" pos="0 0.1 0" euler="0.2 0.3 0.1">
        <joint name="hinge1" type="hinge" axis="0 1 0" pos="0.05 0 0.02" ref="0.3" damping="0.1"/>
        <joint name="hinge2" type="hinge" axis="1 0 1" pos="0 0.03 0" stiffness="0.5"/>
        <inertial pos="0 0 0.4" mass="0.7" diaginertia="0.02 0.03 0.01"/>
        <body name="tip" pos="0 0 0.8">
          <joint name="slide2" type="slide" axis="0 0 1"/>
          <inertial pos="0.02 0 0.05" mass="0.3" diaginertia="0.001 0.002 0.0025"/>
        </body>
      </body>
      <body name="side" pos="0.3 0 0">
        <joint name="hinge3" type="hinge" axis="0 0 1" armature="0.01"/>
        <inertial pos="0.1 0 0" mass="0.4" fullinertia="0.03 0.02 0.025 0.001 0.002 0.003"/>
      </body>
    </body>
  </worldbody>
</mujoco>
"""


def arm_xml(body: str, actuators: str = "") -> str:
    """A small MJCF with the given worldbody content and actuators."""
    return (
        '<mujoco model="probe"><compiler inertiafromgeom="false"/><worldbody>'
        f"{body}</worldbody><actuator>{actuators}</actuator></mujoco>"
    )


TWO_HINGES = (
    '<body name="a"><joint name="shoulder" axis="0 0 1"/><inertial pos="0.5 0 0" mass="1" diaginertia="1 1 1"/>'
    '<body name="b" pos="1 0 0"><joint name="elbow" axis="0 0 1"/><inertial pos="0.5 0 0" mass="1" diaginertia="1 1 1"/>'
    "</body></body>"
)


def states(n: int, seed: int, count: int = N_STATES):
    rng = np.random.default_rng(seed)
    return tuple(jnp.asarray(rng.uniform(lo, hi, (count, n))) for lo, hi in ((-np.pi, np.pi), (-2.0, 2.0), (-2.0, 2.0)))


@jax.jit
def terms(model, Q, V, W):
    """``M, g, C(q, v) w, passive`` at every state."""
    return jax.vmap(lambda q, v, w: (model.mass(q), model.gravity(q), model.coriolis_times(q, v, w), model.passive(q, v)))(Q, V, W)


def c_api(mj, Q, V, W):
    """``(M, g, C w, passive)`` from MuJoCo's C API at each state."""
    d = mujoco.MjData(mj)
    out = [[], [], [], []]

    def rne(q, v):
        d.qpos[:], d.qvel[:] = q, v
        mujoco.mj_forward(mj, d)
        r = np.zeros(mj.nv)
        mujoco.mj_rne(mj, d, 0, r)
        return r

    for q, v, w in zip(*(np.asarray(x) for x in (Q, V, W))):
        g = rne(q, np.zeros(mj.nv))
        M = np.zeros((mj.nv, mj.nv))
        mujoco.mj_fullM(mj, d, M)
        cw = 0.25 * (rne(q, v + w) - rne(q, v - w))
        d.qpos[:], d.qvel[:] = q, v
        mujoco.mj_forward(mj, d)
        for lst, x in zip(out, (M, g, cw, d.qfrc_passive.copy())):
            lst.append(x)
    return [np.stack(x) for x in out]


def ring_net(model, reference=None):
    return npc.Network(npc.Graph.ring(N), model, npc.controllers.BacksteppingSync(Pi=3.5, Delta=1.0, K=12.0),
                       reference if reference is not None else npc.reference.Sinusoid(0.5, 1.0))


def initial(seed: int = 0):
    rng = np.random.default_rng(seed)
    return rng.uniform(-1.0, 1.0, (N, 2)), rng.uniform(-0.5, 0.5, (N, 2))


# ---------------------------------------------------------------------- networks
# (the heaviest tests first, so that pytest-xdist starts them on different workers)
def _zoh_rk4(net, q0, v0, dt, steps):
    """RK4 of the model's ODE with the law's torque held over each step; ``q`` after every step."""

    def step(x, k):
        q, v = x
        tau, _ = net.controller.closed_loop(net, k * dt, q, v, None)
        f = lambda q, v: (v, agent_map(net, lambda m, q, v, u: m.forward_dynamics(q, v, u), q, v, tau))  # noqa: E731
        k1 = f(q, v)
        k2 = f(q + dt / 2 * k1[0], v + dt / 2 * k1[1])
        k3 = f(q + dt / 2 * k2[0], v + dt / 2 * k2[1])
        k4 = f(q + dt * k3[0], v + dt * k3[1])
        q = q + dt / 6 * (k1[0] + 2 * k2[0] + 2 * k3[0] + k4[0])
        v = v + dt / 6 * (k1[1] + 2 * k2[1] + 2 * k3[1] + k4[1])
        return (q, v), q

    return jax.lax.scan(step, (q0, v0), jnp.arange(steps))[1]


@pytest.mark.slow
def test_mjx_plant_agrees_with_model_plant():
    m = npc.models.from_mjcf(TWO_LINK, body_mass=MASSES)
    assert m.integrator == "rk4" and m.num_constraints == 0 and not m.has_passive
    net = ring_net(m)
    q0, v0 = initial(2)
    run = {}
    for plant in ("model", "mjx"):
        for dt in (1e-3, 5e-4):  # dt is traced: one compile per plant
            run[plant, dt] = npc.simulate(net, q0, v0, dt=dt, num_steps=NUM_STEPS, save_every=SAVE_EVERY,
                                          plant=plant, check_dt="off")
            assert run[plant, dt].ok
    # the MJX physics is the model's: RK4 with the torque held equals mjx.step to round-off
    zoh = jax.jit(_zoh_rk4, static_argnums=4)(net, jnp.asarray(q0)[..., None], jnp.asarray(v0)[..., None], 1e-3, 200)
    np.testing.assert_allclose(run["mjx", 1e-3].q[1:21], np.asarray(zoh)[SAVE_EVERY - 1 :: SAVE_EVERY, ..., 0],
                               rtol=0, atol=1e-12)
    # plant="model" re-evaluates the law inside each step; the hold makes an O(dt) difference
    e1 = np.abs(run["mjx", 1e-3].q - run["model", 1e-3].q).max(axis=(1, 2))  # saved every 10 ms
    e2 = np.abs(run["mjx", 5e-4].q - run["model", 5e-4].q).max(axis=(1, 2))  # saved every 5 ms
    assert e1.max() < 1e-2
    common = slice(1, 51)  # t = 10 ms ... 500 ms
    np.testing.assert_allclose(e1[common] / e2[2:101:2], 2.0, rtol=0.1)
    cert = npc.certify(net, run["mjx", 1e-3])
    assert cert.all_hold, cert.summary()


@pytest.mark.slow
def test_ring_of_unequal_arms_tracks_certifies_and_follows_closed_form():
    m = npc.models.from_mjcf(TWO_LINK, body_mass=MASSES)  # inertias scale with the masses
    np.testing.assert_allclose(m.body_inertia[:, :, 2], MASSES / 12, rtol=1e-15)
    net = ring_net(m)
    q0, v0 = initial()
    opts = dict(dt=2e-3, num_steps=NUM_STEPS, save_every=SAVE_EVERY, check_dt="off")  # 2 s
    traj = npc.simulate(net, q0, v0, **opts)
    assert traj.ok
    qd = 0.5 * np.sin(np.asarray(traj.t))
    err = np.abs(np.asarray(traj.q) - qd[:, None, None]).max(axis=(1, 2))
    assert err[-1] < 1e-2 * err[0] and err[-1] < 5e-3
    cert = npc.certify(net, traj)
    assert cert.all_hold, cert.summary()
    assert float(cert.measured_rate) >= float(cert.beta_tight)
    # per-agent masses act as the closed form predicts: the same network of TwoLinkArm(m1, m2)
    closed = lambda M: npc.models.TwoLinkArm(m1=M[:, 0], m2=M[:, 1], I1=M[:, 0] / 12, I2=M[:, 1] / 12)  # noqa: E731
    theirs = npc.simulate(ring_net(closed(MASSES)), q0, v0, **opts)
    np.testing.assert_allclose(traj.q, theirs.q, rtol=0, atol=1e-10)
    np.testing.assert_allclose(traj.tau, theirs.tau, rtol=0, atol=1e-8)
    # new masses are traced: the compiled rollout is reused, and the closed form still agrees
    count = npc.trace_count()
    heavy = MASSES[::-1] * 1.5
    ours2 = npc.simulate(ring_net(m.with_body_mass(heavy)), q0, v0, **opts)
    assert npc.trace_count() == count
    theirs2 = npc.simulate(ring_net(closed(heavy)), q0, v0, **opts)
    np.testing.assert_allclose(ours2.q, theirs2.q, rtol=0, atol=1e-10)
    assert np.abs(np.asarray(ours2.q) - np.asarray(traj.q)).max() > 1e-3


def test_scenario_file_builds_the_ring():
    scenario = pytest.importorskip("netpbc.scenario")
    sc = scenario.load(EXAMPLES / "mjcf_ring.toml")
    net = sc.network()
    assert isinstance(net.model, npc.models.MJCFModel) and net.num_agents == 6
    assert type(net.controller).__name__ == "BacksteppingSync"
    np.testing.assert_array_equal(np.asarray(net.model.body_mass), MASSES)


# ---------------------------------------------------------------------- M, C w, g
def test_two_link_mjcf_equals_closed_form():
    m = npc.models.from_mjcf(TWO_LINK)
    assert (m.dim, m.backend, m.joint_names, m.body_names) == (2, "tree", ("shoulder", "elbow"), ("link1", "link2"))
    Q, V, W = states(2, seed=1)
    ours = [np.asarray(x) for x in terms(m, Q, V, W)]
    ref = [np.asarray(x) for x in terms(npc.models.TwoLinkArm(), Q, V, W)]
    for name, a, b in zip(("M", "g", "C w", "passive"), ours, ref):
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-12, err_msg=name)
    assert np.all(ours[3] == 0)


@pytest.mark.slow
def test_three_link_equals_mujoco_c_api():
    m = npc.models.from_mjcf(THREE_LINK)
    mj = mujoco.MjModel.from_xml_path(THREE_LINK)
    Q, V, W = states(3, seed=2)
    ours = [np.asarray(x) for x in terms(m, Q, V, W)]
    ref = c_api(mj, Q, V, W)
    for name, a, b in zip(("M", "g", "C w"), ours, ref):
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-12, err_msg=name)
    # armature is on M's diagonal: the same arm without it differs by exactly diag(armature)
    bare = npc.models.from_mjcf(Path(THREE_LINK).read_text().replace('armature="0.02"', "")
                                .replace('armature="0.01"', "").replace('armature="0.005"', ""))
    dM = ours[0] - np.asarray(jax.vmap(bare.mass)(Q))
    np.testing.assert_allclose(dM, np.broadcast_to(np.diag([0.02, 0.01, 0.005]), dM.shape), atol=1e-12)


@pytest.mark.slow
def test_slides_offsets_springs_equal_mujoco_c_api():
    m = npc.models.from_mjcf(TORTURE, actuation="generalized")
    mj = mujoco.MjModel.from_xml_string(TORTURE)
    assert m.backend == "tree" and m.has_passive and m.dim == 5
    Q, V, W = states(5, seed=3, count=40)
    ours = [np.asarray(x) for x in terms(m, Q, V, W)]
    ref = c_api(mj, Q, V, W)
    for name, a, b in zip(("M", "g", "C w", "passive"), ours, ref):
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-12, err_msg=name)


@pytest.mark.slow
def test_mjx_backend_equals_closed_form():
    """MJX's own pipeline: full_m after the position stage, g and C w from qfrc_bias (JVP)."""
    m = npc.models.from_mjcf(TWO_LINK, backend="mjx")
    ref = npc.models.TwoLinkArm()
    assert m.backend == "mjx"
    Q, V, W = states(2, seed=4)

    @jax.jit
    def all_terms(model, Q, V, W):
        one = lambda q, v, w: (model.mass(q), model.gravity(q), model.coriolis_times(q, v, w),  # noqa: E731
                               model.inverse_dynamics(q, v, w, v))
        return jax.vmap(one)(Q, V, W)

    for name, a, b in zip(("M", "g", "C w", "M w + C(q, v) v + g"), all_terms(m, Q, V, W), all_terms(ref, Q, V, W)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=0, atol=1e-12, err_msg=name)


@pytest.mark.slow
def test_mass_spd_and_skew():
    report = npc.models.check_model(npc.models.from_mjcf(THREE_LINK), num_samples=64, rtol=1e-12)
    assert report.ok and report.min_eigenvalue > 0 and report.max_skew_residual < 1e-12


# ---------------------------------------------------------------------- refusals
def test_bad_mjcf_keeps_mujoco_message():
    with pytest.raises(npc.models.MJCFError) as err:
        npc.models.from_mjcf("<mujoco><worldbody><body></worldbody></mujoco>")
    assert isinstance(err.value, ValueError) and err.value.mujoco_message
    assert err.value.mujoco_message in str(err.value) and "XML" in str(err.value)
    missing = str(EXAMPLES / "no_such_arm.xml")
    with pytest.raises(npc.models.MJCFError, match="no_such_arm.xml") as err:
        npc.models.from_mjcf(missing)
    assert err.value.mujoco_message in str(err.value)
    with pytest.raises(npc.models.MJCFError, match="inertia") as err:  # a compiler error, with MuJoCo's line
        npc.models.from_mjcf(arm_xml('<body><joint/><inertial pos="0 0 0" mass="1" diaginertia="1 1 3"/></body>'))
    assert err.value.mujoco_message in str(err.value)


def test_free_and_ball_joints_are_refused_by_name():
    inertial = '<inertial pos="0 0 0" mass="1" diaginertia="1 1 1"/>'
    with pytest.raises(npc.models.MJCFError, match=r"'wrist'.*ball joint"):
        npc.models.from_mjcf(arm_xml(f'<body name="hand"><joint name="wrist" type="ball"/>{inertial}</body>'))
    with pytest.raises(npc.models.MJCFError, match=r"'floating_base'.*free joint"):
        npc.models.from_mjcf(arm_xml(f'<body name="base"><freejoint name="floating_base"/>{inertial}</body>'))
    with pytest.raises(npc.models.MJCFError, match=r"unnamed joint #0 \(body 'base'\) is a free joint"):
        npc.models.from_mjcf(arm_xml(f'<body name="base"><freejoint/>{inertial}</body>'))


def test_underactuated_models_are_refused_where_the_law_needs_full_actuation():
    graph, law = npc.Graph.ring(3), npc.controllers.BacksteppingSync()
    under = npc.models.from_mjcf(arm_xml(TWO_HINGES, '<motor joint="shoulder"/>'))
    assert under.undriven == ("elbow",)
    under.mass(jnp.zeros(2))  # the model itself is fine
    with pytest.raises(npc.models.MJCFError, match=r"'elbow'.*1 of its nv = 2 dofs.*actuation='generalized'"):
        npc.Network(graph, under, law)
    with pytest.raises(npc.models.MJCFError, match=r"'shoulder', 'elbow'"):
        npc.Network(graph, npc.models.from_mjcf(arm_xml(TWO_HINGES)), law)
    npc.Network(graph, npc.models.from_mjcf(arm_xml(TWO_HINGES), actuation="generalized"), law)
    full = npc.models.from_mjcf(arm_xml(TWO_HINGES, '<motor joint="shoulder"/><motor joint="elbow" gear="50"/>'))
    npc.Network(graph, full, law)


def test_parameter_and_plant_errors():
    with pytest.raises(npc.models.MJCFError, match=r"body_mass has shape \(3, 4\).*nb = 2"):
        npc.models.from_mjcf(TWO_LINK, body_mass=np.ones((3, 4)))
    with pytest.raises(npc.models.MJCFError, match="finite and >= 0"):
        npc.models.from_mjcf(TWO_LINK, body_mass=[1.0, -1.0])
    with pytest.raises(npc.models.MJCFError, match="world body"):
        npc.models.from_mjcf(TWO_LINK, body_mass=[1.0, 1.0, 1.0])
    m = npc.models.from_mjcf(TWO_LINK, body_mass=[0.0, 1.0, 2.0])  # a leading zero world entry is accepted
    np.testing.assert_array_equal(np.asarray(m.body_mass), [1.0, 2.0])
    with pytest.raises(ValueError, match=r"leading axis \(4\) must equal the number of agents N = 6"):
        ring_net(npc.models.from_mjcf(TWO_LINK, body_mass=np.ones((4, 2))))
    with pytest.raises(npc.models.MJCFError, match="backend"):
        npc.models.from_mjcf(TWO_LINK, backend="drake")
    with pytest.raises(ValueError, match="plant = 'mjx' needs an MJCF model"):
        npc.simulate(ring_net(npc.models.TwoLinkArm()), *initial(), t_final=0.01, dt=1e-3, plant="mjx")
    with pytest.raises(ValueError, match="plant = 'bullet' is not available"):
        npc.simulate(ring_net(m), *initial(), t_final=0.01, dt=1e-3, plant="bullet")
    limited = arm_xml(TWO_HINGES.replace('name="elbow"', 'name="elbow" range="-1 1" limited="true"'))
    with pytest.warns(UserWarning, match="only plant='mjx' applies them"):
        npc.models.from_mjcf(limited, actuation="generalized")
    tendon = (TWO_HINGES, "")
    xml = arm_xml(*tendon).replace("</worldbody>", '</worldbody><tendon><fixed name="t"><joint joint="shoulder" coef="1"/>'
                                                    '</fixed></tendon>')
    assert npc.models.from_mjcf(xml, actuation="generalized").backend == "mjx"
    with pytest.raises(npc.models.MJCFError, match="tendon"):
        npc.models.from_mjcf(xml, backend="tree")
