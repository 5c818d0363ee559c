"""Loading robots (``from_mjcf``'s refusals and warnings, ``from_urdf``) and the MJX backend/plant.

References, all float64:
* the MuJoCo C API on the same compiled model: ``mj_fullM`` for ``M``, ``qfrc_bias`` for the
  bias ``C(q, v) v + g`` (``g`` at ``v = 0``), ``mj_step`` for ``plant="mjx"`` (the same model,
  actuation disabled, ``timestep = dt``, the law's torque held as ``qfrc_applied``);
* Pinocchio's own URDF parser (``pin.buildModelFromXML``; ``crba``, ``computeGeneralizedGravity``)
  for :func:`netpbc.models.from_urdf`, and the same robot written by hand as MJCF.

Tolerances: 1e-12 for ``M``, ``g``, bias (entries O(0.01-10), round-off ~1e-15); 1e-10 for one
``mjx.step`` against ``mj_step`` with a joint limit active (both solve the same constraint
problem with Newton's method to ``tolerance="1e-12"``).
"""

from __future__ import annotations

import struct

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

import netpbc as npc

INERTIAL = '<inertial pos="0 0 0.1" mass="1" diaginertia="0.01 0.012 0.008"/>'


def c_api_terms(mj, Q, V):
    """``(M, g, bias)`` from MuJoCo's C API at each state."""
    d = mujoco.MjData(mj)
    out = ([], [], [])
    for q, v in zip(np.asarray(Q), np.asarray(V)):
        d.qpos[:], d.qvel[:] = q, 0.0
        mujoco.mj_forward(mj, d)
        M = np.zeros((mj.nv, mj.nv))
        mujoco.mj_fullM(mj, d, M)
        g = d.qfrc_bias.copy()
        d.qvel[:] = v
        mujoco.mj_forward(mj, d)
        for lst, x in zip(out, (M, g, d.qfrc_bias.copy())):
            lst.append(x)
    return [np.stack(x) for x in out]


@jax.jit
def model_terms(model, Q, V):
    return jax.vmap(lambda q, v: (model.mass(q), model.gravity(q), model.bias(q, v)))(Q, V)


def random_states(n, count, seed, lo=-1.5, hi=1.5):
    rng = np.random.default_rng(seed)
    return jnp.asarray(rng.uniform(lo, hi, (count, n))), jnp.asarray(rng.uniform(-2, 2, (count, n)))


# ---------------------------------------------------------------------- MJX backend: a hand
HAND = """
<mujoco model="hand_arm">
  <compiler angle="radian" inertiafromgeom="false"/>
  <worldbody>
    <body name="l1" pos="0 0 0.33">
      <joint name="j1" axis="0 0 1" armature="0.1"/>
      <inertial pos="0.003 0.002 -0.047" mass="4.97" fullinertia="0.70 0.71 0.02 -0.0001 0.0067 0.019"/>
      <body name="l2" quat="0.7071068 -0.7071068 0 0">
        <joint name="j2" axis="0 0 1"/>
        <inertial pos="-0.003 -0.028 0.003" mass="0.65" diaginertia="0.008 0.028 0.026"/>
        <body name="l3" pos="0 -0.316 0" quat="0.7071068 0.7071068 0 0">
          <joint name="j3" axis="0 0 1" damping="0.5"/>
          <inertial pos="0.027 0.039 -0.066" mass="3.2" diaginertia="0.037 0.036 0.011"/>
          <body name="hand" pos="0 0 0.107" quat="0.9238795 0 0 -0.3826834">
            <inertial pos="-0.01 0 0.03" mass="0.73" diaginertia="0.001 0.0025 0.0017"/>
            <body name="left_finger" pos="0 0 0.0584">
              <joint name="finger1" type="slide" axis="0 1 0"/>
              <inertial pos="0 0.01 0.02" mass="0.015" diaginertia="2.4e-6 2.4e-6 1e-6"/>
            </body>
            <body name="right_finger" pos="0 0 0.0584" quat="0 0 0 1">
              <joint name="finger2" type="slide" axis="0 1 0"/>
              <inertial pos="0 0.01 0.02" mass="0.015" diaginertia="2.4e-6 2.4e-6 1e-6"/>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>
</mujoco>
"""


