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
* `knn_verified` (exact): the candidates' answer, proven right from the camera geometry for
  most rows (`window_certificate`), checked for the others by a fused counting pass over all N,
  and redone by arg-min passes only for the rows it got wrong.
"""

from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from gsrl_jax.camera import project, world_to_camera
from gsrl_jax.types import Camera

# GaussianEncoderConfig.knn_method / GaussianRefiner.method (their meanings: encoder/model.py)
KNN_METHODS = ("auto", "top_k", "argmin", "pixel_window", "pixel_window_exact")
_NO_INDEX = np.iinfo(np.int32).max  # sorts after every real index


def _squared_distances(q: jax.Array, p: jax.Array) -> jax.Array:
    """|q - p|^2 as elementwise ops (no reduce over x, y, z), so XLA can fuse it into the
    arg-min reduction. Same value as refiner.knn_indices' sum up to float32 rounding: XLA is
    free to order that sum or use FMAs differently, so neighbours whose distances differ in
    the last bit can swap order (or, at the k-th place, membership) between the methods."""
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


def _k_smallest_passes(distances_fn, operand, ids: jax.Array, self_ids: jax.Array, k: int):
    """((R, k) ids, (R, k) squared distances) of the k lexicographically smallest (d2, id) per
    row, excluding `self_ids`.

    `distances_fn(operand)` gives the (R, M) squared distances of the columns `ids` (R, M) or
    (M,). It is evaluated inside every pass on `operand` carried through the loop behind an
    optimization barrier: XLA then cannot hoist the distances out of the loop as an invariant
    (which would store them as an (R, M) array, read back by every pass), so it fuses their
    computation into each pass's reduction. A scan keeps one compiled pass for any k.
    """
    rows = self_ids.shape[0]

    def one_pass(carry, _):
        opaque, prev_d, prev_id = carry
        opaque = jax.lax.optimization_barrier(opaque)
        operand, me = opaque
        d2 = distances_fn(operand)
        # The self mask comes from the barrier too, or it would be hoisted and stored the same way.
        col = jnp.broadcast_to(ids, (rows, ids.shape[-1]))
        after = (d2 > prev_d[:, None]) | ((d2 == prev_d[:, None]) & (col > prev_id[:, None]))
        keep = after & (col != me[:, None])
        best = _lexicographic_min(jnp.where(keep, d2, jnp.inf), jnp.where(keep, col, _NO_INDEX))
        return (opaque, *best), best

    start = ((operand, self_ids), jnp.full((rows,), -jnp.inf, jnp.float32), jnp.full((rows,), -1, jnp.int32))
    _, (dists, picked) = jax.lax.scan(one_pass, start, None, length=k)
    return picked.T, dists.T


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
    chunks = _row_chunks(n, chunk)

    def one_chunk(rows):
        return _exact_rows(points, rows, k)[0]

    return jax.lax.map(one_chunk, chunks).reshape(-1, k)[:n]


def _exact_rows(points: jax.Array, rows: jax.Array, k: int):
    """The exact k nearest (ids, squared distances) of the query `rows` among all points."""
    all_ids = jax.lax.iota(jnp.int32, points.shape[0])
    return _k_smallest_passes(lambda q: _squared_distances(q[:, None, :], points[None, :, :]), points[rows],
                              all_ids, rows, k)


def knn_among_candidates(points: jax.Array, candidates: jax.Array, k: int, chunk: int | None = 1024) -> jax.Array:
    """(N, k) the k nearest of each point among its own (N, M) candidate ids, the point itself
    excluded, ties to the lower id. Candidate ids in a row must be distinct; M - 1 >= k."""
    return _among_candidates(points, candidates, k, chunk)[0]


def _among_candidates(points, candidates, k, chunk):
    n, m = candidates.shape
    if not 0 < k < m:
        raise ValueError(f"need 0 < k < number of candidates, got k={k}, M={m}")
    points = points.astype(jnp.float32)
    candidates = candidates.astype(jnp.int32)

    def one_chunk(rows):
        cand = candidates[rows]
        # M is small: distances once, read by every pass (a gather per pass would cost more).
        d2 = _squared_distances(points[rows][:, None, :], points[cand])
        return _k_smallest_passes(lambda d: d, d2, cand, rows, k)

    ids, dists = jax.lax.map(one_chunk, _row_chunks(n, chunk))
    return ids.reshape(-1, k)[:n], dists.reshape(-1, k)[:n]


def _queue(mask: jax.Array, pad: int) -> tuple[jax.Array, jax.Array]:
    """((N + pad,) ids where `mask` is set, ascending, at the front; their count). By scatter, no sort."""
    n = mask.shape[0]
    slot = jnp.where(mask, jnp.cumsum(mask, dtype=jnp.int32) - 1, n + pad)
    queue = jnp.zeros((n + pad,), jnp.int32).at[slot].set(jnp.arange(n, dtype=jnp.int32), mode="drop")
    return queue, jnp.sum(mask, dtype=jnp.int32)


def _over_queue(queue, start, stop, block, body, init):
    """Apply `body(rows, valid, acc)` to queue[start:stop], `block` ids at a time (the queue needs
    `block` ids of padding past `stop`). Under vmap the loop runs until every cloud's part is
    done (the others idle)."""

    def one_round(state):
        pos, acc = state
        rows = jax.lax.dynamic_slice(queue, (pos,), (block,))
        return pos + block, body(rows, pos + jnp.arange(block) < stop, acc)

    return jax.lax.while_loop(lambda s: s[0] < stop, one_round, (start, init))[1]


def knn_verified(
    points: jax.Array, candidates: jax.Array, k: int, chunk: int | None = 1024, redo_block: int | None = None,
    certify: Callable[[jax.Array], jax.Array] | None = None,
) -> jax.Array:
    """(N, k) exact KNN (equal to knn_argmin and top_k, ties included) from a candidate guess.

    The k nearest among the candidates are the true k nearest exactly when no other point comes
    before the k-th found in (d2, id) order. `certify(kth_d2)` (optional, e.g.
    `window_certificate`) proves that for some rows from geometry; a fused counting pass over all
    N checks every other row. Rows that fail (the candidates missed a neighbour) are redone by
    exact arg-min passes, a block of rows per round. A round costs k passes over N per row of
    its block, whether or not the row needs it, so the block follows the misses: N/16 rows a
    round while that many are left, then `redo_block` rows (default max(k, N/256)). The pixel
    windows miss ~20 rows of 8192 on clean scenes (BENCHMARKS, "Exact KNN"), which is one small
    round instead of an N/16-row round, as costly as the counting pass.
    """
    n = points.shape[0]
    if not 0 < k < n:
        raise ValueError(f"knn needs 0 < k < number of points, got k={k}, N={n}")
    small = max(k, n // 256) if redo_block is None else redo_block
    large = max(small, n // 16)
    points = points.astype(jnp.float32)
    guess, dists = _among_candidates(points, candidates, k, chunk)
    kth_d, kth_id = dists[:, -1], guess[:, -1]
    all_ids = jnp.arange(n, dtype=jnp.int32)

    def count_before_kth(rows):
        d2 = _squared_distances(points[rows][:, None, :], points[None, :, :])
        before = (d2 < kth_d[rows][:, None]) | ((d2 == kth_d[rows][:, None]) & (all_ids <= kth_id[rows][:, None]))
        return jnp.sum(before & (all_ids != rows[:, None]), axis=1, dtype=jnp.int32)

    if certify is None:
        wrong = (jax.lax.map(count_before_kth, _row_chunks(n, chunk)).reshape(-1)[:n] != k)
    else:  # count only the rows the certificate leaves open
        def count_block(rows, valid, acc):
            return acc.at[jnp.where(valid, rows, n)].set(count_before_kth(rows) != k, mode="drop")

        unproven, num_unproven = _queue(~certify(kth_d), large)
        wrong = _over_queue(unproven, jnp.int32(0), num_unproven, large, count_block, jnp.zeros((n,), bool))
    queue, num_wrong = _queue(wrong, large)

    def redo(rows, valid, fixed):
        return fixed.at[jnp.where(valid, rows, n)].set(_exact_rows(points, rows, k)[0], mode="drop")

    # Large rounds while a large block is full, then small ones for the rest.
    large_part = (num_wrong // large) * large
    fixed = _over_queue(queue, jnp.int32(0), large_part, large, redo, guess)
    return _over_queue(queue, large_part, num_wrong, small, redo, fixed)


def window_offsets(half_rows: int, half_cols: int) -> np.ndarray:
    """(M, 2) (row, col) offsets of a (2R+1) x (2C+1) window, row-major (ascending ids)."""
    dr, dc = np.meshgrid(np.arange(-half_rows, half_rows + 1), np.arange(-half_cols, half_cols + 1), indexing="ij")
    return np.stack([dr.ravel(), dc.ravel()], -1)



def _window_centres(points, cameras: Camera, grid, col_stride: int, half_window):
    """Per view: (N,) clamped window-centre grid row and col, and (N, 2) projected (u, v) (0 where
    the projection is invalid). A Gaussian's own view uses its own grid cell as the centre."""
    views, rows, cols = grid
    half_r, half_c = half_window
    ids = jnp.arange(views * rows * cols, dtype=jnp.int32)
    own_view, own_row, own_col = ids // (rows * cols), (ids // cols) % rows, ids % cols
    out = []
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
        out.append((centre_r, centre_c, uv))
    return out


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
    offsets = jnp.asarray(window_offsets(half_r, half_c), jnp.int32)
    per_view = []
    for v, (centre_r, centre_c, _) in enumerate(_window_centres(points, cameras, grid, col_stride, half_window)):
        r = centre_r[:, None] + offsets[None, :, 0]
        c = centre_c[:, None] + offsets[None, :, 1]
        per_view.append(v * rows * cols + r * cols + c)
    return jnp.concatenate(per_view, axis=1)


