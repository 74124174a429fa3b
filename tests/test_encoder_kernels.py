"""Encoder numeric kernels against float64 numpy references: plane-sweep warp, unprojection,
KNN, head activations, view pairing and subsampling. No network is built here."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gsrl_jax.camera import intrinsics_from_fovy, look_at, project, unproject_depth
from gsrl_jax.encoder.cost_volume import (
    correlation_volume, depth_candidates, plane_sweep_warp, scale_camera,
)
from gsrl_jax.encoder.model import nearest_other_view, stratified_indices, subsample
from gsrl_jax.encoder.refiner import from_raw_properties, knn_indices
from gsrl_jax.encoder.regressor import opacity_activation, quats_activation, scales_activation
from gsrl_jax.types import Camera, Gaussians


def _camera(eye, target, h=24, w=32, fovy=50.0):
    return Camera(K=intrinsics_from_fovy(fovy, h, w), world_to_cam=look_at(jnp.array(eye), jnp.array(target)),
                  height=h, width=w)


def _affine_texture(points):
    """Colour affine in world coordinates: bilinear interpolation reproduces it exactly
    wherever the image of a plane is itself affine in (u, v)."""
    a = np.array([[0.7, -0.3, 0.2], [0.1, 0.5, -0.4], [-0.2, 0.3, 0.6]])
    return points @ a.T + np.array([0.1, 0.2, 0.3])


def _np_plane_image(cam: Camera, plane_depth_ref: float, cam_ref: Camera):
    """float64 image of the plane z_ref = d (fronto-parallel to cam_ref) seen by `cam`."""
    K = np.asarray(cam.K, np.float64)
    w2c = np.asarray(cam.world_to_cam, np.float64)
    c2w = np.linalg.inv(w2c)
    ref_w2c = np.asarray(cam_ref.world_to_cam, np.float64)
    j, i = np.meshgrid(np.arange(cam.width) + 0.5, np.arange(cam.height) + 0.5)
    rays = np.stack([j, i, np.ones_like(j)], -1) @ np.linalg.inv(K).T @ c2w[:3, :3].T
    o = c2w[:3, 3]
    n, c = ref_w2c[2, :3], ref_w2c[2, 3]  # plane: n . X + c = d
    t = (plane_depth_ref - c - n @ o) / (rays @ n)
    return _affine_texture(o + t[..., None] * rays)


def test_plane_sweep_warp_exact_for_fronto_parallel_plane():
    # Rectified pair: same orientation, baseline along the camera x axis, so the plane is
    # fronto-parallel in both views and the source image is affine in (u, v).
    ref = _camera([0.0, 0.0, 2.0], [0.0, 0.001, 0.0])
    shift = np.asarray(ref.cam_to_world)[:3, 0] * 0.15  # camera-x direction in world
    src = Camera(K=ref.K, world_to_cam=ref.world_to_cam.at[:3, 3].add(-ref.world_to_cam[:3, :3] @ jnp.asarray(shift)),
                 height=ref.height, width=ref.width)
    d_true = 1.7
    ref_img = _np_plane_image(ref, d_true, ref)
    src_img = jnp.asarray(_np_plane_image(src, d_true, ref), jnp.float32)
    depths = jnp.array([1.2, d_true, 2.4], jnp.float32)
    warped, valid = plane_sweep_warp(src_img, ref, src, depths)
    valid = np.asarray(valid[1])
    assert valid.mean() > 0.5
    np.testing.assert_allclose(np.asarray(warped[1])[valid], ref_img[valid], atol=2e-5)
    # The wrong planes must not match: the test can fail.
    for k in (0, 2):
        vk = np.asarray(valid & np.asarray(plane_sweep_warp(src_img, ref, src, depths)[1][k]))
        assert np.abs(np.asarray(warped[k])[vk] - ref_img[vk]).max() > 1e-2


def _np_warp(src_img, cam_ref, cam_src, depths):
    K_r, K_s = (np.asarray(c.K, np.float64) for c in (cam_ref, cam_src))
    rel = np.asarray(cam_src.world_to_cam, np.float64) @ np.linalg.inv(np.asarray(cam_ref.world_to_cam, np.float64))
    j, i = np.meshgrid(np.arange(cam_ref.width) + 0.5, np.arange(cam_ref.height) + 0.5)
    rays = np.stack([j, i, np.ones_like(j)], -1) @ np.linalg.inv(K_r).T
    out = []
    h, w = src_img.shape[:2]
    for d in depths:
        p = d * rays @ rel[:3, :3].T + rel[:3, 3]
        uv = (p @ K_s.T)[..., :2] / p[..., 2:3]
        x, y = uv[..., 0] - 0.5, uv[..., 1] - 0.5
        ok = (x >= 0) & (x <= w - 1) & (y >= 0) & (y <= h - 1) & (p[..., 2] > 0)
        x0 = np.clip(np.floor(x), 0, w - 2).astype(int)
        y0 = np.clip(np.floor(y), 0, h - 2).astype(int)
        fx, fy = (np.clip(x, 0, w - 1) - x0)[..., None], (np.clip(y, 0, h - 1) - y0)[..., None]
        val = ((src_img[y0, x0] * (1 - fx) + src_img[y0, x0 + 1] * fx) * (1 - fy)
               + (src_img[y0 + 1, x0] * (1 - fx) + src_img[y0 + 1, x0 + 1] * fx) * fy)
        out.append(np.where(ok[..., None], val, 0.0))
    return np.stack(out)


def test_plane_sweep_warp_matches_float64_reference_general_pose():
    ref = _camera([1.0, 0.2, 0.9], [0.0, 0.0, 0.0])
    src = _camera([0.8, -0.4, 1.1], [0.05, 0.0, 0.0])
    rng = np.random.default_rng(0)
    src_img = rng.uniform(size=(src.height, src.width, 5))
    depths = np.asarray(depth_candidates(0.5, 3.0, 7), np.float64)
    got, _ = plane_sweep_warp(jnp.asarray(src_img, jnp.float32), ref, src, jnp.asarray(depths, jnp.float32))
    want = _np_warp(src_img, ref, src, depths)
    assert (np.abs(want).sum(-1) > 0).mean() > 0.3
    # float32 coordinates: a uv error of ~1e-5 px moves a bilinear value by at most ~1e-4.
    np.testing.assert_allclose(np.asarray(got), want, atol=2e-3)
    assert np.mean(np.abs(np.asarray(got) - want)) < 1e-4


def test_correlation_peaks_at_true_plane_and_scale_camera():
    ref = _camera([0.0, 0.0, 2.0], [0.0, 0.001, 0.0], h=32, w=32)
    shift = np.asarray(ref.cam_to_world)[:3, 0] * 0.3
    src = Camera(K=ref.K, world_to_cam=ref.world_to_cam.at[:3, 3].add(-ref.world_to_cam[:3, :3] @ jnp.asarray(shift)),
                 height=32, width=32)
    feat_fn = lambda img: np.concatenate([img, np.sin(17 * img), np.cos(11 * img)], -1)  # noqa: E731
    d_true = 1.5
    depths = depth_candidates(0.8, 3.0, 16)
    k_true = int(np.argmin(np.abs(np.asarray(depths) - d_true)))
    depths = depths.at[k_true].set(d_true)
    f_ref = jnp.asarray(feat_fn(_np_plane_image(ref, d_true, ref) * 5), jnp.float32)
    f_src = jnp.asarray(feat_fn(_np_plane_image(src, d_true, ref) * 5), jnp.float32)
    cost = correlation_volume(f_ref, f_src, ref, src, depths)
    centre = np.asarray(cost)[8:24, 12:28]  # columns that stay in view of the source camera
    assert (np.argmax(centre, axis=-1) == k_true).mean() > 0.95
    small = scale_camera(ref, 8, 8)
    # A world point lands at 1/4 of its full-resolution image coordinates.
    x = jnp.array([[0.1, -0.2, 0.0]])
    np.testing.assert_allclose(project(x, small)[0], project(x, ref)[0] / 4, rtol=1e-6)


def test_unprojection_inverts_projection():
    cam = _camera([0.9, -0.5, 1.2], [0.0, 0.1, 0.0], h=12, w=20)
    rng = np.random.default_rng(2)
    depth = jnp.asarray(rng.uniform(0.3, 3.0, (12, 20)), jnp.float32)
    pts = unproject_depth(depth, cam)
    uv, z = project(pts, cam)
    j, i = np.meshgrid(np.arange(20) + 0.5, np.arange(12) + 0.5)
    np.testing.assert_allclose(uv, np.stack([j, i], -1), atol=2e-4)
    np.testing.assert_allclose(z, depth, rtol=1e-5)
    # float64 reference of eq. 7: X = P D K^-1 u.
    K = np.asarray(cam.K, np.float64)
    c2w = np.linalg.inv(np.asarray(cam.world_to_cam, np.float64))
    p_cam = np.stack([j, i, np.ones_like(j)], -1) @ np.linalg.inv(K).T * np.asarray(depth, np.float64)[..., None]
    np.testing.assert_allclose(pts, p_cam @ c2w[:3, :3].T + c2w[:3, 3], atol=1e-5)


@pytest.mark.parametrize("n,k,chunk,block", [(300, 16, 64, None), (50, 5, 1024, None), (17, 16, 4, None),
                                             (1500, 16, 256, 256)])
def test_knn_equals_brute_force(n, k, chunk, block):
    rng = np.random.default_rng(n)
    pts = rng.normal(size=(n, 3))
    got = np.asarray(knn_indices(jnp.asarray(pts, jnp.float32), k, chunk, block))
    d2 = ((pts[:, None] - pts[None]) ** 2).sum(-1)
    np.fill_diagonal(d2, np.inf)
    want = np.argsort(d2, axis=1)[:, :k]
    assert got.shape == (n, k)
    np.testing.assert_array_equal(np.sort(got, 1), np.sort(want, 1))
    assert not np.any(got == np.arange(n)[:, None])


def test_smallest_k_two_stage_equals_one_top_k():
    # Blocks of 256 over 1000 columns (a ragged last block), with many exact ties.
    from gsrl_jax.encoder.refiner import smallest_k_indices

    d2 = np.random.default_rng(0).integers(0, 40, size=(64, 1000)).astype(np.float32)
    got = np.asarray(smallest_k_indices(jnp.asarray(d2), 16, block=256))
    want = np.argsort(d2, axis=1, kind="stable")[:, :16]  # ascending, ties to the lower column
    np.testing.assert_array_equal(got, want)


def test_knn_rejects_bad_k():
    with pytest.raises(ValueError, match="k=16"):
        knn_indices(jnp.zeros((10, 3)), 16)


def test_head_activations_keep_quats_unit_scales_positive():
    rng = np.random.default_rng(3)
    raw = jnp.asarray(rng.normal(size=(64, 4)) * np.array([1e-3, 1.0, 1e3, 10.0]), jnp.float32)
    q = quats_activation(raw)
    np.testing.assert_allclose(jnp.linalg.norm(q, axis=-1), 1.0, rtol=1e-5)
    log_s = jnp.asarray(rng.normal(size=(64, 3)) * 100, jnp.float32)  # extreme raw outputs
    s = scales_activation(log_s, jnp.full((64,), 0.01))
    assert bool(jnp.all(s > 0)) and bool(jnp.all(jnp.isfinite(s)))
    o = opacity_activation(jnp.asarray(rng.normal(size=(64, 1)) * 5, jnp.float32))
    assert bool(jnp.all((o >= 0) & (o <= 1)))
    # The refiner's decoder activations too.
    g = from_raw_properties(jnp.zeros((64, 3)), jnp.asarray(rng.normal(size=(64, 11)) * 50, jnp.float32))
    np.testing.assert_allclose(jnp.linalg.norm(g.quats, axis=-1), 1.0, rtol=1e-5)
    assert bool(jnp.all(g.scales > 0)) and bool(jnp.all((g.colors >= 0) & (g.colors <= 1)))


def test_nearest_other_view():
    eyes = [[1.0, 0.0, 1.0], [1.0, 0.2, 1.0], [1.0, 0.5, 1.0], [-1.0, 0.0, 1.0]]
    w2c = jnp.stack([look_at(jnp.array(e), jnp.zeros(3)) for e in eyes])
    cams = Camera(K=jnp.stack([intrinsics_from_fovy(45.0, 8, 8)] * 4), world_to_cam=w2c, height=8, width=8)
    np.testing.assert_array_equal(nearest_other_view(cams), [1, 0, 1, 0])


def test_stratified_indices_and_subsample_exact_n():
    idx = stratified_indices(1000, 256)
    assert idx.shape == (256,) and len(np.unique(idx)) == 256 and idx.min() >= 0 and idx.max() < 1000
    n = 40
    g = Gaussians(means=jnp.arange(n * 3.0).reshape(n, 3), quats=jnp.ones((n, 4)) / 2,
                  scales=jnp.ones((n, 3)), colors=jnp.ones((n, 3)) / 2, opacities=jnp.ones((n, 1)))
    key = jax.random.PRNGKey(0)
    for m in (1, 25, 40, 100):
        out = subsample(g, m, key)
        assert out.means.shape == (m, 3) and out.opacities.shape == (m, 1)
        rows = np.asarray(out.means[:, 0] / 3).astype(int)
        np.testing.assert_array_equal(np.asarray(out.means), np.asarray(g.means)[rows])
        if m <= n:
            assert len(np.unique(rows)) == m
    batched = jax.vmap(lambda k: subsample(g, 8, k))(jax.random.split(key, 3))
    assert batched.means.shape == (3, 8, 3)
    with pytest.raises(ValueError):
        subsample(g, 0, key)


def _float32_d2(pts):
    """float32 squared distances (exact for the small-integer point sets below)."""
    p = pts.astype(np.float32)
    diff = p[:, None] - p[None]
    return (diff[..., 0] ** 2 + diff[..., 1] ** 2) + diff[..., 2] ** 2


def _point_sets():
    rng = np.random.default_rng(7)
    return {
        "normal": rng.normal(size=(300, 3)),
        # Coordinates on a 3^3 lattice: every point has ~10 exact duplicates and most distances tie.
        "lattice_duplicates": rng.integers(0, 3, size=(300, 3)).astype(np.float64),
        "all_identical": np.ones((40, 3)),
        "k_is_n_minus_1": rng.normal(size=(17, 3)),
    }


def test_pass_selection_equals_top_k_on_the_same_distances():
    # The selection itself, on given distances: bitwise top_k's order, ties to the lower column.
    from gsrl_jax.encoder.knn import _k_smallest_passes

    rng = np.random.default_rng(3)
    for d2 in (rng.integers(0, 30, size=(64, 500)).astype(np.float32), rng.random((64, 500), np.float32)):
        rows = jnp.arange(64, dtype=jnp.int32) * 7  # each row's own column, excluded like self
        got, dist = _k_smallest_passes(lambda d: d, jnp.asarray(d2), jnp.arange(500, dtype=jnp.int32), rows, 16)
        masked = d2.copy()
        masked[np.arange(64), np.asarray(rows)] = np.inf
        vals, want = jax.lax.top_k(-jnp.asarray(masked), 16)
        np.testing.assert_array_equal(got, want)
        np.testing.assert_array_equal(dist, -vals)


# Distances of these sets are exact in float32 (small integers) or have no near-ties, so the
# methods' different float32 summation of x, y, z cannot reorder anything.
@pytest.mark.parametrize("name", list(_point_sets()))
@pytest.mark.parametrize("chunk", [None, 64, 7])
def test_knn_argmin_equals_top_k_exactly_ties_included(name, chunk):
    from gsrl_jax.encoder.knn import knn_argmin

    pts = _point_sets()[name]
    n, k = len(pts), 16
    got = np.asarray(knn_argmin(jnp.asarray(pts, jnp.float32), k, chunk))
    # Reference 1: lax.top_k on -d2 with the point itself at +inf (knn_indices), order and all.
    np.testing.assert_array_equal(got, np.asarray(knn_indices(jnp.asarray(pts, jnp.float32), k, 64)))
    # Reference 2: a stable sort of the same float32 distances: ascending, ties to the lower index.
    d2 = _float32_d2(pts)
    np.fill_diagonal(d2, np.inf)
    np.testing.assert_array_equal(got, np.argsort(d2, axis=1, kind="stable")[:, :k])
    assert not np.any(got == np.arange(n)[:, None])


def test_knn_argmin_under_jit_and_vmap_matches_per_item():
    from gsrl_jax.encoder.knn import knn_argmin

    pts = jnp.asarray(np.random.default_rng(1).integers(0, 4, size=(3, 120, 3)), jnp.float32)
    batched = jax.jit(jax.vmap(lambda p: knn_argmin(p, 16, 32)))(pts)
    for b in range(3):
        np.testing.assert_array_equal(batched[b], knn_indices(pts[b], 16, 1024))


def test_knn_among_candidates_is_exact_within_each_candidate_set():
    from gsrl_jax.encoder.knn import knn_among_candidates

    rng = np.random.default_rng(2)
    n, m, k = 200, 40, 16
    pts = rng.integers(0, 3, size=(n, 3)).astype(np.float32)  # many ties
    # Distinct, ascending candidate ids per row, the row itself included (it must be skipped).
    cand = np.stack([np.sort(np.append(rng.choice(np.delete(np.arange(n), i), m - 1, replace=False), i))
                     for i in range(n)])
    got = np.asarray(knn_among_candidates(jnp.asarray(pts), jnp.asarray(cand), k, chunk=48))
    d2 = _float32_d2(pts)
    np.fill_diagonal(d2, np.inf)
    sub = np.take_along_axis(d2, cand, axis=1)
    want = np.take_along_axis(cand, np.argsort(sub, axis=1, kind="stable")[:, :k], axis=1)
    np.testing.assert_array_equal(got, want)
    # Every candidate given: the exact KNN.
    full = np.broadcast_to(np.arange(n), (n, n))
    np.testing.assert_array_equal(knn_among_candidates(jnp.asarray(pts), jnp.asarray(full), k),
                                  knn_indices(jnp.asarray(pts), k))


def _two_view_scene(size, seed=0):
    from gsrl_jax.encoder.synthetic import make_multiview

    d = make_multiview(num_states=1, num_views=5, height=size, width=size, hand_camera=False, seed=seed)
    cams = Camera(K=jnp.asarray(d["K"][0, :2]), world_to_cam=jnp.asarray(d["world_to_cam"][0, :2]),
                  height=size, width=size)
    pts = jax.vmap(unproject_depth)(jnp.asarray(d["depth"][0, :2]), cams).reshape(-1, 3)
    return pts, cams


def test_pixel_window_candidates_layout():
    from gsrl_jax.encoder.knn import pixel_window_candidates, window_offsets
    from gsrl_jax.encoder.model import gaussian_grid

    pts, cams = _two_view_scene(16)
    n = pts.shape[0] // 4
    (views, rows, cols), stride = gaussian_grid(2, 16, 16, n)
    assert (views, rows, cols, stride) == (2, 16, 4, 4)
    cand = np.asarray(pixel_window_candidates(pts[stratified_indices(pts.shape[0], n)], cams,
                                              (views, rows, cols), stride, (3, 1)))
    m = len(window_offsets(3, 1))
    assert cand.shape == (n, views * m)
    assert np.all(np.diff(cand, axis=1) > 0)  # distinct and ascending: ties go to the lower id
    assert cand.min() >= 0 and cand.max() < n
    own = np.arange(n) // (rows * cols)
    for v in range(views):  # each view's block stays in that view; the own block holds the point
        block = cand[:, v * m:(v + 1) * m]
        assert np.all(block // (rows * cols) == v)
        assert np.all(np.any(block[own == v] == np.arange(n)[own == v, None], axis=1))
    with pytest.raises(ValueError, match="integer dividing W"):
        gaussian_grid(2, 16, 16, 3 * 16 * 2)


def test_pixel_window_covering_the_grid_is_exact():
    from gsrl_jax.encoder.knn import knn_among_candidates, pixel_window_candidates

    pts, cams = _two_view_scene(16)
    # A 16 x 16 view kept whole is a (2, 16, 16) grid; drop to 9 x 5 per view so a (4, 2)
    # window spans it all (the candidates are then every point).
    grid_pts = pts.reshape(2, 16, 16, 3)[:, :9, :5].reshape(-1, 3)
    cand = pixel_window_candidates(grid_pts, cams, (2, 9, 5), 1, (4, 2))
    np.testing.assert_array_equal(knn_among_candidates(grid_pts, cand, 16), knn_indices(grid_pts, 16))


def test_pixel_window_recall_on_a_rendered_scene():
    from gsrl_jax.encoder.knn import knn_among_candidates, knn_argmin, pixel_window_candidates
    from gsrl_jax.encoder.model import gaussian_grid

    pts, cams = _two_view_scene(32)
    n = pts.shape[0] // 4  # the RL setting's ratio: 1 Gaussian per 4 pixels
    p = pts[stratified_indices(pts.shape[0], n)]
    grid, stride = gaussian_grid(2, 32, 32, n)
    exact = np.asarray(knn_argmin(p, 16))

    def recall(half_window, own_view_only=False):
        cand = pixel_window_candidates(p, cams, grid, stride, half_window)
        if own_view_only:  # keep only the block of the point's own view
            m = cand.shape[1] // 2
            own = (np.arange(n) // (n // 2))[:, None]
            cand = jnp.where(own == 0, cand[:, :m], cand[:, m:])
        got = np.asarray(knn_among_candidates(p, cand, 16))
        return np.mean([len(np.intersect1d(a, b)) for a, b in zip(got, exact)]) / 16

    # Measured 0.999 and 0.989 (seed 0); the floors leave a small margin.
    assert recall((4, 2)) >= 0.99
    assert recall((4, 1)) >= 0.975
    # Both views matter: the true neighbours mix them, so the own view alone misses many.
    assert recall((4, 2), own_view_only=True) < 0.8


@pytest.mark.parametrize("redo_block", [None, 512, 5])
def test_knn_verified_is_exact_whatever_the_candidates(redo_block):
    from gsrl_jax.encoder.knn import knn_verified, pixel_window_candidates
    from gsrl_jax.encoder.model import gaussian_grid

    # Scene candidates (a few rows wrong), then random ones (most rows wrong: many redo rounds).
    pts, cams = _two_view_scene(32)
    n = pts.shape[0] // 4
    p = pts[stratified_indices(pts.shape[0], n)]
    grid, stride = gaussian_grid(2, 32, 32, n)
    cand = pixel_window_candidates(p, cams, grid, stride, (4, 1))
    got = jax.jit(lambda a, c: knn_verified(a, c, 16, 100, redo_block))(p, cand)
    np.testing.assert_array_equal(got, knn_indices(p, 16))
    rng = np.random.default_rng(4)
    q = rng.integers(0, 3, size=(2, 150, 3)).astype(np.float32)  # duplicates and ties
    rand = np.stack([np.stack([np.sort(rng.choice(150, 24, replace=False)) for _ in range(150)]) for _ in range(2)])
    got = jax.vmap(lambda a, c: knn_verified(a, c, 16, 64, redo_block))(jnp.asarray(q), jnp.asarray(rand))
    for b in range(2):
        np.testing.assert_array_equal(got[b], knn_indices(jnp.asarray(q[b]), 16))


def _scene_knn_inputs(size, noise, seed=0):
    from gsrl_jax.encoder.model import gaussian_grid

    from gsrl_jax.encoder.synthetic import make_multiview

    d = make_multiview(num_states=1, num_views=5, height=size, width=size, hand_camera=False, seed=seed)
    cams = Camera(K=jnp.asarray(d["K"][0, :2]), world_to_cam=jnp.asarray(d["world_to_cam"][0, :2]),
                  height=size, width=size)
    depth = jnp.asarray(d["depth"][0, :2])
    depth = depth * (1 + noise * jax.random.normal(jax.random.PRNGKey(seed), depth.shape))
    pts = jax.vmap(unproject_depth)(depth, cams).reshape(-1, 3)
    n = pts.shape[0] // 4
    grid, stride = gaussian_grid(2, size, size, n)
    return pts[stratified_indices(pts.shape[0], n)], cams, grid, stride


@pytest.mark.parametrize("noise", [0.0, 0.03])
def test_window_certificate_never_certifies_a_missed_row(noise):
    from gsrl_jax.encoder.knn import _among_candidates, knn_verified, pixel_window_candidates, window_certificate

    p, cams, grid, stride = _scene_knn_inputs(64, noise)
    window = (6, 2)
    cand = pixel_window_candidates(p, cams, grid, stride, window)
    guess, dists = _among_candidates(p, cand, 16, 256)
    certified = np.asarray(window_certificate(p, cams, grid, stride, window, dists[:, -1]))
    exact = np.asarray(knn_indices(p, 16))
    right = np.all(np.sort(np.asarray(guess), -1) == np.sort(exact, -1), -1)
    assert not np.any(certified & ~right)  # a certified row is always right
    assert (~right).sum() > 0  # the scene has missed rows, so the check above has teeth
    # Measured 0.91 / 0.87 of the rows certified (seed 0). With the ball's reach set to 0 every row
    # certifies, and the missed ones (1 / 5) fail the first assert.
    assert certified.mean() > (0.8 if noise == 0 else 0.7)
    # With the certificate the exact method still returns top_k's neighbours.
    got = jax.jit(lambda a: knn_verified(a, cand, 16, 256, certify=lambda d: window_certificate(
        a, cams, grid, stride, window, d)))(p)
    np.testing.assert_array_equal(got, exact)


def test_window_certificate_is_void_when_a_gaussian_leaves_its_pixel_ray():
    from gsrl_jax.encoder.knn import _among_candidates, pixel_window_candidates, window_certificate

    p, cams, grid, stride = _scene_knn_inputs(64, 0.0)
    moved = p.at[100].add(jnp.array([0.0, 0.0, 0.05]))  # off its ray: the geometry proves nothing
    for pts, expect_any in ((p, True), (moved, False)):
        cand = pixel_window_candidates(pts, cams, grid, stride, (6, 2))
        d = _among_candidates(pts, cand, 16, 256)[1][:, -1]
        assert bool(np.any(window_certificate(pts, cams, grid, stride, (6, 2), d))) == expect_any


def _unfused_hlo_lines(hlo: str) -> list[str]:
    """Instructions outside fusion bodies: the ones whose results are stored buffers."""
    lines, fused = [], False
    for line in hlo.splitlines():
        if line and not line[0].isspace() and line.rstrip().endswith("{"):  # a computation header
            fused = "fused_computation" in line.split("(")[0]
        elif not fused:
            lines.append(line)
    return lines


def test_knn_argmin_stores_no_distance_matrix():
    # The compiled program (XLA CPU) stores no (rows, N) array: the distances live only inside
    # each pass's fused reduction, not hoisted out of the loop. top_k's path does store them.
    from gsrl_jax.encoder.knn import knn_argmin

    n = 1536
    compiled = lambda f: _unfused_hlo_lines(jax.jit(f).lower(jnp.zeros((n, 3))).compile().as_text())  # noqa: E731
    assert not [line for line in compiled(lambda p: knn_argmin(p, 16, None)) if f"[{n},{n}]" in line]
    assert [line for line in compiled(lambda p: knn_indices(p, 16, n)) if f"[{n},{n}]" in line]


def test_edge_layer_matches_float64_reference_with_dense_parameter_names():
    # The refiner's edge layer, h_i' = gelu(W3 max_j gelu(A h_i + B h_j + C rel_ij) + b3), against
    # numpy float64; its parameters keep nn.Dense's names and shapes, so older checkpoints load.
    from gsrl_jax.encoder.refiner import _EdgeLayer

    rng = np.random.default_rng(7)
    n, k, f_in, f_out = 40, 5, 6, 8
    h = rng.normal(size=(n, f_in)).astype(np.float32)
    rel = rng.normal(size=(n, k, 3)).astype(np.float32)
    nbrs = rng.integers(0, n, size=(n, k)).astype(np.int32)
    layer = _EdgeLayer(f_out)
    params = layer.init(jax.random.PRNGKey(0), h, rel, nbrs)
    assert jax.tree.map(np.shape, params) == {"params": {
        "Dense_0": {"bias": (f_out,), "kernel": (f_in, f_out)}, "Dense_1": {"kernel": (f_in, f_out)},
        "Dense_2": {"kernel": (3, f_out)}, "Dense_3": {"bias": (f_out,), "kernel": (f_out, f_out)}}}
    p = jax.tree.map(lambda a: np.asarray(a, np.float64), params["params"])
    gelu = lambda x: 0.5 * x * (1 + np.tanh(np.sqrt(2 / np.pi) * (x + 0.044715 * x**3)))  # noqa: E731 (flax's default)
    a = h @ p["Dense_0"]["kernel"] + p["Dense_0"]["bias"]
    b = h @ p["Dense_1"]["kernel"]
    e = gelu(a[:, None, :] + b[nbrs] + rel.astype(np.float64) @ p["Dense_2"]["kernel"])
    want = gelu(e.max(axis=1) @ p["Dense_3"]["kernel"] + p["Dense_3"]["bias"])
    got = jax.jit(layer.apply)(params, h, rel, nbrs)
    np.testing.assert_allclose(np.asarray(got), want, rtol=1e-5, atol=1e-5)
