<!--
  dail_jax base scene: two UR5 arms with parallel grippers, a table, a head with
  a stereo camera pair. Every task scene includes this file at the top level:
      <mujoco model="task"><include file="base_scene.xml"/> <worldbody>...</worldbody></mujoco>
  World frame: z up, table top at z = 0 (constants.TABLE_Z), robot looks along +x,
  left arm at +y. Collision bits (contype/conaffinity):
      table   1 / 0     objects 2 / 7     finger pads 4 / 0     everything else 0 / 0
  so only pads-objects, objects-table and objects-objects are ever tested.
  Task objects should use class="object" (or the same bits).
  Solver settings: see docs/SIM.md.
-->
<mujoco model="dail_base">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.005" iterations="5" ls_iterations="8" integrator="Euler" cone="pyramidal"/>
  <size memory="8M"/>

  <visual>
    <headlight ambient="0.3 0.3 0.3" diffuse="0.4 0.4 0.4"/>
    <global offwidth="640" offheight="480"/>
  </visual>

  <default>
    <geom contype="0" conaffinity="0"/>
    <default class="ur5">
      <geom group="1"/>
      <default class="arm_link">
        <geom material="arm_mat"/>
      </default>
      <default class="arm_joint">
        <geom material="joint_mat"/>
      </default>
      <default class="gripper">
        <geom material="gripper_mat"/>
      </default>
      <default class="pad">
        <geom contype="4" conaffinity="0" condim="4" friction="1.5 0.02 0.001" solimp="0.95 0.99 0.001" solref="0.01 1" material="pad_mat"/>
      </default>
    </default>
    <default class="object">
      <geom contype="2" conaffinity="7" condim="6" friction="1 0.01 0.001" solref="0.01 1" group="2"/>
    </default>
    <default class="visual">
      <geom contype="0" conaffinity="0" group="0"/>
    </default>
  </default>

  <asset>
    <!-- at least one material is required: mjx.ray indexes mat_rgba (mujoco-mjx 3.17). -->
    <material name="table_mat" rgba="0.72 0.58 0.42 1"/>
    <material name="floor_mat" rgba="0.35 0.35 0.38 1"/>
    <material name="arm_mat" rgba="0.75 0.78 0.82 1"/>
    <material name="joint_mat" rgba="0.25 0.42 0.62 1"/>
    <material name="gripper_mat" rgba="0.2 0.2 0.22 1"/>
    <material name="pad_mat" rgba="0.1 0.1 0.1 1"/>
    <material name="head_mat" rgba="0.15 0.15 0.18 1"/>
  </asset>

  <worldbody>
    <light name="key" directional="true" pos="0.5 0.5 2.0" dir="-0.3 -0.3 -1" diffuse="0.6 0.6 0.6" specular="0.1 0.1 0.1"/>
    <light name="fill" directional="true" pos="1.5 -0.5 1.5" dir="-0.6 0.3 -0.8" diffuse="0.3 0.3 0.3" specular="0 0 0"/>
    <geom name="floor" class="visual" type="plane" pos="0 0 -0.75" size="3 3 0.1" material="floor_mat"/>
    <geom name="table" type="box" pos="0.4 0 -0.025" size="0.6 0.8 0.025" contype="1" conaffinity="0" condim="3" friction="0.8 0.005 0.0001" material="table_mat"/>

    <!-- head: stereo pair 6.5 cm apart, between and above the arms, looking at the workspace centre (0.45, 0, 0). -->
    <body name="head" pos="-0.12 0 0.80">
      <geom name="head_shell" class="visual" type="box" pos="-0.06 0 0.02" size="0.04 0.09 0.05" material="head_mat"/>
      <geom name="head_post" class="visual" type="capsule" fromto="-0.08 0 -0.03 -0.08 0 -0.80" size="0.025" material="head_mat"/>
      <camera name="head_left" pos="0 0.0325 0" xyaxes="0 -1 0 0.81442 0 0.58027" fovy="60"/>
      <camera name="head_right" pos="0 -0.0325 0" xyaxes="0 -1 0 0.81442 0 0.58027" fovy="60"/>
    </body>

    <include file="ur5_left.xml"/>
    <include file="ur5_right.xml"/>
  </worldbody>

  <actuator>
    <include file="ur5_left_actuators.xml"/>
    <include file="ur5_right_actuators.xml"/>
  </actuator>
</mujoco>
