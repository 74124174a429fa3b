"""Stage 3: front-to-back alpha compositing of each tile's K depth-sorted Gaussians.

For pixel p and slot k (nearest first), with sigma = 1/2 d^T Sigma'^-1 d and d = mean - pixel:
    alpha_k = min(0.99, o_k exp(-sigma)), dropped if < 1/255 or sigma < 0,
    T_k = prod_{j<k} (1 - alpha_j),   w_k = alpha_k T_k,
and slot k is drawn only while T_k (1 - alpha_k) >= 1e-4 (the Inria / gsplat early stop; since
T is non-increasing this is a prefix of the slots). Outputs per pixel: sum_k w_k c_k + T_K bg,
the accumulated depth sum_k w_k z_k, and alpha = 1 - T_K.

Three interchangeable implementations (`RasterConfig.compositor`):
- "cumsum": vectorised over K, transmittance from a cumulative sum of log(1 - alpha); autodiff.
- "scan": `lax.scan` over the K slots carrying T; autodiff.
- "custom_vjp": the cumsum forward, and the analytic back-to-front backward of the Inria/gsplat
  kernels; it saves only the (T, K) inputs and recomputes alphas, so the backward never keeps
  (tiles x pixels x K) residuals alive between passes.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from gsrl_jax.splat.config import RasterConfig


def tile_pixel_centers(num_tiles: int, tiles_x: int, tile_size: int, dtype) -> jax.Array:
    """(T, P, 2) pixel centres (u, v) of each tile, P = tile_size**2, row-major in the tile."""
    t = jnp.arange(num_tiles)
    origin = jnp.stack([(t % tiles_x) * tile_size, (t // tiles_x) * tile_size], -1).astype(dtype)
    r = jnp.arange(tile_size, dtype=dtype) + 0.5
    local = jnp.stack(jnp.meshgrid(r, r, indexing="xy"), -1).reshape(-1, 2)  # (u, v), rows of v
    return origin[:, None, :] + local[None, :, :]


def _alpha(mean2d, conic, opacity, pix, cfg: RasterConfig) -> jax.Array:
    """(T, P, K) per-pixel alphas before the early stop (Inria `renderCUDA` / gsplat)."""
    dx = mean2d[:, None, :, 0] - pix[:, :, None, 0]
    dy = mean2d[:, None, :, 1] - pix[:, :, None, 1]
    a, b, c = conic[:, None, :, 0], conic[:, None, :, 1], conic[:, None, :, 2]
    sigma = 0.5 * (a * dx * dx + c * dy * dy) + b * dx * dy
    raw = opacity[:, None, :] * jnp.exp(-jnp.maximum(sigma, 0.0))
    alpha = jnp.minimum(cfg.max_alpha, raw)
    keep = (sigma >= 0.0) & (alpha >= cfg.alpha_threshold)
    return jnp.where(keep, alpha, 0.0)


def _log1m(alpha, cfg: RasterConfig) -> jax.Array:
    return jnp.log(jnp.maximum(1.0 - alpha, cfg.min_one_minus_alpha))


def _drawn(alpha, cfg: RasterConfig) -> jax.Array:
    """(T, P, K) bool: slot is composited (before the early stop). No gradient."""
    alpha = jax.lax.stop_gradient(alpha)
    return jnp.cumsum(_log1m(alpha, cfg), axis=-1) >= jnp.log(cfg.min_transmittance)


def _weights(alpha, cfg: RasterConfig):
    """Drawn alphas, transmittance before each slot, weights and the final transmittance."""
    a = jnp.where(_drawn(alpha, cfg), alpha, 0.0)
    log1m = _log1m(a, cfg)
    log_t = jnp.cumsum(log1m, axis=-1) - log1m
    t_before = jnp.exp(log_t)
    t_final = jnp.exp(jnp.sum(log1m, axis=-1))
    return a, t_before, a * t_before, t_final


def _finish(acc, t_final, background):
    rgb = acc[..., :3] + t_final[..., None] * background
    return rgb, acc[..., 3], 1.0 - t_final


def _composite_cumsum(mean2d, conic, opacity, feat, background, pix, cfg):
    alpha = _alpha(mean2d, conic, opacity, pix, cfg)
    _, _, w, t_final = _weights(alpha, cfg)
    acc = jnp.einsum("tpk,tkf->tpf", w, feat, precision=jax.lax.Precision.HIGHEST)
    return _finish(acc, t_final, background)


def _composite_scan(mean2d, conic, opacity, feat, background, pix, cfg):
    log_min_t = jnp.log(cfg.min_transmittance)

    def step(carry, slot):
        log_t_all, log_t, acc = carry  # log T over all slots (for the stop), log T drawn, sums
        m, cn, o, f = slot
        alpha = _alpha(m[:, None], cn[:, None], o[:, None], pix, cfg)[..., 0]  # (T, P)
        log1m = _log1m(alpha, cfg)
        log_t_all = log_t_all + jax.lax.stop_gradient(log1m)
        a = jnp.where(log_t_all >= log_min_t, alpha, 0.0)
        acc = acc + (a * jnp.exp(log_t))[..., None] * f[:, None, :]
        return (log_t_all, log_t + _log1m(a, cfg), acc), None

    num_tiles, num_pix = pix.shape[:2]
    zeros = jnp.zeros((num_tiles, num_pix), pix.dtype)
    init = (zeros, zeros, jnp.zeros((num_tiles, num_pix, feat.shape[-1]), pix.dtype))
    slots = tuple(jnp.moveaxis(x, 1, 0) for x in (mean2d, conic, opacity, feat))
    (_, log_t, acc), _ = jax.lax.scan(step, init, slots)
    return _finish(acc, jnp.exp(log_t), background)


@functools.partial(jax.custom_vjp, nondiff_argnums=(5, 6))
def _composite_vjp(mean2d, conic, opacity, feat, background, pix_spec, cfg):
    pix = tile_pixel_centers(*pix_spec, mean2d.dtype)
    return _composite_cumsum(mean2d, conic, opacity, feat, background, pix, cfg)


def _composite_vjp_fwd(mean2d, conic, opacity, feat, background, pix_spec, cfg):
    out = _composite_vjp(mean2d, conic, opacity, feat, background, pix_spec, cfg)
    return out, (mean2d, conic, opacity, feat, background, 1.0 - out[2])


def _composite_vjp_bwd(pix_spec, cfg, res, cotangents):
    mean2d, conic, opacity, feat, background, t_final = res
    g_rgb, g_depth, g_alpha = cotangents
    pix = tile_pixel_centers(*pix_spec, mean2d.dtype)
    alpha, alpha_vjp = jax.vjp(
        lambda m, cn, o: _alpha(m, cn, o, pix, cfg), mean2d, conic, opacity
    )
    drawn = _drawn(alpha, cfg)
    a, t_before, w, _ = _weights(alpha, cfg)
    g_feat = jnp.concatenate([g_rgb, g_depth[..., None]], axis=-1)  # (T, P, 4)
    hi = jax.lax.Precision.HIGHEST
    h = jnp.einsum("tpf,tkf->tpk", g_feat, feat, precision=hi)  # dL/d(w_k)
    # The final transmittance multiplies the background in rgb and enters alpha as 1 - T.
    h_final = jnp.einsum("tpc,c->tp", g_rgb, background, precision=hi) - g_alpha
    wh = w * h
    behind = jax.lax.cumsum(wh, axis=2, reverse=True) - wh  # sum over later slots
    behind = behind + (t_final * h_final)[..., None]
    one_minus = jnp.maximum(1.0 - a, cfg.min_one_minus_alpha)
    g_a = jnp.where(drawn, t_before * h - behind / one_minus, 0.0)
    d_mean2d, d_conic, d_opacity = alpha_vjp(g_a)
    d_feat = jnp.einsum("tpk,tpf->tkf", w, g_feat, precision=hi)
    d_background = jnp.einsum("tp,tpc->c", t_final, g_rgb, precision=hi)
    return d_mean2d, d_conic, d_opacity, d_feat, d_background


_composite_vjp.defvjp(_composite_vjp_fwd, _composite_vjp_bwd)


def composite_tiles(mean2d, conic, opacity, color, depth, background, tiles_x: int,
                    cfg: RasterConfig):
    """Composite (T, K) gathered slots. Returns (T, P, 3) rgb, (T, P) depth sum, (T, P) alpha.

    mean2d (T, K, 2), conic (T, K, 3), opacity (T, K) (0 in empty slots), color (T, K, 3),
    depth (T, K), background (3,).
    """
    feat = jnp.concatenate([color, depth[..., None]], axis=-1)
    pix_spec = (mean2d.shape[0], tiles_x, cfg.tile_size)
    if cfg.compositor == "custom_vjp":
        return _composite_vjp(mean2d, conic, opacity, feat, background, pix_spec, cfg)
    pix = tile_pixel_centers(*pix_spec, mean2d.dtype)
    if cfg.compositor == "scan":
        return _composite_scan(mean2d, conic, opacity, feat, background, pix, cfg)
    return _composite_cumsum(mean2d, conic, opacity, feat, background, pix, cfg)
