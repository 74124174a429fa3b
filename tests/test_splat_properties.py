"""gsrl_jax.splat: degenerate inputs (hypothesis), batching, tile overflow, bad input errors."""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from gsrl_jax.camera import intrinsics_from_fovy, look_at
from gsrl_jax.splat import RasterConfig, RenderOutput, render
from gsrl_jax.types import Camera, Gaussians

H, W = 16, 24
N = 6
BG = jnp.array([0.2, 0.4, 0.6])


def make_camera(eye=(3.0, 0.0, 0.5), height=H, width=W) -> Camera:
    return Camera(
        K=intrinsics_from_fovy(50.0, height, width),
        world_to_cam=look_at(jnp.array(eye), jnp.zeros(3)),
        height=height,
        width=width,
    )


def random_gaussians(rng, n, spread=0.5, scale=-2.5) -> Gaussians:
    return Gaussians(
        means=jnp.asarray(rng.normal(size=(n, 3)) * spread, jnp.float32),
        quats=jnp.asarray(rng.normal(size=(n, 4)), jnp.float32),
        scales=jnp.asarray(np.exp(rng.normal(size=(n, 3)) * 0.3 + scale), jnp.float32),
        colors=jnp.asarray(rng.uniform(size=(n, 3)), jnp.float32),
        opacities=jnp.asarray(rng.uniform(0.2, 0.9, size=(n, 1)), jnp.float32),
    )


def _loss(g, w2c, cfg):
    cam = dataclasses.replace(make_camera(), world_to_cam=w2c)
    out = render(g, cam, BG, cfg)
    return jnp.sum(out.rgb) + jnp.sum(out.depth) + jnp.sum(out.alpha) + jnp.sum(out.depth_raw), out


@pytest.fixture(scope="module")
def value_and_grad_fn():
    return jax.jit(jax.value_and_grad(_loss, argnums=(0, 1), has_aux=True), static_argnums=2)


# Rounded to float32 first: hypothesis rejects a sampled value the float32 array cannot hold
# exactly (1e-30 becomes 1.0000000031710769e-30), which failed the test at random.
SPECIAL = [float(np.float32(v)) for v in (0.0, -0.0, 1e-30, -1e-30, 1e30, -1e30, 1e8, np.nan, np.inf, -np.inf)]


def field(shape, lo, hi):
    normal = st.floats(lo, hi, width=32)
    special = st.sampled_from(SPECIAL)
    return hnp.arrays(np.float32, shape, elements=st.one_of(normal, normal, special))


@settings(max_examples=40, deadline=None)
@given(
    means=field((N, 3), -1.5, 4.0),  # x up to 4 puts Gaussians behind the camera at x = 3
    quats=field((N, 4), -1.0, 1.0),
    scales=field((N, 3), 0.0, 2.0),
    colors=field((N, 3), 0.0, 1.0),
    opacities=field((N, 1), -0.5, 1.5),
)
def test_degenerate_inputs_give_finite_outputs_and_gradients(
    value_and_grad_fn, means, quats, scales, colors, opacities
):
    g = Gaussians(means=means, quats=quats, scales=scales, colors=colors, opacities=opacities)
    w2c = make_camera().world_to_cam
    (loss, out), (g_g, g_w2c) = value_and_grad_fn(g, w2c, RasterConfig())
    _assert_all_finite(loss, (out, g_g, g_w2c))
    alpha = np.asarray(out.alpha)
    assert np.all((alpha >= 0) & (alpha <= 1))
    assert np.all(np.asarray(out.depth) >= 0)


def _assert_all_finite(loss, tree) -> None:
    assert np.isfinite(float(loss))
    for leaf in jax.tree.leaves(tree):
        assert np.all(np.isfinite(np.asarray(leaf)))


def _degenerate_case(quat0, scale, scale0, means, opacity):
    return Gaussians(means=jnp.full((N, 3), means), quats=jnp.zeros((N, 4)).at[0, 0].set(quat0),
                     scales=jnp.full((N, 3), scale).at[0, 0].set(scale0),
                     colors=jnp.full((N, 3), 1e30), opacities=jnp.full((N, 1), opacity))


@pytest.mark.parametrize("case", [
    # Two cases hypothesis found: huge finite colours gave NaN quat / mean gradients.
    dict(quat0=1.9948969e-12, scale=1.0, scale0=1.0, means=0.0, opacity=1.0),
    dict(quat0=0.0, scale=0.0, scale0=1e30, means=1.0, opacity=1e30),
])
def test_huge_colours_keep_gradients_finite(value_and_grad_fn, case):
    (loss, out), grads = value_and_grad_fn(_degenerate_case(**case), make_camera().world_to_cam, RasterConfig())
    _assert_all_finite(loss, (out, grads))


