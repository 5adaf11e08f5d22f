<mujoco model="bunny">
  <compiler meshdir="." texturedir="."/>
  <asset>
    <mesh name="bunny_visual" file="visual.obj"/>
    <mesh name="bunny_hull0" file="hulls/hull_000.obj"/>
    <mesh name="bunny_hull1" file="hulls/hull_001.obj"/>
    <mesh name="bunny_hull2" file="hulls/hull_002.obj"/>
    <mesh name="bunny_hull3" file="hulls/hull_003.obj"/>
    <mesh name="bunny_hull4" file="hulls/hull_004.obj"/>
    <mesh name="bunny_hull5" file="hulls/hull_005.obj"/>
    <mesh name="bunny_hull6" file="hulls/hull_006.obj"/>
    <mesh name="bunny_hull7" file="hulls/hull_007.obj"/>
    <mesh name="bunny_hull8" file="hulls/hull_008.obj"/>
    <mesh name="bunny_hull9" file="hulls/hull_009.obj"/>
    <mesh name="bunny_hull10" file="hulls/hull_010.obj"/>
    <material name="bunny_material" rgba="0.7 0.7 0.7 1"/>
  </asset>
  <worldbody>
    <body name="bunny">
      <inertial pos="0 0 0" mass="0.03" fullinertia="5.00245619e-06 4.38139417e-06 6.67108541e-06 -1.30484915e-06 3.21415362e-07 4.58676662e-07"/>
      <geom name="visual" type="mesh" mesh="bunny_visual" material="bunny_material" group="2" contype="0" conaffinity="0" density="0"/>
      <geom name="hull0" type="mesh" mesh="bunny_hull0" group="3" rgba="0.7 0.7 0.7 0.5" friction="1 0.005 0.001" density="0"/>
      <geom name="hull1" type="mesh" mesh="bunny_hull1" group="3" rgba="0.7 0.7 0.7 0.5" friction="1 0.005 0.001" density="0"/>
      <geom name="hull2" type="mesh" mesh="bunny_hull2" group="3" rgba="0.7 0.7 0.7 0.5" friction="1 0.005 0.001" density="0"/>
      <geom name="hull3" type="mesh" mesh="bunny_hull3" group="3" rgba="0.7 0.7 0.7 0.5" friction="1 0.005 0.001" density="0"/>
      <geom name="hull4" type="mesh" mesh="bunny_hull4" group="3" rgba="0.7 0.7 0.7 0.5" friction="1 0.005 0.001" density="0"/>
      <geom name="hull5" type="mesh" mesh="bunny_hull5" group="3" rgba="0.7 0.7 0.7 0.5" friction="1 0.005 0.001" density="0"/>
      <geom name="hull6" type="mesh" mesh="bunny_hull6" group="3" rgba="0.7 0.7 0.7 0.5" friction="1 0.005 0.001" density="0"/>
      <geom name="hull7" type="mesh" mesh="bunny_hull7" group="3" rgba="0.7 0.7 0.7 0.5" friction="1 0.005 0.001" density="0"/>
      <geom name="hull8" type="mesh" mesh="bunny_hull8" group="3" rgba="0.7 0.7 0.7 0.5" friction="1 0.005 0.001" density="0"/>
      <geom name="hull9" type="mesh" mesh="bunny_hull9" group="3" rgba="0.7 0.7 0.7 0.5" friction="1 0.005 0.001" density="0"/>
      <geom name="hull10" type="mesh" mesh="bunny_hull10" group="3" rgba="0.7 0.7 0.7 0.5" friction="1 0.005 0.001" density="0"/>
    </body>
  </worldbody>
</mujoco>