@pytest.mark.slow
def test_mjx_backend_on_sibling_fingers_with_different_quats_equals_c_api():
    """MJX groups sibling bodies; their quats differ (the Panda hand), which numpy leaves broke
    ("numpy arg elements do not match"): backend="mjx" and plant_step against the C API."""
    m = npc.models.from_mjcf(HAND, backend="mjx", actuation="generalized")
    mj = mujoco.MjModel.from_xml_string(HAND)
    assert m.backend == "mjx" and m.dim == 5
    Q, V = random_states(5, 8, seed=1)
    ours = [np.asarray(x) for x in model_terms(m, Q, V)]
    for name, a, b in zip(("M", "g", "bias"), ours, c_api_terms(mj, Q, V)):
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-12, err_msg=name)
    # and the MJX plant steps it: one mjx.step (semi-implicit Euler, damping) equals mj_step
    dt, tau = 1e-3, np.asarray(V[:4]) * 3.0
    q1, v1 = jax.jit(jax.vmap(lambda q, v, u: m.plant_step(q, v, u, dt)))(Q[:4], V[:4], tau)
    mj.opt.timestep = dt
    d = mujoco.MjData(mj)
    for k in range(4):
        d.qpos[:], d.qvel[:], d.qfrc_applied[:] = Q[k], V[k], tau[k]
        mujoco.mj_step(mj, d)
        np.testing.assert_allclose(np.asarray(q1[k]), d.qpos, rtol=0, atol=1e-12)
        np.testing.assert_allclose(np.asarray(v1[k]), d.qvel, rtol=0, atol=1e-12)


# ---------------------------------------------------------------------- MJX plant: joint limits
LIMITED = """
<mujoco model="limited_arm">
  <compiler angle="radian" inertiafromgeom="false"/>
  <option integrator="{integrator}" tolerance="1e-12" iterations="200" ls_tolerance="1e-12"/>
  <worldbody>
    <body name="a" pos="0 0 0.3">
      <joint name="shoulder" axis="0 1 0" limited="true" range="-0.4 0.4" damping="0.2"/>
      <inertial pos="0.25 0 0" mass="1.2" diaginertia="0.004 0.03 0.03"/>
      <body name="b" pos="0.5 0 0" euler="0.3 0 0">
        <joint name="elbow" axis="0 1 0" limited="true" range="-1.5 1.5" armature="0.05"/>
        <inertial pos="0.2 0 0" mass="0.8" diaginertia="0.002 0.015 0.015"/>
        <body name="c" pos="0.4 0 0">
          <joint name="wrist" axis="0 0 1" armature="0.05"/>
          <inertial pos="0.05 0.01 0" mass="0.3" diaginertia="0.0005 0.0006 0.0004"/>
        </body>
      </body>
    </body>
  </worldbody>
  <actuator>
    <motor joint="shoulder" ctrlrange="-20 20" forcerange="-30 30"/>
    <motor joint="elbow" ctrlrange="-20 20" forcerange="-30 30"/>
    <motor joint="wrist" ctrlrange="-5 5"/>
  </actuator>
</mujoco>
"""


def mj_replay_errors(mj, traj, dt):
    """``max |x_{k+1} - mj_step(x_k, tau_k)|`` over every sample, agent and step, and whether a
    limit was active in any step (MuJoCo's ``nefc``)."""
    mj.opt.timestep = dt
    mj.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_ACTUATION)
    d = mujoco.MjData(mj)
    q, v, tau = (np.asarray(x) for x in (traj.q, traj.v, traj.tau))  # (B, T, N, n)
    err, active = 0.0, 0
    for b in range(q.shape[0]):
        for k in range(q.shape[1] - 1):
            for i in range(q.shape[2]):
                mujoco.mj_resetData(mj, d)
                d.qpos[:], d.qvel[:], d.qfrc_applied[:] = q[b, k, i], v[b, k, i], tau[b, k, i]
                mujoco.mj_step(mj, d)
                active += d.nefc
                err = max(err, np.abs(d.qpos - q[b, k + 1, i]).max(), np.abs(d.qvel - v[b, k + 1, i]).max())
    return err, active


