"""Actuator limits that mean something (issue 25 item 5): ``Saturation()`` takes ``forcerange``
and the joints' ``actuatorfrcrange``, refuses or warns about a position servo's ``ctrlrange``
(naming the actuator), and ``simulate`` warns once when the nominal law asks more torque than the
model's ranges at the initial states. References: the MuJoCo C API's model fields
(``mujoco.MjModel.from_xml_string``) and its gravity torque (``qfrc_bias`` at rest)."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

mujoco = pytest.importorskip("mujoco")

import netpbc as npc  # noqa: E402
from netpbc.actuators import force_limits, model_force_limits  # noqa: E402
from netpbc.simulation import check_torque_limits, prepare_state  # noqa: E402

ARM = """
<mujoco model="limits_arm">
  <option gravity="0 0 -9.81"/>
  <worldbody>
    <body name="a">
      <joint name="shoulder" type="hinge" axis="0 1 0" {frc}/>
      <inertial pos="0.25 0 0" mass="1.0" diaginertia="0.01 0.02 0.02"/>
      <body name="b" pos="0.5 0 0">
        <joint name="elbow" type="hinge" axis="0 1 0" actuatorfrcrange="-5 5"/>
        <inertial pos="0.2 0 0" mass="0.8" diaginertia="0.005 0.01 0.01"/>
        <body name="c" pos="0.4 0 0">
          <joint name="wrist" type="hinge" axis="0 1 0"/>
          <inertial pos="0.05 0 0" mass="0.3" diaginertia="0.001 0.001 0.001"/>
        </body>
      </body>
    </body>
  </worldbody>
  <actuator>
    <motor name="m_shoulder" joint="shoulder" gear="2" forcerange="-{f} {f}"/>
    <position name="servo_elbow" joint="elbow" kp="100" ctrlrange="-1 1"/>
    {wrist}
  </actuator>
