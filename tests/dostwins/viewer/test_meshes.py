"""The viewer's body meshes: geoms coloured as MuJoCo draws them, and a textured mesh (an imported scan's) with its
texture baked into corner colours at its texture coordinates."""

from __future__ import annotations

import mujoco
import numpy as np
from PIL import Image

from dostwins.viewer.meshes import body_meshes, geom_texture

# a square of four triangles around a raised centre; u < 0.5 on the left triangle, > 0.5 on the right one
OBJ = """v 0 0 0
v 1 0 0
v 1 1 0
v 0 1 0
v 0.5 0.5 0.2
vt 0.05 0.2
vt 0.95 0.2
vt 0.95 0.8
vt 0.05 0.8
vt 0.45 0.5
vt 0.55 0.5
f 1/1 4/4 5/5
f 2/2 3/3 5/6
"""


def model(tmp_path, rgba: str = "1 1 1 1", texrepeat: str = "1 1") -> mujoco.MjModel:
    img = np.zeros((4, 8, 3), np.uint8)
    img[:, :4] = (250, 10, 10)  # u < 0.5: red
    img[:, 4:] = (10, 10, 250)  # u >= 0.5: blue
    img[2:, :4] = (10, 250, 10)  # u < 0.5, v >= 0.5: green
    Image.fromarray(img).save(tmp_path / "tex.png")
    (tmp_path / "quad.obj").write_text(OBJ)
    xml = f"""<mujoco><compiler meshdir="{tmp_path}" texturedir="{tmp_path}"/><asset>
      <texture name="t" type="2d" file="tex.png"/><material name="m" texture="t" rgba="{rgba}" texrepeat="{texrepeat}"/>
      <mesh name="q" file="quad.obj"/></asset>
      <worldbody><body name="scan"><geom type="mesh" mesh="q" material="m"/></body>
      <body name="box" pos="2 0 0"><geom type="box" size=".1 .1 .1" rgba="0.2 0.4 0.6 1"/></body>
      </worldbody></mujoco>"""
    return mujoco.MjModel.from_xml_string(xml)


def test_a_textured_mesh_carries_its_texture_and_a_plain_geom_its_colour(tmp_path):
    m = model(tmp_path)
    assert geom_texture(m, 0).shape == (4, 8, 3) and geom_texture(m, 1) is None
    meshes = body_meshes(m)
    scan = meshes[m.body("scan").id]
    assert len(scan.vertices) == 6 and len(scan.faces) == 2  # one vertex per triangle corner
    c = np.asarray(scan.visual.vertex_colors)
    # MuJoCo reads an OBJ's v upwards (image row 0 at v = 1): the left triangle's corners at v 0.2 (row 3: green),
    # 0.8 (row 0: red), 0.5 (row 2: green); the right one's all blue
    assert c[:3, :3].tolist() == [[10, 250, 10], [250, 10, 10], [10, 250, 10]]
    assert c[3:, :3].tolist() == [[10, 10, 250]] * 3 and (c[:, 3] == 255).all()
    box = meshes[m.body("box").id]
    assert (np.asarray(box.visual.vertex_colors)[:, :3] == [51, 102, 153]).all()


def test_the_material_tints_and_repeats_the_texture(tmp_path):
    m = model(tmp_path, rgba="0.5 1 1 0.8", texrepeat="2 1")
    c = np.asarray(body_meshes(m)[m.body("scan").id].visual.vertex_colors)
    # u 0.05 -> 0.1 (green, tinted), 0.45 -> 0.9 (blue); 0.55 -> 1.1 = 0.1 (green)
    assert c[0, :3].tolist() == [5, 250, 10] and c[2, :3].tolist() == [5, 10, 250]
    assert c[5, :3].tolist() == [5, 250, 10] and (c[:, 3] == 204).all()
