"""The assembled encoder: `encode` inside user jit/vmap/grad, view layouts, stage-2 learning,
checkpoint round trip and the offline LPIPS. One tiny network, initialised once."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gsrl_jax.encoder import GaussianEncoderConfig, encode, encode_with_aux, init_params
from gsrl_jax.encoder.training_views import MultiViewData
from gsrl_jax.encoder.synthetic import make_multiview
from gsrl_jax.types import Camera

H = W = 32


@pytest.fixture(scope="module")
def data():
    return MultiViewData.from_dict(make_multiview(num_states=4, num_views=5, height=H, width=W, seed=1))


@pytest.fixture(scope="module")
def params(data):
    lo, hi = data.depth_range()
    cfg = GaussianEncoderConfig(height=H, width=W, depth_min=lo, depth_max=hi, num_gaussians=1024)
    return init_params(jax.random.PRNGKey(0), cfg)


def _obs(data, state, views):
    cams = Camera(K=jnp.asarray(data.K[state, views]), world_to_cam=jnp.asarray(data.world_to_cam[state, views]),
                  height=H, width=W)
    return jnp.asarray(data.rgb[state, views], jnp.float32) / 255.0, cams


def test_encode_inside_user_jit_vmap_grad(params, data):
    views = np.array([0, 1])
    imgs, cams = zip(*[_obs(data, s, views) for s in range(3)])
    images = jnp.stack(imgs)
    cameras = jax.tree.map(lambda *a: jnp.stack(a), *cams)

    def user_feature(g):  # a user's own scalar of the Gaussians
        return jnp.sum(g.colors * g.opacities) + 10.0 * jnp.sum(g.scales) + jnp.mean(g.means)

    batched = jax.jit(jax.vmap(lambda im, c: encode(params, im, c)))
    g = batched(images, cameras)
    assert g.means.shape == (3, 1024, 3) and g.quats.shape == (3, 1024, 4)
    np.testing.assert_allclose(jnp.linalg.norm(g.quats, axis=-1), 1.0, rtol=1e-5)
    assert bool(jnp.all(g.scales > 0)) and bool(jnp.all((g.opacities > 0) & (g.opacities < 1)))
    assert bool(jnp.all(jnp.isfinite(g.means)))
    assert float(jnp.min(g.colors)) >= 0.0 and float(jnp.max(g.colors)) <= 1.0
    # Pure: same inputs, same outputs, and observations do not interact under vmap.
    np.testing.assert_array_equal(g.means, batched(images, cameras).means)
    swapped = batched(images[::-1], jax.tree.map(lambda a: a[::-1], cameras))
    np.testing.assert_allclose(swapped.means[::-1], g.means, rtol=1e-5, atol=1e-6)

    f = lambda im, c: jax.vmap(user_feature)(batched(im, c))  # noqa: E731
    grad_fn = jax.jit(jax.vmap(jax.grad(lambda im, c: user_feature(encode(params, im, c)))))
    grads = grad_fn(images, cameras)
    assert grads.shape == images.shape and bool(jnp.all(jnp.isfinite(grads)))
    assert float(jnp.abs(grads).max()) > 0
    # Directional central finite difference agrees with the gradient.
    v = jax.random.normal(jax.random.PRNGKey(3), images.shape) * 0.5
    eps = 1e-2
    fd = (f(images + eps * v, cameras) - f(images - eps * v, cameras)) / (2 * eps)
    ad = jnp.sum((grads * v).reshape(3, -1), axis=1)
    np.testing.assert_allclose(fd, ad, rtol=0.05, atol=0.05 * float(jnp.abs(ad).max()))


def test_encode_single_global_plus_hand_view(params, data):
    hand = int(data.hand_views[0])
    images, cams = _obs(data, 0, np.array([0, hand]))
    g, aux = jax.jit(lambda im, c: encode_with_aux(params, im, c, is_hand=(False, True)))(images, cams)
    assert g.means.shape == (1024, 3) and aux["depth"].shape == (2, H, W)
    lo, hi = params.config.depth_min, params.config.depth_max
    assert bool(jnp.all((aux["depth"] >= lo * 0.999) & (aux["depth"] <= hi * 1.001)))  # eq. 6's range
    with pytest.raises(ValueError, match="is_hand"):
        encode(params, images, cams, is_hand=(False,))
    with pytest.raises(ValueError, match="images must be"):
        encode(params, images[0], cams)


def test_mono_only_uses_the_mono_net_per_view(params, data):
    # Stage 2's mono steps must give each global view the depth a lone global view gets.
    from gsrl_jax.encoder.model import GaussianEncoderNet

    images, cams = _obs(data, 0, np.array([0, 1]))
    net = GaussianEncoderNet(params.config)
    _, both = net.apply(params.variables, images, cams, (False, False), None, True)
    _, stereo = net.apply(params.variables, images, cams, (False, False))
    for v in range(2):
        one_cam = jax.tree.map(lambda a: a[v : v + 1], cams)
        _, alone = net.apply(params.variables, images[v : v + 1], one_cam, (False,))
        np.testing.assert_allclose(both["depth"][v], alone["depth"][0], rtol=1e-5, atol=1e-6)
    assert float(jnp.abs(both["depth"] - stereo["depth"]).max()) > 1e-4  # the stereo path differs


def test_stage2_lowers_render_loss(params, data):
    import functools

    from gsrl_jax.encoder.train import GAUSSIAN_MODULES, TrainConfig, _split, make_optimizer, make_step, stage2_loss
    from gsrl_jax.splat import RasterConfig

    # Real depth isolates stage 2 (regressor + refiner) from the untrained depth nets.
    train = TrainConfig(lr=3e-3, warmup_steps=1, real_depth=True, raster=RasterConfig(capacity=128))
    trainable, frozen = _split(params.variables, GAUSSIAN_MODULES)
    loss_fn = functools.partial(stage2_loss, config=params.config, train=train)
    steps = 30
    opt = make_optimizer(train, steps)
    step = make_step(loss_fn, opt)
    opt_state = opt.init(trainable)
    rng = np.random.default_rng(0)
    fixed = data.stage2_batch(np.random.default_rng(123), 2)
    frozen_before = jax.tree.map(np.asarray, frozen)
    first = None
    for i in range(steps):
        batch = fixed if i == 0 else data.stage2_batch(rng, 2)
        trainable, opt_state, losses, _ = step(trainable, opt_state, frozen, batch)
        if i == 0:
            first = float(losses["l_r"])
    final = float(loss_fn(trainable, frozen, fixed)[1][0]["l_r"])
    assert np.isfinite(final) and final < 0.8 * first, (first, final)
    # Stage 2 never touches the depth modules.
    jax.tree.map(np.testing.assert_array_equal, frozen_before, jax.tree.map(np.asarray, frozen))


def test_save_load_roundtrip(params, tmp_path):
    from gsrl_jax.encoder.train import load_encoder, save_encoder

    save_encoder(tmp_path / "enc", params)
    back = load_encoder(tmp_path / "enc")
    assert back.config == params.config
    jax.tree.map(np.testing.assert_array_equal, back.variables, params.variables)
    with pytest.raises(FileNotFoundError):
        load_encoder(tmp_path / "missing")


def test_cached_encoder_reports_its_psnr_curve(params, data, tmp_path):
    """A cached (or resumed) encoder gives back the whole held-out curve from its eval log: one
    entry per step (the later of a repeated step), a line cut short by a kill skipped."""
    import json

    from gsrl_jax.encoder.train import TrainConfig, save_encoder, train_encoder

    save_encoder(tmp_path / "encoder", params)
    rows = [{"stage": "eval", "step": 50, "psnr": 12.0, "ssim": 0.3},
            {"stage": "eval", "step": 100, "psnr": 14.0, "ssim": 0.4},
            {"stage": "eval", "step": 50, "psnr": 12.5, "ssim": 0.31}]
    (tmp_path / "eval_log.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows) + '{"stage": "ev')
    back, curve = train_encoder(data, params.config, TrainConfig(), tmp_path)
    assert curve == [{"step": 50, "psnr": 12.5, "ssim": 0.31}, {"step": 100, "psnr": 14.0, "ssim": 0.4}]
    jax.tree.map(np.testing.assert_array_equal, back.variables, params.variables)


def test_lpips_vgg_loads_offline():
    from gsrl_jax.encoder.metrics import lpips_vgg, psnr

    x = jax.random.uniform(jax.random.PRNGKey(0), (1, 32, 32, 3))
    y = jnp.clip(x + 0.2 * jax.random.normal(jax.random.PRNGKey(1), x.shape), 0, 1)
    same, diff = float(lpips_vgg(x, x)[0]), float(lpips_vgg(x, y)[0])
    assert abs(same) < 1e-6 and diff > 0.01
    mse = float(np.mean((np.asarray(x, np.float64) - np.asarray(y, np.float64)) ** 2))
    np.testing.assert_allclose(float(psnr(y, x)[0]), -10 * np.log10(mse), rtol=1e-4)


def test_knn_methods_inside_user_jit_vmap_grad(params, data):
    import dataclasses

    from gsrl_jax.encoder import EncoderParams

    imgs, cams = zip(*[_obs(data, s, np.array([0, 1])) for s in range(2)])
    images = jnp.stack(imgs)
    cameras = jax.tree.map(lambda *a: jnp.stack(a), *cams)

    # The decoder starts at zero (refinement = identity, blind to the graph): perturb the
    # refiner's weights so the neighbours reach the output and its gradient.
    variables = jax.tree.map(lambda a: a, params.variables)
    refiner = variables["params"]["refiner"]
    keys = iter(jax.random.split(jax.random.PRNGKey(5), len(jax.tree.leaves(refiner))))
    variables["params"]["refiner"] = jax.tree.map(
        lambda a: a + 0.1 * jax.random.normal(next(keys), a.shape, a.dtype), refiner)

    def with_method(method):  # same weights: the KNN method changes no parameter
        return EncoderParams(variables, dataclasses.replace(params.config, knn_method=method))

    def user_feature(p, im, c):
        g = encode(p, im, c)
        return jnp.sum(g.colors * g.opacities) + 10.0 * jnp.sum(g.scales)

    outs, grads = {}, {}
    for method in ("top_k", "argmin", "pixel_window", "pixel_window_exact", "auto"):
        p = with_method(method)
        outs[method] = jax.jit(jax.vmap(lambda im, c: encode(p, im, c)))(images, cameras)
        grads[method] = jax.jit(jax.vmap(jax.grad(lambda im, c: user_feature(p, im, c))))(images, cameras)
        assert bool(jnp.all(jnp.isfinite(grads[method]))) and float(jnp.abs(grads[method]).max()) > 0
    # The exact methods pick the very same neighbours: identical Gaussians and gradients.
    for method in ("argmin", "pixel_window_exact", "auto"):
        for a, b in zip(jax.tree.leaves(outs[method]), jax.tree.leaves(outs["top_k"])):
            np.testing.assert_array_equal(a, b)
        np.testing.assert_array_equal(grads[method], grads["top_k"])
    # pixel_window: an approximate graph. The untrained depth gives smooth surfaces where it
    # finds every true neighbour, so compare on the real depth of the scene. Two graph layers
    # reach ~16 * 16 Gaussians, so a 0.2% neighbour miss rate changes ~12% of the outputs.
    depths = jnp.asarray(data.depth[:2, :2])
    real = {m: jax.jit(jax.vmap(lambda im, c, d, p=with_method(m): encode(p, im, c, depths=d)))(images, cameras, depths)
            for m in ("top_k", "pixel_window", "pixel_window_exact")}
    np.testing.assert_array_equal(real["pixel_window"].means, real["top_k"].means)  # centres never move
    changed = np.mean(np.any(np.asarray(real["pixel_window"].colors != real["top_k"].colors), axis=-1))
    assert 0 < changed < 0.3
    # Exact up to float32 rounding of near-equal distances (knn._squared_distances): a few
    # rows here get the same neighbours in a swapped order, which changes sums in the last bit;
    # one wrong neighbour would move outputs by ~0.1.
    for a, b in zip(jax.tree.leaves(real["pixel_window_exact"]), jax.tree.leaves(real["top_k"])):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)
    # "auto" where the kept Gaussians form no pixel grid (2*H*W / 1000 is no integer): top_k,
    # the same graph; an explicit window method raises there instead.
    def with_n(method, n):
        return EncoderParams(variables, dataclasses.replace(params.config, knn_method=method, num_gaussians=n))

    odd = {m: jax.jit(jax.vmap(lambda im, c, p=with_n(m, 1000): encode(p, im, c)))(images, cameras)
           for m in ("auto", "top_k")}
    for a, b in zip(jax.tree.leaves(odd["auto"]), jax.tree.leaves(odd["top_k"])):
        np.testing.assert_array_equal(a, b)
    with pytest.raises(ValueError, match="pixel_window"):
        encode(with_n("pixel_window", 1000), images[0], jax.tree.map(lambda a: a[0], cameras))
    # Equal outputs cannot tell the paths apart; their programs can.
    program = lambda p: str(jax.make_jaxpr(lambda im, c: encode(p, im, c))(images[0], jax.tree.map(lambda a: a[0], cameras)))  # noqa: E731
    assert program(with_method("auto")) == program(with_method("pixel_window_exact")) != program(with_method("top_k"))
    assert program(with_n("auto", 1000)) == program(with_n("top_k", 1000))
    with pytest.raises(ValueError, match="knn_method"):
        GaussianEncoderConfig(knn_method="faiss")
    with pytest.raises(ValueError, match="knn_window"):
        GaussianEncoderConfig(knn_window=(1, 1))


def test_training_warns_when_tiles_overflow():
    """A render whose tiles hold more Gaussians than RasterConfig.capacity drops the farther ones;
    training on such renders must say so (it once left PSNR flat at ~15 without a word)."""
    import warnings

    from gsrl_jax.camera import intrinsics_from_fovy, look_at
    from gsrl_jax.encoder.train import warn_if_tiles_overflowed
    from gsrl_jax.splat import RasterConfig, render
    from gsrl_jax.types import Camera, Gaussians

    rng = np.random.default_rng(0)
    n = 300
    g = Gaussians(means=jnp.asarray(rng.normal(size=(n, 3)) * 0.3, jnp.float32),
                  quats=jnp.asarray(rng.normal(size=(n, 4)), jnp.float32),
                  scales=jnp.full((n, 3), 0.05, jnp.float32),
                  colors=jnp.asarray(rng.uniform(size=(n, 3)), jnp.float32),
                  opacities=jnp.full((n, 1), 0.5, jnp.float32))
    cam = Camera(K=jnp.asarray(intrinsics_from_fovy(50.0, 32, 32), jnp.float32),
                 world_to_cam=look_at(jnp.array([3.0, 0.0, 0.5]), jnp.zeros(3)).astype(jnp.float32),
                 height=32, width=32)
    for capacity, overflowing in ((8, True), (1024, False)):
        raster = RasterConfig(capacity=capacity)
        tiles = float(render(g, cam, jnp.zeros(3), raster).num_overflow_tiles)
        assert (tiles > 0) == overflowing, (capacity, tiles)
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            assert warn_if_tiles_overflowed("stage2", 50, tiles, raster) == overflowing
        messages = [str(w.message) for w in caught if issubclass(w.category, RuntimeWarning)]
        assert len(messages) == int(overflowing)
        if overflowing:
            assert f"capacity={capacity}" in messages[0] and "stage2 step 50" in messages[0]
