"""Plane-sweep cost volume (MVSNet-style homography warping, paper Sec. IV "Depth Estimation").

For each depth candidate d, the source feature map is warped into the reference view through
the plane z_ref = d (fronto-parallel to the reference camera): a reference pixel u is lifted to
X = d K_ref^-1 u, carried to the source camera and projected there. This is exactly the
homography H_d = K_src (R + t n^T / d) K_ref^-1 written point-wise, which keeps it valid for any
relative pose and lets the same code serve every candidate.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from gsrl_jax.camera import pixel_centers
from gsrl_jax.types import Camera


def scale_camera(camera: Camera, height: int, width: int) -> Camera:
    """The same camera at another resolution (e.g. the 1/4 feature map).

    With pixel centres at (j + 0.5, i + 0.5), resizing the image by s maps the continuous image
    point (u, v) to (s u, s v), so the first two rows of K are scaled and nothing else changes.
    """
    sx = width / camera.width
    sy = height / camera.height
    scale = jnp.array([[sx], [sy], [1.0]], dtype=camera.K.dtype)
    return Camera(K=camera.K * scale, world_to_cam=camera.world_to_cam, height=height, width=width)


def depth_candidates(depth_min: float, depth_max: float, num: int) -> jax.Array:
    """`num` plane depths uniform in log depth: equal steps in (log) disparity, fine near."""
    if not 0.0 < depth_min < depth_max:
        raise ValueError(f"need 0 < depth_min < depth_max, got {depth_min}, {depth_max}")
    return jnp.exp(jnp.linspace(jnp.log(depth_min), jnp.log(depth_max), num))


def bilinear_sample(image: jax.Array, uv: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Sample (h, w, C) at continuous image points uv (..., 2); zero outside.

    Returns (values (..., C), valid (...,)): valid where the point lies inside the span of
    pixel centres, so every returned value is a true interpolation, never padding.
    """
    h, w = image.shape[:2]
    x = uv[..., 0] - 0.5  # continuous column index
    y = uv[..., 1] - 0.5
    valid = (x >= 0) & (x <= w - 1) & (y >= 0) & (y <= h - 1)
    x = jnp.clip(x, 0.0, w - 1.0)
    y = jnp.clip(y, 0.0, h - 1.0)
    x0 = jnp.clip(jnp.floor(x), 0, max(w - 2, 0)).astype(jnp.int32)
    y0 = jnp.clip(jnp.floor(y), 0, max(h - 2, 0)).astype(jnp.int32)
    x1 = jnp.minimum(x0 + 1, w - 1)
    y1 = jnp.minimum(y0 + 1, h - 1)
    fx = (x - x0)[..., None]
    fy = (y - y0)[..., None]
    top = image[y0, x0] * (1 - fx) + image[y0, x1] * fx
    bottom = image[y1, x0] * (1 - fx) + image[y1, x1] * fx
    out = top * (1 - fy) + bottom * fy
    return out * valid[..., None], valid


def plane_sweep_uv(cam_ref: Camera, cam_src: Camera, depths: jax.Array) -> jax.Array:
    """(D, h, w, 2): where each reference pixel lands in the source image for each plane."""
    uv = pixel_centers(cam_ref.height, cam_ref.width, cam_ref.K.dtype)
    homog = jnp.concatenate([uv, jnp.ones_like(uv[..., :1])], axis=-1)
    rays = homog @ jnp.linalg.inv(cam_ref.K).T  # reference-frame points at depth 1
    ref_to_src = cam_src.world_to_cam @ cam_ref.cam_to_world
    rot, trans = ref_to_src[:3, :3], ref_to_src[:3, 3]
    p_src = depths[:, None, None, None] * (rays @ rot.T)[None] + trans  # (D, h, w, 3)
    z = p_src[..., 2:3]
    uvw = p_src @ cam_src.K.T
    # Points behind the source camera get pushed far outside the image (hence invalid).
    safe_z = jnp.where(z > 1e-6, z, 1e-6)
    out = uvw[..., :2] / safe_z
    return jnp.where(z > 1e-6, out, -1e6)


def plane_sweep_warp(
    feat_src: jax.Array, cam_ref: Camera, cam_src: Camera, depths: jax.Array
) -> tuple[jax.Array, jax.Array]:
    """Warp source features (h, w, C) into the reference view: ((D, h, w, C), valid (D, h, w)).

    Both cameras must already be at the feature resolution (see `scale_camera`).
    """
    uv = plane_sweep_uv(cam_ref, cam_src, depths)
    return bilinear_sample(feat_src, uv)


def correlation_volume(
    feat_ref: jax.Array, feat_src: jax.Array, cam_ref: Camera, cam_src: Camera, depths: jax.Array
) -> jax.Array:
    """(h, w, D) matching cost: channel-mean dot product of reference and warped source features.

    Features are L2-normalised per pixel first so the cost is a cosine similarity in [-1, 1]
    whatever the feature scale; out-of-view candidates get cost 0 (no evidence).
    """
    def unit(f):
        return f * jax.lax.rsqrt(jnp.sum(f * f, axis=-1, keepdims=True) + 1e-6)

    warped, _ = plane_sweep_warp(unit(feat_src), cam_ref, cam_src, depths)
    cost = jnp.sum(unit(feat_ref)[None] * warped, axis=-1)  # (D, h, w)
    return jnp.moveaxis(cost, 0, -1)
