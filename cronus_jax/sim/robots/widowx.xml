<!-- WidowX 250 6DOF, hand-written from the arm's published kinematics
     (SimplerEnv, https://github.com/simpler-env/SimplerEnv; MuJoCo Menagerie,
     https://github.com/google-deepmind/mujoco_menagerie; no meshes).
     Links are visual capsules (contype/conaffinity 0, so the arm never self-collides); only the palm and
     the two finger pads collide, through the <pair>s a task scene adds. Bodies are gravity-compensated
     (gravcomp 1) so the joint position servos track IK targets without a steady sag. The base sits at the
     world origin, facing +x; the tool point (site "tool") is 0.094 m past the wrist-rotate joint along x. -->
<mujoco model="widowx250s">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.005" iterations="5" ls_iterations="8" integrator="implicitfast" cone="pyramidal">
    <flag eulerdamp="disable"/>
  </option>
  <default>
    <default class="widowx">
      <joint damping="2" armature="0.05" frictionloss="0"/>
      <position kp="60" kv="0" forcerange="-30 30"/>
      <geom contype="0" conaffinity="0" group="0" density="0"/>
      <default class="widowx_link">
        <geom type="capsule" size="0.02" rgba="0.15 0.15 0.17 1"/>
      </default>
      <default class="widowx_pad">
        <geom type="box" size="0.012 0.004 0.011" rgba="0.75 0.75 0.78 1" friction="1.5 0.02 0.002" condim="3" solref="0.01 1" solimp="0.95 0.99 0.001"/>
      </default>
      <default class="widowx_finger">
        <joint type="slide" axis="0 1 0" range="0.015 0.037" damping="5" armature="0.01"/>
        <position kp="400" kv="0" forcerange="-8 8" ctrlrange="0.015 0.037"/>
      </default>
    </default>
  </default>
  <worldbody>
    <body name="widowx_base" childclass="widowx">
      <geom name="widowx_base_vis" type="box" size="0.06 0.06 0.036" pos="0 0 0.036" rgba="0.12 0.12 0.14 1"/>
      <body name="widowx_shoulder_link" pos="0 0 0.072" gravcomp="1">
        <inertial pos="0 0 0.02" mass="0.48" diaginertia="0.0004 0.0004 0.0004"/>
        <joint name="waist" axis="0 0 1" range="-3.14159 3.14159"/>
        <geom class="widowx_link" fromto="0 0 0 0 0 0.03865" size="0.035"/>
        <body name="widowx_upper_arm_link" pos="0 0 0.03865" gravcomp="1">
          <inertial pos="0.02 0 0.12" mass="0.43" diaginertia="0.002 0.002 0.0003"/>
          <joint name="shoulder" axis="0 1 0" range="-1.885 1.990"/>
          <geom class="widowx_link" fromto="0 0 0 0.04975 0 0.25" size="0.022"/>
          <body name="widowx_upper_forearm_link" pos="0.04975 0 0.25" gravcomp="1">
            <inertial pos="0.1 0 0" mass="0.23" diaginertia="0.0002 0.001 0.001"/>
            <joint name="elbow" axis="0 1 0" range="-2.147 1.606"/>
            <geom class="widowx_link" fromto="0 0 0 0.175 0 0" size="0.02"/>
            <body name="widowx_lower_forearm_link" pos="0.175 0 0" gravcomp="1">
              <inertial pos="0.04 0 0" mass="0.2" diaginertia="0.0001 0.0003 0.0003"/>
              <joint name="forearm_roll" axis="1 0 0" range="-3.14159 3.14159"/>
              <geom class="widowx_link" fromto="0 0 0 0.075 0 0" size="0.018"/>
              <body name="widowx_wrist_link" pos="0.075 0 0" gravcomp="1">
                <inertial pos="0.03 0 0" mass="0.08" diaginertia="0.00003 0.00003 0.00003"/>
                <joint name="wrist_angle" axis="0 1 0" range="-1.745 2.147"/>
                <geom class="widowx_link" fromto="0 0 0 0.065 0 0" size="0.016"/>
                <body name="widowx_gripper_link" pos="0.065 0 0" gravcomp="1">
                  <inertial pos="0.03 0 0" mass="0.1" diaginertia="0.00005 0.00005 0.00005"/>
                  <joint name="wrist_rotate" axis="1 0 0" range="-3.14159 3.14159"/>
                  <geom name="widowx_palm" type="box" size="0.02 0.03 0.015" pos="0.035 0 0" rgba="0.15 0.15 0.17 1" friction="1 0.01 0.001"/>
                  <site name="tool" pos="0.094 0 0" size="0.004" rgba="1 0 0 0" group="4"/>
                  <body name="widowx_left_finger" pos="0 0 0" gravcomp="1">
                    <inertial pos="0.08 0.02 0" mass="0.02" diaginertia="0.000005 0.000005 0.000005"/>
                    <joint name="left_finger" class="widowx_finger" axis="0 1 0"/>
                    <geom name="widowx_left_pad" class="widowx_pad" pos="0.084 -0.007 0"/>
                  </body>
                  <body name="widowx_right_finger" pos="0 0 0" gravcomp="1">
                    <inertial pos="0.08 -0.02 0" mass="0.02" diaginertia="0.000005 0.000005 0.000005"/>
                    <joint name="right_finger" class="widowx_finger" axis="0 -1 0"/>
                    <geom name="widowx_right_pad" class="widowx_pad" pos="0.084 0.007 0"/>
                  </body>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>
  <actuator>
    <position name="waist" joint="waist" class="widowx" ctrlrange="-3.14159 3.14159"/>
    <position name="shoulder" joint="shoulder" class="widowx" ctrlrange="-1.885 1.990"/>
    <position name="elbow" joint="elbow" class="widowx" ctrlrange="-2.147 1.606"/>
    <position name="forearm_roll" joint="forearm_roll" class="widowx" ctrlrange="-3.14159 3.14159"/>
    <position name="wrist_angle" joint="wrist_angle" class="widowx" ctrlrange="-1.745 2.147"/>
    <position name="wrist_rotate" joint="wrist_rotate" class="widowx" ctrlrange="-3.14159 3.14159"/>
    <position name="left_finger" joint="left_finger" class="widowx_finger"/>
    <position name="right_finger" joint="right_finger" class="widowx_finger"/>
  </actuator>
</mujoco>
