"""A 2D texture mapped onto a mesh by its texture coordinates (RenderConfig(meshes="triangles"),
shading "mujoco"), against MuJoCo's own OpenGL renderer on a scene made for it: a textured
quad mesh whose image differs in every quadrant, seen square-on. MuJoCo maps it by the
coordinates alone, at texrepeat 1 and 2 alike; v counted from the bottom, texrepeat applied or
the texture's mean colour would each move most pixels by a hundred levels or more."""

from __future__ import annotations

import os

import numpy as np
import pytest

os.environ.setdefault("MUJOCO_GL", "egl")

SIZE = 32


def _scene_xml(png: str, repeat: float) -> str:
    # Light and headlight add to 0.9, below the clamp at 1. A 0.2 m square in the plane z = 0 facing +z (the top of a flat pyramid, so that the mesh has a hull), texture coordinates (0, 0) at its -x, +y corner.
    return f"""
<mujoco>
  <visual><quality offsamples="4"/></visual>
  <asset>
    <texture name="quads" type="2d" file="{png}"/>
    <material name="m" texture="quads" texrepeat="{repeat} {repeat}" specular="0" shininess="0"/>
    <mesh name="quad" vertex="-0.1 0.1 0  0.1 0.1 0  0.1 -0.1 0  -0.1 -0.1 0  0 0 -0.02"
          texcoord="0 0  1 0  1 1  0 1  0.5 0.5" face="0 2 1  0 3 2  0 1 4  1 2 4  2 3 4  3 0 4"/>
  </asset>
  <worldbody>
    <light pos="0 0 2" dir="0 0 -1" directional="true" diffuse="0.4 0.4 0.4"/>
    <camera name="top" pos="0 0 0.3" xyaxes="1 0 0 0 1 0" fovy="30"/>
    <body pos="0 0 0">
      <geom type="mesh" mesh="quad" material="m" group="1"/>
    </body>
  </worldbody>
</mujoco>"""


def _quadrant_png(path):
    from PIL import Image

    img = np.zeros((64, 64, 3), np.uint8)
    img[:32, :32] = (230, 30, 30)  # top-left red
    img[:32, 32:] = (30, 230, 30)  # top-right green
    img[32:, :32] = (30, 30, 230)  # bottom-left blue
    img[32:, 32:] = (230, 230, 30)  # bottom-right yellow
    Image.fromarray(img).save(path)


@pytest.fixture(scope="module")
def png(tmp_path_factory):
    path = str(tmp_path_factory.mktemp("tex") / "quads.png")
    _quadrant_png(path)
    return path


@pytest.mark.parametrize("repeat", [1.0, 2.0])
def test_a_mesh_texture_follows_its_coordinates_as_mujoco_maps_them(png, repeat):
    from gsrl_jax.sim.render import RenderConfig
    from xml_scenes import load_scene, mujoco_frame, port_frame

    m, d, scene, poses = load_scene(_scene_xml(png, repeat), meshes=True)
    try:
        ref = mujoco_frame(m, d, SIZE)
    except Exception as e:  # no GL on this machine
        pytest.skip(f"MuJoCo's renderer is unavailable: {e!r}")
    ours = port_frame(scene, poses, SIZE, RenderConfig(shading="mujoco", meshes="triangles"))[0]
    quad = ref.reshape(-1, 3).std(0).max() > 20  # the quad fills the view with four colours
    assert quad
    diff = np.abs(ours.astype(float) - ref.astype(float))
    # Texture edges blur differently (MSAA against the port's samples, filtering); the quadrant
    # interiors agree.
    assert np.median(diff) < 4.0
    assert diff.mean() < 10.0
