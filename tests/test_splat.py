"""gsrl_jax.splat against a plain float64 dense reference, finite differences, and batching.

The reference below is written independently of the package: every Gaussian against every
pixel, sorted by depth, composited one Gaussian at a time with the Inria early stop.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gsrl_jax.camera import intrinsics_from_fovy, look_at
from gsrl_jax.splat import RasterConfig, render
from gsrl_jax.types import Camera, Gaussians

H, W = 40, 48  # not multiples of 16: exercises the padded edge tiles
BG = np.array([0.2, 0.4, 0.6])


def random_scene(rng: np.random.Generator, n: int) -> dict[str, np.ndarray]:
    """Gaussians around the origin, a few behind the camera or off screen."""
    means = rng.normal(size=(n, 3)) * 0.6
    means[: n // 10] += np.array([6.0, 0.0, 0.0])  # behind the camera at x = 3
    means[n // 10 : n // 5] += np.array([0.0, 4.0, 0.0])  # off to the side
    return dict(
        means=means,
        quats=rng.normal(size=(n, 4)),
        scales=np.exp(rng.normal(size=(n, 3)) * 0.5 - 2.7),
        colors=rng.uniform(size=(n, 3)),
        opacities=rng.uniform(0.05, 1.0, size=(n, 1)),
    )


def camera_params(eye=(3.0, 0.4, 0.8)) -> dict[str, np.ndarray]:
    k = np.asarray(intrinsics_from_fovy(50.0, H, W), np.float64)
    k[0, 2] += 1.7  # off-centre principal point
    w2c = np.asarray(look_at(jnp.array(eye), jnp.zeros(3)), np.float64)
    return dict(K=k, world_to_cam=w2c)


def to_jax(scene, cam, dtype):
    g = Gaussians(**{k: jnp.asarray(v, dtype) for k, v in scene.items()})
    c = Camera(K=jnp.asarray(cam["K"], dtype), world_to_cam=jnp.asarray(cam["world_to_cam"], dtype),
               height=H, width=W)
    return g, c


def reference_render(scene, cam, bg, height=H, width=W):
    """Dense float64 rasterizer: (rgb, depth normalised by alpha, alpha)."""
    q = scene["quats"] / np.linalg.norm(scene["quats"], axis=-1, keepdims=True)
    w, x, y, z = q.T
    rot = np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )
    cov = np.einsum("nij,nj,nkj->nik", rot, scene["scales"] ** 2, rot)
    r_w, t_w = cam["world_to_cam"][:3, :3], cam["world_to_cam"][:3, 3]
    p = scene["means"] @ r_w.T + t_w
    k = cam["K"]
    fx, fy, cx, cy = k[0, 0], k[1, 1], k[0, 2], k[1, 2]
    tanx, tany = width / (2 * fx), height / (2 * fy)
    zz = p[:, 2]
    txz = np.clip(p[:, 0] / zz, -(cx / fx + 0.3 * tanx), (width - cx) / fx + 0.3 * tanx)
    tyz = np.clip(p[:, 1] / zz, -(cy / fy + 0.3 * tany), (height - cy) / fy + 0.3 * tany)
    n = len(zz)
    jac = np.zeros((n, 2, 3))
    jac[:, 0, 0] = fx / zz
    jac[:, 0, 2] = -fx * txz / zz
    jac[:, 1, 1] = fy / zz
    jac[:, 1, 2] = -fy * tyz / zz
    tj = jac @ r_w
    cov2 = tj @ cov @ np.swapaxes(tj, 1, 2) + 0.3 * np.eye(2)
    inv = np.linalg.inv(cov2)
    uv = np.stack([fx * p[:, 0] / zz + cx, fy * p[:, 1] / zz + cy], -1)
    vv, uu = np.meshgrid(np.arange(height) + 0.5, np.arange(width) + 0.5, indexing="ij")
    pix = np.stack([uu, vv], -1).reshape(-1, 2)
    rgb = np.zeros((len(pix), 3))
    dsum = np.zeros(len(pix))
    trans = np.ones(len(pix))
    done = np.zeros(len(pix), bool)
    for i in np.argsort(zz):
        if zz[i] <= 0.01:
            continue
        d = uv[i] - pix
        sigma = 0.5 * np.einsum("pi,ij,pj->p", d, inv[i], d)
        alpha = np.minimum(0.99, scene["opacities"][i, 0] * np.exp(-sigma))
        use = (sigma >= 0) & (alpha >= 1 / 255) & ~done
        new_t = trans * (1 - alpha)
        stop = use & (new_t < 1e-4)
        done |= stop
        use &= ~stop
        wgt = np.where(use, alpha * trans, 0.0)
        rgb += wgt[:, None] * scene["colors"][i]
        dsum += wgt * zz[i]
        trans = np.where(use, new_t, trans)
    alpha_img = 1 - trans
    rgb += trans[:, None] * bg
    depth = np.where(alpha_img > 1e-6, dsum / np.maximum(alpha_img, 1e-300), 0.0)
    shape = (height, width)
    return rgb.reshape(shape + (3,)), depth.reshape(shape), alpha_img.reshape(shape)


def rel_err(a, b):
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return np.max(np.abs(a - b)) / max(np.max(np.abs(b)), 1e-12)


VARIANTS = [
    RasterConfig(compositor=c, selection=s, capacity=256)
    for c in ("cumsum", "scan", "custom_vjp")
    for s in ("sort", "top_k")
]


@pytest.fixture(scope="module")
def scene64():
    return random_scene(np.random.default_rng(0), 64), camera_params()


@pytest.mark.parametrize("cfg", VARIANTS, ids=lambda c: f"{c.compositor}-{c.selection}")
def test_matches_dense_reference_float64(scene64, cfg):
    scene, cam = scene64
    ref = reference_render(scene, cam, BG)
    assert ref[2].max() > 0.5 and (ref[2] < 0.01).mean() > 0.05  # scene is neither empty nor full
    with jax.enable_x64(True):
        g, c = to_jax(scene, cam, jnp.float64)
        out = jax.jit(render, static_argnums=3)(g, c, jnp.asarray(BG), cfg)
        assert out.rgb.dtype == jnp.float64
        assert int(out.num_overflow_tiles) == 0
        for got, want in zip((out.rgb, out.depth, out.alpha), ref):
            assert rel_err(got, want) <= 1e-4
        np.testing.assert_allclose(out.depth_raw, ref[1] * ref[2], atol=1e-9)


def test_matches_dense_reference_float32(scene64):
    scene, cam = scene64
    ref = reference_render(scene, cam, BG)
    g, c = to_jax(scene, cam, jnp.float32)
    out = jax.jit(render)(g, c, jnp.asarray(BG, jnp.float32))
    assert out.rgb.dtype == jnp.float32
    # float32 rounding can flip the 1/255 and 1e-4 thresholds at a few pixels
    for got, want in zip((out.rgb, out.depth, out.alpha), ref):
        assert np.median(np.abs(np.asarray(got) - want)) <= 1e-5
        assert rel_err(got, want) <= 1e-2


# ---------------------------------------------------------------- gradients (float64)

GRAD_FIELDS = ("means", "quats", "scales", "colors", "opacities")


def _loss_fn(cfg, weights):
    w_rgb, w_depth, w_alpha = weights

    def loss(g, c):
        out = render(g, c, jnp.asarray(BG), cfg)
        return (
            jnp.sum(out.rgb * w_rgb) + jnp.sum(out.depth * w_depth) + jnp.sum(out.alpha * w_alpha)
        )

    return loss


@pytest.mark.parametrize("compositor", ["cumsum", "scan", "custom_vjp"])
def test_gradients_match_central_differences(compositor):
    rng = np.random.default_rng(1)
    scene = random_scene(rng, 24)
    scene["opacities"] = rng.uniform(0.3, 0.95, size=(24, 1))
    cam = camera_params()
    cfg = RasterConfig(compositor=compositor, capacity=64)
    with jax.enable_x64(True):
        weights = tuple(jnp.asarray(rng.normal(size=s)) for s in ((H, W, 3), (H, W), (H, W)))
        loss = jax.jit(_loss_fn(cfg, weights))
        g, c = to_jax(scene, cam, jnp.float64)
        grads_g, grads_c = jax.jit(jax.grad(_loss_fn(cfg, weights), argnums=(0, 1)))(g, c)
        eps = 1e-6
        checks = [(f, getattr(g, f).shape) for f in GRAD_FIELDS] + [("translation", (3,))]
        for field, shape in checks:
            direction = rng.normal(size=shape)
            if field == "translation":
                d4 = np.zeros((4, 4))
                d4[:3, 3] = direction
                plus = dataclasses.replace(c, world_to_cam=c.world_to_cam + eps * d4)
                minus = dataclasses.replace(c, world_to_cam=c.world_to_cam - eps * d4)
                fd = (loss(g, plus) - loss(g, minus)) / (2 * eps)
                analytic = np.sum(np.asarray(grads_c.world_to_cam) * d4)
            else:
                plus = g.replace(**{field: getattr(g, field) + eps * direction})
                minus = g.replace(**{field: getattr(g, field) - eps * direction})
                fd = (loss(plus, c) - loss(minus, c)) / (2 * eps)
                analytic = np.sum(np.asarray(getattr(grads_g, field)) * direction)
            assert abs(analytic) > 1e-3, field  # the loss depends on this field
            assert abs(fd - analytic) <= 1e-5 * max(1.0, abs(analytic)), (field, fd, analytic)


def test_gradient_wrt_camera_rotation_and_background():
    rng = np.random.default_rng(2)
    scene = random_scene(rng, 24)
    cam = camera_params()
    with jax.enable_x64(True):
        weights = tuple(jnp.asarray(rng.normal(size=s)) for s in ((H, W, 3), (H, W), (H, W)))

        def loss(w2c, bg):
            g, c = to_jax(scene, cam, jnp.float64)
            out = render(g, dataclasses.replace(c, world_to_cam=w2c), bg)
            return jnp.sum(out.rgb * weights[0]) + jnp.sum(out.depth * weights[1])

        w2c, bg = jnp.asarray(cam["world_to_cam"]), jnp.asarray(BG)
        g_w2c, g_bg = jax.jit(jax.grad(loss, argnums=(0, 1)))(w2c, bg)
        f = jax.jit(loss)
        eps = 1e-6
        d = np.zeros((4, 4))
        d[:3, :3] = rng.normal(size=(3, 3))
        fd = (f(w2c + eps * d, bg) - f(w2c - eps * d, bg)) / (2 * eps)
        np.testing.assert_allclose(np.sum(np.asarray(g_w2c) * d), fd, rtol=1e-5)
        db = rng.normal(size=3)
        fd = (f(w2c, bg + eps * db) - f(w2c, bg - eps * db)) / (2 * eps)
        np.testing.assert_allclose(np.sum(np.asarray(g_bg) * db), fd, rtol=1e-5)
