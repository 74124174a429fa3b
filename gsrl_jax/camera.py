"""Pinhole camera math in the conventions of `gsrl_jax.types`."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from gsrl_jax.types import Camera


def intrinsics_from_fovy(fovy_deg: float | jax.Array, height: int, width: int) -> jax.Array:
    """K for square pixels with vertical field of view `fovy_deg` (MuJoCo's `cam_fovy`)."""
    f = 0.5 * height / jnp.tan(jnp.deg2rad(fovy_deg) / 2.0)
    return jnp.array([[f, 0.0, width / 2.0], [0.0, f, height / 2.0], [0.0, 0.0, 1.0]]) * jnp.ones(
        (), dtype=jnp.result_type(f)
    )


def look_at(eye: jax.Array, target: jax.Array, up: jax.Array = jnp.array([0.0, 0.0, 1.0])) -> jax.Array:
    """World-to-camera (4, 4) for an OpenCV camera at `eye` looking at `target`."""
    eye, target, up = (jnp.asarray(a, dtype=jnp.result_type(float)) for a in (eye, target, up))
    z = target - eye
    z = z / jnp.linalg.norm(z)
    x = jnp.cross(z, up)
    x = x / jnp.linalg.norm(x)
    y = jnp.cross(z, x)
    rot = jnp.stack([x, y, z])  # rows: camera axes in world coordinates
    out = jnp.eye(4, dtype=rot.dtype)
    out = out.at[:3, :3].set(rot)
    return out.at[:3, 3].set(-rot @ eye)


def world_to_camera(points: jax.Array, camera: Camera) -> jax.Array:
    """(..., 3) world points -> (..., 3) camera-frame points."""
    rot = camera.world_to_cam[:3, :3]
    return points @ rot.T + camera.world_to_cam[:3, 3]


def project(points: jax.Array, camera: Camera) -> tuple[jax.Array, jax.Array]:
    """(..., 3) world points -> ((..., 2) image (u, v), (...,) depth along the optical axis)."""
    p_cam = world_to_camera(points, camera)
    depth = p_cam[..., 2]
    safe = jnp.where(jnp.abs(depth) < 1e-12, 1e-12, depth)
    uvw = p_cam @ camera.K.T
    return uvw[..., :2] / safe[..., None], depth


def pixel_centers(height: int, width: int, dtype=jnp.float32) -> jax.Array:
    """(H, W, 2) continuous (u, v) of each pixel centre."""
    v, u = jnp.meshgrid(
        jnp.arange(height, dtype=dtype) + 0.5, jnp.arange(width, dtype=dtype) + 0.5, indexing="ij"
    )
    return jnp.stack([u, v], axis=-1)


def unproject_depth(depth: jax.Array, camera: Camera) -> jax.Array:
    """(H, W) depth along the optical axis -> (H, W, 3) world points (paper eq. 7)."""
    uv = pixel_centers(camera.height, camera.width, depth.dtype)
    homog = jnp.concatenate([uv, jnp.ones_like(uv[..., :1])], axis=-1)
    rays = homog @ jnp.linalg.inv(camera.K).T  # camera-frame points at depth 1
    p_cam = rays * depth[..., None]
    c2w = camera.cam_to_world
    return p_cam @ c2w[:3, :3].T + c2w[:3, 3]
