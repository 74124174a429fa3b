"""gsrl_jax.splat against a plain float64 dense reference, finite differences, and batching.

The reference below is written independently of the package: every Gaussian against every
pixel, sorted by depth, composited one Gaussian at a time with the Inria early stop.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gsrl_jax.camera import intrinsics_from_fovy, look_at
from gsrl_jax.splat import RasterConfig, render
from gsrl_jax.types import Camera, Gaussians

H, W = 40, 48  # not multiples of 16: exercises the padded edge tiles
BG = np.array([0.2, 0.4, 0.6])


def camera_params(eye=(3.0, 0.4, 0.8)) -> dict[str, np.ndarray]:
    k = np.array(intrinsics_from_fovy(50.0, H, W), np.float64)
    k[0, 2] += 1.7  # off-centre principal point
    w2c = np.array(look_at(jnp.array(eye), jnp.zeros(3)), np.float64)
    return dict(K=k, world_to_cam=w2c)


def random_scene(rng: np.random.Generator, n: int, cam=None) -> dict[str, np.ndarray]:
    """Gaussians around the origin, some behind the camera or off screen; the last 5 are placed
    in the camera frame to exercise the 0.99 alpha clamp and the transmittance stop (4 opaque
    ones stacked in depth) and the Jacobian clamp (a wide one centred outside the view)."""
    cam = camera_params() if cam is None else cam
    means = rng.normal(size=(n, 3)) * 0.6
    means[: n // 10] += np.array([6.0, 0.0, 0.0])  # behind the camera at x = 3
    means[n // 10 : n // 5] += np.array([0.0, 4.0, 0.0])  # off to the side
    scales = np.exp(rng.normal(size=(n, 3)) * 0.5 - 2.7)
    opacities = rng.uniform(0.05, 1.0, size=(n, 1))
    k, w2c = cam["K"], cam["world_to_cam"]
    p_cam = np.array(
        [[0.1, 0.05, 2.6], [0.12, 0.04, 2.8], [0.08, 0.07, 3.0], [0.11, 0.06, 3.2], [2.4, 0.3, 2.0]]
    )
    p_cam[:, :2] *= p_cam[:, 2:] * (W / (2 * k[0, 0]))  # the last at x/z = 2.4 tan(fov_x/2)
    means[-5:] = (p_cam - w2c[:3, 3]) @ w2c[:3, :3]
    scales[-5:] = [[0.12, 0.12, 0.05]] * 4 + [[0.7, 0.3, 0.3]]
    opacities[-5:] = [[0.999], [0.995], [1.0], [0.999], [0.6]]
    return dict(
        means=means,
        quats=rng.normal(size=(n, 4)),
        scales=scales,
        colors=rng.uniform(size=(n, 3)),
        opacities=opacities,
    )


def to_jax(scene, cam, dtype):
    g = Gaussians(**{k: jnp.asarray(v, dtype) for k, v in scene.items()})
    c = Camera(K=jnp.asarray(cam["K"], dtype), world_to_cam=jnp.asarray(cam["world_to_cam"], dtype),
               height=H, width=W)
    return g, c


def reference_render(scene, cam, bg, height=H, width=W, eps2d=0.3, antialiased=False):
    """Dense float64 rasterizer: (rgb, depth normalised by alpha, alpha). With `antialiased`,
    each opacity is scaled by sqrt(det S / det(S + eps2d I)) (Mip-Splatting's 2D filter, gsplat's
    "antialiased" mode), 0 for a splat with det S <= 0."""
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
    cov2_raw = tj @ cov @ np.swapaxes(tj, 1, 2)
    cov2 = cov2_raw + eps2d * np.eye(2)
    inv = np.linalg.inv(cov2)
    opacities = scene["opacities"][:, 0]
    if antialiased:
        ratio = np.maximum(np.linalg.det(cov2_raw), 0.0) / np.linalg.det(cov2)
        opacities = opacities * np.sqrt(ratio)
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
        alpha = np.minimum(0.99, opacities[i] * np.exp(-sigma))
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


# Selection only changes which slots are filled, so it is crossed with one compositor.
VARIANTS = [
    RasterConfig(compositor="cumsum"),
    RasterConfig(compositor="scan"),
    RasterConfig(compositor="custom_vjp"),
    RasterConfig(compositor="chunked", chunk=8, selection="sort"),  # several chunks
    RasterConfig(compositor="chunked", chunk=8, selection="top_k"),
]


@pytest.fixture(scope="module")
def scene64():
    return random_scene(np.random.default_rng(0), 64), camera_params()


@pytest.mark.parametrize(
    "cfg", VARIANTS, ids=lambda c: f"{c.compositor}-{c.chunk}-{c.selection}"
)
def test_matches_dense_reference_float64(scene64, cfg):
    scene, cam = scene64
    ref = reference_render(scene, cam, BG)
    assert ref[2].max() > 0.5 and (ref[2] < 0.01).mean() > 0.05  # scene is neither empty nor full
    assert_render_matches_float64(scene, cam, cfg, ref)


def assert_render_matches_float64(scene, cam, cfg: RasterConfig, ref) -> None:
    """`render` in float64 under `cfg` equals the dense reference's (rgb, depth, alpha)."""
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
    k = camera_params()["K"]

    def loss(g, w2c, bg):
        cam = Camera(K=jnp.asarray(k), world_to_cam=w2c, height=H, width=W)
        out = render(g, cam, bg, cfg)
        return (
            jnp.sum(out.rgb * w_rgb) + jnp.sum(out.depth * w_depth) + jnp.sum(out.alpha * w_alpha)
        )

    return loss


