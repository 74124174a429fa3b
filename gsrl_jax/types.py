"""Shared pytrees: Gaussians, Camera and offline-RL batches.

Conventions used across the package:
- World frame: MuJoCo's (z up, metres).
- Camera frame: OpenCV's (x right, y down, z forward). MuJoCo cameras look down -z
  with y up; `gsrl_jax.sim` converts them.
- Image coordinates: row 0 is the top row; pixel (row i, col j) has its centre at the
  continuous image point (u, v) = (j + 0.5, i + 0.5). K maps camera coordinates to
  (u, v), so a centred camera has cx = W / 2, cy = H / 2.
- Quaternions are (w, x, y, z), as in MuJoCo.
"""

from __future__ import annotations

from typing import Any, Mapping

import jax
import jax.numpy as jnp
from flax import struct


@struct.dataclass
class Gaussians:
    """A set of 3D Gaussians; every field has leading shape (..., N)."""

    means: jax.Array  # (..., N, 3) world-frame centres
    quats: jax.Array  # (..., N, 4) unit quaternions (w, x, y, z)
    scales: jax.Array  # (..., N, 3) standard deviations along the principal axes, > 0
    colors: jax.Array  # (..., N, 3) RGB in [0, 1]
    opacities: jax.Array  # (..., N, 1) in [0, 1]

    @property
    def num(self) -> int:
        return self.means.shape[-2]

    def features(self) -> jax.Array:
        """Per-Gaussian feature vector (..., N, 14): position, rotation, scale, colour, opacity."""
        return jnp.concatenate(
            [self.means, self.quats, self.scales, self.colors, self.opacities], axis=-1
        )


@struct.dataclass
class Camera:
    """A pinhole camera. `height` and `width` are static (they fix array shapes under jit)."""

    K: jax.Array  # (..., 3, 3) intrinsics
    world_to_cam: jax.Array  # (..., 4, 4) rigid transform, world -> OpenCV camera frame
    height: int = struct.field(pytree_node=False)
    width: int = struct.field(pytree_node=False)

    @property
    def cam_to_world(self) -> jax.Array:
        rot = self.world_to_cam[..., :3, :3]
        trans = self.world_to_cam[..., :3, 3]
        rot_t = jnp.swapaxes(rot, -1, -2)
        inv = jnp.zeros_like(self.world_to_cam)
        inv = inv.at[..., :3, :3].set(rot_t)
        inv = inv.at[..., :3, 3].set(-jnp.einsum("...ij,...j->...i", rot_t, trans))
        return inv.at[..., 3, 3].set(1.0)

    @property
    def position(self) -> jax.Array:
        return self.cam_to_world[..., :3, 3]


@struct.dataclass
class Batch:
    """One offline-RL training batch. Observations are dicts of arrays keyed by robomimic names.

    For sequence learners (IRIS) every leaf has shape (B, T, ...); otherwise (B, ...).
    """

    obs: Mapping[str, Any]
    actions: jax.Array
    rewards: jax.Array
    next_obs: Mapping[str, Any]
    dones: jax.Array
