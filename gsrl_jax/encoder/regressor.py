"""Gaussian regressor E_phi and its heads (paper eqs. 7-8 and the R, S, o activations).

Per pixel: X is the unprojected predicted depth (eq. 7), c is the pixel's RGB, and R, S, o
come from 1x1-conv heads on the fused map F_R = E_phi(D + F + I) (eq. 8):
R = normalise(H_r), S = exp(H_s), o = sigmoid(H_o).
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

from gsrl_jax.camera import unproject_depth
from gsrl_jax.encoder.backbone import UNet, upsample
from gsrl_jax.types import Camera, Gaussians

# Raw scale outputs are clipped so that exp() can never overflow (e^6 ~ 400 pixel footprints).
_LOG_SCALE_CLIP = 6.0


def _bias(value):
    def init(key, shape, dtype=jnp.float32):
        return jnp.broadcast_to(jnp.asarray(value, dtype), shape)

    return init


class _Head(nn.Module):
    """Three 1x1 convolutions (the paper's heads), last one zero-weight with a chosen bias."""

    out: int
    bias: tuple[float, ...]
    hidden: int = 32

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        x = nn.gelu(nn.Conv(self.hidden, (1, 1))(x))
        x = nn.gelu(nn.Conv(self.hidden, (1, 1))(x))
        return nn.Conv(
            self.out, (1, 1), kernel_init=nn.initializers.normal(1e-3), bias_init=_bias(self.bias)
        )(x)


def quats_activation(raw: jax.Array) -> jax.Array:
    """norm(H_r): unit quaternion along the channel axis (w, x, y, z)."""
    return raw * jax.lax.rsqrt(jnp.sum(raw * raw, axis=-1, keepdims=True) + 1e-12)


def scales_activation(raw: jax.Array, footprint: jax.Array) -> jax.Array:
    """exp(H_s), in units of the pixel's footprint on the surface (depth / focal * spacing).

    The unit makes the zero output mean "one pixel wide" at any depth, so one network fits near
    and far cameras; the result is positive by construction.
    """
    return jnp.exp(jnp.clip(raw, -_LOG_SCALE_CLIP, _LOG_SCALE_CLIP)) * footprint[..., None]


def opacity_activation(raw: jax.Array) -> jax.Array:
    """sigmoid(H_o)."""
    return jax.nn.sigmoid(raw)


class GaussianRegressor(nn.Module):
    """E_phi on D + F + I -> raw (quat 4, log-scale 3, opacity-logit 1) maps at full resolution.

    `feat_inp=False` is the paper's "w/o feat_inp" ablation: the image replaces the features.
    """

    depth_min: float
    depth_max: float
    feat_inp: bool = True
    width: int = 32

    @nn.compact
    def __call__(self, depth: jax.Array, feat: jax.Array, images: jax.Array) -> dict[str, jax.Array]:
        scale = images.shape[-3] // feat.shape[-3]
        # Depth enters normalised (its eq.-6 sigmoid coordinate) so the input is O(1).
        d = jnp.log(jnp.clip(depth, self.depth_min, self.depth_max) / self.depth_min)
        d = (d / jnp.log(self.depth_max / self.depth_min))[..., None]
        if self.feat_inp:
            f = upsample(nn.Conv(32, (1, 1))(feat), scale)
        else:
            f = images - 0.5
        x = jnp.concatenate([d, f, images - 0.5], axis=-1)
        fused = UNet((32, 48, 64, 96), self.width)(x)
        return {
            "quats": _Head(4, (1.0, 0.0, 0.0, 0.0))(fused),
            "log_scales": _Head(3, (0.0, 0.0, 0.0))(fused),
            # Start semi-opaque: sigmoid(1) ~ 0.73, so early renders are neither empty nor saturated.
            "opacity_logit": _Head(1, (1.0,))(fused),
        }


def pixel_footprint(depth: jax.Array, camera: Camera) -> jax.Array:
    """(H, W) metric width of one pixel at its depth: depth / mean focal length."""
    focal = 0.5 * (camera.K[0, 0] + camera.K[1, 1])
    return depth / focal


def pixel_gaussians(
    raw: dict[str, jax.Array], depth: jax.Array, images: jax.Array, camera: Camera,
    spacing: float = 1.0,
) -> Gaussians:
    """One view's per-pixel Gaussians (H*W of them): X by eq. 7, c = I, R/S/o by the heads.

    `spacing` (>= 1) is the mean distance in pixels between the Gaussians kept from this view,
    so that the unit scale still covers the image after subsampling.
    """
    means = unproject_depth(depth, camera)
    footprint = pixel_footprint(depth, camera) * spacing
    h, w = depth.shape
    flat = lambda a: a.reshape(h * w, a.shape[-1])  # noqa: E731
    return Gaussians(
        means=flat(means),
        quats=flat(quats_activation(raw["quats"])),
        scales=flat(scales_activation(raw["log_scales"], footprint)),
        colors=flat(images),
        opacities=flat(opacity_activation(raw["opacity_logit"])),
    )
