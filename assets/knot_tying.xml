<!-- KnotTying task scene: the base scene plus a rope of 10 capsule links.

     Rope: 10 links of 3.5 cm (35 cm rope), radius 0.9 cm (1.8 cm thick toy rope),
     10 g each. Link i is a FREE body; consecutive links are joined by a `connect`
     equality (a ball joint at their common end). `jax.jit(mjx.step)` compile on the loaded 2-core
     CPU (docs/TASKS_BIMANUAL.md): 10-link nested hinge chain, pads on every link: 322 s;
     8 links nested, pads on 3 links: 53 s; 8 flat links, pads on all: 68 s; 8 flat links, pads on
     3: 32 s. So: flat links, pad contacts on the grasped links only. No bending stiffness (a
     floppy rope); damping on the free joints keeps it calm.

     Collisions (contype/conaffinity): class "rope" 8/1 touches only the table (bit 1); class
     "rope_grip" 8/5 also the finger pads (bit 4). Only the links a hand grasps are rope_grip:
     end A (rope_0, the left hand's end), the knot link (rope_5, the right hand's pick-up) and
     end B (rope_9, the right hand's second grasp). NO rope self-contact, so the "knot" is
     geometric: the initial loop's crossing links pass through each other.

     In the XML the rope lies straight along +x (the connect anchors are computed from this
     layout); dail_jax/tasks/knot_tying.py places each link to lay out the loop. -->
<mujoco model="dail_knot_tying">
  <include file="base_scene.xml"/>

  <default>
    <default class="rope">
      <joint type="free" damping="0.002" armature="0.0001"/>
      <geom type="capsule" size="0.009" fromto="-0.0175 0 0 0.0175 0 0" mass="0.01" contype="8" conaffinity="1"
            condim="3" friction="1.5 0.01 0.001" solref="0.01 1" group="2" material="rope_mat"/>
      <equality solref="0.01 1"/>
      <default class="rope_grip">
        <geom conaffinity="5" material="rope_end_mat"/>
      </default>
    </default>
  </default>

  <asset>
    <material name="rope_mat" rgba="0.85 0.80 0.70 1"/>
    <material name="rope_end_mat" rgba="0.80 0.20 0.15 1"/>
  </asset>

  <worldbody>
    <body name="rope_0" pos="0.3175 -0.05 0.0091">
      <joint name="rope_0" class="rope"/>
      <geom name="rope_0" class="rope_grip"/>
    </body>
    <body name="rope_1" pos="0.3525 -0.05 0.0091">
      <joint name="rope_1" class="rope"/>
      <geom name="rope_1" class="rope"/>
    </body>
    <body name="rope_2" pos="0.3875 -0.05 0.0091">
      <joint name="rope_2" class="rope"/>
      <geom name="rope_2" class="rope"/>
    </body>
    <body name="rope_3" pos="0.4225 -0.05 0.0091">
      <joint name="rope_3" class="rope"/>
      <geom name="rope_3" class="rope"/>
    </body>
    <body name="rope_4" pos="0.4575 -0.05 0.0091">
      <joint name="rope_4" class="rope"/>
      <geom name="rope_4" class="rope"/>
    </body>
    <body name="rope_5" pos="0.4925 -0.05 0.0091">
      <joint name="rope_5" class="rope"/>
      <geom name="rope_5" class="rope_grip"/>
    </body>
    <body name="rope_6" pos="0.5275 -0.05 0.0091">
      <joint name="rope_6" class="rope"/>
      <geom name="rope_6" class="rope"/>
    </body>
    <body name="rope_7" pos="0.5625 -0.05 0.0091">
      <joint name="rope_7" class="rope"/>
      <geom name="rope_7" class="rope"/>
    </body>
    <body name="rope_8" pos="0.5975 -0.05 0.0091">
      <joint name="rope_8" class="rope"/>
      <geom name="rope_8" class="rope"/>
    </body>
    <body name="rope_9" pos="0.6325 -0.05 0.0091">
      <joint name="rope_9" class="rope"/>
      <geom name="rope_9" class="rope_grip"/>
    </body>
  </worldbody>

  <equality>
    <connect name="rope_0_1" class="rope" body1="rope_0" body2="rope_1" anchor="0.0175 0 0"/>
    <connect name="rope_1_2" class="rope" body1="rope_1" body2="rope_2" anchor="0.0175 0 0"/>
    <connect name="rope_2_3" class="rope" body1="rope_2" body2="rope_3" anchor="0.0175 0 0"/>
    <connect name="rope_3_4" class="rope" body1="rope_3" body2="rope_4" anchor="0.0175 0 0"/>
    <connect name="rope_4_5" class="rope" body1="rope_4" body2="rope_5" anchor="0.0175 0 0"/>
    <connect name="rope_5_6" class="rope" body1="rope_5" body2="rope_6" anchor="0.0175 0 0"/>
    <connect name="rope_6_7" class="rope" body1="rope_6" body2="rope_7" anchor="0.0175 0 0"/>
    <connect name="rope_7_8" class="rope" body1="rope_7" body2="rope_8" anchor="0.0175 0 0"/>
    <connect name="rope_8_9" class="rope" body1="rope_8" body2="rope_9" anchor="0.0175 0 0"/>
  </equality>
</mujoco>
