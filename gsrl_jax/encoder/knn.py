"""K-nearest-neighbour selection for the refiner's graph without a sort over all N points.

Two methods besides the refiner's `lax.top_k` (refiner.knn_indices):

* `knn_argmin` (exact): K passes of a fused masked arg-min over all N columns. Pass t takes the
  lexicographically next (squared distance, index) after pass t-1's, so it reproduces top_k's
  order, ties to the lower index, exactly. Distances are recomputed inside every pass, so XLA
  can fuse the elementwise producer into the reduction and no (rows, N) matrix needs to exist.
* `knn_among_candidates` + `pixel_window_candidates` (approximate): the Gaussians come from
  pixels, so each one's neighbours are looked for only in a pixel window around it in its own
  view and around its projection in every other view, then selected exactly (same passes) among
  those few candidates.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from gsrl_jax.camera import project
from gsrl_jax.types import Camera

_NO_INDEX = np.iinfo(np.int32).max  # sorts after every real index


def _squared_distances(q: jax.Array, p: jax.Array) -> jax.Array:
    """|q - p|^2 summed x, y, z in that order, as refiner.knn_indices sums them, so equal
    inputs give bitwise-equal distances (and so equal tie-breaking) in both methods."""
    dx = q[..., 0] - p[..., 0]
    dy = q[..., 1] - p[..., 1]
    dz = q[..., 2] - p[..., 2]
    return (dx * dx + dy * dy) + dz * dz


def _lexicographic_min(d2: jax.Array, ids: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Row-wise smallest (d2, id) pair over the last axis: one variadic reduce, value and id both."""

    def pick(a, b):
        a_first = (a[0] < b[0]) | ((a[0] == b[0]) & (a[1] < b[1]))
        return jnp.where(a_first, a[0], b[0]), jnp.where(a_first, a[1], b[1])

    init = (jnp.array(jnp.inf, d2.dtype), jnp.array(_NO_INDEX, ids.dtype))
    return jax.lax.reduce((d2, ids), init, pick, (d2.ndim - 1,))


def _k_smallest_passes(distances_fn, ids: jax.Array, self_ids: jax.Array, k: int) -> jax.Array:
    """(R, k) ids of the k lexicographically smallest (d2, id) per row, excluding `self_ids`.

    `distances_fn()` gives the (R, M) squared distances of the columns `ids` (R, M) or (M,).
    It is called inside the loop body, so each pass recomputes the distances in the fused
    reduction rather than reading a stored matrix. A scan keeps one compiled pass for any k.
    """
    ids = jnp.broadcast_to(ids, (self_ids.shape[0], ids.shape[-1]))
    not_self = ids != self_ids[:, None]

    def one_pass(prev, _):
        prev_d, prev_id = prev
        d2 = distances_fn()
        after = (d2 > prev_d[:, None]) | ((d2 == prev_d[:, None]) & (ids > prev_id[:, None]))
        keep = after & not_self
        best = _lexicographic_min(jnp.where(keep, d2, jnp.inf), jnp.where(keep, ids, _NO_INDEX))
        return best, best[1]

    rows = self_ids.shape[0]
    start = (jnp.full((rows,), -jnp.inf, jnp.float32), jnp.full((rows,), -1, jnp.int32))
    _, picked = jax.lax.scan(one_pass, start, None, length=k)
    return picked.T


