"""3D-convolutional ResNet for (D, D, D, C) voxel grids (the paper's 64^3 occupancy + rgb)."""

from __future__ import annotations

from typing import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp


def _group_norm(channels: int) -> nn.GroupNorm:
    # GroupNorm, not BatchNorm, for the same reason as the image ResNet (see nets/resnet.py).
    return nn.GroupNorm(num_groups=max(1, channels // 16))


class BasicBlock3D(nn.Module):
    """Two 3x3x3 convs with a residual connection (projected when stride or width change)."""

    channels: int
    stride: int = 1

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        s = (self.stride,) * 3
        pad = ((1, 1),) * 3
        y = nn.Conv(self.channels, (3, 3, 3), s, padding=pad, use_bias=False)(x)
        y = nn.relu(_group_norm(self.channels)(y))
        y = nn.Conv(self.channels, (3, 3, 3), padding=pad, use_bias=False)(y)
        y = _group_norm(self.channels)(y)
        if self.stride != 1 or x.shape[-1] != self.channels:
            x = nn.Conv(self.channels, (1, 1, 1), s, use_bias=False, name="shortcut")(x)
            x = _group_norm(self.channels)(x)
        return nn.relu(x + y)


class VoxelResNet(nn.Module):
    """(B, D, D, D, C) -> (B, feature_dim). A stride-2 stem, then one stride-2 block per stage:
    64^3 -> 32^3 -> 16^3 -> 8^3 -> 4^3, global average pool, Linear."""

    feature_dim: int = 64  # same width as robomimic's per-camera visual feature
    widths: Sequence[int] = (32, 64, 128, 256)
    blocks: Sequence[int] = (1, 1, 1, 1)

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        if x.ndim != 5:
            raise ValueError(f"VoxelResNet expects (B, D, D, D, C), got shape {x.shape}")
        x = x.astype(jnp.float32)
        x = nn.Conv(self.widths[0], (3, 3, 3), (2, 2, 2), padding=((1, 1),) * 3, use_bias=False)(x)
        x = nn.relu(_group_norm(self.widths[0])(x))
        for stage, (width, n) in enumerate(zip(self.widths, self.blocks)):
            for i in range(n):
                x = BasicBlock3D(width, stride=2 if (i == 0 and stage > 0) else 1)(x)
        x = jnp.mean(x, axis=(1, 2, 3))
        return nn.Dense(self.feature_dim, name="out")(x)