def test_invalid_gaussians_are_invisible(value_and_grad_fn):
    """NaN / inf / behind-camera / zero-opacity Gaussians change nothing next to valid ones
    and receive zero gradient."""
    rng = np.random.default_rng(0)
    good = random_gaussians(rng, 2)
    bad = Gaussians(
        means=jnp.array([[np.nan, 0, 0], [5.0, 0, 0], [0, 0, 0], [0, 0, 0]], jnp.float32),
        quats=jnp.array([[1, 0, 0, 0], [1, 0, 0, 0], [np.inf, 0, 0, 0], [1, 0, 0, 0]], jnp.float32),
        scales=jnp.full((4, 3), 0.1, jnp.float32),
        colors=jnp.full((4, 3), 0.5, jnp.float32),
        opacities=jnp.array([[0.9], [0.9], [0.9], [0.0]], jnp.float32),
    )
    both = jax.tree.map(lambda a, b: jnp.concatenate([a, b]), bad, good)  # bad ones first
    (_, out), (grads, _) = value_and_grad_fn(both, make_camera().world_to_cam, RasterConfig())
    ref = jax.jit(render)(good, make_camera(), BG)
    assert float(ref.alpha.max()) > 0.1
    np.testing.assert_allclose(out.rgb, ref.rgb, atol=1e-6)
    np.testing.assert_allclose(out.alpha, ref.alpha, atol=1e-6)
    for leaf in jax.tree.leaves(grads):
        np.testing.assert_array_equal(np.asarray(leaf)[:4], 0.0)
        assert np.any(np.asarray(leaf)[4:] != 0.0)


def test_empty_scene_is_background():
    empty = Gaussians(*(jnp.zeros((0, d)) for d in (3, 4, 3, 3, 1)))
    out = jax.jit(render)(empty, make_camera(), BG)
    np.testing.assert_array_equal(out.rgb, np.broadcast_to(BG, (H, W, 3)))
    np.testing.assert_array_equal(out.alpha, 0.0)
    np.testing.assert_array_equal(out.depth, 0.0)
    assert int(out.num_overflow_tiles) == 0


# ---------------------------------------------------------------- batching


@pytest.fixture(scope="module")
def batch():
    rng = np.random.default_rng(3)
    scenes = [random_gaussians(rng, 20) for _ in range(3)]
    cams = [make_camera(eye) for eye in ((3.0, 0.0, 0.5), (0.5, 2.5, 1.0), (-2.0, -2.0, 2.0))]
    stack = lambda xs: jax.tree.map(lambda *a: jnp.stack(a), *xs)  # noqa: E731
    return scenes, cams, stack(scenes), stack(cams)


MULTI_CHUNK = RasterConfig(compositor="chunked", chunk=4)  # batched early-exit loops


def _batch_loss(g, c):
    out = render(g, c, BG, MULTI_CHUNK)
    return jnp.sum(out.rgb**2) + jnp.sum(out.depth), out


def test_vmap_over_scene_camera_pairs_equals_loop(batch):
    """Outputs and gradients of a batch of (scene, camera) pairs equal the per-pair ones."""
    scenes, cams, scene_b, cam_b = batch
    batched = jax.jit(
        jax.value_and_grad(
            lambda g, c: (lambda v: (jnp.sum(v[0]), v[1]))(jax.vmap(_batch_loss)(g, c)),
            argnums=(0, 1),
            has_aux=True,
        )
    )
    single = jax.jit(jax.value_and_grad(_batch_loss, argnums=(0, 1), has_aux=True))
    (_, out_b), (g_b, c_b) = batched(scene_b, cam_b)
    for i in range(3):
        (_, out_i), (g_i, c_i) = single(scenes[i], cams[i])
        for name in ("rgb", "depth", "alpha", "depth_raw", "num_overflow_tiles"):
            np.testing.assert_allclose(
                getattr(out_b, name)[i], getattr(out_i, name), rtol=1e-5, atol=1e-5, err_msg=name
            )
        for a, b in zip(jax.tree.leaves(g_i), jax.tree.leaves(g_b)):
            np.testing.assert_allclose(b[i], a, rtol=1e-4, atol=1e-5)
        np.testing.assert_allclose(c_b.world_to_cam[i], c_i.world_to_cam, rtol=1e-4, atol=1e-4)
    assert float(jnp.abs(out_b.rgb[0] - out_b.rgb[1]).max()) > 0.05  # views differ


def test_vmap_over_scenes_with_one_camera_equals_loop(batch):
    scenes, cams, scene_b, _ = batch
    one = functools.partial(render, config=MULTI_CHUNK)
    out_b = jax.jit(jax.vmap(one, in_axes=(0, None, None)))(scene_b, cams[0], BG)
    loop = [jax.jit(one)(s, cams[0], BG) for s in scenes]
    for name in ("rgb", "depth", "alpha"):
        np.testing.assert_allclose(
            getattr(out_b, name), np.stack([getattr(o, name) for o in loop]), rtol=1e-5,
            atol=1e-5, err_msg=name,
        )


# ---------------------------------------------------------------- tile overflow