@pytest.mark.slow
def test_mjx_plant_with_joint_limits_equals_mj_step():
    """A batch through simulate(plant="mjx") on a limited arm with actuator ranges; every step
    equals MuJoCo's mj_step from the same state with the same held torque. The reference
    (amplitude 0.8 rad) drives the shoulder into its +-0.4 rad limit."""
    xml = LIMITED.format(integrator="RK4")
    with pytest.warns(UserWarning, match="only plant='mjx' applies them") as rec:
        m = npc.models.from_mjcf(xml)
    assert len(rec) == 1 and "actuator ctrlrange/forcerange: not applied" in str(rec[0].message)
    assert m.integrator == "rk4" and m.num_constraints == 2
    net = npc.Network(npc.Graph.path(2), m, npc.controllers.BacksteppingSync(Pi=3.0, Delta=1.0, K=8.0),
                      npc.reference.Sinusoid(0.8, 2.0))
    rng = np.random.default_rng(3)
    q0 = rng.uniform(-0.3, 0.3, (3, 2, 3))
    dt, steps = 2e-3, 150
    traj = npc.simulate(net, q0, np.zeros_like(q0), dt=dt, num_steps=steps, plant="mjx", check_dt="off")
    assert traj.ok.all()
    err, active = mj_replay_errors(mujoco.MjModel.from_xml_string(xml), traj, dt)
    assert active > 0  # the limit is hit
    assert err < 1e-10, err
    q = np.asarray(traj.q)[..., 0]
    assert 0.39 < q.max() < 0.45  # the shoulder stops at its limit (a soft constraint)


@pytest.mark.slow
def test_implicit_integrator_steps_as_implicitfast_in_mjx():
    """MJX has no "implicit": plant_step uses "implicitfast", equal to MuJoCo's implicitfast step,
    limits active or not (one warning says so)."""
    xml = LIMITED.format(integrator="implicit")
    with pytest.warns(UserWarning, match=r"integrator='implicit'.*'implicitfast'") as rec:
        m = npc.models.from_mjcf(xml)
    assert len(rec) == 1 and m.integrator == "implicitfast"
    rng = np.random.default_rng(7)
    Q = np.concatenate([rng.uniform(-0.3, 0.3, (3, 3)), [[0.45, 0.2, 0.0], [-0.41, 1.6, 0.3]]])  # last two: limits
    V, tau, dt = rng.uniform(-1, 1, Q.shape), rng.uniform(-5, 5, Q.shape), 2e-3
    q1, v1 = jax.jit(jax.vmap(lambda q, v, u: m.plant_step(q, v, u, dt)))(Q, V, tau)
    mj = mujoco.MjModel.from_xml_string(xml.replace('integrator="implicit"', 'integrator="implicitfast"'))
    mj.opt.timestep = dt
    mj.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_ACTUATION)
    d = mujoco.MjData(mj)
    for k in range(len(Q)):
        mujoco.mj_resetData(mj, d)
        d.qpos[:], d.qvel[:], d.qfrc_applied[:] = Q[k], V[k], tau[k]
        mujoco.mj_step(mj, d)
        assert (d.nefc > 0) == (k >= 3)
        np.testing.assert_allclose(q1[k], d.qpos, rtol=0, atol=1e-10)
        np.testing.assert_allclose(v1[k], d.qvel, rtol=0, atol=1e-10)


# ---------------------------------------------------------------------- what is ignored, refused
IMPLICIT_CYLINDER_BOX = f"""
<mujoco model="on_a_table">
  <compiler inertiafromgeom="false"/>
  <option integrator="implicit"/>
  <worldbody>
    <geom name="table" type="box" size="1 1 0.05"/>
    <body name="a" pos="0 0 0.5">
      <joint name="j1" axis="0 1 0"/>{INERTIAL}
      <geom name="can" type="cylinder" size="0.05 0.1" pos="0 0 0.2"/>
      <body name="b" pos="0 0 0.3"><joint name="j2" axis="1 0 0"/>{INERTIAL}</body>
    </body>
  </worldbody>
  <actuator><motor joint="j1"/><motor joint="j2"/></actuator>
</mujoco>
"""