</mujoco>
"""
WRIST_SERVO = '<position name="servo_wrist" joint="wrist" kp="300" ctrlrange="-2 2"/>'
WRIST_MOTOR = '<motor name="m_wrist" joint="wrist" gear="1.5" ctrlrange="-4 4"/>'


def xml(f=30.0, wrist=WRIST_SERVO, frc=""):
    return ARM.format(f=f, wrist=wrist, frc=frc)


def model(text):
    return npc.models.from_mjcf(text, warn_constraints=False)


def test_force_limits_from_the_c_api_fields():
    """Per dof: gear x forcerange (motor), the joint's actuatorfrcrange (the elbow's position servo
    has none of its own), a motor's gear x gain x ctrlrange; a servo's kp x ctrlrange is no limit."""
    for wrist in (WRIST_SERVO, WRIST_MOTOR):
        mj = mujoco.MjModel.from_xml_string(xml(wrist=wrist))
        lim = force_limits(mj)
        sh = mj.actuator("m_shoulder")
        lo0, hi0 = sorted(sh.gear[0] * sh.forcerange)
        el = mj.joint("elbow").id
        assert bool(mj.jnt_actfrclimited[el]) and not bool(mj.actuator("servo_elbow").forcelimited[0])
        np.testing.assert_array_equal(lim.low[:2], [lo0, mj.jnt_actfrcrange[el][0]])
        np.testing.assert_array_equal(lim.high[:2], [hi0, mj.jnt_actfrcrange[el][1]])
        if wrist == WRIST_SERVO:
            a = mj.actuator("servo_wrist")
            assert lim.low[2] == -np.inf and lim.high[2] == np.inf
            assert [s[:2] for s in lim.servos] == [("servo_wrist", "wrist")]
            np.testing.assert_allclose(lim.servos[0][2], a.gainprm[0] * a.ctrlrange)  # kp x ctrlrange, for the message
        else:
            a = mj.actuator("m_wrist")
            np.testing.assert_allclose([lim.low[2], lim.high[2]], a.gear[0] * a.gainprm[0] * a.ctrlrange)
            assert lim.servos == ()
        # the parsed model's mjx.Model gives the same limits as the C API's MjModel
        lm = model_force_limits(model(xml(wrist=wrist)))
        np.testing.assert_array_equal(lm.low, lim.low)
        np.testing.assert_array_equal(lm.high, lim.high)


def test_saturation_warns_or_refuses_on_a_position_servo():
    m = model(xml())
    g = npc.Graph.path(2)
    with pytest.warns(UserWarning, match="'servo_wrist' on joint 'wrist'.*position range, not a torque limit"):
        sat = npc.effects.Saturation().resolve(g, m)
    np.testing.assert_array_equal(np.asarray(sat.high)[0], [60.0, 5.0, np.inf])
    servos_only = """
    <mujoco model="servos"><worldbody><body><joint name="j" axis="0 1 0"/>
      <inertial pos="0.1 0 0" mass="1" diaginertia="0.01 0.01 0.01"/></body></worldbody>
      <actuator><position name="pos_j" joint="j" kp="4000" ctrlrange="-1.5 1.5"/></actuator></mujoco>"""
    with pytest.raises(ValueError, match=r"'pos_j' on joint 'j': kp x ctrlrange = \[-6000, 6000\]"):
        npc.effects.Saturation().resolve(npc.Graph.path(2), model(servos_only))


@pytest.mark.slow
def test_simulate_warns_once_when_the_law_exceeds_a_forcerange():
    """At rest at the set point a computed-torque law asks the gravity torque g(q); MuJoCo's
    qfrc_bias at rest is g(q). With the shoulder's range below it, simulate warns once, naming
    agent, joint, torque and range; not again; not with Saturation; not within the ranges."""
    q_d = np.array([0.3, -0.2, 0.1])
    mj = mujoco.MjModel.from_xml_string(xml(f=1.0, wrist=WRIST_MOTOR))
    d = mujoco.MjData(mj)
    d.qpos[:] = q_d
    mujoco.mj_forward(mj, d)
    g_sh = float(d.qfrc_bias[0])
    assert abs(g_sh) > 2.0  # beyond gear x forcerange = 2 N m
    m = model(xml(f=1.0, wrist=WRIST_MOTOR))
    net = npc.Network(npc.Graph.path(2), m, npc.controllers.SlotineLiSync(Pi=3.5, Delta=1.0, K=12.0),
                      npc.reference.Constant(q_d))
    q0 = np.broadcast_to(q_d, (3, 2, 3)).copy()
    x0, _ = prepare_state(net, q0, None, None)
    with pytest.warns(UserWarning, match="limits_arm") as rec:
        msg = check_torque_limits(net, x0, 0.0)
    assert len(rec) == 1
    assert "joint 'shoulder'" in msg and "[-2, 2] (forcerange)" in msg and "3 of 3 samples" in msg
    asked = float(msg.split("the law asks ")[1].split(" N m")[0])
    np.testing.assert_allclose(asked, g_sh, rtol=1e-3)  # 4 significant digits in the message
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert check_torque_limits(net, x0, 0.0) is None  # once
        sat = net.replace(effects=(npc.effects.Saturation(),))
        assert check_torque_limits(sat, prepare_state(sat, q0, None, None)[0], 0.0) is None
        wide = net.replace(model=model(xml(f=1e3, wrist=WRIST_MOTOR)))
        assert check_torque_limits(wide, x0, 0.0) is None
    # through simulate itself (a new model name: not yet warned)
    m2 = model(xml(f=1.0, wrist=WRIST_MOTOR).replace("limits_arm", "limits_arm2"))
    with pytest.warns(UserWarning, match="limits_arm2': agent 0, joint 'shoulder'"):
        npc.simulate(net.replace(model=m2), q0[:1], None, dt=1e-3, num_steps=2, check_dt="off")
