"""robomimic's VisualCore for one camera: ResNet18 conv trunk -> SpatialSoftmax -> Linear.

Sources (ARISE-Initiative/robomimic): models/base_nets.py `ResNet18Conv` (torchvision resnet18
without avgpool/fc, stride 32), `SpatialSoftmax` (1x1 conv to 32 keypoints, softmax over pixels,
expected (x, y) on a [-1, 1] grid, temperature 1), models/obs_core.py `VisualCore` (flatten, then
Linear to feature_dimension 64) and `CropRandomizer` (random 76x76 crops of 84x84 in training,
the centre crop in evaluation).

One deliberate change: GroupNorm replaces torchvision's BatchNorm. BatchNorm couples the samples of
a batch and needs mutable running statistics, which would make `act` depend on hidden state and
break the pure `update(state, batch)` form; robomimic's own diffusion policy makes the same swap.
"""

from __future__ import annotations

from typing import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp


def _group_norm(channels: int) -> nn.GroupNorm:
    # 16 channels per group, as robomimic's `replace_bn_with_gn` (diffusion policy) does.
    return nn.GroupNorm(num_groups=max(1, channels // 16))


class BasicBlock(nn.Module):
    """torchvision's ResNet BasicBlock: two 3x3 convs, projection shortcut on stride/width change."""

    channels: int
    stride: int = 1

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        s = (self.stride, self.stride)
        y = nn.Conv(self.channels, (3, 3), s, padding=((1, 1), (1, 1)), use_bias=False)(x)
        y = nn.relu(_group_norm(self.channels)(y))
        y = nn.Conv(self.channels, (3, 3), padding=((1, 1), (1, 1)), use_bias=False)(y)
        y = _group_norm(self.channels)(y)
        if self.stride != 1 or x.shape[-1] != self.channels:
            x = nn.Conv(self.channels, (1, 1), s, use_bias=False, name="shortcut")(x)
            x = _group_norm(self.channels)(x)
        return nn.relu(x + y)


class ResNet18Conv(nn.Module):
    """ResNet18 up to layer4 (output stride 32): 76x76 input -> 3x3x512."""

    widths: Sequence[int] = (64, 128, 256, 512)  # torchvision resnet18
    blocks: Sequence[int] = (2, 2, 2, 2)  # torchvision resnet18

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        x = nn.Conv(self.widths[0], (7, 7), (2, 2), padding=((3, 3), (3, 3)), use_bias=False)(x)
        x = nn.relu(_group_norm(self.widths[0])(x))
        x = nn.max_pool(x, (3, 3), (2, 2), padding=((1, 1), (1, 1)))
        for stage, (width, n) in enumerate(zip(self.widths, self.blocks)):
            for i in range(n):
                x = BasicBlock(width, stride=2 if (i == 0 and stage > 0) else 1)(x)
        return x


class SpatialSoftmax(nn.Module):
    """Keypoints as softmax-weighted mean pixel positions: (B, H, W, C) -> (B, 2 * num_kp)."""

    num_kp: int = 32  # robomimic VisualCore pool_kwargs
    temperature: float = 1.0  # robomimic: fixed, not learned

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        b, h, w, _ = x.shape
        x = nn.Conv(self.num_kp, (1, 1), name="keypoints")(x)
        logits = x.reshape(b, h * w, self.num_kp) / self.temperature
        attention = jax.nn.softmax(logits, axis=1)
        pos_x, pos_y = jnp.meshgrid(jnp.linspace(-1.0, 1.0, w), jnp.linspace(-1.0, 1.0, h))
        grid = jnp.stack([pos_x.reshape(-1), pos_y.reshape(-1)], axis=-1)  # (H*W, 2)
        keypoints = jnp.einsum("bpk,pd->bkd", attention, grid)
        return keypoints.reshape(b, 2 * self.num_kp)


def center_crop(images: jax.Array, size: int) -> jax.Array:
    """(B, H, W, C) -> (B, size, size, C), the evaluation-time crop."""
    h, w = images.shape[-3:-1]
    top, left = (h - size) // 2, (w - size) // 2
    return images[:, top : top + size, left : left + size, :]


def random_crop(images: jax.Array, size: int, key: jax.Array) -> jax.Array:
    """(B, H, W, C) -> (B, size, size, C), an independent uniform crop per image."""
    b, h, w, c = images.shape
    tops_key, lefts_key = jax.random.split(key)
    tops = jax.random.randint(tops_key, (b,), 0, h - size + 1)
    lefts = jax.random.randint(lefts_key, (b,), 0, w - size + 1)
    crop = lambda img, t, l: jax.lax.dynamic_slice(img, (t, l, 0), (size, size, c))  # noqa: E731
    return jax.vmap(crop)(images, tops, lefts)


class VisualCore(nn.Module):
    """One camera: uint8 (B, H, W, 3) -> (B, feature_dim)."""

    feature_dim: int = 64  # robomimic obs encoder feature_dimension
    crop_size: int = 76  # robomimic CropRandomizer crop_height/crop_width
    num_kp: int = 32
    widths: Sequence[int] = (64, 128, 256, 512)
    blocks: Sequence[int] = (2, 2, 2, 2)

    @nn.compact
    def __call__(self, images: jax.Array, train: bool) -> jax.Array:
        h, w = images.shape[-3:-1]
        if self.crop_size > min(h, w):
            raise ValueError(f"crop_size {self.crop_size} exceeds the image size {h}x{w}")
        x = images.astype(jnp.float32) / 255.0  # robomimic's rgb processing: scale to [0, 1]
        if train and self.crop_size < min(h, w):
            x = random_crop(x, self.crop_size, self.make_rng("crop"))
        else:
            x = center_crop(x, self.crop_size)
        x = ResNet18Conv(self.widths, self.blocks)(x)
        x = SpatialSoftmax(self.num_kp)(x)
        return nn.Dense(self.feature_dim)(x)
