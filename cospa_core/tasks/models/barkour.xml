<!-- A Barkour-like quadruped for COSPA's Barkour-Weight task, written by this project.

     Sources. [vB]: google_barkour_vb/barkour_vb_mjx.xml of mujoco_menagerie (commit 022b235),
     the robot the paper's MJX Barkour policy ran on. [tut]: the MJX tutorial's Barkour
     environment (mjx/tutorial.ipynb), which trained that policy and overrides vB's damping and
     gains. vB's meshes are not shipped: the legs are drawn as capsules that do not collide,
     and only the foot spheres touch the floor, as in vB.

     Frames. vB places each body in a mesh frame; here every body frame is parallel to the
     torso's (x forward, y left, z up) at qpos 0, and each number below is vB's, re-expressed
     in that frame by compiling vB (meshes removed) with MuJoCo 4.0.1 and reading the joint
     anchors, joint axes, foot centres and the inertias in world coordinates at qpos 0. The
     joint axes and so the signs and ranges of the angles are vB's. Left and right legs, and
     front and hind legs, are mirror images; vB's legs differ from the mirror by at most 0.2 mm.

     cospa_core/tasks/robot_models.py scales the torso's mass and inertia by z (Barkour-Weight),
     or every actuator's gain, bias and force range (Barkour-Wear: z times the force). -->
