"""Depth predictors: stereo (plane-sweep cost volume) and mono (single image), paper eq. 6.

The networks output a logit x per pixel; depth is D_pred = depth_min * exp(D_max * sigmoid(x))
with D_max = ln(depth_max / depth_min) taken from the dataset. Measured in units of depth_min
this is the paper's eq. 6 verbatim, D_pred = exp(D_max * sigmoid(x)) (the "normalised log
disparity" sigmoid(x) in [0, 1]); the unit keeps the range tight around the scene's depths.
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

from gsrl_jax.encoder.backbone import ResBlock, UNet, upsample
from gsrl_jax.encoder.cost_volume import correlation_volume, depth_candidates, scale_camera
from gsrl_jax.types import Camera


def depth_from_logit(logit: jax.Array, depth_min: float, depth_max: float) -> jax.Array:
    """Paper eq. 6: D = exp(D_max * sigmoid(x)) in units of depth_min."""
    log_range = jnp.log(depth_max / depth_min)
    return depth_min * jnp.exp(log_range * jax.nn.sigmoid(logit))


def logit_from_depth(depth: jax.Array, depth_min: float, depth_max: float) -> jax.Array:
    """Inverse of `depth_from_logit` (clipped into the open range)."""
    t = jnp.log(jnp.clip(depth, depth_min, depth_max) / depth_min) / jnp.log(depth_max / depth_min)
    t = jnp.clip(t, 1e-4, 1 - 1e-4)
    return jnp.log(t) - jnp.log1p(-t)


class _FullResHead(nn.Module):
    """Quarter-resolution logit -> full-resolution logit, refined with the image's edges."""

    @nn.compact
    def __call__(self, logit_q: jax.Array, images: jax.Array) -> jax.Array:
        up = upsample(logit_q, 4)
        x = jnp.concatenate([up, images - 0.5], axis=-1)
        x = nn.Conv(16, (3, 3))(x)
        x = ResBlock(16)(x)
        delta = nn.Conv(1, (3, 3), kernel_init=nn.initializers.zeros)(nn.gelu(x))
        return (up + delta)[..., 0]


class StereoDepthNet(nn.Module):
    """D(F_s1, F_s2): cost volume of F_s2 warped into s1, regularised by a 2D UNet.

    The D cost channels are treated as image channels (a 2D UNet over (h, w, D + C)) rather than
    a 3D conv regulariser: the same information, much cheaper at 128x128 on any backend.
    """

    depth_min: float
    depth_max: float
    num_candidates: int = 32

    @nn.compact
    def __call__(
        self, feat_ref: jax.Array, feat_src: jax.Array, cam_ref: Camera, cam_src: Camera,
        images_ref: jax.Array,
    ) -> jax.Array:
        """Batched over a leading axis: feats (B, h, w, C), cams (B,), images (B, H, W, 3)."""
        h, w = feat_ref.shape[-3:-1]
        depths = depth_candidates(self.depth_min, self.depth_max, self.num_candidates)

        def one(f_ref, f_src, c_ref, c_src):
            return correlation_volume(
                f_ref, f_src, scale_camera(c_ref, h, w), scale_camera(c_src, h, w), depths
            )

        cost = jax.vmap(one)(feat_ref, feat_src, cam_ref, cam_src)  # (B, h, w, D)
        x = jnp.concatenate([cost, nn.Conv(32, (1, 1))(feat_ref)], axis=-1)
        logit_q = nn.Conv(1, (3, 3))(nn.gelu(UNet((48, 64, 96), 32)(x)))
        return _FullResHead()(logit_q, images_ref)


class MonoDepthNet(nn.Module):
    """Single-image depth: the same UNet and head, fed only the reference features."""

    depth_min: float
    depth_max: float

    @nn.compact
    def __call__(self, feat: jax.Array, images: jax.Array) -> jax.Array:
        x = UNet((48, 64, 96), 32)(feat)
        logit_q = nn.Conv(1, (3, 3))(nn.gelu(x))
        return _FullResHead()(logit_q, images)
