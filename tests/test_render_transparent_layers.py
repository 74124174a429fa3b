"""Two transparent layers composited as MuJoCo's renderer does (RenderConfig.transparent_layers).

mjr_render keeps transparent geoms out of the depth buffer and draws them twice, front to back
and then back to front, each draw blending with its geom's alpha. Over two layers that is the
sequence near, far, far, near. The scene makes the order visible: a red layer (alpha 0.3)
above a blue one (alpha 0.4) above a grey floor, lit by an ambient headlight only, so each
surface's colour is its rgba. MuJoCo's frame is the reference. The other orders, and the
port's one-layer look, land 15-70 levels away from it in some channel."""

from __future__ import annotations

import os

import numpy as np
import pytest

os.environ.setdefault("MUJOCO_GL", "egl")

SIZE = 16

_XML = """
<mujoco>
  <visual><headlight ambient="1 1 1" diffuse="0 0 0" specular="0 0 0"/></visual>
  <worldbody>
    <camera name="top" pos="0 0 1.5" xyaxes="1 0 0 0 1 0" fovy="20"/>
    <geom name="floor" type="plane" size="2 2 0.1" rgba="0.2 0.2 0.2 1" group="1"/>
    <geom name="near" type="box" pos="0 0 0.8" size="0.4 0.4 0.02" rgba="1 0 0 0.3" group="1"/>
    <geom name="far" type="box" pos="0 0 0.5" size="0.4 0.4 0.02" rgba="0 0 1 0.4" group="1"/>
  </worldbody>
</mujoco>"""


def _blend(order, base):
    c = np.asarray(base, np.float64)
    for rgb, a in order:
        c = a * np.asarray(rgb, np.float64) + (1.0 - a) * c
    return 255.0 * c


NEAR, FAR, FLOOR = ((1.0, 0.0, 0.0), 0.3), ((0.0, 0.0, 1.0), 0.4), (0.2, 0.2, 0.2)


@pytest.fixture(scope="module")
def frames():
    from gsrl_jax.sim.render import RenderConfig
    from xml_scenes import load_scene, mujoco_frame, port_frame

    m, d, scene, poses = load_scene(_XML)
    out = {}
    for layers in (1, 2):
        for shading in ("mujoco", "flat"):
            rgb, seg = port_frame(scene, poses, SIZE, RenderConfig(shading=shading, transparent_layers=layers))
            out[shading, layers] = (rgb.astype(np.float64), seg)
    out["mujoco"] = mujoco_frame(m, d, SIZE).astype(np.float64)
    return out


def test_the_scene_shows_mujocos_order(frames):
    # The reference itself: near, far, far, near, and no other order, is what MuJoCo draws.
    centre = frames["mujoco"][SIZE // 2, SIZE // 2]
    assert np.abs(centre - _blend((NEAR, FAR, FAR, NEAR), FLOOR)).max() <= 2.0
    for other in ((FAR, NEAR, NEAR, FAR), (NEAR, FAR, NEAR, FAR), (NEAR, NEAR)):
        assert np.abs(centre - _blend(other, FLOOR)).max() >= 15.0


def test_two_layers_match_mujoco(frames):
    ours, mj = frames["mujoco", 2][0], frames["mujoco"]
    assert np.abs(ours - mj).max() <= 2.0, np.abs(ours - mj).max()


def test_one_layer_misses_the_far_one(frames):
    # The port's one-layer look shows the red layer over the floor alone: far from MuJoCo's.
    ours, mj = frames["mujoco", 1][0], frames["mujoco"]
    assert np.abs(ours - mj).max() >= 50.0
    assert np.abs(ours[SIZE // 2, SIZE // 2] - _blend((NEAR, NEAR), FLOOR)).max() <= 2.0


def test_labels_are_the_nearest_layer(frames):
    labels = {frames[key][1][SIZE // 2, SIZE // 2] for key in (("mujoco", 1), ("mujoco", 2), ("flat", 2))}
    assert len(labels) == 1 and labels.pop() >= 0


def test_flat_look_blends_back_to_front_once(frames):
    one, two = frames["flat", 1][0], frames["flat", 2][0]
    # The flat look's own shading of each surface, read off the one-layer frame: red over the
    # floor once; then the blue layer sits between them.
    assert np.abs(two - one).max() >= 20.0


def test_config_checks_the_layer_count():
    from gsrl_jax.sim.render import RenderConfig, config_from_spec, renderer_id, renderer_tag

    with pytest.raises(ValueError, match="transparent_layers"):
        RenderConfig(transparent_layers=3)
    cfg = config_from_spec("mujoco:4:triangles@1:2")
    assert cfg.transparent_layers == 2 and cfg.mesh_error == pytest.approx(1e-3)
    assert renderer_id(cfg)[0] == 6 and renderer_tag(cfg).endswith("-2layers")
    assert renderer_id(config_from_spec("mujoco:4:triangles@1"))[0] == 5
    with pytest.raises(ValueError, match="LAYERS"):
        config_from_spec("mujoco:4:triangles:x")
