<!-- The Ant of COSPA's Ant-Weight and Ant-Leg tasks (and Ant-Wear), written by this project.

     Every number is Brax's envs/assets/ant.xml (brax 0.14.2, the Ant COSPA builds on) unless a
     comment says otherwise. Kept from Brax: the torso sphere, four legs of three capsules (a
     fixed hip segment, a thigh on a z-axis hip hinge, a shin on an ankle hinge), 8 motors of
     gear 150, and only the four foot spheres colliding with the floor. Changed: the actuators
     are listed in joint order (Brax lists hip_4 first), so that commands, JointState and
     observations share one order; Brax's <custom> block (its own solver numerics) is dropped.

     cospa_core/tasks/robot_models.py edits this file per hidden parameter z: the torso geom's
     density (Ant-Weight) and every leg length (Ant-Leg), masses following from the geometry;
     or every motor's gain (Ant-Wear: the torque 150 z ctrl). -->
<mujoco model="ant">
  <!-- Degrees as in Brax's file. Masses and inertias from the geoms (inertiafromgeom). -->
  <compiler angle="degree" inertiafromgeom="true"/>
  <!-- Brax: dt 0.01 s and 4 solver iterations; MuJoCo's default Euler integrator (Brax's
       file sets none). The tasks step it 5 times per control step of 0.05 s (Brax n_frames). -->
  <option timestep="0.01" iterations="4"/>
  <default>
    <!-- Brax: hinge armature 1, damping 1. Geoms do not collide (contype 0, conaffinity 0),
         have density 5 and friction (1, 0.5, 0.5). -->
    <joint armature="1" damping="1"/>
    <geom contype="0" conaffinity="0" condim="3" density="5.0" friction="1 0.5 0.5"/>
    <!-- Brax: motors with control range [-1, 1] and gear 150. -->
    <motor ctrlrange="-1 1" gear="150"/>
  </default>
  <!-- Visual only: a checkered floor, so that a video shows the robot's progress. -->
  <asset>
    <texture name="grid" type="2d" builtin="checker" rgb1="0.35 0.4 0.45" rgb2="0.25 0.3 0.35"
             width="256" height="256"/>
    <material name="grid" texture="grid" texrepeat="1 1" texuniform="true"/>
  </asset>
  <worldbody>
    <!-- Brax's floor plane (40 m): conaffinity 1, so that the feet (contype 1) touch it. -->
    <geom name="floor" type="plane" size="40 40 40" conaffinity="1" material="grid"/>
    <!-- Brax: torso at z 0.75 (the tasks reset it to Brax's init_qpos z 0.55), a sphere of
         radius 0.25 on a free joint without armature or damping. -->
    <body name="torso" pos="0 0 0.75">
      <joint name="root" type="free" armature="0" damping="0"/>
      <geom name="torso_geom" type="sphere" size="0.25"/>
      <!-- Each leg, as in Brax: a fixed segment from the torso centre to the hip, (+-0.2,
           +-0.2) in xy; a thigh of the same length on the hip hinge (z axis, +-30 degrees); a
           shin twice as long on the ankle hinge (perpendicular to the leg in the horizontal
           plane, 30 to 70 degrees, the sign per leg as in Brax); capsule radius 0.08; a
           massless foot sphere of radius 0.08 at the tip, the only geom that collides. -->
      <body name="front_left_leg">
        <geom name="aux_1_geom" type="capsule" fromto="0 0 0 0.2 0.2 0" size="0.08"/>
        <body name="aux_1" pos="0.2 0.2 0">
          <joint name="hip_1" axis="0 0 1" range="-30 30"/>
          <geom name="left_leg_geom" type="capsule" fromto="0 0 0 0.2 0.2 0" size="0.08"/>
          <body name="front_left_shin" pos="0.2 0.2 0">
            <joint name="ankle_1" axis="-1 1 0" range="30 70"/>
            <geom name="left_ankle_geom" type="capsule" fromto="0 0 0 0.4 0.4 0" size="0.08"/>
            <geom name="left_foot_geom" type="sphere" pos="0.4 0.4 0" size="0.08" mass="0"
                  contype="1"/>
          </body>
        </body>
      </body>
      <body name="front_right_leg">
        <geom name="aux_2_geom" type="capsule" fromto="0 0 0 -0.2 0.2 0" size="0.08"/>
        <body name="aux_2" pos="-0.2 0.2 0">
          <joint name="hip_2" axis="0 0 1" range="-30 30"/>
          <geom name="right_leg_geom" type="capsule" fromto="0 0 0 -0.2 0.2 0" size="0.08"/>
          <body name="front_right_shin" pos="-0.2 0.2 0">
            <joint name="ankle_2" axis="1 1 0" range="-70 -30"/>
            <geom name="right_ankle_geom" type="capsule" fromto="0 0 0 -0.4 0.4 0" size="0.08"/>
            <geom name="right_foot_geom" type="sphere" pos="-0.4 0.4 0" size="0.08" mass="0"
                  contype="1"/>
          </body>
        </body>
      </body>
      <body name="back_leg">
        <geom name="aux_3_geom" type="capsule" fromto="0 0 0 -0.2 -0.2 0" size="0.08"/>
        <body name="aux_3" pos="-0.2 -0.2 0">
          <joint name="hip_3" axis="0 0 1" range="-30 30"/>
          <geom name="back_leg_geom" type="capsule" fromto="0 0 0 -0.2 -0.2 0" size="0.08"/>
          <body name="back_shin" pos="-0.2 -0.2 0">
            <joint name="ankle_3" axis="-1 1 0" range="-70 -30"/>
            <geom name="third_ankle_geom" type="capsule" fromto="0 0 0 -0.4 -0.4 0" size="0.08"/>
            <geom name="third_foot_geom" type="sphere" pos="-0.4 -0.4 0" size="0.08" mass="0"
                  contype="1"/>
          </body>
        </body>
      </body>
      <body name="right_back_leg">
        <geom name="aux_4_geom" type="capsule" fromto="0 0 0 0.2 -0.2 0" size="0.08"/>
        <body name="aux_4" pos="0.2 -0.2 0">
          <joint name="hip_4" axis="0 0 1" range="-30 30"/>
          <geom name="rightback_leg_geom" type="capsule" fromto="0 0 0 0.2 -0.2 0" size="0.08"/>
          <body name="right_back_shin" pos="0.2 -0.2 0">
            <joint name="ankle_4" axis="1 1 0" range="30 70"/>
            <geom name="fourth_ankle_geom" type="capsule" fromto="0 0 0 0.4 -0.4 0" size="0.08"/>
            <geom name="fourth_foot_geom" type="sphere" pos="0.4 -0.4 0" size="0.08" mass="0"
                  contype="1"/>
          </body>
        </body>
      </body>
    </body>
  </worldbody>
  <actuator>
    <motor name="hip_1" joint="hip_1"/>
    <motor name="ankle_1" joint="ankle_1"/>
    <motor name="hip_2" joint="hip_2"/>
    <motor name="ankle_2" joint="ankle_2"/>
    <motor name="hip_3" joint="hip_3"/>
    <motor name="ankle_3" joint="ankle_3"/>
    <motor name="hip_4" joint="hip_4"/>
    <motor name="ankle_4" joint="ankle_4"/>
  </actuator>
  <keyframe>
    <!-- Brax's init_qpos: torso at z 0.55, upright; hips 0, ankles +-1 rad (57 degrees, inside
         each ankle's range). The tasks reset to it plus noise. -->
    <key name="home" qpos="0 0 0.55 1 0 0 0  0 1  0 -1  0 -1  0 1"/>
  </keyframe>
</mujoco>
