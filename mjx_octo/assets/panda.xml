<!--
  Franka Emika Panda for mjx_octo, built from primitives only (no meshes), so it loads
  from package data alone and steps fast in MJX.

  Kinematics follow Franka's published modified (Craig) DH parameters: every body frame
  below sits on its joint axis, so joint i rotates about the local z of link i.
  Fingers are fixed geometry (nq = nv = nu = 7). Contacts are disabled and gravity is off:
  the real Franka controller compensates gravity internally, and a reach task needs no
  contact. See docs/ENV.md for the physics numbers and how they were measured.
-->
<mujoco model="mjx_octo_panda">
  <compiler angle="radian" autolimits="true"/>

  <!-- One 0.05 s physics step per 0.05 s control step (FrankaReach n_substeps=1). The servo
       gains (joint damping and actuator kp below) are tied to this timestep: retune together.
       No constraints at all: no contacts, and joint targets are clipped to the joint ranges
       instead of simulating limit constraints, so MJX never runs its constraint solver. -->
  <option timestep="0.05" integrator="Euler" gravity="0 0 0">
    <flag contact="disable" constraint="disable"/>
  </option>

  <visual>
    <global offwidth="640" offheight="640"/>
    <quality shadowsize="0"/>
    <headlight ambient="0.45 0.45 0.45" diffuse="0.35 0.35 0.35" specular="0.05 0.05 0.05"/>
    <rgba haze="0.9 0.92 0.95 1"/>
  </visual>

  <asset>
    <texture name="sky" type="skybox" builtin="gradient" rgb1="0.93 0.95 0.98" rgb2="0.78 0.82 0.88"
      width="64" height="64"/>
    <texture name="floor_tex" type="2d" builtin="checker" rgb1="0.80 0.78 0.74" rgb2="0.72 0.70 0.66"
      width="64" height="64"/>
    <material name="floor" texture="floor_tex" texrepeat="8 8" specular="0" shininess="0"/>
    <material name="white" rgba="0.94 0.94 0.93 1" specular="0.3" shininess="0.3"/>
    <material name="dark" rgba="0.18 0.18 0.20 1" specular="0.2" shininess="0.2"/>
    <material name="target" rgba="0.1 0.85 0.2 0.55" specular="0" emission="0.3"/>
  </asset>

  <default>
    <default class="panda">
      <geom contype="0" conaffinity="0" group="1" material="white"/>
      <!-- Per-joint damping (below) is the servo's velocity gain, see <actuator>. -->
      <joint axis="0 0 1" armature="0.1" damping="0" range="-2.8973 2.8973"/>
      <position ctrlrange="-2.8973 2.8973"/>
      <default class="dark">
        <geom material="dark"/>
      </default>
    </default>
  </default>

  <worldbody>
    <light name="key" pos="0.8 -0.6 2.5" dir="-0.3 0.25 -1" directional="true" castshadow="false"
      diffuse="0.55 0.55 0.55" specular="0.1 0.1 0.1"/>
    <light name="fill" pos="-1 1 2" dir="0.4 -0.4 -1" directional="true" castshadow="false"
      diffuse="0.2 0.2 0.22" specular="0 0 0"/>
    <geom name="floor" type="plane" size="2 2 0.05" material="floor" contype="0" conaffinity="0"/>

    <!-- Fixed above the workspace, in front of and to the right of the arm, looking back at
         it: the whole arm and the whole target zone are in view at 256x256. -->
    <camera name="overhead" pos="1.05 -0.85 1.15" xyaxes="0.757 0.653 0.000 -0.350 0.406 0.844" fovy="50"/>

    <body name="target" mocap="true" pos="0.5 0 0.55">
      <geom name="target_geom" type="sphere" size="0.04" material="target" contype="0"
        conaffinity="0" group="0"/>
    </body>

    <body name="link0" childclass="panda">
      <inertial pos="-0.04 0 0.05" mass="0.63" diaginertia="0.0032 0.0039 0.0043"/>
      <geom name="base" type="cylinder" pos="0 0 0.075" size="0.085 0.075"/>
      <geom name="base_rear" type="box" pos="-0.085 0 0.05" size="0.08 0.07 0.05"/>
      <geom name="base_plate" type="box" class="dark" pos="-0.04 0 0.006" size="0.15 0.11 0.006"/>
      <geom name="base_ring" type="cylinder" class="dark" pos="0 0 0.148" size="0.065 0.006"/>

      <body name="link1" pos="0 0 0.333">
        <inertial pos="0 -0.02 -0.07" mass="4.97" diaginertia="0.040 0.038 0.010"/>
        <joint name="joint1" damping="1400"/>
        <geom name="link1_tube" type="cylinder" fromto="0 0 -0.18 0 0 -0.04" size="0.06"/>
        <geom name="link1_cap" type="cylinder" fromto="0 -0.065 0 0 0.065 0" size="0.06"/>

        <body name="link2" quat="0.7071068 -0.7071068 0 0">
          <inertial pos="0 -0.07 0.03" mass="0.65" diaginertia="0.008 0.0028 0.0080"/>
          <joint name="joint2" damping="2700" range="-1.7628 1.7628"/>
          <geom name="link2_ring" type="cylinder" class="dark" fromto="0 0 0.066 0 0 0.078" size="0.058"/>
          <geom name="link2_tube" type="capsule" fromto="0 -0.04 0 0 -0.19 0" size="0.058"/>

          <body name="link3" pos="0 -0.316 0" quat="0.7071068 0.7071068 0 0">
            <inertial pos="0.03 0.02 -0.07" mass="3.23" diaginertia="0.037 0.036 0.011"/>
            <joint name="joint3" damping="1400"/>
            <geom name="link3_ring" type="cylinder" class="dark" fromto="0 0 -0.13 0 0 -0.118" size="0.056"/>
            <geom name="link3_tube" type="capsule" fromto="0 0 -0.11 0 0 -0.03" size="0.056"/>
            <geom name="link3_bridge" type="box" pos="0.04 0 0" size="0.045 0.05 0.05"/>
            <geom name="link3_cap" type="cylinder" fromto="0.0825 -0.06 0 0.0825 0.06 0" size="0.056"/>

            <body name="link4" pos="0.0825 0 0" quat="0.7071068 0.7071068 0 0">
              <inertial pos="-0.05 0.1 0.03" mass="3.59" diaginertia="0.028 0.020 0.026"/>
              <joint name="joint4" damping="1000" range="-3.0718 -0.0698"/>
              <geom name="link4_ring" type="cylinder" class="dark" fromto="0 0 0.062 0 0 0.074" size="0.054"/>
              <geom name="link4_bridge" type="box" pos="-0.04 0.02 0" size="0.045 0.05 0.052"/>
              <geom name="link4_cap" type="cylinder" fromto="-0.0825 0.06 0 -0.0825 0.12 0" size="0.054"/>

              <body name="link5" pos="-0.0825 0.384 0" quat="0.7071068 -0.7071068 0 0">
                <inertial pos="0 0.04 -0.1" mass="1.23" diaginertia="0.036 0.030 0.009"/>
                <joint name="joint5" damping="145"/>
                <geom name="link5_ring" type="cylinder" class="dark" fromto="0 0 -0.255 0 0 -0.243" size="0.052"/>
                <geom name="link5_tube" type="capsule" fromto="0 0 -0.235 0 0 -0.06" size="0.05"/>
                <geom name="link5_fin" type="box" class="dark" pos="0 0.045 -0.2" size="0.03 0.025 0.06"/>
                <geom name="link5_cap" type="cylinder" fromto="0 -0.055 0 0 0.055 0" size="0.05"/>

                <body name="link6" quat="0.7071068 0.7071068 0 0">
                  <inertial pos="0.06 -0.01 -0.01" mass="1.67" diaginertia="0.0025 0.0045 0.0055"/>
                  <joint name="joint6" damping="155" range="-0.0175 3.7525"/>
                  <geom name="link6_ring" type="cylinder" class="dark" fromto="0 0 -0.067 0 0 -0.055" size="0.05"/>
                  <geom name="link6_arm" type="box" pos="0.045 0 -0.0" size="0.05 0.045 0.048"/>
                  <geom name="link6_cap" type="cylinder" fromto="0.088 0 0 0.088 0.05 0" size="0.046"/>

                  <body name="link7" pos="0.088 0 0" quat="0.7071068 0.7071068 0 0">
                    <inertial pos="0.01 0 0.06" mass="0.74" diaginertia="0.012 0.010 0.005"/>
                    <joint name="joint7" damping="105"/>
                    <geom name="link7_tube" type="cylinder" fromto="0 0 -0.01 0 0 0.075" size="0.045"/>
                    <geom name="link7_flange" type="cylinder" class="dark" fromto="0 0 0.075 0 0 0.107" size="0.04"/>

                    <body name="hand" pos="0 0 0.107" quat="0.9238795 0 0 -0.3826834">
                      <inertial pos="0 0 0.04" mass="0.73" diaginertia="0.0025 0.001 0.0017"/>
                      <geom name="hand_mount" type="cylinder" class="dark" fromto="0 0 0 0 0 0.012" size="0.035"/>
                      <geom name="hand_body" type="box" pos="0 0 0.035" size="0.025 0.095 0.024"/>
                      <geom name="hand_strip" type="box" class="dark" pos="0 0 0.0545" size="0.022 0.09 0.0045"/>
                      <geom name="finger_left" type="box" pos="0 0.022 0.083" size="0.011 0.009 0.026"/>
                      <geom name="pad_left" type="box" class="dark" pos="0 0.0125 0.095" size="0.0095 0.0015 0.012"/>
                      <geom name="finger_right" type="box" pos="0 -0.022 0.083" size="0.011 0.009 0.026"/>
                      <geom name="pad_right" type="box" class="dark" pos="0 -0.0125 0.095" size="0.0095 0.0015 0.012"/>
                      <!-- Franka's published flange-to-TCP offset for the hand is 0.1034 m. -->
                      <site name="fingertip" pos="0 0 0.1034" size="0.006" rgba="1 0.3 0.2 0.8" group="4"/>
                      <!-- 10 cm out on the hand's -x side, looking along the fingers (hand +z), tilted
                           toward them and toward hand +y (= forward at home): fingers at the bottom. -->
                      <camera name="wrist" pos="-0.1 0 0.01" xyaxes="0.000 -0.955 0.296 -0.927 0.111 0.358" fovy="75"/>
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

  <!-- Stiff, heavily damped joint servos (the Franka's own joint controller, idealised):
       the servo's damping is the joint damping above, which MuJoCo's Euler integrator
       treats implicitly. damping = 50 * M_ii(home) / timestep makes it dominate the
       joint-space inertia, and kp = damping / timestep makes each physics step land
       (almost) exactly on the target. See docs/ENV.md for the measured tracking. -->
  <actuator>
    <position class="panda" name="actuator1" joint="joint1" kp="28000"/>
    <position class="panda" name="actuator2" joint="joint2" kp="54000" ctrlrange="-1.7628 1.7628"/>
    <position class="panda" name="actuator3" joint="joint3" kp="28000"/>
    <position class="panda" name="actuator4" joint="joint4" kp="20000" ctrlrange="-3.0718 -0.0698"/>
    <position class="panda" name="actuator5" joint="joint5" kp="2900"/>
    <position class="panda" name="actuator6" joint="joint6" kp="3100" ctrlrange="-0.0175 3.7525"/>
    <position class="panda" name="actuator7" joint="joint7" kp="2100"/>
  </actuator>

  <keyframe>
    <key name="home" qpos="0 0 0 -1.57079 0 1.57079 -0.7853" ctrl="0 0 0 -1.57079 0 1.57079 -0.7853"/>
  </keyframe>
</mujoco>
