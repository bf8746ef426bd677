<!-- The Google robot (RT-1 "everyday robot") arm, hand-written from the arm's published kinematics
     (SimplerEnv, https://github.com/simpler-env/SimplerEnv; MuJoCo Menagerie,
     https://github.com/google-deepmind/mujoco_menagerie; no meshes): a base 0.062 m up, torso yaw 0.5945 m
     above it, then shoulder, bicep, elbow, forearm,
     wrist and gripper-roll joints at the listed offsets, a tool point 0.16 m past the roll joint, two
     revolute fingers pivoting at (0, +-0.025, 0.0586), and the head camera about 1.17 m up, tilted down
     0.785 rad. Links are visual capsules that never collide (self-collision off); the finger pads collide
     through the <pair>s a task scene adds. Bodies are gravity-compensated. -->
<mujoco model="google_robot">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.005" iterations="5" ls_iterations="8" integrator="implicitfast" cone="pyramidal">
    <flag eulerdamp="disable"/>
  </option>
  <default>
    <default class="google">
      <joint damping="10" armature="0.1"/>
      <position kp="300" forcerange="-80 80"/>
      <geom contype="0" conaffinity="0" group="0" density="0"/>
      <default class="google_link">
        <geom type="capsule" size="0.045" rgba="0.85 0.85 0.86 1"/>
      </default>
      <default class="google_pad">
        <geom type="box" size="0.012 0.005 0.014" rgba="0.2 0.2 0.22 1" friction="1.5 0.02 0.002" condim="3" solref="0.01 1" solimp="0.95 0.99 0.001"/>
      </default>
      <default class="google_finger">
        <joint type="hinge" axis="1 0 0" range="0.01 1.3" damping="1" armature="0.005"/>
        <position kp="20" forcerange="-3 3" ctrlrange="0.01 1.3"/>
      </default>
    </default>
  </default>
  <worldbody>
    <body name="google_base" pos="0 0 0.062" childclass="google">
      <geom type="cylinder" size="0.25 0.062" rgba="0.3 0.3 0.32 1"/>
      <geom class="google_link" fromto="0 0 0 0 0 0.55" size="0.1" rgba="0.9 0.9 0.9 1"/>
      <body name="google_head" pos="0 0 1.108">
        <geom type="box" size="0.06 0.1 0.05" rgba="0.9 0.9 0.9 1"/>
        <camera name="head" pos="0.07 0 0" xyaxes="0 -1 0 0.7071 0 0.7071" fovy="62"/>
      </body>
      <body name="google_torso" pos="0 0 0.5945" gravcomp="1">
        <inertial pos="0 -0.08 0.05" mass="3" diaginertia="0.05 0.05 0.05"/>
        <joint name="torso" axis="0 0 1" range="-3.14159 3.14159"/>
        <geom class="google_link" fromto="0 0 0 0 -0.167 0.113" size="0.06"/>
        <body name="google_shoulder" pos="0 -0.167 0.113" gravcomp="1">
          <inertial pos="0 0 0.1" mass="2" diaginertia="0.02 0.02 0.005"/>
          <joint name="shoulder" axis="0 1 0" range="-3.14159 3.14159"/>
          <geom class="google_link" fromto="0 0 0 0 0.0023 0.215"/>
          <body name="google_bicep" pos="0 0.0023 0.215" gravcomp="1">
            <inertial pos="0 0 0.09" mass="1.5" diaginertia="0.01 0.01 0.003"/>
            <joint name="bicep" axis="0 0 1" range="-3.14159 3.14159"/>
            <geom class="google_link" fromto="0 0 0 0 -0.064 0.185"/>
            <body name="google_elbow" pos="0 -0.064 0.185" gravcomp="1">
              <inertial pos="0 -0.05 0.05" mass="1.2" diaginertia="0.01 0.01 0.003"/>
              <joint name="elbow" axis="0 1 0" range="-2.6 2.6"/>
              <geom class="google_link" fromto="0 0 0 0 -0.101 0.0915" size="0.04"/>
              <body name="google_forearm" pos="0 -0.101 0.0915" gravcomp="1">
                <inertial pos="0 0 0.13" mass="1" diaginertia="0.008 0.008 0.002"/>
                <joint name="forearm" axis="0 0 1" range="-3.14159 3.14159"/>
                <geom class="google_link" fromto="0 0 0 0 -0.006 0.2735" size="0.04"/>
                <body name="google_wrist" pos="0 -0.006 0.2735" gravcomp="1">
                  <inertial pos="0 0 0.05" mass="0.6" diaginertia="0.002 0.002 0.001"/>
                  <joint name="wrist" axis="0 1 0" range="-2.2 2.2"/>
                  <geom class="google_link" fromto="0 0 0 0 0.006 0.109" size="0.035"/>
                  <body name="google_gripper" pos="0 0.006 0.109" gravcomp="1">
                    <inertial pos="0 0 0.04" mass="0.4" diaginertia="0.001 0.001 0.001"/>
                    <joint name="gripper_roll" axis="0 0 1" range="-3.14159 3.14159"/>
                    <geom name="google_palm" type="box" size="0.04 0.04 0.02" pos="0 0 0.03" rgba="0.25 0.25 0.27 1" friction="1 0.01 0.001"/>
                    <site name="tool" pos="0 0 0.16" size="0.004" rgba="1 0 0 0" group="4"/>
                    <body name="google_left_finger" pos="0 0.025 0.0586" euler="-0.6 0 0" gravcomp="1">
                      <inertial pos="0 0 0.05" mass="0.03" diaginertia="0.00003 0.00003 0.00001"/>
                      <joint name="left_finger" class="google_finger"/>
                      <geom class="google_link" fromto="0 0 0 0 0 0.075" size="0.008" rgba="0.25 0.25 0.27 1"/>
                      <geom name="google_left_pad" class="google_pad" pos="0 -0.004 0.085"/>
                    </body>
                    <body name="google_right_finger" pos="0 -0.025 0.0586" euler="0.6 0 0" gravcomp="1">
                      <inertial pos="0 0 0.05" mass="0.03" diaginertia="0.00003 0.00003 0.00001"/>
                      <joint name="right_finger" class="google_finger" axis="-1 0 0"/>
                      <geom class="google_link" fromto="0 0 0 0 0 0.075" size="0.008" rgba="0.25 0.25 0.27 1"/>
                      <geom name="google_right_pad" class="google_pad" pos="0 0.004 0.085"/>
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
    <position name="torso" joint="torso" class="google" ctrlrange="-3.14159 3.14159"/>
    <position name="shoulder" joint="shoulder" class="google" ctrlrange="-3.14159 3.14159"/>
    <position name="bicep" joint="bicep" class="google" ctrlrange="-3.14159 3.14159"/>
    <position name="elbow" joint="elbow" class="google" ctrlrange="-2.6 2.6"/>
    <position name="forearm" joint="forearm" class="google" ctrlrange="-3.14159 3.14159"/>
    <position name="wrist" joint="wrist" class="google" ctrlrange="-2.2 2.2"/>
    <position name="gripper_roll" joint="gripper_roll" class="google" ctrlrange="-3.14159 3.14159"/>
    <position name="left_finger" joint="left_finger" class="google_finger"/>
    <position name="right_finger" joint="right_finger" class="google_finger"/>
  </actuator>
</mujoco>
