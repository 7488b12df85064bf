<!-- BoxPush task scene: the base scene plus a box (free body) and a visual goal line.
     The box is pushed along +x by both closed grippers' pads. Its geom has priority 1 so its own
     friction (0.6) is used against the table and the pads instead of MuJoCo's default max() rule:
     a lower sliding friction than the table 0.8 keeps the push force small; solref 0.02 (softer than the pads) stops the box bouncing off the pads, and the pads can
     still steer it. Sizes are documented in docs/TASKS.md; dail_jax/tasks/box_push.py reads them
     from the model (nothing is duplicated in Python). -->
<mujoco model="dail_box_push">
  <include file="base_scene.xml"/>

  <asset>
    <material name="box_mat" rgba="0.20 0.45 0.85 1"/>
    <material name="goal_mat" rgba="0.10 0.75 0.25 1"/>
  </asset>

  <worldbody>
    <body name="box" pos="0.40 0 0.04">
      <freejoint name="box"/>
      <geom name="box" class="object" type="box" size="0.05 0.14 0.04" mass="0.4" priority="1"
            friction="0.6 0.01 0.001" solref="0.02 1" condim="3" material="box_mat"/>
    </body>
    <!-- goal: the far (+x) edge of the box at the goal pose, drawn as a thin line on the table -->
    <geom name="goal_line" class="visual" type="box" pos="0.61 0 0.0005" size="0.004 0.16 0.0005" material="goal_mat"/>
  </worldbody>
</mujoco>