@pytest.mark.slow
def test_what_only_mujoco_stepping_uses_does_not_stop_from_mjcf():
    with pytest.warns(UserWarning) as rec:
        m = npc.models.from_mjcf(IMPLICIT_CYLINDER_BOX)
    assert len(rec) == 1
    text = str(rec[0].message)
    assert "integrator='implicit'" in text and "mjGEOM_CYLINDER, mjtGeom.mjGEOM_BOX" in text
    assert "plant='mjx') is refused" in text
    # the laws' M, g (kernel) and MJX's dynamics-only copy (backend="mjx") equal the C API
    mj = mujoco.MjModel.from_xml_string(IMPLICIT_CYLINDER_BOX)
    Q, V = random_states(2, 6, seed=4)
    ref = c_api_terms(mj, Q, V)
    for model in (m, npc.models.from_mjcf(IMPLICIT_CYLINDER_BOX, backend="mjx", warn_constraints=False)):
        for name, a, b in zip(("M", "g", "bias"), model_terms(model, Q, V), ref):
            np.testing.assert_allclose(np.asarray(a), b, rtol=0, atol=1e-12, err_msg=f"{model.backend} {name}")
    net = npc.Network(npc.Graph.path(2), m, npc.controllers.BacksteppingSync())
    with pytest.raises(npc.models.MJCFError, match=r"plant='mjx' is not available.*collisions not implemented.*"
                       r"contype=\"0\" conaffinity=\"0\".*plant='model'") as err:
        npc.simulate(net, np.zeros((2, 2)), np.zeros((2, 2)), t_final=0.01, dt=1e-3, plant="mjx")
    assert "collisions not implemented" in err.value.mujoco_message
    traj = npc.simulate(net, np.full((2, 2), 0.1), np.zeros((2, 2)), t_final=0.01, dt=1e-3, check_dt="off")
    assert traj.ok


def test_refusals_name_the_joint_and_keep_mujoco_messages():
    ball = f'<mujoco><worldbody><body name="hand"><joint name="wrist" type="ball"/>{INERTIAL}</body></worldbody></mujoco>'
    with pytest.raises(npc.models.MJCFError, match=r"joint 'wrist' \(body 'hand'\) is a ball joint"):
        npc.models.from_mjcf(ball)
    bad = "<mujoco>\n<worldbody>\n<body>\n<joint type='hinj'/>\n</body></worldbody></mujoco>"
    with pytest.raises(npc.models.MJCFError) as err:
        npc.models.from_mjcf(bad)
    msg = str(err.value)
    assert err.value.mujoco_message in msg and "invalid keyword: 'hinj'" in msg
    assert "line 4: <joint type='hinj'/>" in msg  # the offending line, quoted
    with pytest.raises(npc.models.MJCFError, match=r"XML_ERROR_MISMATCHED_ELEMENT.*Line number=1"):
        npc.models.from_mjcf("<mujoco><worldbody><body></worldbody></mujoco>")
    with pytest.raises(npc.models.MJCFError, match=r"source=.*needs an MJCF file path.*got int"):
        npc.models.from_mjcf(3)


# ---------------------------------------------------------------------- URDF
def urdf_arm(mesh1: str, mesh2: str) -> str:
    """A 3-link arm: revolute (limited), continuous, revolute, and a fixed end-effector link with mass."""
    inertia = '<inertia ixx="{a}" iyy="{b}" izz="{c}" ixy="{xy}" ixz="{xz}" iyz="{yz}"/>'
    link = ('<link name="{n}"><inertial><origin xyz="{com}" rpy="{rpy}"/><mass value="{m}"/>' + inertia + "</inertial>"
            "{geom}</link>")
    col = '<collision><origin xyz="0 0 0.1"/><geometry><mesh filename="{f}"/></geometry></collision>'
    vis = '<visual><geometry><mesh filename="package://arm_description/meshes/visual/{n}.dae"/></geometry></visual>'
    joint = ('<joint name="{n}" type="{t}"><parent link="{p}"/><child link="{c}"/><origin xyz="{xyz}" rpy="{rpy}"/>'
             '<axis xyz="{ax}"/>{lim}</joint>')
    lim = '<limit lower="-2.0" upper="2.0" effort="80" velocity="2"/>'
    off = dict(xy=0.001, xz=-0.0005, yz=0.0008)
    return (
        '<robot name="urdf_arm">'
        '<link name="base"/>'
        + link.format(n="link1", com="0.01 0 0.15", rpy="0.1 0 0", m=3.0, a=0.03, b=0.032, c=0.01, **off,
                      geom=col.format(f=mesh1) + vis.format(n="link1"))
        + link.format(n="link2", com="0.2 0.01 0", rpy="0 0.2 0.1", m=2.0, a=0.005, b=0.04, c=0.041, **off,
                      geom=col.format(f=mesh2))
        + link.format(n="link3", com="0.15 0 0.01", rpy="0 0 0", m=1.0, a=0.002, b=0.012, c=0.012, **off, geom="")
        + link.format(n="tool", com="0.02 0 0", rpy="0 0 0", m=0.5, a=0.0004, b=0.0005, c=0.0006, xy=1e-5, xz=-2e-5, yz=3e-5, geom="")
        + joint.format(n="j1", t="revolute", p="base", c="link1", xyz="0 0 0.1", rpy="0 0 0", ax="0 0 1", lim=lim)
        + joint.format(n="j2", t="continuous", p="link1", c="link2", xyz="0 0 0.3", rpy="0.3 0 0.2", ax="0 1 0", lim="")
        + joint.format(n="j3", t="revolute", p="link2", c="link3", xyz="0.4 0 0", rpy="0 0 0", ax="0 0.6 0.8", lim=lim)
        + joint.format(n="ee", t="fixed", p="link3", c="tool", xyz="0.3 0 0", rpy="0 0.5 0", ax="1 0 0", lim="")
        + "</robot>"
    )