def _row_chunks(n: int, chunk: int | None) -> jax.Array:
    """(num_chunks, chunk) row ids covering range(n); the last chunk repeats row n - 1."""
    chunk = n if chunk is None else min(chunk, n)
    num_chunks = -(-n // chunk)
    return jnp.minimum(jnp.arange(num_chunks * chunk, dtype=jnp.int32), n - 1).reshape(num_chunks, chunk)


def knn_argmin(points: jax.Array, k: int, chunk: int | None = 1024) -> jax.Array:
    """(N, k) indices of each point's k nearest other points: exactly `lax.top_k` on -d2 with
    the point itself excluded (refiner.knn_indices), but by k arg-min passes, no sort.

    `chunk` query rows are done at a time (None: all), so even if the reduction is not fused,
    no more than chunk * N distances are live.
    """
    n = points.shape[0]
    if not 0 < k < n:
        raise ValueError(f"knn needs 0 < k < number of points, got k={k}, N={n}")
    points = points.astype(jnp.float32)
    all_ids = jnp.arange(n, dtype=jnp.int32)
    chunks = _row_chunks(n, chunk)

    def one_chunk(rows):
        q = points[rows]
        return _k_smallest_passes(lambda: _squared_distances(q[:, None, :], points[None, :, :]), all_ids, rows, k)

    return jax.lax.map(one_chunk, chunks).reshape(-1, k)[:n]


def knn_among_candidates(points: jax.Array, candidates: jax.Array, k: int, chunk: int | None = 1024) -> jax.Array:
    """(N, k) the k nearest of each point among its own (N, M) candidate ids, the point itself
    excluded, ties to the lower id. Candidate ids in a row must be distinct; M - 1 >= k."""
    n, m = candidates.shape
    if not 0 < k < m:
        raise ValueError(f"need 0 < k < number of candidates, got k={k}, M={m}")
    points = points.astype(jnp.float32)
    candidates = candidates.astype(jnp.int32)
    chunks = _row_chunks(n, chunk)

    def one_chunk(rows):
        cand = candidates[rows]
        q = points[rows]
        return _k_smallest_passes(lambda: _squared_distances(q[:, None, :], points[cand]), cand, rows, k)

    return jax.lax.map(one_chunk, chunks).reshape(-1, k)[:n]


def window_offsets(half_rows: int, half_cols: int) -> np.ndarray:
    """(M, 2) (row, col) offsets of a (2R+1) x (2C+1) window, row-major (ascending ids)."""
    dr, dc = np.meshgrid(np.arange(-half_rows, half_rows + 1), np.arange(-half_cols, half_cols + 1), indexing="ij")
    return np.stack([dr.ravel(), dc.ravel()], -1)


def pixel_window_candidates(
    points: jax.Array, cameras: Camera, grid: tuple[int, int, int], col_stride: int,
    half_window: tuple[int, int],
) -> jax.Array:
    """(N, V*M) candidate ids for Gaussians laid out as a (views, rows, cols) grid in id order.

    Gaussian id v*rows*cols + r*cols + c comes from pixel row r, pixel column in
    [c*col_stride, (c+1)*col_stride) of view v (model.stratified_indices' layout when every
    image row keeps the same count). Candidates: a window of half size `half_window` (grid rows,
    grid cols) around the Gaussian in its own view, and around its projection in each other
    view. Windows are shifted inside the grid at borders, so every window has M distinct ids
    and the own-view one always holds M - 1 others; views come in order, so ids ascend.
    """
    views, rows, cols = grid
    half_r, half_c = half_window
    if rows < 2 * half_r + 1 or cols < 2 * half_c + 1:
        raise ValueError(f"pixel window {half_window} does not fit the {rows}x{cols} Gaussian grid")
    ids = jnp.arange(views * rows * cols, dtype=jnp.int32)
    own_view, own_row, own_col = ids // (rows * cols), (ids // cols) % rows, ids % cols
    offsets = jnp.asarray(window_offsets(half_r, half_c), jnp.int32)
    per_view = []
    for v in range(views):
        cam = jax.tree.map(lambda a: a[v], cameras)
        uv, depth = project(points, cam)
        # Off-image or behind-camera projections just give some clamped window: extra candidates
        # whose distances are exact, never wrong neighbours.
        uv = jnp.where(jnp.isfinite(uv) & (depth[:, None] > 0), uv, 0.0)
        row = jnp.clip(jnp.floor(uv[:, 1]), 0, rows - 1).astype(jnp.int32)
        col = jnp.clip(jnp.floor(uv[:, 0] / col_stride), 0, cols - 1).astype(jnp.int32)
        mine = own_view == v
        centre_r = jnp.clip(jnp.where(mine, own_row, row), half_r, rows - 1 - half_r)
        centre_c = jnp.clip(jnp.where(mine, own_col, col), half_c, cols - 1 - half_c)
        r = centre_r[:, None] + offsets[None, :, 0]
        c = centre_c[:, None] + offsets[None, :, 1]
        per_view.append(v * rows * cols + r * cols + c)
    return jnp.concatenate(per_view, axis=1)
