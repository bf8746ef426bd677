<!-- Franka Emika Panda, hand-written from the arm's published kinematics (MuJoCo Menagerie's franka_emika_panda,
     https://github.com/google-deepmind/mujoco_menagerie; no meshes): joint offsets
     0.333 (z), 0.316, 0.0825, -0.0825 / 0.384, 0.088, flange 0.107, the hand turned -45 deg about z, and a
     tool point 0.1 m past the flange between the fingertips. Links are visual capsules that never collide
     (arm self-collision off); the hand and the finger pads collide through the <pair>s a task scene adds.
     Bodies are gravity-compensated so the joint servos track IK targets. -->
<mujoco model="panda">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.005" iterations="5" ls_iterations="8" integrator="implicitfast" cone="pyramidal">
    <flag eulerdamp="disable"/>
  </option>
  <default>
    <default class="panda">
      <joint axis="0 0 1" damping="50" armature="0.1"/>
      <position kp="2000" forcerange="-87 87"/>
      <geom contype="0" conaffinity="0" group="0" density="0"/>
      <default class="panda_link">
        <geom type="capsule" size="0.055" rgba="0.92 0.92 0.94 1"/>
      </default>
      <default class="panda_pad">
        <geom type="box" size="0.009 0.005 0.012" rgba="0.2 0.2 0.22 1" friction="1.5 0.02 0.002" condim="3" solref="0.01 1" solimp="0.95 0.99 0.001"/>
      </default>
      <default class="panda_finger">
        <joint type="slide" axis="0 1 0" range="0 0.04" damping="5" armature="0.01"/>
        <position kp="800" forcerange="-20 20" ctrlrange="0 0.04"/>
      </default>
    </default>
  </default>
  <worldbody>
    <body name="panda_link0" childclass="panda">
      <geom class="panda_link" fromto="0 0 0 0 0 0.2" size="0.07" rgba="0.85 0.85 0.87 1"/>
      <body name="panda_link1" pos="0 0 0.333" gravcomp="1">
        <inertial pos="0 -0.04 -0.05" mass="4.97" diaginertia="0.7 0.7 0.01"/>
        <joint name="joint1" range="-2.8973 2.8973"/>
        <geom class="panda_link" fromto="0 0 -0.13 0 0 0"/>
        <body name="panda_link2" quat="1 -1 0 0" gravcomp="1">
          <inertial pos="0 -0.07 0.03" mass="0.65" diaginertia="0.02 0.02 0.01"/>
          <joint name="joint2" range="-1.7628 1.7628"/>
          <geom class="panda_link" fromto="0 0 0 0 -0.2 0"/>
          <body name="panda_link3" pos="0 -0.316 0" quat="1 1 0 0" gravcomp="1">
            <inertial pos="0.04 0.03 -0.07" mass="3.23" diaginertia="0.04 0.04 0.01"/>
            <joint name="joint3" range="-2.8973 2.8973"/>
            <geom class="panda_link" fromto="0 0 -0.1 0.0825 0 0" size="0.05"/>
            <body name="panda_link4" pos="0.0825 0 0" quat="1 1 0 0" gravcomp="1">
              <inertial pos="-0.05 0.1 0.03" mass="3.59" diaginertia="0.04 0.04 0.01"/>
              <joint name="joint4" range="-3.0718 -0.0698"/>
              <geom class="panda_link" fromto="0 0 0 -0.0825 0.1 0" size="0.05"/>
              <body name="panda_link5" pos="-0.0825 0.384 0" quat="1 -1 0 0" gravcomp="1">
                <inertial pos="0 0.04 -0.1" mass="1.23" diaginertia="0.04 0.04 0.01"/>
                <joint name="joint5" range="-2.8973 2.8973"/>
                <geom class="panda_link" fromto="0 0.08 -0.23 0 0 -0.04" size="0.045"/>
                <body name="panda_link6" quat="1 1 0 0" gravcomp="1">
                  <inertial pos="0.05 -0.01 0.01" mass="1.67" diaginertia="0.01 0.01 0.01"/>
                  <joint name="joint6" range="-0.0175 3.7525"/>
                  <geom class="panda_link" fromto="0 0 -0.02 0.088 0 0" size="0.045"/>
                  <body name="panda_link7" pos="0.088 0 0" quat="1 1 0 0" gravcomp="1">
                    <inertial pos="0 0 0.08" mass="0.74" diaginertia="0.01 0.01 0.01"/>
                    <joint name="joint7" range="-2.8973 2.8973"/>
                    <geom class="panda_link" fromto="0 0 0 0 0 0.09" size="0.04"/>
                    <body name="panda_hand" pos="0 0 0.107" quat="0.9238795 0 0 -0.3826834" gravcomp="1">
                      <inertial pos="0 0 0.03" mass="0.73" diaginertia="0.001 0.0025 0.0017"/>
                      <geom name="panda_hand_box" type="box" size="0.025 0.1 0.025" pos="0 0 0.03" rgba="0.92 0.92 0.94 1" friction="1 0.01 0.001"/>
                      <site name="tool" pos="0 0 0.1" size="0.004" rgba="1 0 0 0" group="4"/>
                      <body name="panda_left_finger" pos="0 0 0.0584" gravcomp="1">
                        <inertial pos="0 0.01 0.03" mass="0.015" diaginertia="0.00001 0.00001 0.00001"/>
                        <joint name="finger_joint1" class="panda_finger"/>
                        <geom name="panda_left_pad" class="panda_pad" pos="0 0.005 0.042"/>
                      </body>
                      <body name="panda_right_finger" pos="0 0 0.0584" gravcomp="1">
                        <inertial pos="0 -0.01 0.03" mass="0.015" diaginertia="0.00001 0.00001 0.00001"/>
                        <joint name="finger_joint2" class="panda_finger" axis="0 -1 0"/>
                        <geom name="panda_right_pad" class="panda_pad" pos="0 -0.005 0.042"/>
                      </body>
                    </body>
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
    <position name="joint1" joint="joint1" class="panda" ctrlrange="-2.8973 2.8973"/>
    <position name="joint2" joint="joint2" class="panda" ctrlrange="-1.7628 1.7628"/>
    <position name="joint3" joint="joint3" class="panda" ctrlrange="-2.8973 2.8973"/>
    <position name="joint4" joint="joint4" class="panda" ctrlrange="-3.0718 -0.0698"/>
    <position name="joint5" joint="joint5" class="panda" ctrlrange="-2.8973 2.8973"/>
    <position name="joint6" joint="joint6" class="panda" ctrlrange="-0.0175 3.7525"/>
    <position name="joint7" joint="joint7" class="panda" ctrlrange="-2.8973 2.8973"/>
    <position name="finger_joint1" joint="finger_joint1" class="panda_finger"/>
    <position name="finger_joint2" joint="finger_joint2" class="panda_finger"/>
  </actuator>
</mujoco>