def rotated_inertia(diag, off, rpy):
    """``fullinertia`` (MJCF order) of a URDF inertia given in a frame rotated by ``rpy`` (extrinsic x-y-z)."""
    from scipy.spatial.transform import Rotation

    (a, b, c), (xy, xz, yz) = diag, off
    inertia = np.array([[a, xy, xz], [xy, b, yz], [xz, yz, c]])
    R = Rotation.from_euler("xyz", rpy).as_matrix()
    out = R @ inertia @ R.T
    return " ".join(repr(float(x)) for x in (out[0, 0], out[1, 1], out[2, 2], out[0, 1], out[0, 2], out[1, 2]))


# the same robot by hand: URDF rpy is extrinsic X-Y-Z (eulerseq="XYZ"); fixed link = a body with no joint
ARM_MJCF_TEMPLATE = """
<mujoco model="urdf_arm_by_hand">
  <compiler angle="radian" eulerseq="XYZ" inertiafromgeom="false"/>
  <worldbody>
    <body name="link1" pos="0 0 0.1">
      <joint name="j1" axis="0 0 1"/>
      <inertial pos="0.01 0 0.15" mass="3" fullinertia="{I1}"/>
      <body name="link2" pos="0 0 0.3" euler="0.3 0 0.2">
        <joint name="j2" axis="0 1 0"/>
        <inertial pos="0.2 0.01 0" mass="2" fullinertia="{I2}"/>
        <body name="link3" pos="0.4 0 0">
          <joint name="j3" axis="0 0.6 0.8"/>
          <inertial pos="0.15 0 0.01" mass="1" fullinertia="0.002 0.012 0.012 0.001 -0.0005 0.0008"/>
          <body name="tool" pos="0.3 0 0" euler="0 0.5 0">
            <inertial pos="0.02 0 0" mass="0.5" fullinertia="0.0004 0.0005 0.0006 1e-5 -2e-5 3e-5"/>
          </body>
        </body>
      </body>
    </body>
  </worldbody>
</mujoco>
"""
OFF = (0.001, -0.0005, 0.0008)
ARM_MJCF = ARM_MJCF_TEMPLATE.format(I1=rotated_inertia((0.03, 0.032, 0.01), OFF, (0.1, 0, 0)),
                                    I2=rotated_inertia((0.005, 0.04, 0.041), OFF, (0, 0.2, 0.1)))


def binary_stl(path):
    """A small tetrahedron as a binary STL (MuJoCo reads binary STL only)."""
    tris = [((0, 0, 0), (0.1, 0, 0), (0, 0.1, 0)), ((0, 0, 0), (0, 0, 0.1), (0.1, 0, 0)),
            ((0, 0, 0), (0, 0.1, 0), (0, 0, 0.1)), ((0.1, 0, 0), (0, 0.1, 0), (0, 0, 0.1))]
    data = b"\0" * 80 + struct.pack("<I", len(tris))
    for t in tris:
        data += struct.pack("<3f", 0, 0, 0) + b"".join(struct.pack("<3f", *v) for v in t) + b"\0\0"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(data)


def pinocchio_terms(urdf: str, Q):
    """``(M, g)`` from Pinocchio's URDF parser; continuous joints take ``(cos, sin)``."""
    pin = pytest.importorskip("pinocchio")
    model = pin.buildModelFromXML(urdf)
    data = model.createData()
    Ms, gs = [], []
    for q in np.asarray(Q):
        x = pin.neutral(model)
        for j in range(1, model.njoints):
            jm = model.joints[j]
            if jm.nq == 2:  # continuous (unbounded revolute)
                x[jm.idx_q:jm.idx_q + 2] = np.cos(q[jm.idx_v]), np.sin(q[jm.idx_v])
            else:
                x[jm.idx_q] = q[jm.idx_v]
        M = pin.crba(model, data, x).copy()
        Ms.append(np.triu(M) + np.triu(M, 1).T)
        gs.append(pin.computeGeneralizedGravity(model, data, x).copy())
    return [np.stack(Ms), np.stack(gs)], model


