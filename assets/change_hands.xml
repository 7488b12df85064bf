<!-- ChangeHands task scene: the base scene plus a toy banana (one free body, three capsules).

     Banana frame: long axis = local +y (the "stem" end, marked by a dark tip, is at +y), curve
     toward local +x, local z up when it lies on the table. Middle capsule straight (5 cm between
     its end centres), the two end capsules bent 15 deg toward +x (5 cm each); radius 1.75 cm
     (3.5 cm thick), 18.2 cm tip to tip, 0.12 kg. The three capsule bottoms lie in one plane, so
     it rests on the table on all three (stable, like a real banana on its side). Sliding friction 2
     (a rubber toy; contact friction is the max of the pair): less creep out of a fingertip grasp;
     torsional 0.03 m (~ mu x the radius of a 1.5 cm contact patch): resists turning in the grip.
     dail_jax/tasks/change_hands.py reads every size from the model. -->
<mujoco model="dail_change_hands">
  <include file="base_scene.xml"/>

  <asset>
    <material name="banana_mat" rgba="0.96 0.84 0.18 1"/>
    <material name="stem_mat" rgba="0.35 0.25 0.08 1"/>
  </asset>

  <worldbody>
    <body name="banana" pos="0.45 0.10 0.0176" quat="0 0 0 1">
      <freejoint name="banana"/>
      <geom name="banana_mid" class="object" type="capsule" size="0.0175" friction="2 0.03 0.001" fromto="0 -0.025 0 0 0.025 0"
            mass="0.04" material="banana_mat"/>
      <geom name="banana_stem" class="object" type="capsule" size="0.0175" friction="2 0.03 0.001" fromto="0 0.025 0 0.01294 0.07330 0"
            mass="0.04" material="banana_mat"/>
      <geom name="banana_tail" class="object" type="capsule" size="0.0175" friction="2 0.03 0.001" fromto="0 -0.025 0 0.01294 -0.07330 0"
            mass="0.04" material="banana_mat"/>
      <geom name="banana_stem_tip" class="visual" type="sphere" size="0.0125" pos="0.01553 0.08296 0" mass="0"
            material="stem_mat"/>
    </body>
  </worldbody>
</mujoco>
