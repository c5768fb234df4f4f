<!--
  JAKA Zu 7, dynamics-only MJCF for diffctrl (no meshes, no collision geometry).

  Provenance: link frames, joint axes and ranges, masses, centres of mass and full inertia
  tensors are transcribed from jaka_zu7.urdf of JakaCobot/jaka_robot
  (jaka_robot_v2.2/src/jaka_description/urdf/jaka_zu7.urdf, commit
  612a59d52ec92c85883a8bf38c7ec56281327d3a; a SolidWorks-to-URDF export, no upstream licence).
  The URDF itself is not shipped.  Changes against it:
  * the URDF's 1.5708 rad twists are written as exact quarter turns (quaternions below);
  * masses and inertias are the URDF's figures (a steel-density CAD export, 91.9 kg in all);
    the plant loader (diffctrl/plants/mjx_arm.py) scales them uniformly to the configured
    total mass (22 kg by default, the Zu 7's catalogue weight), keeping the centres of mass;
  * the URDF's effort limits (2000/1500/1500/1000/1000/1000 N m) are placeholders; the motor
    ctrlrange below is a Zu 7-class estimate (150 N m for J1-J3, 28 N m for J4-J6, the joint
    torque ratings of the comparable 5 kg-payload UR5e), see docs/paper-notes.md (section "JAKA Zu 7");
  * no armature, damping or friction (the nominal model); the true plant adds friction itself.
  Body frames coincide with the modified (Craig) D-H frames of the paper's Table 2 with
  theta_i = q_i (no joint offsets, same directions), except d1 = 120.15 mm here (143.4 mm in
  the paper): a constant shift along the J1 (gravity) axis that leaves M, C and G unchanged.
-->
<mujoco model="jaka_zu7">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.001" integrator="Euler" gravity="0 0 -9.81">
    <flag contact="disable" eulerdamp="disable"/>
  </option>
  <default>
    <joint type="hinge" axis="0 0 1" armature="0" damping="0" frictionloss="0"/>
    <geom contype="0" conaffinity="0"/>
    <motor gear="1" ctrllimited="true"/>
  </default>
  <worldbody>
    <body name="Link_0">
      <inertial pos="0.00096371 8.8222E-08 0.019555" mass="4.0392"
                fullinertia="0.0048763 0.0068003 0.010618 -1.8056E-07 2.5196E-05 -1.7678E-09"/>
      <body name="Link_1" pos="0 0 0.12015">
        <joint name="joint_1" range="-6.28 6.28"/>
        <inertial pos="-2.5186E-07 0.0033226 -0.001509" mass="15.135"
                  fullinertia="0.044302 0.043091 0.030523 1.5349E-07 -6.1966E-07 1.4326E-05"/>
        <body name="Link_2" quat="0.7071067811865476 0.7071067811865476 0 0">
          <joint name="joint_2" range="-1.48 4.62"/>
          <inertial pos="0.18 8.8001E-09 -0.14308" mass="42.872"
                    fullinertia="0.1014 1.1119 1.0844 -1.1106E-06 -1.3363E-07 2.9045E-08"/>
          <body name="Link_3" pos="0.36 0 0">
            <joint name="joint_3" range="-3.05 3.05"/>
            <inertial pos="0.15515 5.4643E-08 -0.012576" mass="16.562"
                      fullinertia="0.020968 0.28365 0.27848 -3.9001E-06 -0.018394 -1.2859E-07"/>
            <body name="Link_4" pos="0.30353 0 -0.11501">
              <joint name="joint_4" range="-1.48 4.62"/>
              <inertial pos="-2.1345E-06 -0.0058004 0.0026717" mass="5.5525"
                        fullinertia="0.0092564 0.0052251 0.0089683 1.1341E-07 -1.2578E-08 -8.3499E-05"/>
              <body name="Link_5" pos="0 -0.1135 0" quat="0.7071067811865476 0.7071067811865476 0 0">
                <joint name="joint_5" range="-6.28 6.28"/>
                <inertial pos="-2.0304E-06 -0.0028889 -0.0023424" mass="6.3339"
                          fullinertia="0.012993 0.0058454 0.0127 -1.0764E-07 5.8559E-09 4.5426E-05"/>
                <body name="Link_6" pos="0 0.107 0" quat="0.7071067811865476 -0.7071067811865476 0 0">
                  <joint name="joint_6" range="-6.28 6.28"/>
                  <inertial pos="2.7652E-05 -1.3485E-05 -0.021245" mass="1.4169"
                            fullinertia="0.00071853 0.00072375 0.0011337 -6.9778E-07 -6.378E-07 8.3072E-07"/>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>
  <actuator>
    <motor name="joint_1" joint="joint_1" ctrlrange="-150 150"/>
    <motor name="joint_2" joint="joint_2" ctrlrange="-150 150"/>
    <motor name="joint_3" joint="joint_3" ctrlrange="-150 150"/>
    <motor name="joint_4" joint="joint_4" ctrlrange="-28 28"/>
    <motor name="joint_5" joint="joint_5" ctrlrange="-28 28"/>
    <motor name="joint_6" joint="joint_6" ctrlrange="-28 28"/>
  </actuator>
</mujoco>