@pytest.mark.slow
def test_urdf_arm_equals_mjcf_by_hand_and_pinocchio(tmp_path):
    urdf = urdf_arm("package://arm_description/meshes/link1.stl", "meshes/missing_link2.stl")
    # missing meshes are refused by default, naming the file, the link and the fix
    with pytest.raises(npc.models.MJCFError, match=r"collision mesh 'package://arm_description/meshes/link1.stl' of "
                       r"link 'link1' is not there.*package_dirs=.*missing_meshes='drop'"):
        npc.models.from_urdf(urdf)
    # package:// resolves through package_dirs; the missing mesh of link2 is dropped, in the one warning
    binary_stl(tmp_path / "ros" / "arm_description" / "meshes" / "link1.stl")
    with pytest.warns(UserWarning, match=r"collision of link 'link2' \(meshes/missing_link2.stl\)") as rec:
        m = npc.models.from_urdf(urdf, package_dirs=[tmp_path / "ros"], missing_meshes="drop")
    assert len(rec) == 1
    assert (m.name, m.dim, m.joint_names, m.actuation) == ("urdf_arm", 3, ("j1", "j2", "j3"), "generalized")
    assert m.body_names == ("base", "link1", "link2", "link3", "tool")  # fixed links stay bodies
    mj_urdf = mujoco.MjModel.from_xml_string(ARM_MJCF)
    Q, V = random_states(3, 10, seed=5)
    ours = [np.asarray(x) for x in model_terms(m, Q, V)]
    by_hand = c_api_terms(mj_urdf, Q, V)
    for name, a, b in zip(("M", "g", "bias"), ours, by_hand):
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-12, err_msg=f"MJCF by hand: {name}")
    (M_pin, g_pin), pin_model = pinocchio_terms(urdf, Q)
    assert pin_model.nv == 3 and pin_model.nq == 4  # the continuous joint is (cos, sin) in Pinocchio
    np.testing.assert_allclose(ours[0], M_pin, rtol=0, atol=1e-12, err_msg="Pinocchio crba")
    np.testing.assert_allclose(ours[1], g_pin, rtol=0, atol=1e-12, err_msg="Pinocchio gravity")
    # a file source resolves relative meshes from its own folder
    binary_stl(tmp_path / "meshes" / "missing_link2.stl")
    path = tmp_path / "arm.urdf"
    path.write_text(urdf.replace("package://arm_description/", ""))
    binary_stl(tmp_path / "meshes" / "link1.stl")
    m2 = npc.models.from_urdf(path, warn_constraints=False)
    assert m2.mjx_model.model.ngeom == 2  # both collision meshes found; the visual one dropped unread
    np.testing.assert_allclose(np.asarray(model_terms(m2, Q, V)[0]), ours[0], rtol=0, atol=1e-14)


def test_urdf_errors_name_the_problem():
    with pytest.raises(npc.models.MJCFError, match=r"root element <mujoco>.*from_mjcf"):
        npc.models.from_urdf("<mujoco/>")
    with pytest.raises(npc.models.MJCFError, match=r"not well-formed XML: mismatched tag: line 3.*\nline 3: </robot>"):
        npc.models.from_urdf('<robot name="r">\n<link name="a">\n</robot>')
    with pytest.raises(npc.models.MJCFError, match=r"no URDF file 'nowhere.urdf'"):
        npc.models.from_urdf("nowhere.urdf")
    floating = ('<robot name="r"><link name="world"/><link name="a"><inertial><mass value="1"/><inertia ixx="1" '
                'iyy="1" izz="1" ixy="0" ixz="0" iyz="0"/></inertial></link><joint name="base_joint" type="floating">'
                '<parent link="world"/><child link="a"/></joint></robot>')
    with pytest.raises(npc.models.MJCFError, match=r"'base_joint'.*free joint"):
        npc.models.from_urdf(floating)
    with pytest.raises(npc.models.MJCFError, match="missing_meshes"):
        npc.models.from_urdf(floating, missing_meshes="ignore")
