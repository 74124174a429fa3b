"""Stage 2: tile binning. Each 16x16 tile keeps its K nearest overlapping Gaussians.

gsplat (`isect_tiles`) and the Inria rasterizer emit a variable-length list of (tile, depth)
keys and radix-sort it; a fixed capacity K per tile gives static shapes instead. Selection is
discrete, so nothing here carries gradients. Memory is O(tiles x N) booleans/ints, never
O(pixels x N).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from gsrl_jax.splat.project import Projected


@struct.dataclass
class TileBins:
    index: jax.Array  # (T, K) int32 Gaussian index per slot, nearest first
    slot_valid: jax.Array  # (T, K) bool: slot holds an overlapping Gaussian
    count: jax.Array  # (T,) int32 overlapping Gaussians per tile (may exceed K)
    num_overflow_tiles: jax.Array  # () int32 tiles with count > K


def tile_grid(height: int, width: int, tile_size: int) -> tuple[int, int]:
    return -(-height // tile_size), -(-width // tile_size)


def overlap_mask(
    mean2d: jax.Array, radius: jax.Array, valid: jax.Array, height: int, width: int, tile_size: int
) -> jax.Array:
    """(T, N) bool: the Gaussian's screen bounding box reaches a pixel centre of the tile."""
    tiles_y, tiles_x = tile_grid(height, width, tile_size)
    dtype = mean2d.dtype
    # Pixel centres of tile t lie in [t*ts + 0.5, min((t+1)*ts, size) - 0.5].
    lo_x = jnp.arange(tiles_x, dtype=dtype) * tile_size + 0.5
    hi_x = jnp.minimum(lo_x - 0.5 + tile_size, width) - 0.5
    lo_y = jnp.arange(tiles_y, dtype=dtype) * tile_size + 0.5
    hi_y = jnp.minimum(lo_y - 0.5 + tile_size, height) - 0.5
    mean = jax.lax.stop_gradient(mean2d)
    rx, ry = radius[:, 0], radius[:, 1]
    in_x = (mean[None, :, 0] + rx >= lo_x[:, None]) & (mean[None, :, 0] - rx <= hi_x[:, None])
    in_y = (mean[None, :, 1] + ry >= lo_y[:, None]) & (mean[None, :, 1] - ry <= hi_y[:, None])
    hit = in_y[:, None, :] & in_x[None, :, :] & valid[None, None, :]
    return hit.reshape(tiles_y * tiles_x, -1)


def bin_gaussians(
    proj: Projected, height: int, width: int, tile_size: int, capacity: int, method: str = "sort"
) -> TileBins:
    """Keep, per tile, the `capacity` nearest overlapping Gaussians, sorted front to back.

    method "sort": one argsort of all depths, then the first K hits of each tile in that order
    (cumulative count + binary search); "top_k": `lax.top_k` of -depth per tile.
    """
    n = proj.depth.shape[0]
    k = min(capacity, n)
    depth = jax.lax.stop_gradient(proj.depth)
    if method == "top_k":
        hit = overlap_mask(proj.mean2d, proj.radius, proj.valid, height, width, tile_size)
        count = jnp.sum(hit, axis=-1, dtype=jnp.int32)
        score = jnp.where(hit, -depth[None, :], -jnp.inf)
        vals, index = jax.lax.top_k(score, k)
        slot_valid = vals > -jnp.inf
    elif method == "sort":
        order = jnp.argsort(jnp.where(proj.valid, depth, jnp.inf))
        # Overlaps of the depth-sorted Gaussians: permute (N,) inputs, not the (T, N) mask.
        hit = overlap_mask(
            proj.mean2d[order], proj.radius[order], proj.valid[order], height, width, tile_size
        )
        count = jnp.sum(hit, axis=-1, dtype=jnp.int32)
        rank = jnp.cumsum(hit, axis=-1, dtype=jnp.int32)  # (T, N) hits so far
        want = jnp.arange(1, k + 1, dtype=jnp.int32)
        pos = jax.vmap(lambda r: jnp.searchsorted(r, want, side="left"))(rank)  # k-th hit
        slot_valid = want[None, :] <= count[:, None]
        index = order[jnp.minimum(pos, n - 1)]
    else:
        raise ValueError(f"method={method!r}; expected 'sort' or 'top_k'")
    index = jnp.where(slot_valid, index, 0).astype(jnp.int32)
    overflow = jnp.sum(count > capacity, dtype=jnp.int32)
    return TileBins(index=index, slot_valid=slot_valid, count=count, num_overflow_tiles=overflow)
