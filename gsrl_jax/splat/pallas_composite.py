"""Stage 3 as fused Pallas kernels: one program per tile, per-pixel state in registers.

The same compositing as `composite.py` (alpha = min(0.99, o exp(-sigma)), skipped below 1/255
or for sigma < 0, a pixel stops at the first slot that would take its transmittance below
1e-4), over the same (T, K) depth-sorted slots that `tiles.bin_gaussians` fills, with the same
capacity; only the execution differs. The layout of the work follows gsplat's
`rasterize_to_pixels` CUDA kernels (nerfstudio-project/gsplat,
gsplat/cuda/csrc/RasterizeToPixels3DGSFwd.cu and ...Bwd.cu):

- forward: a program walks its tile's slots front to back with the transmittance T and the
  accumulated colour / depth of all its pixels as loop state, and leaves the loop once every
  pixel has stopped (checked every EXIT_CHECK_SLOTS slots) or the filled slots run out. It
  writes T_final and, per pixel, one past the last slot it drew (gsplat's `last_ids`).
- backward: a program walks the same slots back to front from the largest of those ends. T
  before slot k comes back from T_final by dividing by (1 - alpha_k) at each drawn slot, and
  the sum over later slots S_k = sum_{j>k} w_j h_j + T_final dL/dT_final is carried along, so
  dL/dalpha_k = T_k h_k - S_k / (1 - alpha_k) with h_k = dL/dw_k. The per-pixel terms of a slot
  are summed over the tile's pixels in the program and written to that slot; the slots' sum
  over tiles into each Gaussian is the transpose of the gather that filled them (an XLA
  scatter-add outside the kernel), where gsplat uses atomic adds.

Pallas lowers this on the GPU through Triton: every array a program handles has a power-of-two
size (slots are padded to a power of two, the fields of a slot to 16, pixels to a power of two),
indices are int32, and per-slot values are scalar loads from the slot block. `interpret=True`
runs the same kernels on any backend (and in float64), which is how the CPU tests check them.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from jax.experimental import pallas as pl

from gsrl_jax.splat.config import RasterConfig

# Rows of the packed (T, FIELDS, K) slot block; the remaining rows are zero padding.
MEAN_U, MEAN_V, CONIC_A, CONIC_B, CONIC_C, OPACITY, RED, GREEN, BLUE, DEPTH = range(10)
FIELDS = 16
FEATURES = (RED, GREEN, BLUE, DEPTH)  # composited per pixel, in the order of the outputs
# The forward checks whether every pixel of the tile has stopped once per this many slots: the
# check is a reduction over the tile (a barrier on the GPU), as gsplat's is once per batch.
EXIT_CHECK_SLOTS = 32


def _next_pow2(n: int) -> int:
    return 1 << max(0, int(n) - 1).bit_length()


def pack_slots(mean2d, conic, opacity, feat) -> jax.Array:
    """(T, K, ...) slot fields -> (T, FIELDS, K_pad) with K_pad the next power of two. Padded
    slots have opacity 0, which no pixel draws."""
    k = opacity.shape[1]
    rows = jnp.concatenate([mean2d, conic, opacity[..., None], feat], axis=-1)  # (T, K, 10)
    k_pad = _next_pow2(k)
    rows = jnp.pad(rows, ((0, 0), (0, k_pad - k), (0, FIELDS - rows.shape[-1])))
    return jnp.swapaxes(rows, 1, 2)


def _pixel_centres(tiles_x: int, tile_size: int, num_pix: int, dtype):
    """(P_pad,) u and v of this program's tile, row-major in the tile as in `composite.py`;
    entries past tile_size**2 are padding whose outputs are dropped."""
    tile = pl.program_id(0)
    p = jax.lax.iota(jnp.int32, num_pix)
    u = (tile % tiles_x) * tile_size + p % tile_size
    v = (tile // tiles_x) * tile_size + p // tile_size
    return u.astype(dtype) + 0.5, v.astype(dtype) + 0.5


def _slot(slots_ref, k):
    """Scalar fields of slot k."""
    return [slots_ref[f, k] for f in range(DEPTH + 1)]


def _splat(fields, pu, pv, cfg: RasterConfig):
    """Per-pixel sigma, exp(-sigma), o exp(-sigma) and the clamped alpha of one slot."""
    mu, mv, a, b, c, o = fields[:OPACITY + 1]
    dx, dy = mu - pu, mv - pv
    sigma = 0.5 * (a * dx * dx + c * dy * dy) + b * dx * dy
    vis = jnp.exp(-jnp.maximum(sigma, 0.0))
    raw = o * vis
    return dx, dy, sigma, vis, raw, jnp.minimum(cfg.max_alpha, raw)


def _forward_kernel(slots_ref, filled_ref, acc_ref, t_final_ref, end_ref, *, tiles_x,
                    tile_size, cfg: RasterConfig):
    num_pix = t_final_ref.shape[-1]
    dtype = t_final_ref.dtype
    pu, pv = _pixel_centres(tiles_x, tile_size, num_pix, dtype)
    filled = filled_ref[0]

    def cond(state):
        k, _, done = state[:3]
        return (k < filled) & (jnp.min(done) == 0)

    def slot(k, state):
        trans, done, end, *acc = state
        fields = _slot(slots_ref, k)
        _, _, sigma, _, _, alpha = _splat(fields, pu, pv, cfg)
        visible = (sigma >= 0.0) & (alpha >= cfg.alpha_threshold) & (done == 0)
        next_trans = trans * jnp.maximum(1.0 - alpha, cfg.min_one_minus_alpha)
        stop = visible & (next_trans < cfg.min_transmittance)
        draw = visible & ~stop
        weight = jnp.where(draw, alpha * trans, 0.0)
        acc = [s + weight * fields[f] for s, f in zip(acc, FEATURES)]
        trans = jnp.where(draw, next_trans, trans)
        done = jnp.where(stop, 1, done)
        end = jnp.where(draw, k + 1, end)
        return (trans, done, end, *acc)

    def block(state):  # slots k .. k + EXIT_CHECK_SLOTS, within the filled ones
        k = state[0]
        block_end = jnp.minimum(k + EXIT_CHECK_SLOTS, filled)
        return (block_end,) + tuple(jax.lax.fori_loop(k, block_end, slot, state[1:]))

    zeros_i = jnp.zeros((num_pix,), jnp.int32)
    zeros_f = jnp.zeros((num_pix,), dtype)
    init = (jnp.int32(0), jnp.ones((num_pix,), dtype), zeros_i, zeros_i) + (zeros_f,) * 4
    _, trans, _, end, *acc = jax.lax.while_loop(cond, block, init)
    for row, s in enumerate(acc):
        acc_ref[row, :] = s
    t_final_ref[...] = trans
    end_ref[...] = end


def _backward_kernel(slots_ref, t_final_ref, end_ref, g_acc_ref, g_t_final_ref, d_slots_ref, *,
                     tiles_x, tile_size, cfg: RasterConfig):
    num_pix = t_final_ref.shape[-1]
    num_slots = d_slots_ref.shape[-1]
    dtype = t_final_ref.dtype
    pu, pv = _pixel_centres(tiles_x, tile_size, num_pix, dtype)
    t_final = t_final_ref[...]
    end = end_ref[...]
    g_feat = [g_acc_ref[row, :] for row in range(len(FEATURES))]
    last = jnp.max(end)  # slots at or past it were drawn by no pixel of the tile

    def body(j, carry):
        trans, behind = carry
        k = last - 1 - j
        fields = _slot(slots_ref, k)
        dx, dy, sigma, vis, raw, alpha = _splat(fields, pu, pv, cfg)
        drawn = (k < end) & (sigma >= 0.0) & (alpha >= cfg.alpha_threshold)
        one_minus = jnp.maximum(1.0 - alpha, cfg.min_one_minus_alpha)
        trans = jnp.where(drawn, trans / one_minus, trans)  # T before slot k
        weight = jnp.where(drawn, alpha * trans, 0.0)
        h = sum(g * fields[f] for g, f in zip(g_feat, FEATURES))
        g_alpha = jnp.where(drawn, trans * h - behind / one_minus, 0.0)
        behind = behind + weight * h
        # The 0.99 clamp passes no gradient to o exp(-sigma) (jnp.minimum in composite.py).
        g_raw = jnp.where(raw < cfg.max_alpha, g_alpha, 0.0)
        g_sigma = -g_raw * fields[OPACITY] * vis
        a, b, c = fields[CONIC_A], fields[CONIC_B], fields[CONIC_C]
        grads = {
            MEAN_U: g_sigma * (a * dx + b * dy),
            MEAN_V: g_sigma * (b * dx + c * dy),
            CONIC_A: 0.5 * g_sigma * dx * dx,
            CONIC_B: g_sigma * dx * dy,
            CONIC_C: 0.5 * g_sigma * dy * dy,
            OPACITY: g_raw * vis,
        }
        grads.update({f: weight * g for g, f in zip(g_feat, FEATURES)})
        for f, g in grads.items():  # the padding rows stay unwritten: `pack_slots` drops them
            d_slots_ref[f, k] = jnp.sum(g)
        return trans, behind

    # S after the last slot: T_final enters rgb (background) and alpha (1 - T_final).
    init = (t_final, t_final * g_t_final_ref[...])
    jax.lax.fori_loop(jnp.int32(0), last, body, init)

    def clear(k, carry):  # slots no pixel drew get zero gradient
        d_slots_ref[:, k] = jnp.zeros((FIELDS,), dtype)
        return carry

    jax.lax.fori_loop(last, jnp.int32(num_slots), clear, 0)


def _compiler_params(cfg: RasterConfig):
    from jax.experimental.pallas import triton as pl_triton

    return pl_triton.CompilerParams(num_warps=cfg.pallas_num_warps)


def _tile_spec(shape):
    """BlockSpec giving each program (one tile) its row of a (T, ...) array."""
    rest = tuple(shape[1:])
    return pl.BlockSpec((None,) + rest, lambda t: (t,) + (0,) * len(rest))


@functools.partial(jax.custom_vjp, nondiff_argnums=(1, 2, 3))
def _composite(slots, num_pix: int, layout: tuple[int, int], cfg: RasterConfig):
    return _forward(slots, num_pix, layout, cfg)[0]


def _forward(slots, num_pix, layout, cfg):
    tiles_x, tile_size = layout
    num_tiles = slots.shape[0]
    dtype = slots.dtype
    # Filled slots come first (`bin_gaussians`), and a drawn Gaussian has opacity >= 1/255.
    filled = jnp.sum(slots[:, OPACITY, :] > 0, axis=1, dtype=jnp.int32)[:, None]
    out_shape = (
        jax.ShapeDtypeStruct((num_tiles, len(FEATURES), num_pix), dtype),
        jax.ShapeDtypeStruct((num_tiles, num_pix), dtype),
        jax.ShapeDtypeStruct((num_tiles, num_pix), jnp.int32),
    )
    acc, t_final, end = pl.pallas_call(
        functools.partial(_forward_kernel, tiles_x=tiles_x, tile_size=tile_size, cfg=cfg),
        out_shape=out_shape,
        grid=(num_tiles,),
        in_specs=[_tile_spec(slots.shape), _tile_spec(filled.shape)],
        out_specs=[_tile_spec(s.shape) for s in out_shape],
        interpret=cfg.pallas_interpret,
        compiler_params=None if cfg.pallas_interpret else _compiler_params(cfg),
        name="splat_composite_forward",
    )(slots, filled)
    return (acc, t_final), (slots, t_final, end)


def _composite_bwd(num_pix, layout, cfg, res, cotangents):
    slots, t_final, end = res
    g_acc, g_t_final = cotangents
    tiles_x, tile_size = layout
    ins = (slots, t_final, end, g_acc, g_t_final)
    d_slots = pl.pallas_call(
        functools.partial(_backward_kernel, tiles_x=tiles_x, tile_size=tile_size, cfg=cfg),
        out_shape=jax.ShapeDtypeStruct(slots.shape, slots.dtype),
        grid=(slots.shape[0],),
        in_specs=[_tile_spec(x.shape) for x in ins],
        out_specs=_tile_spec(slots.shape),
        interpret=cfg.pallas_interpret,
        compiler_params=None if cfg.pallas_interpret else _compiler_params(cfg),
        name="splat_composite_backward",
    )(*ins)
    return (d_slots,)


_composite.defvjp(_forward, _composite_bwd)


def composite_tiles_pallas(mean2d, conic, opacity, feat, tiles_x: int, cfg: RasterConfig):
    """(T, K) gathered slots -> (T, P, F) accumulated features sum_k w_k f_k and (T, P) final
    transmittance, P = tile_size**2; differentiable w.r.t. every slot field."""
    if min(opacity.shape) == 0:  # no tiles or no Gaussians: nothing is drawn
        num_tiles, num_pix = opacity.shape[0], cfg.tile_size**2
        return (jnp.zeros((num_tiles, num_pix, feat.shape[-1]), opacity.dtype),
                jnp.ones((num_tiles, num_pix), opacity.dtype))
    num_pix = cfg.tile_size**2
    acc, t_final = _composite(
        pack_slots(mean2d, conic, opacity, feat), _next_pow2(num_pix), (tiles_x, cfg.tile_size),
        cfg,
    )
    return jnp.swapaxes(acc, 1, 2)[:, :num_pix], t_final[:, :num_pix]
