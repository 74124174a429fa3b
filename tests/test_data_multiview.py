"""Multi-view file layout and the nearest-source-view rule (no rendering)."""

import numpy as np
import pytest

from gsrl_jax.camera import look_at
from gsrl_jax.data.multiview_dataset import load_multiview, nearest_source_views, save_multiview


def ring_extrinsics(angles_deg, radius=1.0):
    out = []
    for a in np.deg2rad(angles_deg):
        eye = np.array([radius * np.cos(a), radius * np.sin(a), 0.5])
        out.append(np.asarray(look_at(eye, np.zeros(3))))
    return np.stack(out).astype(np.float32)


def test_nearest_source_views_by_camera_centre():
    w2c = ring_extrinsics([0, 10, 50, -15, 120])
    np.testing.assert_array_equal(nearest_source_views(w2c, 0), [1, 3])
    np.testing.assert_array_equal(nearest_source_views(w2c, 2), [1, 0])
    allowed = np.array([True, False, True, True, True])
    np.testing.assert_array_equal(nearest_source_views(w2c, 0, candidates=allowed), [3, 2])
    with pytest.raises(ValueError, match="only 1 candidate"):
        nearest_source_views(w2c, 0, candidates=np.array([True, True, False, False, False]))


def test_save_load_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    S, V, H = 3, 4, 6
    arrays = {
        "rgb": rng.integers(0, 256, (S, V, H, H, 3), dtype=np.uint8),
        "depth": rng.uniform(0.1, 3, (S, V, H, H)).astype(np.float32),
        "K": np.tile(np.eye(3, dtype=np.float32), (S, V, 1, 1)),
        "world_to_cam": np.tile(ring_extrinsics([0, 30, 60, 90])[None], (S, 1, 1, 1)),
        "is_hand": np.array([False, True, False, False]),
        "camera_names": np.array(["agentview", "robot0_eye_in_hand", "arc0", "arc1"]),
    }
    path = tmp_path / "mv.hdf5"
    save_multiview(path, arrays, task="lift")
    back = load_multiview(path)
    for key, value in arrays.items():
        np.testing.assert_array_equal(back[key], value, err_msg=key)
    assert back["task"] == "lift"
    bad = dict(arrays, depth=arrays["depth"][:2])
    save_multiview(tmp_path / "bad.hdf5", bad)
    with pytest.raises(ValueError, match="'depth' has leading shape"):
        load_multiview(tmp_path / "bad.hdf5")
    with pytest.raises(ValueError, match="missing"):
        save_multiview(tmp_path / "x.hdf5", {"rgb": arrays["rgb"]})


def _fronto_camera(x_shift, size):
    """OpenCV camera at (x_shift, 0, 0) looking down +z (world = camera axes), f = size."""
    K = np.array([[size, 0, size / 2], [0, size, size / 2], [0, 0, 1]], np.float32)
    w2c = np.eye(4, dtype=np.float32)
    w2c[0, 3] = -x_shift
    return K, w2c


def test_visible_from_sources_frustum_and_occlusion():
    from gsrl_jax.data.multiview_dataset import visible_from_sources

    size, z = 16, 2.0
    plane = np.full((size, size), z, np.float32)
    K_s, w2c_s = _fronto_camera(0.0, size)

    def seen(x_shift, source_depth):
        K_t, w2c_t = _fronto_camera(x_shift, size)
        return np.asarray(visible_from_sources(plane, K_t, w2c_t, source_depth[None], K_s[None], w2c_s[None]))

    # the same camera sees all of itself
    assert seen(0.0, plane).all()
    # shifted by 0.7 m: a target pixel is seen iff its plane point falls inside the source image
    # (float64 pinhole reference, pixel centres at +0.5)
    u = np.arange(size) + 0.5
    x_world = 0.7 + (u - size / 2) / size * z
    col = np.floor(x_world / z * size + size / 2)
    expected_cols = (col >= 0) & (col < size)
    assert 0 < expected_cols.sum() < size
    np.testing.assert_array_equal(seen(0.7, plane), np.tile(expected_cols, (size, 1)))
    # an occluder 1 m in front of the plane, in the source only, hides what is behind it
    occluded = plane.copy()
    occluded[4:9, 2:12] = 1.0
    mask = seen(0.0, occluded)
    assert not mask[4:9, 2:12].any() and mask.sum() == size * size - 5 * 10


def test_render_multiview_rejects_bad_states_before_building_anything(tmp_path):
    from gsrl_jax.data.multiview_dataset import render_multiview

    with pytest.raises(ValueError, match=r"non-empty \(S, D\)"):
        render_multiview("lift", np.zeros((0, 10)), tmp_path / "mv.hdf5")
    with pytest.raises(ValueError, match=r"non-empty \(S, D\)"):
        render_multiview("lift", np.zeros(10), tmp_path / "mv.hdf5")
    with pytest.raises(ValueError, match=r"source must be \(S, 2\)"):
        render_multiview("lift", np.zeros((3, 10)), tmp_path / "mv.hdf5", source=np.zeros((2, 2)))
    assert not (tmp_path / "mv.hdf5").exists()
