"""RasterConfig(kernel="pallas"): the fused per-tile Pallas kernels, run in interpret mode on the
CPU, against the XLA compositor and test_splat's float64 dense reference, for values and
gradients (including central differences in float64 and degenerate Gaussians), under vmap,
with tile overflow, and through Pallas' Triton lowering for the GPU."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from test_splat import random_scene, reference_render, rel_err
from test_splat_properties import _cluster, make_camera

from gsrl_jax.camera import intrinsics_from_fovy, look_at
from gsrl_jax.splat import RasterConfig, pallas_composite, render
from gsrl_jax.splat.composite import resolve_kernel
from gsrl_jax.splat.pallas_composite import composite_tiles_pallas
from gsrl_jax.types import Camera, Gaussians

H = W = 32  # 2 x 2 tiles of 16
BG = np.array([0.2, 0.4, 0.6])
CAPACITY = 32
PALLAS = RasterConfig(kernel="pallas", pallas_interpret=True, capacity=CAPACITY)
XLA = RasterConfig(kernel="xla", capacity=CAPACITY, chunk=8)  # several chunks
FIELDS = ("means", "quats", "scales", "colors", "opacities")


def camera32(eye=(3.0, 0.4, 0.8)) -> dict[str, np.ndarray]:
    k = np.array(intrinsics_from_fovy(50.0, H, W), np.float64)
    k[0, 2] += 1.3  # off-centre principal point
    return dict(K=k, world_to_cam=np.array(look_at(jnp.array(eye), jnp.zeros(3)), np.float64))


def to_jax(scene, cam, dtype):
    g = Gaussians(**{k: jnp.asarray(v, dtype) for k, v in scene.items()})
    c = Camera(K=jnp.asarray(cam["K"], dtype), world_to_cam=jnp.asarray(cam["world_to_cam"], dtype),
               height=H, width=W)
    return g, c


def with_degenerate(scene, cam):
    """Appends, in front of the camera unless said: one behind it, one of huge scale (covers
    the image), one of zero scale, one of zero opacity."""
    w2c = cam["world_to_cam"]
    p_cam = np.array([[0.0, 0.0, -1.0], [0.1, 0.0, 2.5], [0.05, 0.05, 2.7], [0.0, 0.1, 2.6]])
    extra = dict(
        means=(p_cam - w2c[:3, 3]) @ w2c[:3, :3],
        quats=np.array([[1.0, 0.2, 0.0, 0.1]] * 4),
        scales=np.array([[0.1] * 3, [30.0, 30.0, 30.0], [0.0] * 3, [0.1] * 3]),
        colors=np.full((4, 3), 0.7),
        opacities=np.array([[0.9], [0.3], [0.9], [0.0]]),
    )
    return {k: np.concatenate([scene[k], extra[k]]) for k in scene}


@pytest.fixture(scope="module")
def scene48():
    cam = camera32()
    return random_scene(np.random.default_rng(0), 48, cam), cam


@pytest.fixture(scope="module")
def render_fn():
    return jax.jit(render, static_argnums=3)


def _outputs(out):
    return out.rgb, out.depth, out.alpha, out.depth_raw


@pytest.mark.parametrize("tile_size", [16, 8, 12], ids=lambda t: f"tile{t}")
def test_forward_matches_xla_and_reference_float64(scene48, render_fn, tile_size):
    """tile 16: 2 x 2 tiles; 8: 64-pixel programs; 12: 144 pixels padded to 256."""
    scene, cam = scene48
    ref = reference_render(scene, cam, BG, height=H, width=W)
    assert ref[2].max() > 0.9 and (ref[2] < 0.01).mean() > 0.05  # neither empty nor full
    pallas = RasterConfig(kernel="pallas", pallas_interpret=True, capacity=CAPACITY,
                          tile_size=tile_size)
    xla = RasterConfig(kernel="xla", capacity=CAPACITY, tile_size=tile_size)
    with jax.enable_x64(True):
        g, c = to_jax(scene, cam, jnp.float64)
        bg = jnp.asarray(BG)
        out = render_fn(g, c, bg, pallas)
        base = render_fn(g, c, bg, xla)
        assert out.rgb.dtype == jnp.float64
        assert int(out.num_overflow_tiles) == int(base.num_overflow_tiles) == 0
        for got, want in zip(_outputs(out), _outputs(base)):
            np.testing.assert_allclose(got, want, rtol=0, atol=1e-12)
        for got, want in zip((out.rgb, out.depth, out.alpha), ref):
            assert rel_err(got, want) <= 1e-4
        # The comparison can fail: one Gaussian's opacity halved changes the XLA image.
        dim = g.replace(opacities=g.opacities.at[-2].multiply(0.5))
        assert float(jnp.max(jnp.abs(render_fn(dim, c, bg, xla).rgb - out.rgb))) > 1e-2


@pytest.mark.parametrize("check_every", [1, 4])
def test_exit_check_interval_changes_nothing(scene48, monkeypatch, check_every):
    """The forward leaves a tile's loop only between blocks of EXIT_CHECK_SLOTS slots (32, more
    than these tiles hold): with blocks of 1 and 4 the early exit really cuts the loop, and
    values and gradients stay the XLA path's."""
    monkeypatch.setattr(pallas_composite, "EXIT_CHECK_SLOTS", check_every)
    scene, cam = scene48
    weights = tuple(jnp.asarray(np.random.default_rng(8).normal(size=s))
                    for s in ((H, W, 3), (H, W), (H, W)))
    with jax.enable_x64(True):
        g, c = to_jax(scene, cam, jnp.float64)
        args = (g, c.world_to_cam, c.K, jnp.asarray(BG))
        # Fresh functions, so that jit traces again under the patched constant.
        ours = jax.jit(jax.value_and_grad(lambda *a: _loss_fn(PALLAS, weights)(*a)))(*args)
        base = jax.jit(jax.value_and_grad(lambda *a: _loss_fn(XLA, weights)(*a)))(*args)
    ours, base = jax.tree.map(np.asarray, (ours, base))
    np.testing.assert_allclose(ours[0], base[0], rtol=1e-12)
    for got, want in zip(jax.tree.leaves(ours[1]), jax.tree.leaves(base[1])):
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-10 * np.max(np.abs(want)))


