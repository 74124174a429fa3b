"""Evaluation protocols: which source views render which held-out target, and the scores.

Two protocols score a trained encoder on held-out states:
- "nearest_two" (the paper's, Sec. IV-A): every global view of a camera set is a target, rendered
  from the Gaussians of its two nearest other global views (`MultiViewData.nearest_views`, the
  rule that pairs views in training). How near those are depends on how dense the set is, so a
  dense camera set renders the held-out states for it.
- "runtime_pair": the two cameras a policy encodes at run time, agentview and the eye-in-hand
  camera, render every other global view.
Beside PSNR / SSIM (/ LPIPS-VGG) each reports its coverage: the share of target pixels that
either source sees (`data.multiview_dataset.visible_from_sources`). The rest of a target no
encoder of those sources can know but by guessing, so a PSNR means little without it.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np

from gsrl_jax.encoder import metrics
from gsrl_jax.encoder.training_views import MultiViewData

PROTOCOLS = ("nearest_two", "runtime_pair")


@dataclasses.dataclass(frozen=True)
class ViewItem:
    """One scored render: `target` of `state` from the Gaussians of `sources` (view indices)."""

    state: int
    target: int
    sources: tuple[int, ...]
    is_hand: tuple[bool, ...]  # per source: eye-in-hand (its depth from the hand net)


def nearest_two_items(data: MultiViewData) -> list[ViewItem]:
    """Every (state, global view) as a target, its two nearest other global views as sources."""
    if data.global_views.size < 3:
        raise ValueError(f"nearest_two needs >= 3 global views (a target and two sources), "
                         f"got {data.global_views.size}")
    return [ViewItem(int(s), int(t), tuple(int(v) for v in data.nearest_views(s, t, 2)), (False, False))
            for s in range(data.num_states) for t in data.global_views]


def runtime_pair_items(data: MultiViewData, agent_view: int, hand_view: int) -> list[ViewItem]:
    """Every other global view of every state as a target of (agentview, hand camera)."""
    v = data.rgb.shape[1]
    if not (0 <= agent_view < v and 0 <= hand_view < v):
        raise ValueError(f"agent_view={agent_view}, hand_view={hand_view}: the data has views 0..{v - 1}")
    if data.is_hand[agent_view] or not data.is_hand[hand_view]:
        raise ValueError(f"runtime_pair needs a global agent view and an eye-in-hand view; is_hand is "
                         f"{bool(data.is_hand[agent_view])} for view {agent_view} and "
                         f"{bool(data.is_hand[hand_view])} for view {hand_view}")
    targets = [int(t) for t in data.global_views if t != agent_view]
    if not targets:
        raise ValueError("runtime_pair needs a global view besides the agent view to render")
    return [ViewItem(s, t, (int(agent_view), int(hand_view)), (False, True))
            for s in range(data.num_states) for t in targets]


def spread(items: list, max_items: int | None) -> list:
    """At most `max_items` of `items`, evenly spaced over the list (every state keeps some targets
    where the list runs state by state); all of them when None or when there are fewer."""
    if max_items is None or len(items) <= max_items:
        return list(items)
    if max_items < 1:
        raise ValueError(f"max_items must be >= 1, got {max_items}")
    idx = np.unique(np.round(np.linspace(0, len(items) - 1, max_items)).astype(np.int64))
    return [items[i] for i in idx]


def gather(data: MultiViewData, items: list[ViewItem]) -> dict[str, np.ndarray]:
    """The arrays `train.render_target` reads, stacked over items: src_* (B, 2, ...), tgt_* (B, ...)."""
    out: dict[str, list] = {}
    for it in items:
        src = np.asarray(it.sources)
        for key, arr in (("rgb", data.rgb), ("depth", data.depth), ("K", data.K), ("world_to_cam", data.world_to_cam)):
            out.setdefault(f"src_{key}", []).append(arr[it.state, src])
            out.setdefault(f"tgt_{key}", []).append(arr[it.state, it.target])
    return {k: np.stack(v) for k, v in out.items()}


def _seen(item):
    from gsrl_jax.data.multiview_dataset import visible_from_sources

    return visible_from_sources(item["tgt_depth"], item["tgt_K"], item["tgt_world_to_cam"],
                                item["src_depth"], item["src_K"], item["src_world_to_cam"])


@jax.jit
def _coverage_batch(batch):
    return jax.vmap(lambda it: jnp.mean(_seen(it)))(batch)


def _batches(data: MultiViewData, items: list[ViewItem], batch: int):
    """(stacked arrays padded to `batch` by repeating the last item, number of real items)."""
    for i in range(0, len(items), batch):
        chunk = items[i : i + batch]
        keep = len(chunk)
        yield gather(data, chunk + [chunk[-1]] * (batch - keep)), keep  # one static shape: one compile


def coverage(data: MultiViewData, items: list[ViewItem], batch: int = 8) -> np.ndarray:
    """(len(items),) share of each target's pixels that either of its sources sees."""
    if not items:
        raise ValueError("no items to score")
    got = [np.asarray(_coverage_batch(b))[:keep] for b, keep in _batches(data, items, batch)]
    return np.concatenate(got)


