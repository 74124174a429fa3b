"""Evaluation protocols: the nearest-two choice against a brute-force distance, the run-time pair,
coverage against visible_from_sources, and the scores of one tiny encoder."""

import itertools

import jax
import numpy as np
import pytest

from gsrl_jax.encoder.protocols import (
    ViewItem, coverage, evaluate_protocol, gather, nearest_two_items, runtime_pair_items, spread,
)
from gsrl_jax.encoder.synthetic import _look_at, make_multiview
from gsrl_jax.encoder.training_views import MultiViewData


def _cameras_data(w2c: np.ndarray, is_hand: np.ndarray, size: int = 16) -> MultiViewData:
    s, v = w2c.shape[:2]
    return MultiViewData.from_dict({
        "rgb": np.zeros((s, v, size, size, 3), np.uint8), "depth": np.ones((s, v, size, size), np.float32),
        "K": np.tile(np.eye(3, dtype=np.float32), (s, v, 1, 1)), "world_to_cam": w2c.astype(np.float32),
        "is_hand": is_hand})


def _brute_force_nearest_two(w2c: np.ndarray, is_hand: np.ndarray, target: int) -> tuple[int, int]:
    """The two global views of least cost d + mean_d * (1 - cos angle), from the inverted matrices:
    centre = c2w[:3, 3], optical axis = c2w[:3, 2] (independent of the code under test)."""
    c2w = np.linalg.inv(w2c.astype(np.float64))
    glob = [v for v in range(len(w2c)) if not is_hand[v]]
    centre = {v: c2w[v, :3, 3] for v in glob}
    axis = {v: c2w[v, :3, 2] for v in glob}
    mean_d = np.mean([np.linalg.norm(centre[a] - centre[b]) for a in glob for b in glob])
    cost = {v: np.linalg.norm(centre[v] - centre[target]) + mean_d * (1 - axis[v] @ axis[target])
            for v in glob if v != target}
    best = min(itertools.combinations(cost, 2), key=lambda pair: (cost[pair[0]] + cost[pair[1]], pair))
    return tuple(sorted(best, key=lambda v: (cost[v], v)))


def test_nearest_two_matches_brute_force_with_a_decoy_that_looks_away():
    rng = np.random.default_rng(0)
    cams, is_hand = [], []
    for a in np.deg2rad([-60, -35, -10, 5, 30, 55]):
        eye = np.array([np.cos(a), np.sin(a), 0.6]) + rng.normal(0, 0.03, 3)
        cams.append(_look_at(eye, [0, 0, 0.05]))
        is_hand.append(False)
    # A decoy next to view 2 that looks the other way: the nearest centre, a poor source view.
    eye2 = np.linalg.inv(cams[2])[:3, 3]
    cams.append(_look_at(eye2 + [0.02, 0.0, 0.0], eye2 + [1.0, 0.3, 0.0]))
    is_hand.append(False)
    cams.append(_look_at([0.05, 0.0, 0.6], [0.0, 0.0, 0.0], up=(1.0, 0.0, 0.0)))  # a hand view
    is_hand.append(True)
    w2c, is_hand = np.stack(cams)[None], np.array(is_hand)
    data = _cameras_data(w2c, is_hand)
    items = nearest_two_items(data)
    assert [it.target for it in items] == [v for v in range(len(is_hand)) if not is_hand[v]]
    for it in items:
        assert it.sources == _brute_force_nearest_two(w2c[0], is_hand, it.target), it
        assert it.target not in it.sources and not any(is_hand[list(it.sources)])
        assert it.is_hand == (False, False)
    # The angle term matters here: by centre distance alone the decoy would be a source of view 2.
    by_distance = np.argsort(np.linalg.norm(np.linalg.inv(w2c[0])[:7, :3, 3] - eye2, axis=-1))
    assert 6 in by_distance[1:3] and 6 not in items[2].sources