def test_forward_float32_matches_xla(scene48, render_fn):
    scene, cam = scene48
    g, c = to_jax(scene, cam, jnp.float32)
    bg = jnp.asarray(BG, jnp.float32)
    out, base = render_fn(g, c, bg, PALLAS), render_fn(g, c, bg, XLA)
    assert out.rgb.dtype == jnp.float32
    # Linear (kernel) vs log-space (XLA) transmittance differ by float32 rounding; in this
    # scene no pixel sits close enough to the 1/255 or 1e-4 thresholds for it to flip one.
    for got, want in zip(_outputs(out), _outputs(base)):
        assert np.median(np.abs(np.asarray(got) - np.asarray(want))) <= 1e-6
        assert rel_err(got, want) <= 1e-5


def test_auto_is_xla_and_pallas_needs_interpret_off_the_gpu():
    assert resolve_kernel(RasterConfig()) == "xla"  # until the kernels are timed on a GPU
    if jax.default_backend() != "gpu":
        with pytest.raises(ValueError, match="pallas_interpret"):
            resolve_kernel(RasterConfig(kernel="pallas"))
    assert resolve_kernel(PALLAS) == "pallas"
    with pytest.raises(ValueError, match="kernel"):
        RasterConfig(kernel="triton")


def test_empty_scene_is_background(render_fn):
    empty = Gaussians(*(jnp.zeros((0, d)) for d in (3, 4, 3, 3, 1)))
    cam = camera32()
    c = Camera(K=jnp.asarray(cam["K"]), world_to_cam=jnp.asarray(cam["world_to_cam"]), height=H,
               width=W)
    out = render_fn(empty, c, jnp.asarray(BG, jnp.float32), PALLAS)
    np.testing.assert_allclose(out.rgb, np.broadcast_to(BG, (H, W, 3)), atol=1e-7)
    np.testing.assert_array_equal(out.alpha, 0.0)


# ---------------------------------------------------------------- gradients (float64)


def _loss_fn(cfg, weights):
    """A random linear functional of rgb, depth and alpha, as a function of every input that
    `render` differentiates: the Gaussians, world_to_cam, K and the background."""
    w_rgb, w_depth, w_alpha = weights

    def loss(g, w2c, k, bg):
        out = render(g, Camera(K=k, world_to_cam=w2c, height=H, width=W), bg, cfg)
        return (
            jnp.sum(out.rgb * w_rgb) + jnp.sum(out.depth * w_depth) + jnp.sum(out.alpha * w_alpha)
        )

    return loss


@pytest.fixture(scope="module")
def grad_problem():
    """A float64 scene with the degenerate Gaussians appended, random output weights, and
    jitted gradients of the pallas and XLA losses."""
    rng = np.random.default_rng(1)
    cam = camera32()
    scene = random_scene(rng, 28, cam)
    scene["opacities"] = rng.uniform(0.3, 0.95, size=(28, 1))
    scene = with_degenerate(scene, cam)
    with jax.enable_x64(True):
        weights = tuple(jnp.asarray(rng.normal(size=s)) for s in ((H, W, 3), (H, W), (H, W)))
        g, c = to_jax(scene, cam, jnp.float64)
        args = (g, c.world_to_cam, c.K, jnp.asarray(BG))
        loss = {name: jax.jit(_loss_fn(cfg, weights)) for name, cfg in
                (("pallas", PALLAS), ("xla", XLA))}
        grads = {name: jax.jit(jax.grad(fn, argnums=(0, 1, 2, 3)))(*args)
                 for name, fn in loss.items()}
    return rng, args, loss, grads