<mujoco model="barkour">
  <compiler angle="radian"/>
  <!-- [tut]: physics step 0.004 s, 5 per control step of 0.02 s. [vB]'s MJX numerics: 1 solver
       iteration, 5 line-search iterations, implicit Euler damping off. -->
  <option timestep="0.004" iterations="1" ls_iterations="5">
    <flag eulerdamp="disable"/>
  </option>
  <default>
    <!-- [tut]: joint damping 0.5239 (vB: 0.024). [vB]: armature 0.011. -->
    <joint damping="0.5239" armature="0.011"/>
    <!-- Visual geoms: no contact, no mass (each body has an explicit inertial). -->
    <geom contype="0" conaffinity="0" group="1" rgba="0.6 0.8 0.9 1"/>
    <!-- Position actuators, [vB]'s affine form: force = Kp (target - q) - Kd qdot, with
         [vB]'s Kd 0.5 and its +-18 N m torque limit. Kp 140, 4 x [tut]'s 35 (vB: 50): at 35
         the robot cannot stand under Barkour-Weight's payloads z >= 2.5 with targets within
         the task's home +- 0.3 rad (it sinks below the 0.18 m termination height), while at
         140 it stands under every payload with at most 13 N m
         (benchmarks/barkour_payload.py, results/barkour_payload.json). -->
    <general biastype="affine" gainprm="140 0 0" biasprm="0 -140 -0.5" forcerange="-18 18"/>
    <!-- [vB] joint and control ranges (rad). -->
    <default class="abduction">
      <joint range="-1.0472 1.0472"/>
      <general ctrlrange="-0.9472 0.9472"/>
    </default>
    <default class="hip">
      <joint range="-1.54706 3.02902" axis="0 -1 0"/>
      <general ctrlrange="-1.44706 2.92902"/>
    </default>
    <default class="knee">
      <joint range="0 2.44346" axis="0 1 0"/>
      <general ctrlrange="0.1 2.34346"/>
    </default>
    <!-- [vB] foot: sphere of radius 0.0175 at (0.2142, 0, -0.0780) from the knee at qpos 0
         (0.228 m of shin), friction (0.8, 0.02, 0.01), solimp (0.015, 1, 0.031); collides with
         the floor only (contype 0, conaffinity 1). -->
    <default class="foot">
      <geom type="sphere" size="0.0175" pos="0.2142 0 -0.0780" contype="0" conaffinity="1"
            group="0" friction="0.8 0.02 0.01" solimp="0.015 1 0.031" rgba="0.2 0.4 0.7 1"/>
    </default>
  </default>
  <!-- Visual only: a checkered floor, so that a video shows the robot's progress. -->
  <asset>
    <texture name="grid" type="2d" builtin="checker" rgb1="0.35 0.4 0.45" rgb2="0.25 0.3 0.35"
             width="256" height="256"/>
    <material name="grid" texture="grid" texrepeat="1 1" texuniform="true"/>
  </asset>
  <worldbody>
    <!-- A floor with MuJoCo's default friction; contacts take the larger friction of the two
         geoms, so foot-floor contacts have (1, 0.02, 0.01). -->
    <geom name="floor" type="plane" size="20 20 0.1" contype="1" conaffinity="0" group="0"
          material="grid"/>
    <!-- [vB] home height: the torso at z 0.28 puts the feet on the floor at the home pose. -->
    <body name="torso" pos="0 0 0.28">
      <freejoint name="torso"/>
      <!-- [vB] torso: 6.04352 kg, centre of mass and inertia in world axes at qpos 0
           (Ixx Iyy Izz Ixy Ixz Iyz, kg m^2). -->
      <inertial pos="0.0055 -0.0004 0.0084" mass="6.04352"
                fullinertia="0.05125 0.12027 0.14455 -0.00012 -0.0032 -0.00006"/>
      <geom name="torso_geom" type="box" size="0.2 0.07 0.05" rgba="0.8 0.75 0.9 1"/>
      <!-- Each leg: [vB] abduction anchor at (+-0.1717, +0.0892 | -0.0908, 0) on the torso,
           axis -x on the left and +x on the right; hip anchor (+-0.065, +-0.0309, 0) further
           out (forward on the front legs, back on the hind legs), axis -y; knee anchor
           (-0.19, +-0.0696, 0) from the hip, axis +y. [vB] masses: abduction 0.787 kg, upper
           leg 1.155 kg, lower leg 0.171238 kg; centres of mass and inertias in world axes. -->
      <body name="abduction_front_left" pos="0.1717 0.0892 0">
        <inertial pos="0.0602 0.0055 0.0003" mass="0.787"
                  fullinertia="0.00100 0.00144 0.00117 -0.00001 0 0"/>
        <joint name="abduction_front_left" class="abduction" axis="-1 0 0"/>
        <body name="upper_leg_front_left" pos="0.065 0.0309 0">
          <inertial pos="-0.0241 0.0453 0.0040" mass="1.155"
                    fullinertia="0.00141 0.00551 0.00516 0.00068 0.00036 -0.00010"/>
          <joint name="hip_front_left" class="hip"/>
          <geom type="capsule" fromto="0 0 0 -0.19 0.0696 0" size="0.02"/>
          <body name="lower_leg_front_left" pos="-0.19 0.0696 0">
            <inertial pos="0.0896 0 -0.0302" mass="0.171238"
                      fullinertia="0.00014 0.00137 0.00125 0 0.00036 0"/>
            <joint name="knee_front_left" class="knee"/>
            <geom type="capsule" fromto="0 0 0 0.2142 0 -0.0780" size="0.012"/>
            <geom name="foot_front_left" class="foot"/>
          </body>
        </body>
      </body>
      <body name="abduction_hind_left" pos="-0.1718 0.0892 0">
        <inertial pos="-0.0602 0.0055 -0.0003" mass="0.787"
                  fullinertia="0.00100 0.00144 0.00117 0.00001 0 0"/>
        <joint name="abduction_hind_left" class="abduction" axis="-1 0 0"/>
        <body name="upper_leg_hind_left" pos="-0.065 0.0309 0">
          <inertial pos="-0.0241 0.0453 0.0040" mass="1.155"
                    fullinertia="0.00141 0.00551 0.00516 0.00068 0.00036 -0.00010"/>
          <joint name="hip_hind_left" class="hip"/>
          <geom type="capsule" fromto="0 0 0 -0.19 0.0696 0" size="0.02"/>
          <body name="lower_leg_hind_left" pos="-0.19 0.0696 0">
            <inertial pos="0.0896 0 -0.0302" mass="0.171238"
                      fullinertia="0.00014 0.00137 0.00125 0 0.00036 0"/>
            <joint name="knee_hind_left" class="knee"/>
            <geom type="capsule" fromto="0 0 0 0.2142 0 -0.0780" size="0.012"/>
            <geom name="foot_hind_left" class="foot"/>
          </body>
        </body>
      </body>
      <body name="abduction_front_right" pos="0.1717 -0.0908 0">
        <inertial pos="0.0602 -0.0055 -0.0003" mass="0.787"
                  fullinertia="0.00100 0.00144 0.00117 0.00001 0 0"/>
        <joint name="abduction_front_right" class="abduction" axis="1 0 0"/>
        <body name="upper_leg_front_right" pos="0.065 -0.0309 0">
          <inertial pos="-0.0241 -0.0453 0.0040" mass="1.155"
                    fullinertia="0.00141 0.00551 0.00516 -0.00068 0.00036 0.00010"/>
          <joint name="hip_front_right" class="hip"/>
          <geom type="capsule" fromto="0 0 0 -0.19 -0.0696 0" size="0.02"/>
          <body name="lower_leg_front_right" pos="-0.19 -0.0696 0">
            <inertial pos="0.0896 0 -0.0302" mass="0.171238"
                      fullinertia="0.00014 0.00137 0.00125 0 0.00036 0"/>
            <joint name="knee_front_right" class="knee"/>
            <geom type="capsule" fromto="0 0 0 0.2142 0 -0.0780" size="0.012"/>
            <geom name="foot_front_right" class="foot"/>
          </body>
        </body>
      </body>
      <body name="abduction_hind_right" pos="-0.1718 -0.0908 0">
        <inertial pos="-0.0602 -0.0055 0.0003" mass="0.787"
                  fullinertia="0.00100 0.00144 0.00117 -0.00001 0 0"/>
        <joint name="abduction_hind_right" class="abduction" axis="1 0 0"/>
        <body name="upper_leg_hind_right" pos="-0.065 -0.0309 0">
          <inertial pos="-0.0241 -0.0453 0.0040" mass="1.155"
                    fullinertia="0.00141 0.00551 0.00516 -0.00068 0.00036 0.00010"/>
          <joint name="hip_hind_right" class="hip"/>
          <geom type="capsule" fromto="0 0 0 -0.19 -0.0696 0" size="0.02"/>
          <body name="lower_leg_hind_right" pos="-0.19 -0.0696 0">
            <inertial pos="0.0896 0 -0.0302" mass="0.171238"
                      fullinertia="0.00014 0.00137 0.00125 0 0.00036 0"/>
            <joint name="knee_hind_right" class="knee"/>
            <geom type="capsule" fromto="0 0 0 0.2142 0 -0.0780" size="0.012"/>
            <geom name="foot_hind_right" class="foot"/>
          </body>
        </body>
      </body>
    </body>
  </worldbody>
  <!-- [vB] actuator order: per leg abduction, hip, knee; legs front left, hind left, front
       right, hind right (the joint order too). -->
  <actuator>
    <general name="abduction_front_left" class="abduction" joint="abduction_front_left"/>
    <general name="hip_front_left" class="hip" joint="hip_front_left"/>
    <general name="knee_front_left" class="knee" joint="knee_front_left"/>
    <general name="abduction_hind_left" class="abduction" joint="abduction_hind_left"/>
    <general name="hip_hind_left" class="hip" joint="hip_hind_left"/>
    <general name="knee_hind_left" class="knee" joint="knee_hind_left"/>
    <general name="abduction_front_right" class="abduction" joint="abduction_front_right"/>
    <general name="hip_front_right" class="hip" joint="hip_front_right"/>
    <general name="knee_front_right" class="knee" joint="knee_front_right"/>
    <general name="abduction_hind_right" class="abduction" joint="abduction_hind_right"/>
    <general name="hip_hind_right" class="hip" joint="hip_hind_right"/>
    <general name="knee_hind_right" class="knee" joint="knee_hind_right"/>
  </actuator>
  <keyframe>
    <!-- [vB] home: torso at z 0.28, upright; every leg (abduction 0, hip 0.5, knee 1.0), the
         position targets it holds (ctrl). -->
    <key name="home"
         qpos="0 0 0.28 1 0 0 0  0 0.5 1  0 0.5 1  0 0.5 1  0 0.5 1"
         ctrl="0 0.5 1  0 0.5 1  0 0.5 1  0 0.5 1"/>
  </keyframe>
</mujoco>