@pytest.fixture(scope="module")
def fd_problem():
    """A float64 scene, a random scalar loss of all outputs, and its central differences along
    one random direction per input (the forward is shared by every compositor)."""
    return central_difference_problem(1, RasterConfig(compositor="cumsum", capacity=64),
                                      GRAD_FIELDS + ("translation", "rotation", "background"))


def central_difference_problem(seed: int, cfg: RasterConfig, fields):
    """(weights, (gaussians, world_to_cam, background), directions, central differences): a
    float64 scene of 24 Gaussians and a random scalar loss of rgb, depth and alpha rendered under
    `cfg`, differenced along one random direction per field (a Gaussian field, "translation",
    "rotation" or "background")."""
    rng = np.random.default_rng(seed)
    scene = random_scene(rng, 24)
    scene["opacities"] = rng.uniform(0.3, 0.95, size=(24, 1))
    cam = camera_params()
    with jax.enable_x64(True):
        weights = tuple(jnp.asarray(rng.normal(size=s)) for s in ((H, W, 3), (H, W), (H, W)))
        g, c = to_jax(scene, cam, jnp.float64)
        args = (g, c.world_to_cam, jnp.asarray(BG))
        loss = jax.jit(_loss_fn(cfg, weights))
        eps = 1e-6
        directions, fds = {}, {}
        for field in fields:
            if field in GRAD_FIELDS:
                d = rng.normal(size=getattr(g, field).shape)
                step = lambda e, d=d, field=field: (  # noqa: E731
                    g.replace(**{field: getattr(g, field) + e * d}), args[1], args[2]
                )
            elif field == "background":
                d = rng.normal(size=3)
                step = lambda e, d=d: (g, args[1], args[2] + e * d)  # noqa: E731
            else:
                d = np.zeros((4, 4))
                if field == "translation":
                    d[:3, 3] = rng.normal(size=3)
                else:
                    d[:3, :3] = rng.normal(size=(3, 3))
                step = lambda e, d=d: (g, args[1] + e * d, args[2])  # noqa: E731
            directions[field] = d
            fds[field] = float(loss(*step(eps)) - loss(*step(-eps))) / (2 * eps)
    return weights, args, directions, fds


def assert_gradients_match(problem, cfg: RasterConfig) -> None:
    """`cfg`'s float64 gradients agree with `problem`'s central differences, field by field."""
    weights, args, directions, fds = problem
    with jax.enable_x64(True):
        grads = jax.jit(jax.grad(_loss_fn(cfg, weights), argnums=(0, 1, 2)))(*args)
    g_gauss, g_w2c, g_bg = (jax.tree.map(np.asarray, x) for x in grads)
    for field, d in directions.items():
        if field in GRAD_FIELDS:
            grad = getattr(g_gauss, field)
        else:
            grad = g_bg if field == "background" else g_w2c
        analytic = float(np.sum(grad * d))
        assert np.all(np.isfinite(grad)), field
        assert abs(analytic) > 1e-3, field  # the loss really depends on this input
        assert abs(fds[field] - analytic) <= 1e-5 * max(1.0, abs(analytic)), (
            field, fds[field], analytic
        )


@pytest.mark.parametrize("compositor", ["cumsum", "scan", "custom_vjp", "chunked"])
def test_gradients_match_central_differences(fd_problem, compositor):
    assert_gradients_match(fd_problem, RasterConfig(compositor=compositor, capacity=64, chunk=8))