@functools.lru_cache(maxsize=16)
def _score_fn(config, train, is_hand: tuple[bool, ...]):
    from gsrl_jax.encoder.train import render_target

    def one(variables, item):
        out, _ = render_target(variables, item, config, train, is_hand=is_hand)
        tgt = item["tgt_rgb"].astype(jnp.float32) / 255.0
        seen = _seen(item)
        err = jnp.mean((jnp.clip(out.rgb, 0.0, 1.0) - tgt) ** 2, -1)
        return {"rgb": out.rgb, "psnr": metrics.psnr(out.rgb, tgt), "ssim": metrics.ssim(out.rgb, tgt),
                "coverage": jnp.mean(seen), "seen_pixels": jnp.sum(seen),
                "seen_mse": jnp.sum(jnp.where(seen, err, 0.0)) / jnp.maximum(jnp.sum(seen), 1),
                "overflow_tiles": out.num_overflow_tiles}

    return jax.jit(jax.vmap(one, in_axes=(None, 0)))


def evaluate_protocol(params, data: MultiViewData, items: list[ViewItem], train, batch: int = 8,
                      with_lpips: bool = False, images_out: list | None = None) -> dict:
    """Mean scores of `items` rendered by the encoder `params` (an `EncoderParams`) under `train`'s
    rasterizer and depth source (`TrainConfig.real_depth`).

    psnr / ssim: whole target; coverage: the share of target pixels a source sees; psnr_seen: the
    PSNR over those pixels only (mean over views with any); lpips where `with_lpips`.
    `images_out`, if given, receives (rendered, target) uint8 HWC pairs for LPIPS elsewhere."""
    if not items:
        raise ValueError("no items to score")
    flags = {it.is_hand for it in items}
    if len(flags) != 1:
        raise ValueError(f"items mix source layouts {sorted(flags)}; score each layout apart")
    fn = _score_fn(params.config, train, flags.pop())
    got: dict[str, list] = {}
    for stacked, keep in _batches(data, items, batch):
        out = fn(params.variables, stacked)
        for key in ("psnr", "ssim", "coverage", "seen_pixels", "seen_mse", "overflow_tiles"):
            got.setdefault(key, []).extend(np.asarray(out[key])[:keep].tolist())
        if with_lpips:
            from gsrl_jax.encoder.train import _lpips_jit

            got.setdefault("lpips", []).extend(np.asarray(_lpips_jit(out["rgb"], stacked["tgt_rgb"]))[:keep].tolist())
        if images_out is not None:
            rendered = np.asarray(jnp.clip(jnp.round(out["rgb"] * 255.0), 0, 255).astype(jnp.uint8))
            images_out += list(zip(rendered[:keep], stacked["tgt_rgb"][:keep]))
    seen_mse = np.asarray(got["seen_mse"])[np.asarray(got["seen_pixels"]) > 0]
    res = {"psnr": float(np.mean(got["psnr"])), "ssim": float(np.mean(got["ssim"])),
           "coverage": float(np.mean(got["coverage"])),
           "psnr_seen": float(np.mean(-10.0 * np.log10(np.maximum(seen_mse, 1e-10)))) if seen_mse.size else None,
           "overflow_tiles": float(np.mean(got["overflow_tiles"])), "num_views": len(items),
           "source_angle_deg": float(np.mean(source_angles_deg(data, items)))}
    if with_lpips:
        res["lpips"] = float(np.mean(got["lpips"]))
    return res


def source_angles_deg(data: MultiViewData, items: list[ViewItem]) -> np.ndarray:
    """(len(items),) mean angle in degrees between each target's optical axis and its sources'."""
    axis = data.world_to_cam[..., 2, :3].astype(np.float64)  # camera z in world coordinates
    out = []
    for it in items:
        cos = np.clip(axis[it.state, list(it.sources)] @ axis[it.state, it.target], -1.0, 1.0)
        out.append(np.degrees(np.arccos(cos)).mean())
    return np.asarray(out)
