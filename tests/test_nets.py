"""Observation encoders: shapes, finite gradients, and the numeric pieces against references."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gsrl_jax.nets.obs_encoder import ObsEncoderConfig, ObsEncoder, example_obs, parse_obs_spec
from gsrl_jax.nets.resnet import SpatialSoftmax, center_crop, random_crop
from gsrl_jax.nets.set_transformer import SetTransformer

# Small shapes: the encoders are size-generic, and compiling an 84x84 ResNet or a 64^3 3D-conv
# backward pass takes minutes on a shared 2-core CPU. The full sizes run in benchmarks/learners.py.
SMALL = dataclasses.replace(ObsEncoderConfig().small(), crop_size=36)
PROPRIO = {
    "robot0_eef_pos": jax.ShapeDtypeStruct((3,), jnp.float32),
    "robot0_eef_quat": jax.ShapeDtypeStruct((4,), jnp.float32),
    "robot0_gripper_qpos": jax.ShapeDtypeStruct((2,), jnp.float32),
}
MODALITIES = {
    "image": (jax.ShapeDtypeStruct((40, 40, 6), jnp.uint8), 2 * SMALL.feature_dim),  # 2 views
    "points": (jax.ShapeDtypeStruct((32, 6), jnp.float32), SMALL.feature_dim),
    "gaussians": (jax.ShapeDtypeStruct((32, 14), jnp.float32), SMALL.feature_dim),
    "voxels": (jax.ShapeDtypeStruct((16, 16, 16, 4), jnp.float32), SMALL.feature_dim),
    "low_dim": (jax.ShapeDtypeStruct((10,), jnp.float32), 10),
}


def random_obs(spec, batch, key):
    out = {}
    for i, (k, s) in enumerate(sorted(spec.items())):
        kk = jax.random.fold_in(key, i)
        shape = (batch,) + s.shape
        if s.dtype == jnp.uint8:
            out[k] = jax.random.randint(kk, shape, 0, 256).astype(jnp.uint8)
        else:
            out[k] = jax.random.uniform(kk, shape, minval=-1, maxval=1)
    return out


@pytest.mark.parametrize("modality", list(MODALITIES))
def test_encoder_shapes_and_finite_gradients(modality):
    spec = dict(PROPRIO, **{modality: MODALITIES[modality][0]})
    name, proprio = parse_obs_spec(spec)
    encoder = ObsEncoder(name, proprio, SMALL)
    key = jax.random.PRNGKey(0)
    params = encoder.init({"params": key, "crop": key}, example_obs(spec), train=False)
    obs = random_obs(spec, 2, key)

    def loss(p, o):
        out = encoder.apply(p, o, train=True, rngs={"crop": key})
        return jnp.sum(out**2), out

    (value, out), (g_params, g_obs) = jax.value_and_grad(loss, argnums=(0, 1), has_aux=True,
                                                         allow_int=True)(params, obs)
    assert out.shape == (2, 9 + MODALITIES[modality][1])
    np.testing.assert_allclose(out[:, :3], obs["robot0_eef_pos"])  # proprio passes through first
    assert np.isfinite(float(value))
    leaves = jax.tree.leaves(g_params)
    assert all(np.all(np.isfinite(g)) for g in leaves)
    if modality != "low_dim":
        assert sum(float(jnp.abs(g).sum()) for g in leaves) > 0
    if modality in ("points", "gaussians", "voxels"):
        assert np.all(np.isfinite(g_obs[modality])) and float(jnp.abs(g_obs[modality]).sum()) > 0


def test_leading_batch_dims_are_kept():
    spec = dict(PROPRIO, points=MODALITIES["points"][0])
    encoder = ObsEncoder("points", tuple(PROPRIO), SMALL)
    params = encoder.init(jax.random.PRNGKey(0), example_obs(spec))
    obs = random_obs(spec, 6, jax.random.PRNGKey(1))
    seq = jax.tree.map(lambda x: x.reshape((2, 3) + x.shape[1:]), obs)
    flat_out = encoder.apply(params, obs)
    seq_out = encoder.apply(params, seq)
    assert seq_out.shape == (2, 3, flat_out.shape[-1])
    np.testing.assert_allclose(seq_out.reshape(flat_out.shape), flat_out, rtol=1e-5, atol=1e-5)


def test_spatial_softmax_matches_float64_reference():
    x = np.random.default_rng(0).normal(size=(2, 5, 7, 3))
    module = SpatialSoftmax(num_kp=4)
    params = module.init(jax.random.PRNGKey(0), jnp.asarray(x, jnp.float32))
    out = np.asarray(module.apply(params, jnp.asarray(x, jnp.float32)))
    w = np.asarray(params["params"]["keypoints"]["kernel"], np.float64)[0, 0]  # (3, 4)
    b = np.asarray(params["params"]["keypoints"]["bias"], np.float64)
    logits = (x @ w + b).reshape(2, 35, 4)
    p = np.exp(logits - logits.max(1, keepdims=True))
    p /= p.sum(1, keepdims=True)
    gx, gy = np.meshgrid(np.linspace(-1, 1, 7), np.linspace(-1, 1, 5))
    ref = np.stack([np.einsum("bpk,p->bk", p, gx.reshape(-1)), np.einsum("bpk,p->bk", p, gy.reshape(-1))], -1)
    np.testing.assert_allclose(out, ref.reshape(2, 8), rtol=1e-5, atol=1e-6)


def test_spatial_softmax_gradient_matches_central_differences():
    module = SpatialSoftmax(num_kp=2)
    x = jax.random.normal(jax.random.PRNGKey(3), (1, 3, 4, 2))
    params = module.init(jax.random.PRNGKey(0), x)
    f = lambda v: jnp.sum(module.apply(params, v) * jnp.arange(1.0, 5.0))  # noqa: E731
    grad = np.asarray(jax.grad(f)(x)).reshape(-1)
    eps = 1e-2
    for i in [0, 5, 11, 17, 23]:
        d = jnp.zeros(x.size).at[i].set(eps).reshape(x.shape)
        fd = (float(f(x + d)) - float(f(x - d))) / (2 * eps)
        assert abs(fd - grad[i]) < 2e-3 * max(1.0, abs(fd)), (i, fd, grad[i])


def test_crops():
    images = jnp.arange(2 * 84 * 84 * 3, dtype=jnp.float32).reshape(2, 84, 84, 3)
    center = center_crop(images, 76)
    np.testing.assert_array_equal(center, images[:, 4:80, 4:80])  # robomimic: (84 - 76) // 2 = 4
    crops = random_crop(images, 76, jax.random.PRNGKey(0))
    assert crops.shape == (2, 76, 76, 3)
    for b in range(2):  # every crop is a contiguous window of its own image
        top = int(crops[b, 0, 0, 0] - images[b, 0, 0, 0]) // (84 * 3)
        left = int(crops[b, 0, 0, 0] - images[b, 0, 0, 0]) % (84 * 3) // 3
        assert 0 <= top <= 8 and 0 <= left <= 8
        np.testing.assert_array_equal(crops[b], images[b, top : top + 76, left : left + 76])
    many = random_crop(jnp.repeat(images[:1], 16, 0), 76, jax.random.PRNGKey(1))
    assert len({float(c[0, 0, 0]) for c in many}) > 1  # crops differ between samples


@pytest.mark.parametrize("keypoints", [0, 3])
def test_set_transformer_is_permutation_invariant(keypoints):
    x = jax.random.normal(jax.random.PRNGKey(0), (2, 20, 14))
    module = SetTransformer(feature_dim=8, dim=8, num_heads=2, num_inducing=4, num_blocks=2,
                            num_keypoints=keypoints, position_features=6)
    params = module.init(jax.random.PRNGKey(1), x)
    perm = jax.random.permutation(jax.random.PRNGKey(2), 20)
    np.testing.assert_allclose(module.apply(params, x), module.apply(params, x[:, perm]), rtol=1e-4, atol=1e-5)

def test_set_transformer_keypoints_match_float64_reference():
    """The output layer sees the pooled feature and, per keypoint, the softmax(score)-weighted mean
    of the elements' positions; recomputed in float64 from the module's own intermediates."""
    x = jax.random.normal(jax.random.PRNGKey(0), (3, 10, 14))
    mask = jnp.arange(10)[None, :] < jnp.array([[10], [7], [4]])
    module = SetTransformer(feature_dim=5, dim=8, num_heads=2, num_inducing=4, num_blocks=1,
                            num_keypoints=3, position_features=6, keypoint_temperature=2.5)
    params = module.init(jax.random.PRNGKey(1), x, mask)
    out, state = module.apply(params, x, mask, capture_intermediates=True)
    inner = state["intermediates"]
    h = np.asarray(inner["isab_0"]["__call__"][0], np.float64)
    pooled = np.asarray(inner["pool"]["__call__"][0], np.float64)[:, 0]
    p = jax.tree.map(lambda a: np.asarray(a, np.float64), params["params"])
    logits = (h @ p["keypoint_scores"]["kernel"] + p["keypoint_scores"]["bias"]) * 2.5
    np.testing.assert_allclose(np.exp(p["keypoint_log_temperature"]), 2.5, rtol=1e-6)
    logits = np.where(np.asarray(mask)[..., None], logits, -np.inf)
    weights = np.exp(logits - logits.max(1, keepdims=True))
    weights /= weights.sum(1, keepdims=True)
    keypoints = np.einsum("bnk,bnp->bkp", weights, np.asarray(x, np.float64)[..., :6]).reshape(3, -1)
    features = np.concatenate([pooled, keypoints], -1)
    expected = features @ p["out"]["kernel"] + p["out"]["bias"]
    np.testing.assert_allclose(np.asarray(out), expected, rtol=1e-4, atol=1e-5)
    # the keypoints' share of the output is not negligible, so the check above sees them
    without = np.concatenate([pooled, 0 * keypoints], -1) @ p["out"]["kernel"] + p["out"]["bias"]
    assert np.max(np.abs(expected - without)) > 1e-2


def test_content_keypoints_follow_a_translated_scene():
    """Keypoints scored by content weigh each element by its own non-position columns (float64
    reference of the per-element MLP), so moving every element by d moves each keypoint by d,
    where keypoints scored by the attention features do not follow."""
    x = jax.random.normal(jax.random.PRNGKey(0), (2, 16, 17))
    mask = jnp.arange(16)[None, :] < jnp.array([[16], [9]])
    kw = dict(feature_dim=5, dim=8, num_heads=2, num_inducing=4, num_blocks=1, num_keypoints=3,
              position_features=6, keypoint_temperature=2.0)
    content = SetTransformer(**kw, keypoint_scores="content")
    params = content.init(jax.random.PRNGKey(1), x, mask)
    _, state = content.apply(params, x, mask, capture_intermediates=True)
    logits = np.asarray(state["intermediates"]["keypoint_scores"]["__call__"][0], np.float64)
    p = jax.tree.map(lambda a: np.asarray(a, np.float64), params["params"])
    hidden = np.maximum(np.asarray(x, np.float64)[..., 6:] @ p["keypoint_content"]["kernel"]
                        + p["keypoint_content"]["bias"], 0.0)
    normed = (hidden - hidden.mean(-1, keepdims=True)) / np.sqrt(hidden.var(-1, keepdims=True) + 1e-6)
    normed = normed * p["keypoint_content_norm"]["scale"] + p["keypoint_content_norm"]["bias"]
    expected = normed @ p["keypoint_scores"]["kernel"] + p["keypoint_scores"]["bias"]
    np.testing.assert_allclose(logits, expected, rtol=1e-4, atol=1e-4)

    shift = jnp.zeros(17).at[:6].set(jnp.array([0.7, -0.4, 0.2, 0.7, -0.4, 0.2]))

    def keypoint_logits(module, params, x):
        _, state = module.apply(params, x, mask, capture_intermediates=True)
        return np.asarray(state["intermediates"]["keypoint_scores"]["__call__"][0])

    np.testing.assert_allclose(keypoint_logits(content, params, x + shift), logits, rtol=1e-5, atol=1e-5)
    features = SetTransformer(**kw)
    fparams = features.init(jax.random.PRNGKey(1), x, mask)
    assert np.max(np.abs(keypoint_logits(features, fparams, x + shift)
                         - keypoint_logits(features, fparams, x))) > 1e-2
    with pytest.raises(ValueError, match="keypoint_scores"):
        SetTransformer(**kw, keypoint_scores="colour").init(jax.random.PRNGKey(1), x, mask)


def test_set_transformer_bfloat16_tracks_float32():
    """bfloat16 activations over the same float32 parameters: the encoding stays within bf16's
    rounding of the float32 one, and its gradient points the same way."""
    x = jax.random.normal(jax.random.PRNGKey(0), (4, 64, 14))
    mask = jnp.arange(64)[None, :] < jnp.array([[64], [40], [20], [5]])
    kw = dict(feature_dim=8, dim=32, num_heads=2, num_inducing=8, num_blocks=2, num_keypoints=4, position_features=6)
    full, half = SetTransformer(**kw), SetTransformer(**kw, compute_dtype="bfloat16")
    params = full.init(jax.random.PRNGKey(1), x, mask)
    assert jax.tree.structure(params) == jax.tree.structure(half.init(jax.random.PRNGKey(1), x, mask))
    out32, out16 = full.apply(params, x, mask), half.apply(params, x, mask)
    assert out16.dtype == jnp.float32
    scale = float(jnp.max(jnp.abs(out32)))
    assert 0.0 < float(jnp.max(jnp.abs(out16 - out32))) < 0.05 * scale  # rounded, not wrong

    def loss(module):
        return lambda p: jnp.sum(module.apply(p, x, mask) ** 2)

    g32 = jnp.concatenate([g.ravel() for g in jax.tree.leaves(jax.grad(loss(full))(params))])
    g16 = jnp.concatenate([g.ravel() for g in jax.tree.leaves(jax.grad(loss(half))(params))])
    assert float(g32 @ g16 / (jnp.linalg.norm(g32) * jnp.linalg.norm(g16))) > 0.99


@pytest.mark.parametrize("keypoints", [0, 3])
def test_set_transformer_mask_ignores_empty_slots(keypoints):
    """A set padded with masked-out slots of any content encodes as the set alone."""
    x = jax.random.normal(jax.random.PRNGKey(0), (2, 12, 14))
    module = SetTransformer(feature_dim=8, dim=8, num_heads=2, num_inducing=4, num_blocks=2,
                            num_keypoints=keypoints, position_features=6)
    params = module.init(jax.random.PRNGKey(1), x)
    junk = 50.0 * jax.random.normal(jax.random.PRNGKey(3), (2, 8, 14))
    padded = jnp.concatenate([junk[:, :3], x, junk[:, 3:]], axis=1)
    mask = jnp.concatenate([jnp.zeros((2, 3), bool), jnp.ones((2, 12), bool), jnp.zeros((2, 5), bool)], 1)
    alone = module.apply(params, x)
    np.testing.assert_allclose(module.apply(params, padded, mask), alone, rtol=1e-4, atol=1e-5)
    # unmasked, the junk changes the encoding: the mask is what removes it
    assert float(jnp.max(jnp.abs(module.apply(params, padded) - alone))) > 1e-2
    with pytest.raises(ValueError, match="mask must have shape"):
        module.apply(params, padded, mask[:, :-1])


def test_gaussians_of_zero_opacity_are_empty_slots():
    """ObsEncoder on Gaussians: rows of zero opacity (the padding of a cropped set) do not count."""
    obs = example_obs(dict(PROPRIO, gaussians=jax.ShapeDtypeStruct((16, 14), jnp.float32)), (2,))
    g = jax.random.uniform(jax.random.PRNGKey(0), (2, 10, 14), minval=0.1, maxval=1.0)
    module = ObsEncoder("gaussians", tuple(PROPRIO), SMALL)
    params = module.init(jax.random.PRNGKey(1), {**obs, "gaussians": g})
    empty = jnp.concatenate([jax.random.normal(jax.random.PRNGKey(2), (2, 6, 13)), jnp.zeros((2, 6, 1))], -1)
    padded = jnp.concatenate([g[:, :4], empty, g[:, 4:]], axis=1)
    np.testing.assert_allclose(module.apply(params, {**obs, "gaussians": padded}),
                               module.apply(params, {**obs, "gaussians": g}), rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize(
    "spec, message",
    [
        (dict(PROPRIO), "exactly one modality"),
        (dict(PROPRIO, image=MODALITIES["image"][0], points=MODALITIES["points"][0]), "exactly one modality"),
        (dict(PROPRIO, points=jax.ShapeDtypeStruct((32, 5), jnp.float32)), "6 features"),
        (dict(PROPRIO, image=jax.ShapeDtypeStruct((84, 84, 4), jnp.uint8)), "3 per view"),
        (dict(PROPRIO, low_dim=MODALITIES["low_dim"][0], extra=jax.ShapeDtypeStruct((1,), jnp.float32)), "unknown"),
        ({"robot0_eef_pos": jax.ShapeDtypeStruct((4,), jnp.float32), "object": MODALITIES["low_dim"][0]}, "robot0_eef_pos"),
    ],
)
def test_bad_obs_spec_is_rejected(spec, message):
    with pytest.raises(ValueError, match=message):
        parse_obs_spec(spec)
