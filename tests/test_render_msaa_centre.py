"""4x multisampling shades once per pixel, at its centre (RenderConfig(shading="mujoco")).

OpenGL's multisampling finds which primitive covers each of a pixel's four sample points, but
runs the fragment's shading (the texture lookup included) once per pixel and primitive, with
the attributes at the pixel centre. So inside one surface a multisampled pixel is its
single-sample pixel. The scene makes the difference large: a checkerboard of 7 mm squares, seen
square-on at 5 mm per pixel, whose colour changes inside most pixels; averaging four lookups at
the sample points moves them by 7 levels on average. MuJoCo's own renderer (offsamples 4) is
the reference: 0.41/255 from the port's frame, 7.36 from the per-sample one."""

from __future__ import annotations

import os

import numpy as np
import pytest

os.environ.setdefault("MUJOCO_GL", "egl")

import jax  # noqa: E402

SIZE = 32

# A 2 x 2 texel checker, texuniform: one image per 2 / 143 m, so a texel is 7 mm. The camera
# 0.3 m above the plane with fovy 30 sees 0.16 m across 32 px: 5 mm per pixel. Light and
# headlight add to 0.9, below the clamp at 1.
_XML = """
<mujoco>
  <visual><quality offsamples="4"/></visual>
  <asset>
    <texture name="c" type="2d" builtin="checker" width="2" height="2" rgb1="0.9 0.9 0.9" rgb2="0.1 0.1 0.1"/>
    <material name="m" texture="c" texrepeat="143 143" texuniform="true" specular="0" shininess="0"/>
  </asset>
  <worldbody>
    <light pos="0 0 2" dir="0 0 -1" directional="true" diffuse="0.4 0.4 0.4"/>
    <camera name="top" pos="0.0013 0.0021 0.3" xyaxes="1 0 0 0 1 0" fovy="30"/>
    <geom type="plane" size="0.5 0.5 0.01" material="m" group="1"/>
  </worldbody>
</mujoco>"""


@pytest.fixture(scope="module")
def frames():
    import jax.numpy as jnp

    from gsrl_jax.sim.render import _MSAA4, RenderConfig, camera_from_pose, render_views
    from gsrl_jax.types import Camera
    from xml_scenes import load_scene, mujoco_frame, port_frame

    m, d, scene, poses = load_scene(_XML)
    out = {}
    for samples in (1, 4):
        out[samples] = port_frame(scene, poses, SIZE, RenderConfig(shading="mujoco", samples=samples))[0].astype(np.int32)
    # What shading each sample where it lands gives: the mean of four single-sample frames with
    # the pixel centre moved to each sample point.
    cam = camera_from_pose(poses.cam_xpos[0], poses.cam_xmat[0], scene.cam_fovy[0], SIZE, SIZE)
    one = RenderConfig(shading="mujoco", samples=1)
    per_sample = 0.0
    for ox, oy in _MSAA4:
        K = cam.K.astype(jnp.float32).at[0, 2].add(0.5 - ox).at[1, 2].add(0.5 - oy)
        shifted = jax.tree.map(lambda a: a[None], Camera(K=K, world_to_cam=cam.world_to_cam, height=SIZE, width=SIZE))
        rgb, _, _ = render_views(scene, poses, shifted, one)
        per_sample = per_sample + np.asarray(rgb[0]).astype(np.float64) / len(_MSAA4)
    out["per_sample"] = per_sample
    out["mujoco"] = mujoco_frame(m, d, SIZE).astype(np.int32)
    return out


def test_inside_one_surface_four_samples_shade_as_one(frames):
    # The plane fills the view, so every pixel is inside it.
    diff = np.abs(frames[4] - frames[1])
    assert diff.max() <= 1, f"4 samples differ from 1 inside the plane by up to {diff.max()} levels"
    # The scene is one that would tell: shading at the four sample points moves the pixels.
    moved = np.abs(frames["per_sample"] - frames[1]).mean()
    assert moved > 5, f"shading at the sample points moves interior pixels by only {moved:.1f} levels"


def test_the_multisampled_checker_matches_mujocos(frames):
    # Measured (mujoco 3.9.0, Mesa llvmpipe): 0.41/255 shaded at the centre, 7.36 at the samples.
    err = np.abs(frames[4] - frames["mujoco"]).mean()
    assert err < 1.5, f"mean abs difference {err:.2f}/255 against MuJoCo's multisampled frame"
    assert np.abs(frames["per_sample"] - frames["mujoco"]).mean() > 4 * err
