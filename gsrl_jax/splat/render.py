"""`render`: project -> bin into tiles -> composite, for one scene and one camera.

Batch with `jax.vmap` (over scenes, cameras, or both); everything is static-shaped, so
`jit(value_and_grad(vmap(render)))` compiles once per (N, H, W, config).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from gsrl_jax.splat.composite import composite_tiles
from gsrl_jax.splat.config import RasterConfig
from gsrl_jax.splat.project import project_gaussians
from gsrl_jax.splat.tiles import bin_gaussians, tile_grid
from gsrl_jax.types import Camera, Gaussians


@struct.dataclass
class RenderOutput:
    rgb: jax.Array  # (H, W, 3) composited colour over the background
    # (H, W) expected depth along the optical axis, normalised by alpha (gsplat "ED"):
    # sum_k w_k z_k / sum_k w_k; 0 where nothing was drawn.
    depth: jax.Array
    alpha: jax.Array  # (H, W) accumulated opacity 1 - T_final
    num_overflow_tiles: jax.Array  # () int32 tiles with more overlapping Gaussians than capacity
    depth_raw: jax.Array  # (H, W) accumulated depth sum_k w_k z_k (gsplat "D")


def _untile(x: jax.Array, tiles_y: int, tiles_x: int, ts: int, height: int, width: int):
    """(T, P, ...) -> (H, W, ...)."""
    rest = x.shape[2:]
    x = x.reshape((tiles_y, tiles_x, ts, ts) + rest)
    x = jnp.swapaxes(x, 1, 2).reshape((tiles_y * ts, tiles_x * ts) + rest)
    return x[:height, :width]


def render(
    gaussians: Gaussians,
    camera: Camera,
    background: jax.Array,
    config: RasterConfig = RasterConfig(),
) -> RenderOutput:
    """Rasterize (N,) Gaussians into one (H, W) image of `camera` (OpenCV frame, pixel
    centres at +0.5; see `gsrl_jax.types`). Differentiable w.r.t. every Gaussian field,
    `camera.world_to_cam`, `camera.K` and `background`."""
    background = jnp.asarray(background)
    if background.shape != (3,):
        raise ValueError(f"background has shape {background.shape}; expected (3,)")
    height, width, ts = camera.height, camera.width, config.tile_size
    tiles_y, tiles_x = tile_grid(height, width, ts)

    proj = project_gaussians(gaussians, camera, config)
    dtype = proj.mean2d.dtype
    background = jnp.where(jnp.isfinite(background), background, 0.0).astype(dtype)
    bins = bin_gaussians(proj, height, width, ts, config.capacity, config.selection)
    idx = bins.index
    rgb, depth_raw, alpha = composite_tiles(
        proj.mean2d[idx],
        proj.conic[idx],
        jnp.where(bins.slot_valid, proj.opacity[idx], 0.0),
        proj.color[idx],
        proj.depth[idx],
        background,
        tiles_x,
        config,
    )
    rgb, depth_raw, alpha = (
        _untile(x, tiles_y, tiles_x, ts, height, width) for x in (rgb, depth_raw, alpha)
    )
    has_alpha = alpha > 1e-6
    depth = jnp.where(has_alpha, depth_raw / jnp.where(has_alpha, alpha, 1.0), 0.0)
    return RenderOutput(
        rgb=rgb,
        depth=depth,
        alpha=alpha,
        num_overflow_tiles=bins.num_overflow_tiles,
        depth_raw=depth_raw,
    )