def test_runtime_pair_items_and_bad_views():
    data = MultiViewData.from_dict(make_multiview(num_states=2, num_views=4, height=16, width=16, seed=0))
    hand = int(data.hand_views[0])
    items = runtime_pair_items(data, 0, hand)
    assert [(it.state, it.target) for it in items] == [(s, t) for s in range(2) for t in (1, 2, 3)]
    assert all(it.sources == (0, hand) and it.is_hand == (False, True) for it in items)
    with pytest.raises(ValueError, match="eye-in-hand"):
        runtime_pair_items(data, 0, 1)
    with pytest.raises(ValueError, match="eye-in-hand"):
        runtime_pair_items(data, hand, hand)
    with pytest.raises(ValueError, match="views 0.."):
        runtime_pair_items(data, 0, 9)


def test_spread_is_even_and_complete():
    items = list(range(100))
    picked = spread(items, 5)
    assert picked == [0, 25, 50, 74, 99]
    assert spread(items, None) == items and spread(items, 200) == items
    assert len(spread(items, 33)) == len(set(spread(items, 33))) == 33
    with pytest.raises(ValueError):
        spread(items, 0)


@pytest.fixture(scope="module")
def scene():
    return MultiViewData.from_dict(make_multiview(num_states=2, num_views=5, height=16, width=16, seed=3))


def test_coverage_equals_visible_from_sources(scene):
    from gsrl_jax.data.multiview_dataset import visible_from_sources

    hand = int(scene.hand_views[0])
    items = nearest_two_items(scene) + runtime_pair_items(scene, 0, hand)
    # A target among its own sources: every pixel with a surface is seen, the sky is not.
    items.append(ViewItem(1, 2, (2, 4), (False, False)))
    got = coverage(scene, items, batch=4)
    for it, value in zip(items, got):
        src = list(it.sources)
        seen = np.asarray(visible_from_sources(
            scene.depth[it.state, it.target], scene.K[it.state, it.target], scene.world_to_cam[it.state, it.target],
            scene.depth[it.state, src], scene.K[it.state, src], scene.world_to_cam[it.state, src]))
        assert value == pytest.approx(seen.mean(), abs=1e-7), it
    own = scene.depth[1, 2]
    assert got[-1] == pytest.approx(np.mean(own > 0), abs=1e-7)
    assert 0 < got[:-1].min() and got[:-1].max() < 1
    batch = gather(scene, items[:2])
    assert batch["src_rgb"].shape == (2, 2, 16, 16, 3) and batch["tgt_world_to_cam"].shape == (2, 4, 4)
    np.testing.assert_array_equal(batch["src_depth"][1], scene.depth[items[1].state, list(items[1].sources)])


def test_evaluate_protocol_scores_both_layouts(scene):
    from gsrl_jax.encoder import GaussianEncoderConfig, init_params
    from gsrl_jax.encoder.train import TrainConfig
    from gsrl_jax.splat import RasterConfig

    lo, hi = scene.depth_range()
    params = init_params(jax.random.PRNGKey(0), GaussianEncoderConfig(
        height=16, width=16, depth_min=lo, depth_max=hi, num_gaussians=128))
    train = TrainConfig(raster=RasterConfig(capacity=256))
    hand = int(scene.hand_views[0])
    for items in (spread(nearest_two_items(scene), 3), runtime_pair_items(scene, 0, hand)[:3]):
        images = []
        m = evaluate_protocol(params, scene, items, train, batch=2, images_out=images)
        assert m["num_views"] == 3 and len(images) == 3 and images[0][0].dtype == np.uint8
        assert np.isfinite(m["psnr"]) and 0 < m["ssim"] < 1
        assert m["coverage"] == pytest.approx(float(coverage(scene, items).mean()), abs=1e-6)
        assert 0 < m["source_angle_deg"] < 90
    with pytest.raises(ValueError, match="mix source layouts"):
        evaluate_protocol(params, scene, items + nearest_two_items(scene)[:1], train)
