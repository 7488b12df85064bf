<!-- Pick task scene: the base scene plus a toy apple and a toy orange (free bodies, ~7 cm). -->
<mujoco model="dail_pick">
  <include file="base_scene.xml"/>

  <asset>
    <material name="apple_mat" rgba="0.80 0.08 0.10 1"/>
    <material name="orange_mat" rgba="0.98 0.55 0.05 1"/>
  </asset>

  <worldbody>
    <body name="apple" pos="0.45 0.12 0.035">
      <freejoint name="apple"/>
      <geom name="apple" class="object" type="sphere" size="0.035" mass="0.15" material="apple_mat"/>
    </body>
    <body name="orange" pos="0.45 -0.12 0.036">
      <freejoint name="orange"/>
      <geom name="orange" class="object" type="sphere" size="0.036" mass="0.12" material="orange_mat"/>
    </body>
  </worldbody>
</mujoco>
