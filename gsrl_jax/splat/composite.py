"""Stage 3: front-to-back alpha compositing of each tile's K depth-sorted Gaussians.

For pixel p and slot k (nearest first), with sigma = 1/2 d^T Sigma'^-1 d and d = mean - pixel:
    alpha_k = min(0.99, o_k exp(-sigma)), dropped if < 1/255 or sigma < 0,
    T_k = prod_{j<k} (1 - alpha_j),   w_k = alpha_k T_k,
and slot k is drawn only while T_k (1 - alpha_k) >= 1e-4 (the Inria / gsplat early stop). T is
non-increasing, so the drawn slots are a prefix and, for them, T_k is the plain product over
all earlier slots: one cumulative sum of log(1 - alpha) gives both the stop and the weights.
Outputs per pixel: sum_k w_k c_k + T_final bg, the accumulated depth sum_k w_k z_k, and
alpha = 1 - T_final, with T_final the product over the drawn slots.

Interchangeable implementations (`RasterConfig.compositor`):
- "cumsum": vectorised over K; autodiff.
- "scan": `lax.scan` over the K slots carrying T; autodiff.
- "custom_vjp": the cumsum forward, and the analytic back-to-front backward of the Inria/gsplat
  kernels; it saves only the (T, K) inputs and recomputes alphas, so the backward never keeps
  (tiles x pixels x K) residuals alive between passes.
- "chunked": the custom_vjp math over chunks of C slots in a while loop that exits once every
  pixel has stopped or the filled slots run out (the Inria/gsplat early exit, at chunk
  granularity); memory is O(tiles x pixels x C) and the work follows the scene, not K.

With `RasterConfig.kernel` "pallas" (the GPU default), `pallas_composite.py` computes the same
accumulated features and final transmittance in fused per-tile kernels instead; background and
alpha are finished here either way.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from gsrl_jax.splat.config import RasterConfig
from gsrl_jax.splat.pallas_composite import composite_tiles_pallas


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


def _transmittance(alpha, log_t0, cfg: RasterConfig):
    """For (T, P, C) alphas after a log-transmittance `log_t0` (T, P) over all earlier slots:
    drawn mask (no gradient), T before each slot, log T over all slots at the end, and the
    sum of log(1 - alpha) over the drawn slots."""
    log1m = _log1m(alpha, cfg)
    incl = log_t0[..., None] + jnp.cumsum(log1m, axis=-1)
    drawn = jax.lax.stop_gradient(incl) >= jnp.log(cfg.min_transmittance)
    t_before = jnp.exp(incl - log1m)
    drawn_log1m = jnp.sum(jnp.where(drawn, log1m, 0.0), axis=-1)
    return drawn, t_before, incl[..., -1], drawn_log1m


def _weighted_sum(w, feat):
    """(T, P, C) weights x (T, C, F) features -> (T, P, F); multiply-reduce, which XLA fuses."""
    return jnp.sum(w[..., None] * feat[:, None, :, :], axis=2)


def _finish(acc, t_final, background):
    rgb = acc[..., :3] + t_final[..., None] * background
    return rgb, acc[..., 3], 1.0 - t_final


def _composite_cumsum(mean2d, conic, opacity, feat, background, pix, cfg):
    alpha = _alpha(mean2d, conic, opacity, pix, cfg)
    zeros = jnp.zeros(pix.shape[:2], pix.dtype)
    drawn, t_before, _, drawn_log1m = _transmittance(alpha, zeros, cfg)
    acc = _weighted_sum(jnp.where(drawn, alpha * t_before, 0.0), feat)
    return _finish(acc, jnp.exp(drawn_log1m), background)


def _composite_scan(mean2d, conic, opacity, feat, background, pix, cfg):
    log_min_t = jnp.log(cfg.min_transmittance)

    def step(carry, slot):
        log_t_all, log_t, acc = carry  # log T over all slots (for the stop), over drawn, sums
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


def _slot_backward(alpha, alpha_vjp, log_t0, behind, feat, g_feat, cfg):
    """Analytic backward of one block of slots (Inria `renderCUDABackward`, vectorised).

    With h_k = dL/dw_k and S_k = sum_{j>k} w_j h_j + T_final dL/dT_final (`behind` carries
    the part after this block), dL/dalpha_k = T_k h_k - S_k / (1 - alpha_k) on drawn slots.
    Returns the cotangents of (mean2d, conic, opacity, feat) and the new `behind`.
    """
    drawn, t_before, _, _ = _transmittance(alpha, log_t0, cfg)
    w = jnp.where(drawn, alpha * t_before, 0.0)
    h = jnp.sum(g_feat[:, :, None, :] * feat[:, None, :, :], axis=-1)  # (T, P, C)
    wh = w * h
    later = jax.lax.cumsum(wh, axis=2, reverse=True) - wh + behind[..., None]
    one_minus = jnp.maximum(1.0 - alpha, cfg.min_one_minus_alpha)
    g_alpha = jnp.where(drawn, t_before * h - later / one_minus, 0.0)
    d_feat = jnp.sum(w[..., None] * g_feat[:, :, None, :], axis=1)  # (T, C, F)
    return alpha_vjp(g_alpha) + (d_feat,), behind + jnp.sum(wh, axis=-1)


def _final_cotangent(g_rgb, g_alpha, background):
    """dL/dT_final: T_final weights the background in rgb and enters alpha as 1 - T_final."""
    return jnp.sum(g_rgb * background, axis=-1) - g_alpha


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
    g_feat = jnp.concatenate([g_rgb, g_depth[..., None]], axis=-1)  # (T, P, 4)
    behind = t_final * _final_cotangent(g_rgb, g_alpha, background)
    grads, _ = _slot_backward(
        alpha, alpha_vjp, jnp.zeros_like(t_final), behind, feat, g_feat, cfg
    )
    return grads + (jnp.sum(t_final[..., None] * g_rgb, axis=(0, 1)),)


_composite_vjp.defvjp(_composite_vjp_fwd, _composite_vjp_bwd)


# ---------------------------------------------------------------- chunked (early exit)


def _chunk_geometry(k: int, chunk: int) -> tuple[int, int]:
    c = max(1, min(chunk, k))
    return c, max(1, -(-k // c))  # at least one (empty) chunk, so shapes exist for K = 0


def _pad_slots(x, k_pad: int):
    pad = [(0, 0)] * x.ndim
    pad[1] = (0, k_pad - x.shape[1])
    return jnp.pad(x, pad)


def _chunk(x, i, c: int):
    return jax.lax.dynamic_slice_in_dim(x, i * c, c, axis=1)


def _chunked_forward(mean2d, conic, opacity, feat, background, pix_spec, cfg):
    """Front to back over chunks of C slots in a while loop that stops when every pixel has
    hit the transmittance stop or the filled slots run out (slots are filled front first).
    Also returns log T over all slots at the start of each chunk, for the backward."""
    pix = tile_pixel_centers(*pix_spec, mean2d.dtype)
    num_tiles, num_pix = pix.shape[:2]
    c, nc = _chunk_geometry(mean2d.shape[1], cfg.chunk)
    mean2d, conic, opacity, feat = (_pad_slots(x, c * nc) for x in (mean2d, conic, opacity, feat))
    filled = jnp.sum(opacity > 0, axis=1)  # per tile; valid slots come first
    n_chunks = (jnp.max(filled, initial=0) + c - 1) // c
    log_min_t = jnp.log(cfg.min_transmittance)
    dtype = pix.dtype

    def cond(state):
        i, log_t_all = state[0], state[1]
        return (i < n_chunks) & jnp.any(log_t_all >= log_min_t)

    def body(state):
        i, log_t_all, log_t, acc, starts = state
        starts = jax.lax.dynamic_update_index_in_dim(starts, log_t_all, i, 0)
        alpha = _alpha(_chunk(mean2d, i, c), _chunk(conic, i, c), _chunk(opacity, i, c), pix, cfg)
        drawn, t_before, log_t_all, drawn_log1m = _transmittance(alpha, log_t_all, cfg)
        acc = acc + _weighted_sum(jnp.where(drawn, alpha * t_before, 0.0), _chunk(feat, i, c))
        return i + 1, log_t_all, log_t + drawn_log1m, acc, starts

    zeros = jnp.zeros((num_tiles, num_pix), dtype)
    init = (jnp.zeros((), jnp.int32), zeros, zeros,
            jnp.zeros((num_tiles, num_pix, feat.shape[-1]), dtype),
            jnp.zeros((nc, num_tiles, num_pix), dtype))
    n_run, _, log_t, acc, starts = jax.lax.while_loop(cond, body, init)
    t_final = jnp.exp(log_t)
    return _finish(acc, t_final, background), (n_run, t_final, starts)


@functools.partial(jax.custom_vjp, nondiff_argnums=(5, 6))
def _composite_chunked(mean2d, conic, opacity, feat, background, pix_spec, cfg):
    return _chunked_forward(mean2d, conic, opacity, feat, background, pix_spec, cfg)[0]


def _composite_chunked_fwd(mean2d, conic, opacity, feat, background, pix_spec, cfg):
    out, res = _chunked_forward(mean2d, conic, opacity, feat, background, pix_spec, cfg)
    return out, (mean2d, conic, opacity, feat, background) + res


def _composite_chunked_bwd(pix_spec, cfg, res, cotangents):
    """Back to front over the chunks the forward ran, carrying the sum over later slots."""
    mean2d, conic, opacity, feat, background, n_run, t_final, starts = res
    g_rgb, g_depth, g_alpha = cotangents
    k = mean2d.shape[1]
    pix = tile_pixel_centers(*pix_spec, mean2d.dtype)
    c, nc = _chunk_geometry(k, cfg.chunk)
    padded = tuple(_pad_slots(x, c * nc) for x in (mean2d, conic, opacity, feat))
    g_feat = jnp.concatenate([g_rgb, g_depth[..., None]], axis=-1)  # (T, P, F)

    def body(j, state):
        behind, grads = state
        i = n_run - 1 - j
        m, cn, o, f = (_chunk(x, i, c) for x in padded)
        alpha, alpha_vjp = jax.vjp(lambda m, cn, o: _alpha(m, cn, o, pix, cfg), m, cn, o)
        log_t0 = jax.lax.dynamic_index_in_dim(starts, i, 0, keepdims=False)
        d_chunk, behind = _slot_backward(alpha, alpha_vjp, log_t0, behind, f, g_feat, cfg)
        grads = tuple(
            jax.lax.dynamic_update_slice_in_dim(g, d, i * c, axis=1) for g, d in zip(grads, d_chunk)
        )
        return behind, grads

    behind = t_final * _final_cotangent(g_rgb, g_alpha, background)
    grads0 = tuple(jnp.zeros_like(x) for x in padded)
    _, grads = jax.lax.fori_loop(0, n_run, body, (behind, grads0))
    d_background = jnp.sum(t_final[..., None] * g_rgb, axis=(0, 1))
    return tuple(g[:, :k] for g in grads) + (d_background,)


_composite_chunked.defvjp(_composite_chunked_fwd, _composite_chunked_bwd)


def resolve_kernel(cfg: RasterConfig) -> str:
    """"xla" or "pallas" for this config on the default backend ("auto": see RasterConfig.kernel)."""
    on_gpu = jax.default_backend() == "gpu"
    kernel = cfg.kernel if cfg.kernel != "auto" else "xla"
    if kernel == "pallas" and not (on_gpu or cfg.pallas_interpret):
        raise ValueError(
            f"kernel='pallas' on backend {jax.default_backend()!r}: the Pallas kernels lower "
            "only on the GPU here; set pallas_interpret=True to run them interpreted"
        )
    return kernel


def composite_tiles(mean2d, conic, opacity, color, depth, background, tiles_x: int,
                    cfg: RasterConfig):
    """Composite (T, K) gathered slots. Returns (T, P, 3) rgb, (T, P) depth sum, (T, P) alpha.

    mean2d (T, K, 2), conic (T, K, 3), opacity (T, K) (0 in empty slots), color (T, K, 3),
    depth (T, K), background (3,).
    """
    feat = jnp.concatenate([color, depth[..., None]], axis=-1)
    if resolve_kernel(cfg) == "pallas":
        acc, t_final = composite_tiles_pallas(mean2d, conic, opacity, feat, tiles_x, cfg)
        return _finish(acc, t_final, background)
    pix_spec = (mean2d.shape[0], tiles_x, cfg.tile_size)
    if cfg.compositor == "custom_vjp":
        return _composite_vjp(mean2d, conic, opacity, feat, background, pix_spec, cfg)
    if cfg.compositor == "chunked":
        return _composite_chunked(mean2d, conic, opacity, feat, background, pix_spec, cfg)
    pix = tile_pixel_centers(*pix_spec, mean2d.dtype)
    if cfg.compositor == "scan":
        return _composite_scan(mean2d, conic, opacity, feat, background, pix, cfg)
    return _composite_cumsum(mean2d, conic, opacity, feat, background, pix, cfg)
