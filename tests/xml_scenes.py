"""Small MJCF test scenes rendered by the port and by MuJoCo's own renderer, shared by the
tests that hold one rendering rule against MuJoCo's (the MSAA centre, mesh textures,
transparent layers). Each scene has a camera named "top"."""

from __future__ import annotations

import jax
import mujoco
import numpy as np


def load_scene(xml: str, meshes: bool = False):
    """(model, data after mj_forward, the port's scene with MuJoCo's lighting, its poses)."""
    from gsrl_jax.sim.render import build_render_scene, poses_from_mjdata

    m = mujoco.MjModel.from_xml_string(xml)
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    return m, d, build_render_scene(m, shading="mujoco", meshes=meshes), poses_from_mjdata(d)


def port_frame(scene, poses, size: int, config):
    """The port's (rgb, segmentation) of camera "top" as numpy arrays, (size, size[, 3])."""
    from gsrl_jax.sim.render import render_cameras

    rgb, _, seg = jax.jit(lambda p: render_cameras(scene, p, ("top",), size, size, config))(poses)
    return np.asarray(rgb[0]), np.asarray(seg[0])


def mujoco_frame(m, d, size: int) -> np.ndarray:
    """MuJoCo's own rgb of camera "top" (uint8, size x size x 3)."""
    with mujoco.Renderer(m, size, size) as r:
        r.update_scene(d, camera="top")
        return r.render()