def test_gradients_match_xla_float64(grad_problem):
    _, _, _, grads = grad_problem
    ours, base = grads["pallas"], grads["xla"]
    names = [f"gaussians.{f}" for f in FIELDS] + ["world_to_cam", "K", "background"]
    leaves = jax.tree.leaves(ours[0]) + list(ours[1:])
    base_leaves = jax.tree.leaves(base[0]) + list(base[1:])
    for name, got, want in zip(names, leaves, base_leaves):
        got, want = np.asarray(got), np.asarray(want)
        assert np.all(np.isfinite(got)), name
        assert np.max(np.abs(want)) > 1e-3, name  # the loss depends on it
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-10 * np.max(np.abs(want)),
                                   err_msg=name)


def test_degenerate_gaussians_get_the_xla_gradients(grad_problem):
    """The last four: behind the camera and zero opacity get zero gradient; huge and zero
    scale are drawn and get the XLA path's gradients (checked above for all rows)."""
    _, _, _, grads = grad_problem
    g = jax.tree.map(np.asarray, grads["pallas"][0])
    for f in FIELDS:
        rows = getattr(g, f)[-4:]
        np.testing.assert_array_equal(rows[0], 0.0, err_msg=f"behind the camera: {f}")
        np.testing.assert_array_equal(rows[3], 0.0, err_msg=f"zero opacity: {f}")
    for row, what in ((1, "huge scale"), (2, "zero scale")):
        assert np.any(g.means[-4 + row] != 0.0) and np.any(g.colors[-4 + row] != 0.0), what


def _direction(rng, name, args):
    """A random direction for one input: a Gaussian field, the world_to_cam translation or
    rotation block, the focal lengths of K, or the background."""
    g = args[0]
    if name in FIELDS:
        return rng.normal(size=getattr(g, name).shape)
    d = np.zeros((4, 4) if name in ("translation", "rotation") else (3,))
    if name == "translation":
        d[:3, 3] = rng.normal(size=3)
    elif name == "rotation":
        d[:3, :3] = rng.normal(size=(3, 3))
    elif name == "focal":
        return np.diag([40.0, 40.0, 0.0])
    else:
        d[:] = rng.normal(size=3)
    return d


def _step(args, name, e, d):
    g, w2c, k, bg = args
    if name in FIELDS:
        return (g.replace(**{name: getattr(g, name) + e * d}), w2c, k, bg)
    if name in ("translation", "rotation"):
        return (g, w2c + e * d, k, bg)
    if name == "focal":
        return (g, w2c, k + e * d, bg)
    return (g, w2c, k, bg + e * d)


def test_gradients_match_central_differences(grad_problem):
    rng, args, loss, grads = grad_problem
    ours = grads["pallas"]
    eps = 1e-6
    with jax.enable_x64(True):
        for name in FIELDS + ("translation", "rotation", "focal", "background"):
            d = _direction(rng, name, args)
            if name in FIELDS:
                grad = getattr(ours[0], name)
            else:
                grad = ours[{"translation": 1, "rotation": 1, "focal": 2, "background": 3}[name]]
            analytic = float(np.sum(np.asarray(grad) * d))
            fn = loss["pallas"]
            fd = float(fn(*_step(args, name, eps, d)) - fn(*_step(args, name, -eps, d))) / (2 * eps)
            assert abs(analytic) > 1e-3, name  # the loss depends on this input
            assert abs(fd - analytic) <= 1e-5 * max(1.0, abs(analytic)), (name, fd, analytic)


def test_gradients_float32_match_xla(scene48):
    scene, cam = scene48
    rng = np.random.default_rng(7)
    weights = tuple(jnp.asarray(rng.normal(size=s), jnp.float32)
                    for s in ((H, W, 3), (H, W), (H, W)))
    g, c = to_jax(scene, cam, jnp.float32)
    args = (g, c.world_to_cam, c.K, jnp.asarray(BG, jnp.float32))
    ours = jax.jit(jax.grad(_loss_fn(PALLAS, weights), argnums=(0, 1)))(*args)
    base = jax.jit(jax.grad(_loss_fn(XLA, weights), argnums=(0, 1)))(*args)
    for got, want in zip(jax.tree.leaves(ours), jax.tree.leaves(base)):
        got, want = np.asarray(got), np.asarray(want)
        assert rel_err(got, want) <= 1e-3
        assert np.median(np.abs(got - want)) <= 1e-4 * np.max(np.abs(want))


# ---------------------------------------------------------------- batching and overflow


