"""Stage 1: project 3D Gaussians to screen-space 2D Gaussians (EWA splatting).

Sigma = R S S^T R^T in the world frame, Sigma' = J W Sigma W^T J^T on screen, with J the
affine (first-order) Jacobian of the perspective projection (Zwicker et al. 2001; Kerbl et al.
2023, eq. 5-6). Every Gaussian that cannot be drawn (non-finite input, behind the near plane,
beyond the far plane, degenerate covariance, opacity below the alpha threshold) is flagged
invalid rather than dropped, so shapes stay static and gradients stay finite.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from gsrl_jax.splat.config import RasterConfig
from gsrl_jax.types import Camera, Gaussians

# Scales are clipped so that squares and products in the covariance stay finite in float32
# (1e4 m is far beyond any scene here; gradients vanish only past the clip).
_MAX_SCALE = 1e4
# Colours are clipped for the same reason: a colour multiplies every gradient that flows back
# through alpha, and 1e30 times the normalisation's 1/|q| (|q| = 2e-12) overflowed float32
# into NaN (found by hypothesis). RGB lives in [0, 1]; only absurd inputs reach the clip.
_MAX_COLOR = 1e6


@struct.dataclass
class Projected:
    """Per-Gaussian screen-space quantities, each with leading shape (N,)."""

    mean2d: jax.Array  # (N, 2) image point (u, v)
    conic: jax.Array  # (N, 3) inverse 2D covariance (a, b, c) = [[a, b], [b, c]]
    depth: jax.Array  # (N,) camera-frame z of the centre
    radius: jax.Array  # (N, 2) screen half-extent along u and v, in pixels (no gradient)
    opacity: jax.Array  # (N,) in [0, 1]; 0 for invalid Gaussians
    color: jax.Array  # (N, 3)
    valid: jax.Array  # (N,) bool


def _finite_rows(x: jax.Array) -> jax.Array:
    return jnp.all(jnp.isfinite(x), axis=-1)


def quat_to_rotmat(quats: jax.Array) -> jax.Array:
    """(N, 4) quaternions (w, x, y, z), normalised here; a zero quaternion maps to identity."""
    norm2 = jnp.sum(quats * quats, axis=-1, keepdims=True)
    ok = norm2 > 1e-24
    identity = jnp.array([1.0, 0.0, 0.0, 0.0], dtype=quats.dtype)
    q = jnp.where(ok, quats, identity) / jnp.sqrt(jnp.where(ok, norm2, 1.0))
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    rows = [
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ]
    return jnp.stack([jnp.stack(r, axis=-1) for r in rows], axis=-2)


def project_gaussians(gaussians: Gaussians, camera: Camera, config: RasterConfig) -> Projected:
    """Project (N,) Gaussians through one camera; see the module docstring."""
    if gaussians.means.ndim != 2 or gaussians.means.shape[-1] != 3:
        raise ValueError(
            f"gaussians.means has shape {gaussians.means.shape}; expected (N, 3) for one scene "
            "(use jax.vmap for batches)"
        )
    if camera.world_to_cam.shape != (4, 4) or camera.K.shape != (3, 3):
        raise ValueError(
            f"camera has K {camera.K.shape}, world_to_cam {camera.world_to_cam.shape}; "
            "expected (3, 3) and (4, 4) for one camera (use jax.vmap for batches)"
        )
    dtype = jnp.result_type(gaussians.means.dtype, camera.world_to_cam.dtype, jnp.float32)
    means = gaussians.means.astype(dtype)
    quats = gaussians.quats.astype(dtype)
    scales = gaussians.scales.astype(dtype)
    colors = gaussians.colors.astype(dtype)
    opac = gaussians.opacities.astype(dtype)[..., 0]

    # Sanitize: a Gaussian with any non-finite field is invalid and its fields are replaced by
    # harmless values (the `where` also zeroes their gradients instead of making them NaN).
    finite = (
        _finite_rows(means)
        & _finite_rows(quats)
        & _finite_rows(scales)
        & _finite_rows(colors)
        & jnp.isfinite(opac)
    )
    means = jnp.where(finite[:, None], means, 0.0)
    quats = jnp.where(finite[:, None], quats, jnp.array([1.0, 0.0, 0.0, 0.0], dtype))
    scales = jnp.clip(jnp.where(finite[:, None], scales, 0.0), -_MAX_SCALE, _MAX_SCALE)
    colors = jnp.clip(jnp.where(finite[:, None], colors, 0.0), -_MAX_COLOR, _MAX_COLOR)
    opac = jnp.clip(jnp.where(finite, opac, 0.0), 0.0, 1.0)

    w2c = camera.world_to_cam.astype(dtype)
    K = camera.K.astype(dtype)
    cam_ok = jnp.all(jnp.isfinite(w2c)) & jnp.all(jnp.isfinite(K)) & (K[0, 0] > 0) & (K[1, 1] > 0)
    w2c = jnp.where(cam_ok, w2c, jnp.eye(4, dtype=dtype))
    K = jnp.where(cam_ok, K, jnp.eye(3, dtype=dtype))
    rot_w, trans_w = w2c[:3, :3], w2c[:3, 3]
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]

    p_cam = means @ rot_w.T + trans_w
    z = p_cam[:, 2]
    in_depth = (z > config.near) & (z < config.far)
    zs = jnp.where(in_depth, z, 1.0)  # safe divisor; invalid rows are masked below

    # Jacobian clamp: the centre's x/z, y/z limited to the field of view plus a 0.3 tan(fov/2)
    # margin (gsplat `persp_proj`; equals Inria's 1.3 tan(fov/2) for a centred principal point).
    margin = config.fov_clamp - 1.0
    tan_fovx = 0.5 * camera.width / fx
    tan_fovy = 0.5 * camera.height / fy
    lim_x_pos = (camera.width - cx) / fx + margin * tan_fovx
    lim_x_neg = cx / fx + margin * tan_fovx
    lim_y_pos = (camera.height - cy) / fy + margin * tan_fovy
    lim_y_neg = cy / fy + margin * tan_fovy
    tx = zs * jnp.clip(p_cam[:, 0] / zs, -lim_x_neg, lim_x_pos)
    ty = zs * jnp.clip(p_cam[:, 1] / zs, -lim_y_neg, lim_y_pos)
    zero = jnp.zeros_like(zs)
    jac = jnp.stack(
        [
            jnp.stack([fx / zs, zero, -fx * tx / (zs * zs)], axis=-1),
            jnp.stack([zero, fy / zs, -fy * ty / (zs * zs)], axis=-1),
        ],
        axis=-2,
    )  # (N, 2, 3)

    rs = quat_to_rotmat(quats) * scales[:, None, :]  # R S
    cov_world = rs @ jnp.swapaxes(rs, -1, -2)
    t = jac @ rot_w  # J W
    cov2d = t @ cov_world @ jnp.swapaxes(t, -1, -2)
    b = cov2d[:, 0, 1]
    det_orig = cov2d[:, 0, 0] * cov2d[:, 1, 1] - b * b
    a = cov2d[:, 0, 0] + config.eps2d
    c = cov2d[:, 1, 1] + config.eps2d
    det = a * c - b * b
    det_ok = det > 0.0
    det_s = jnp.where(det_ok, det, 1.0)
    conic = jnp.stack([c / det_s, -b / det_s, a / det_s], axis=-1)

    if config.antialiased:
        # Energy-preserving dilation: o' = o sqrt(det S / det S'), S' = S + eps2d I. Source of
        # the formula: gsplat's `add_blur` (gsplat/cuda/include/utils.cuh), compensation =
        # sqrt(max(0, det_orig / det_blur)), which its projection multiplies into the opacity
        # before the alpha-threshold cull and the opacity-aware extent, as here (Mip-Splatting,
        # Yu et al. 2024, 2D Mip filter). det S <= 0 means a splat of zero screen area (or the
        # rounding of one): its energy o 2 pi sqrt(det S) is 0, so the factor is 0 and the splat
        # is culled, the limit of det S -> 0+. The two `where`s keep the sqrt's infinite slope
        # at 0 out of the gradient.
        comp_ok = det_ok & (det_orig > 0.0)
        ratio = jnp.where(comp_ok, det_orig / det_s, 1.0)
        opac = opac * jnp.where(comp_ok, jnp.sqrt(ratio), 0.0)

    mean2d = jnp.stack([fx * p_cam[:, 0] / zs + cx, fy * p_cam[:, 1] / zs + cy], axis=-1)

    visible_opacity = opac >= config.alpha_threshold
    valid = finite & cam_ok & in_depth & det_ok & visible_opacity & _finite_rows(conic)
    valid = valid & _finite_rows(mean2d)

    # Opacity-aware extent: beyond sqrt(2 ln(o / threshold)) sigma the alpha is below the
    # threshold anyway (gsplat's ALPHA_THRESHOLD radius), capped at 3.33 sigma (gsplat).
    o_safe = jnp.where(visible_opacity, opac, config.alpha_threshold)
    extent = jnp.minimum(
        config.max_extent_sigmas, jnp.sqrt(2.0 * jnp.log(o_safe / config.alpha_threshold))
    )
    radius = extent[:, None] * jnp.sqrt(jnp.stack([jnp.maximum(a, 0.0), jnp.maximum(c, 0.0)], -1))
    radius = jax.lax.stop_gradient(radius)

    zero2 = jnp.zeros((), dtype)
    return Projected(
        mean2d=jnp.where(valid[:, None], mean2d, zero2),
        conic=jnp.where(valid[:, None], conic, zero2),
        depth=jnp.where(valid, z, zero2),
        radius=jnp.where(valid[:, None], radius, zero2),
        opacity=jnp.where(valid, opac, zero2),
        color=colors,
        valid=valid,
    )
