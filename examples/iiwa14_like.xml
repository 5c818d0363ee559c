<!--
  An iiwa14-like 7-joint arm: the KUKA LBR iiwa 14's link frames and link inertials as in MuJoCo
  Menagerie's kuka_iiwa_14 model (masses 5.76, 6.35, 3.5, 3.5, 3.5, 1.8, 1.2 kg), hinges along each
  body's z axis, no geometry, no armature, no joint limits, one motor per joint (no force range).
  Written by benchmarks/rigid_body.py (iiwa14()); tests/test_inertia_scaled.py checks the two agree.

  At the paper's damping K = 12 on every joint its light wrist makes Cor. 1 stiff (RK4 limit about
  2e-4 s); the inertia-scaled gain K = InertiaScaled(12) = 12 M(q) runs at dt = 1e-3
  (docs/THEORY.md, "Inertia-scaled gains"; notebooks/03_gain_tuning.ipynb tunes a ring of six).
-->
<mujoco model="iiwa14_like">
  <compiler angle="radian" inertiafromgeom="false" balanceinertia="true"/>
  <option integrator="RK4"/>
  <worldbody>
    <body name="link1" pos="0 0 0.1575" quat="1 0 0 0">
      <joint name="j1" axis="0 0 1" armature="0"/>
      <inertial pos="0 -0.03 0.12" mass="5.76" diaginertia="0.0333 0.033 0.0123"/>
      <body name="link2" pos="0 0 0.2025" quat="0 0 1 1">
        <joint name="j2" axis="0 0 1" armature="0"/>
        <inertial pos="0.0003 0.059 0.042" mass="6.35" diaginertia="0.0305 0.0304 0.011"/>
        <body name="link3" pos="0 0.2045 0" quat="0 0 1 1">
          <joint name="j3" axis="0 0 1" armature="0"/>
          <inertial pos="0 0.03 0.13" mass="3.5" diaginertia="0.025 0.0238 0.0076"/>
          <body name="link4" pos="0 0 0.2155" quat="1 1 0 0">
            <joint name="j4" axis="0 0 1" armature="0"/>
            <inertial pos="0 0.067 0.034" mass="3.5" diaginertia="0.017 0.0164 0.006"/>
            <body name="link5" pos="0 0.1845 0" quat="0 0 1 1">
              <joint name="j5" axis="0 0 1" armature="0"/>
              <inertial pos="0.0001 0.021 0.076" mass="3.5" diaginertia="0.01 0.0087 0.00449"/>
              <body name="link6" pos="0 0 0.2155" quat="1 1 0 0">
                <joint name="j6" axis="0 0 1" armature="0"/>
                <inertial pos="0 0.0006 0.0004" mass="1.8" diaginertia="0.0049 0.0047 0.0036"/>
                <body name="link7" pos="0 0.081 0" quat="0 0 1 1">
                  <joint name="j7" axis="0 0 1" armature="0"/>
                  <inertial pos="0 0 0.02" mass="1.2" diaginertia="0.001 0.001 0.001"/>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>
  <actuator>
    <motor joint="j1"/>
    <motor joint="j2"/>
    <motor joint="j3"/>
    <motor joint="j4"/>
    <motor joint="j5"/>
    <motor joint="j6"/>
    <motor joint="j7"/>
  </actuator>
</mujoco>