def test_vmap_over_scenes_and_cameras_equals_xla():
    """vmap adds a grid axis over the batch to both kernels; outputs and gradients of a batch
    of (scene, camera) pairs equal the XLA path's."""
    rng = np.random.default_rng(3)
    cams = [camera32(eye) for eye in ((3.0, 0.4, 0.8), (0.5, 2.5, 1.0))]
    pairs = [to_jax(random_scene(rng, 24, cam), cam, jnp.float32) for cam in cams]
    stack = lambda xs: jax.tree.map(lambda *a: jnp.stack(a), *xs)  # noqa: E731
    g_b, c_b = stack([p[0] for p in pairs]), stack([p[1] for p in pairs])
    bg = jnp.asarray(BG, jnp.float32)

    def value_and_grad(cfg):
        def loss(g, w2c):
            cams = c_b.replace(world_to_cam=w2c)
            out = jax.vmap(lambda g, c: render(g, c, bg, cfg))(g, cams)
            return jnp.sum(out.rgb**2) + jnp.sum(out.depth), out
        return jax.jit(jax.value_and_grad(loss, argnums=(0, 1), has_aux=True))(
            g_b, c_b.world_to_cam)

    (_, out), grads = value_and_grad(PALLAS)
    (_, base), base_grads = value_and_grad(XLA)
    assert float(jnp.abs(out.rgb[0] - out.rgb[1]).max()) > 0.05  # the views differ
    for name in ("rgb", "depth", "alpha", "num_overflow_tiles"):
        np.testing.assert_allclose(getattr(out, name), getattr(base, name), atol=1e-5,
                                   err_msg=name)
    for got, want in zip(jax.tree.leaves(grads), jax.tree.leaves(base_grads)):
        np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-4 * float(jnp.max(jnp.abs(want))))


def test_overflow_is_counted_and_composited_like_xla(render_fn):
    """The kernel reads the same (T, capacity) bins: an overflowing tile is counted in
    num_overflow_tiles and keeps its nearest `capacity` Gaussians, as on the XLA path."""
    rng = np.random.default_rng(4)
    cam = make_camera(height=32, width=32)
    a, _ = _cluster(10, (8.0, 8.0), cam, rng)  # inside tile (0, 0) only
    b, _ = _cluster(10, (24.0, 20.0), cam, rng)  # inside tile (1, 1) only
    g = jax.tree.map(lambda x, y: jnp.concatenate([x, y]), a, b)
    bg = jnp.asarray(BG, jnp.float32)
    small = render_fn(g, cam, bg, RasterConfig(kernel="pallas", pallas_interpret=True,
                                               capacity=4))
    small_xla = render_fn(g, cam, bg, RasterConfig(kernel="xla", capacity=4))
    full = render_fn(g, cam, bg, RasterConfig(kernel="pallas", pallas_interpret=True,
                                              capacity=20))
    assert int(small.num_overflow_tiles) == int(small_xla.num_overflow_tiles) == 2
    assert int(full.num_overflow_tiles) == 0
    np.testing.assert_allclose(small.rgb, small_xla.rgb, atol=1e-6)
    assert float(jnp.abs(full.rgb - small.rgb).max()) > 1e-3  # the capacity bound is real


# ---------------------------------------------------------------- GPU lowering


def test_kernels_pass_the_triton_lowering():
    """Lowers forward and backward for CUDA on this machine (no GPU needed): Pallas' Triton
    lowering rejects non-power-of-two blocks, unsupported ops and the like here already; only
    Triton's own compile to PTX is left for the GPU."""
    cfg = RasterConfig(kernel="pallas", capacity=24)  # K = 24 pads to 32 slots
    num_tiles, k = 4, 24
    args = (jax.ShapeDtypeStruct((num_tiles, k, 2), jnp.float32),
            jax.ShapeDtypeStruct((num_tiles, k, 3), jnp.float32),
            jax.ShapeDtypeStruct((num_tiles, k), jnp.float32),
            jax.ShapeDtypeStruct((num_tiles, k, 4), jnp.float32))

    def loss(*slots):
        acc, t_final = composite_tiles_pallas(*slots, 2, cfg)
        return jnp.sum(acc) + jnp.sum(t_final)

    batched = jax.vmap(jax.grad(loss, argnums=(0, 1, 2, 3)))
    batch = tuple(jax.ShapeDtypeStruct((3,) + a.shape, a.dtype) for a in args)
    try:
        text = jax.jit(batched).trace(*batch).lower(lowering_platforms=("cuda",)).as_text()
    except (NotImplementedError, RuntimeError) as e:  # a jaxlib without the CUDA lowering
        if "triton" in str(e).lower() or "cuda" in str(e).lower():
            pytest.skip(f"no CUDA lowering in this jaxlib: {e}")
        raise
    assert text.count("__gpu$xla.gpu.triton") == 2  # forward and backward kernels