# Slack, in pixels, for float32 rounding in the certificate's projections (a round trip
# unproject -> project is off by ~1e-4 px at 128x128), and the relative slack on distances.
_CERTIFY_PIXEL_TOL = 0.05
_CERTIFY_RADIUS_SLACK = 1e-4


def window_certificate(
    points: jax.Array, cameras: Camera, grid: tuple[int, int, int], col_stride: int,
    half_window: tuple[int, int], kth_d2: jax.Array,
) -> jax.Array:
    """(N,) True where the pixel windows provably hold every point within sqrt(kth_d2) of a row.

    Geometry, not a search: every Gaussian lies on the ray of its own pixel (checked here for all
    of them: if any is off, no row is certified). A point within distance r of row i then
    projects, in its own view, inside the projection of the ball B(x_i, r), whose extent about
    x_i's projection is bounded by f * r * sqrt(X^2 + Z^2) / (Z (Z - r)) (camera coordinates
    of x_i, Z > r). If that extent, widened by the pixel it can sit in, lies inside row i's
    window in every view, no point outside the candidates can come before the k-th candidate,
    so the candidates' answer is exact without the counting pass.
    """
    views, rows, cols = grid
    half_r, half_c = half_window
    n = points.shape[0]
    ids = jnp.arange(n, dtype=jnp.int32)
    own_view, own_row, own_col = ids // (rows * cols), (ids // cols) % rows, ids % cols
    r = jnp.sqrt(jnp.maximum(kth_d2, 0.0)) * (1 + _CERTIFY_RADIUS_SLACK) + 1e-7
    tol = _CERTIFY_PIXEL_TOL
    on_rays = jnp.ones((n,), bool)
    certified = jnp.ones((n,), bool)
    for v, (centre_r, centre_c, _) in enumerate(_window_centres(points, cameras, grid, col_stride, half_window)):
        cam = jax.tree.map(lambda a: a[v], cameras)
        p = world_to_camera(points, cam)
        x, y, z = p[:, 0], p[:, 1], p[:, 2]
        k = cam.K
        in_front = z > r
        zs = jnp.where(in_front, z, 1.0)
        u = (k[0, 0] * x + k[0, 1] * y) / zs + k[0, 2]
        w = (k[1, 0] * x + k[1, 1] * y) / zs + k[1, 2]
        # This view's own Gaussians must sit on their pixels: row centre, column inside the run.
        mine = own_view == v
        fits = ((jnp.abs(w - (own_row + 0.5)) <= tol) & (u >= own_col * col_stride + 0.5 - tol)
                & (u <= (own_col + 1) * col_stride - 0.5 + tol) & (z > 0))
        on_rays &= jnp.where(mine, fits, True)
        # Bound on how far the ball's projection reaches from x_i's (the tangent of its half-angle).
        spread = r / (zs * jnp.maximum(zs - r, 1e-12))
        ax, ay = spread * jnp.sqrt(x * x + z * z), spread * jnp.sqrt(y * y + z * z)
        reach_u = jnp.abs(k[0, 0]) * ax + jnp.abs(k[0, 1]) * ay
        reach_w = jnp.abs(k[1, 0]) * ax + jnp.abs(k[1, 1]) * ay
        # Grid cells a point of this view in the ball can occupy (its pixel centre is within tol).
        row_lo = jnp.clip(jnp.ceil(w - reach_w - 0.5 - tol), 0, rows - 1)
        row_hi = jnp.clip(jnp.floor(w + reach_w - 0.5 + tol), 0, rows - 1)
        col_lo = jnp.clip(jnp.ceil((u - reach_u + 0.5 - tol) / col_stride - 1), 0, cols - 1)
        col_hi = jnp.clip(jnp.floor((u + reach_u - 0.5 + tol) / col_stride), 0, cols - 1)
        inside = ((row_lo >= centre_r - half_r) & (row_hi <= centre_r + half_r)
                  & (col_lo >= centre_c - half_c) & (col_hi <= centre_c + half_c))
        certified &= in_front & jnp.isfinite(reach_u) & jnp.isfinite(reach_w) & inside
    return certified & jnp.all(on_rays)
