"""Convolutional building blocks: the shared feature extractor `Ex` (paper eq. 5) and a UNet.

No batch statistics anywhere (no BatchNorm): the frozen encoder must be a pure function of
(params, images), identical for a batch of one and a batch of thousands.
"""

from __future__ import annotations

from typing import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp


class ResBlock(nn.Module):
    features: int

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        y = nn.Conv(self.features, (3, 3))(nn.gelu(x))
        y = nn.Conv(self.features, (3, 3))(nn.gelu(y))
        if x.shape[-1] != self.features:
            x = nn.Conv(self.features, (1, 1))(x)
        return x + y


class FeatureExtractor(nn.Module):
    """Ex: image (..., H, W, 3) in [0, 1] -> features (..., H/4, W/4, features).

    Quarter resolution is where the cost volume is built, as in GPS-Gaussian / MVSNet-style
    stereo (matching at 1/4 keeps the plane sweep cheap at 128x128).
    """

    features: int = 64

    @nn.compact
    def __call__(self, images: jax.Array) -> jax.Array:
        x = (images - 0.5) * 2.0
        x = nn.Conv(32, (5, 5))(x)
        x = ResBlock(32)(x)
        x = nn.Conv(48, (3, 3), strides=(2, 2))(nn.gelu(x))
        x = ResBlock(48)(x)
        x = nn.Conv(self.features, (3, 3), strides=(2, 2))(nn.gelu(x))
        x = ResBlock(self.features)(x)
        x = ResBlock(self.features)(x)
        return x


def upsample(x: jax.Array, factor: int) -> jax.Array:
    """Bilinear upsampling of (..., h, w, C) by an integer factor (half-pixel centres)."""
    shape = x.shape[:-3] + (x.shape[-3] * factor, x.shape[-2] * factor, x.shape[-1])
    return jax.image.resize(x, shape, method="bilinear")


class UNet(nn.Module):
    """A small UNet: stride-2 conv downs, bilinear ups, skip concatenation.

    Spatial size must be divisible by 2 ** (len(features) - 1).
    """

    features: Sequence[int] = (32, 48, 64, 96)
    out_features: int = 32

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        x = nn.Conv(self.features[0], (3, 3))(x)
        skips = []
        for i, f in enumerate(self.features):
            if i > 0:
                x = nn.Conv(f, (3, 3), strides=(2, 2))(nn.gelu(x))
            x = ResBlock(f)(x)
            skips.append(x)
        for f, skip in zip(reversed(self.features[:-1]), reversed(skips[:-1])):
            x = upsample(x, 2)
            x = jnp.concatenate([x, skip], axis=-1)
            x = nn.Conv(f, (3, 3))(nn.gelu(x))
            x = ResBlock(f)(x)
        return nn.Conv(self.out_features, (3, 3))(nn.gelu(x))
