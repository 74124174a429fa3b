"""Synthetic multi-view scenes with exact depth: textured ground plane plus random boxes.

Ray-cast analytically in numpy (no MuJoCo, no rasterizer), so tests and `--quick` benchmark runs
get consistent RGB-D views of many states, in the same dict layout the data stage produces:
{"rgb": (S, V, H, W, 3) uint8, "depth": (S, V, H, W) float32 metres, "K": (S, V, 3, 3),
 "world_to_cam": (S, V, 4, 4) OpenCV convention, "is_hand": (V,) bool}.
"""

from __future__ import annotations

import numpy as np


def _look_at(eye, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    eye, target, up = (np.asarray(a, np.float64) for a in (eye, target, up))
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    rot = np.stack([x, y, z])
    out = np.eye(4)
    out[:3, :3] = rot
    out[:3, 3] = -rot @ eye
    return out


def _intrinsics(fovy_deg: float, h: int, w: int) -> np.ndarray:
    f = 0.5 * h / np.tan(np.deg2rad(fovy_deg) / 2)
    return np.array([[f, 0, w / 2], [0, f, h / 2], [0, 0, 1.0]])


def _texture(points: np.ndarray, base: np.ndarray, freq: float) -> np.ndarray:
    """Smooth colour pattern in world coordinates (so every view sees the same surface colour)."""
    x, y, z = points[..., 0], points[..., 1], points[..., 2]
    pattern = 0.5 + 0.5 * np.sin(freq * x) * np.cos(freq * y) * np.cos(0.7 * freq * z)
    return np.clip(base * (0.45 + 0.55 * pattern[..., None]), 0.0, 1.0)


def _raycast(K, w2c, h, w, boxes, box_colors, rng_freq):
    c2w = np.linalg.inv(w2c)
    j, i = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    rays_cam = np.stack([j, i, np.ones_like(j)], -1) @ np.linalg.inv(K).T  # z = 1: t is depth
    d = rays_cam @ c2w[:3, :3].T
    o = c2w[:3, 3]
    t_best = np.full((h, w), np.inf)
    color = np.zeros((h, w, 3))
    # Ground plane z = 0.
    with np.errstate(divide="ignore", invalid="ignore"):
        t_plane = np.where(d[..., 2] < -1e-9, -o[2] / d[..., 2], np.inf)
    hit = t_plane < t_best
    t_best = np.where(hit, t_plane, t_best)
    p = o + t_best[..., None] * d
    color = np.where(hit[..., None], _texture(p, np.array([0.85, 0.8, 0.7]), rng_freq), color)
    # Axis-aligned boxes by the slab method; faces shaded by their normal for visible edges.
    for (lo, hi), base in zip(boxes, box_colors):
        with np.errstate(divide="ignore", invalid="ignore"):
            t0 = (lo - o) / d
            t1 = (hi - o) / d
        tmin = np.nanmax(np.minimum(t0, t1), axis=-1)
        tmax = np.nanmin(np.maximum(t0, t1), axis=-1)
        hit = (tmax >= tmin) & (tmin > 1e-6) & (tmin < t_best)
        p = o + tmin[..., None] * d
        face = np.argmax(np.abs(np.minimum(t0, t1) - tmin[..., None]) < 1e-9, axis=-1)
        shade = np.array([0.8, 0.9, 1.0])[face][..., None]
        c = _texture(p, base, 2 * rng_freq) * shade
        t_best = np.where(hit, tmin, t_best)
        color = np.where(hit[..., None], c, color)
    sky = np.array([0.35, 0.45, 0.6])
    miss = ~np.isfinite(t_best)
    color = np.where(miss[..., None], sky, color)
    depth = np.where(miss, 0.0, t_best)  # 0 marks "no surface" (invalid for depth losses)
    return color, depth


def arc_cameras(num: int, radius: float, height: float, spread_deg: float, offset_deg: float = 0.0):
    """`num` world-to-camera matrices on an arc around the origin, looking at the scene centre."""
    angles = np.deg2rad(offset_deg + np.linspace(-spread_deg / 2, spread_deg / 2, num))
    target = np.array([0.0, 0.0, 0.05])
    return [
        _look_at([radius * np.cos(a), radius * np.sin(a), height], target) for a in angles
    ]


def make_multiview(
    num_states: int = 8, num_views: int = 6, height: int = 64, width: int = 64,
    hand_camera: bool = True, seed: int = 0, fovy_deg: float = 45.0,
) -> dict[str, np.ndarray]:
    """Random box scenes seen from `num_views` arc cameras (+ one top-down 'hand' camera)."""
    rng = np.random.default_rng(seed)
    K = _intrinsics(fovy_deg, height, width)
    cams = arc_cameras(num_views, radius=1.0, height=0.8, spread_deg=60.0)
    is_hand = [False] * num_views
    if hand_camera:
        cams.append(_look_at([0.05, 0.0, 0.6], [0.0, 0.0, 0.0], up=(1.0, 0.0, 0.0)))
        is_hand.append(True)
    v = len(cams)
    out = {
        "rgb": np.zeros((num_states, v, height, width, 3), np.uint8),
        "depth": np.zeros((num_states, v, height, width), np.float32),
        "K": np.broadcast_to(K, (num_states, v, 3, 3)).astype(np.float32).copy(),
        "world_to_cam": np.broadcast_to(np.stack(cams), (num_states, v, 4, 4)).astype(np.float32).copy(),
        "is_hand": np.asarray(is_hand),
    }
    for s in range(num_states):
        boxes, colors = [], []
        for _ in range(rng.integers(2, 4)):
            centre = np.append(rng.uniform(-0.25, 0.25, 2), 0.0)
            half = rng.uniform(0.04, 0.1, 3)
            lo, hi = centre - half, centre + half
            lo[2], hi[2] = 0.0, 2 * half[2]
            boxes.append((lo, hi))
            colors.append(rng.uniform(0.2, 1.0, 3))
        freq = rng.uniform(15.0, 30.0)
        for c in range(v):
            rgb, depth = _raycast(K, cams[c], height, width, boxes, colors, freq)
            out["rgb"][s, c] = np.round(rgb * 255).astype(np.uint8)
            out["depth"][s, c] = depth
    return out