def _cluster(n, pixel_uv, cam, rng):
    """n small Gaussians at different depths along the ray through image point `pixel_uv`."""
    k_inv = np.linalg.inv(np.asarray(cam.K))
    c2w = np.asarray(cam.cam_to_world)
    ray = k_inv @ np.array([pixel_uv[0], pixel_uv[1], 1.0])
    depths = np.linspace(1.5, 3.5, n)
    rng.shuffle(depths)
    p_cam = ray[None, :] * depths[:, None]
    means = p_cam @ c2w[:3, :3].T + c2w[:3, 3]
    return Gaussians(
        means=jnp.asarray(means, jnp.float32),
        quats=jnp.tile(jnp.array([[1.0, 0, 0, 0]]), (n, 1)),
        scales=jnp.full((n, 3), 0.004, jnp.float32),
        colors=jnp.asarray(rng.uniform(size=(n, 3)), jnp.float32),
        opacities=jnp.full((n, 1), 0.3, jnp.float32),
    ), depths


@pytest.mark.parametrize("selection", ["sort", "top_k"])
def test_overflow_is_counted_and_keeps_the_nearest(selection):
    rng = np.random.default_rng(4)
    cam = make_camera(height=32, width=32)
    a, depths_a = _cluster(10, (8.0, 8.0), cam, rng)  # inside tile (0, 0) only
    b, depths_b = _cluster(10, (24.0, 20.0), cam, rng)  # inside tile (1, 1) only
    g = jax.tree.map(lambda x, y: jnp.concatenate([x, y]), a, b)
    fn = jax.jit(render, static_argnums=3)
    small = RasterConfig(capacity=4, selection=selection)
    large = RasterConfig(capacity=20, selection=selection)
    out = fn(g, cam, BG, small)
    full = fn(g, cam, BG, large)
    assert int(out.num_overflow_tiles) == 2
    assert int(full.num_overflow_tiles) == 0
    # The kept slots are the 4 nearest of each tile: same image as zeroing the others.
    keep = np.zeros(20, bool)
    keep[np.argsort(depths_a)[:4]] = True
    keep[10 + np.argsort(depths_b)[:4]] = True
    nearest = g.replace(opacities=jnp.where(keep[:, None], g.opacities, 0.0))
    np.testing.assert_allclose(out.rgb, fn(nearest, cam, BG, large).rgb, atol=1e-6)
    assert float(jnp.abs(full.rgb - out.rgb).max()) > 1e-3  # the capacity bound is real


# ---------------------------------------------------------------- errors and types


def test_bad_inputs_raise_clear_errors():
    g = random_gaussians(np.random.default_rng(5), 4)
    with pytest.raises(ValueError, match="background"):
        render(g, make_camera(), jnp.zeros(4))
    with pytest.raises(ValueError, match=r"means has shape \(2, 4, 3\)"):
        render(jax.tree.map(lambda a: jnp.stack([a, a]), g), make_camera(), BG)
    with pytest.raises(ValueError, match="compositor"):
        RasterConfig(compositor="fast")
    with pytest.raises(ValueError, match="near"):
        RasterConfig(near=0.0)


def test_output_is_a_pytree_with_documented_shapes():
    out = jax.eval_shape(render, random_gaussians(np.random.default_rng(6), 5), make_camera(), BG)
    assert isinstance(out, RenderOutput)
    assert out.rgb.shape == (H, W, 3) and out.depth.shape == (H, W) and out.alpha.shape == (H, W)
    assert out.num_overflow_tiles.shape == () and out.num_overflow_tiles.dtype == jnp.int32
    assert len(jax.tree.leaves(out)) == 5


# ---------------------------------------------------------------- memory bound


def test_gradient_memory_is_far_below_n_times_pixels():
    """XLA's compiled temp memory of jit(grad(vmap(render))) must not scale like N x pixels:
    a dense (every Gaussian x every pixel) float32 backward would need >= 4 N H W bytes."""
    b, n, size = 2, 32768, 64
    g = Gaussians(*(jax.ShapeDtypeStruct((b, n, d), jnp.float32) for d in (3, 4, 3, 3, 1)))
    cam = Camera(K=jax.ShapeDtypeStruct((b, 3, 3), jnp.float32),
                 world_to_cam=jax.ShapeDtypeStruct((b, 4, 4), jnp.float32),
                 height=size, width=size)

    def loss(g, c):
        return jnp.sum(jax.vmap(lambda g, c: render(g, c, BG).rgb)(g, c))

    mem = jax.jit(jax.grad(loss, argnums=(0, 1))).lower(g, cam).compile().memory_analysis()
    dense_bytes = 4 * b * n * size * size
    # ours: ~50 MB here, of which ~27 MB does not depend on N (tiles x pixels x chunk)
    assert mem.temp_size_in_bytes < 0.1 * dense_bytes, (mem.temp_size_in_bytes, dense_bytes)
