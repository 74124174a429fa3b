"""RGB of the port's renderer against robosuite's own (MuJoCo's OpenGL renderer, MUJOCO_GL=egl or
osmesa on the CPU), Lift at 32 px: RenderConfig(shading="mujoco", samples=4) is close to it,
with meshes="triangles" closer still, and the default "flat" shading is not (so the thresholds
can fail).

Thresholds from benchmarks/render_rgb_fidelity.py on these states (3 states, seed 1): "mujoco"
x4 with convex proxies agentview 5.9/255 and 23.9 dB, hand camera 2.9/255 and 28.1 dB; "flat"
11.8 and 21.5 dB, 16.4 and 19.6 dB. On its first 4 states the proxies reach agentview 3.56/255
and 26.6 dB, hand camera 2.51 and 28.0 dB, and the meshes' triangles 1.87 and 33.2 dB, 0.85 and
42.2 dB: the triangle thresholds sit a little outside the triangles' values and well inside the
proxies', so a regression to proxy-like geometry or normals fails them. robosuite's frames are
rendered before any JAX work (an EGL context read back after jitted CPU work was seen returning
garbage in one process).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from gsrl_jax.sim.random_states import random_states
from gsrl_jax.sim.render import RenderConfig, poses_from_mjdata, render_cameras

pytest.importorskip("robosuite")

SIZE = 32
CAMERAS = ("agentview", "robot0_eye_in_hand")
# camera: (max mean abs difference /255, min PSNR dB)
THRESHOLDS = {"agentview": (7.0, 22.8), "robot0_eye_in_hand": (3.6, 27.0)}
TRIANGLE_THRESHOLDS = {"agentview": (2.5, 31.0), "robot0_eye_in_hand": (1.3, 38.0)}


@pytest.fixture(scope="module")
def frames():
    """robosuite's frames first, then the port's in both shadings, for 3 states of Lift."""
    from gsrl_jax.sim.build import make_robosuite_env
    from gsrl_jax.sim.render import build_render_scene

    env = make_robosuite_env("lift", seed=0, has_offscreen_renderer=True)
    env.reset()
    m, d = env.sim.model._model, env.sim.data._data
    refs, poses = {c: [] for c in CAMERAS}, []
    for q in random_states(m, d, 3, seed=1):
        d.qpos[:] = q
        mujoco.mj_forward(m, d)
        for c in CAMERAS:
            refs[c].append(env.sim.render(camera_name=c, width=SIZE, height=SIZE)[::-1].copy())
        poses.append(poses_from_mjdata(d))
    refs = {c: np.stack(v) for c, v in refs.items()}
    for c, v in refs.items():
        assert v.std() > 5.0, f"robosuite's {c} frames are blank: broken GL context?"
    scene = build_render_scene(m, shading="mujoco", meshes=True)
    batch = jax.tree.map(lambda *a: jnp.stack(a), *poses)
    ours = {}
    for name, cfg in (("mujoco", RenderConfig(shading="mujoco", samples=4)), ("flat", RenderConfig()),
                      ("triangles", RenderConfig(shading="mujoco", samples=4, meshes="triangles"))):
        fn = jax.jit(jax.vmap(lambda p, cfg=cfg: render_cameras(scene, p, CAMERAS, SIZE, SIZE, cfg)[0]))
        ours[name] = np.asarray(fn(batch))
    return refs, ours


def _metrics(ours, ref):
    diff = ours.astype(np.float64) - ref.astype(np.float64)
    return float(np.abs(diff).mean()), float(10 * np.log10(255.0**2 / max(float(np.mean(diff**2)), 1e-12)))


def _assert_within(frames, name, camera, thresholds):
    """The `name` render of `camera` is within (max mean abs /255, min PSNR dB) of robosuite's."""
    refs, ours = frames
    max_abs, min_psnr = thresholds
    mean_abs, psnr = _metrics(ours[name][:, CAMERAS.index(camera)], refs[camera])
    assert mean_abs <= max_abs, f"{camera}: mean abs difference {mean_abs:.2f}/255 > {max_abs}"
    assert psnr >= min_psnr, f"{camera}: PSNR {psnr:.2f} dB < {min_psnr}"


@pytest.mark.parametrize("camera", CAMERAS)
def test_mujoco_shading_matches_robosuite_rgb(frames, camera):
    _assert_within(frames, "mujoco", camera, THRESHOLDS[camera])


@pytest.mark.parametrize("camera", CAMERAS)
def test_mesh_triangles_match_robosuite_rgb(frames, camera):
    refs, ours = frames
    max_abs, min_psnr = TRIANGLE_THRESHOLDS[camera]
    _assert_within(frames, "triangles", camera, (max_abs, min_psnr))
    # The convex proxies miss these thresholds: they test the triangles' geometry.
    mean_abs, psnr = _metrics(ours["mujoco"][:, CAMERAS.index(camera)], refs[camera])
    assert mean_abs > max_abs or psnr < min_psnr, (camera, mean_abs, psnr)


@pytest.mark.parametrize("camera", CAMERAS)
def test_flat_shading_fails_the_thresholds(frames, camera):
    """The thresholds discriminate: the default shading misses both of them."""
    refs, ours = frames
    c = CAMERAS.index(camera)
    max_abs, min_psnr = THRESHOLDS[camera]
    mean_abs, psnr = _metrics(ours["flat"][:, c], refs[camera])
    assert mean_abs > max_abs and psnr < min_psnr, (camera, mean_abs, psnr)


def test_config_rejects_unknown_shading_and_samples():
    with pytest.raises(ValueError, match="shading"):
        RenderConfig(shading="phong")
    with pytest.raises(ValueError, match="samples"):
        RenderConfig(samples=2)
    assert RenderConfig(shading="mujoco").num_samples == 4 and RenderConfig().num_samples == 1


def test_renderer_id_follows_the_default_config():
    """Cached data keep their renderer id while the default shading is "flat"; "mujoco" is v3."""
    from gsrl_jax.sim.render import RENDER_VERSION, RENDERER, renderer_id

    assert renderer_id(RenderConfig()) == (RENDER_VERSION, RENDERER)
    assert renderer_id(RenderConfig(shading="flat")) == (2, "gsrl_jax.sim.render v2 (ray-cast convex proxies)")
    assert renderer_id(RenderConfig(shading="mujoco"))[0] == 5
    assert renderer_id(RenderConfig(shading="mujoco", samples=1))[0] == 3
