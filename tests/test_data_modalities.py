"""Modality transforms on synthetic ray-cast scenes: points on surfaces, voxels vs a float64 splat."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gsrl_jax.camera import intrinsics_from_fovy, look_at
from gsrl_jax.data.modalities import (
    ModalityConfig,
    WorkspaceBox,
    fused_points,
    make_transform,
    masked_sample,
    splat_voxels,
)
from gsrl_jax.types import Gaussians

H, W = 24, 32
CAMS = ("agentview", "sideview")
TABLE_Z = 0.8
SPHERE_C = np.array([0.05, -0.02, 0.86])
SPHERE_R = 0.08
BOX = WorkspaceBox((-0.3, -0.3, 0.79), (0.3, 0.3, 1.2))


def raycast(K, w2c):
    """float64 depth (along the optical axis) of the table plane z = TABLE_Z and a sphere."""
    c2w = np.linalg.inv(w2c)
    v, u = np.meshgrid(np.arange(H) + 0.5, np.arange(W) + 0.5, indexing="ij")
    rays_cam = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K).T  # z = 1
    rays = rays_cam @ c2w[:3, :3].T
    origin = c2w[:3, 3]
    t_plane = np.where(rays[..., 2] < 0, (TABLE_Z - origin[2]) / rays[..., 2], np.inf)
    oc = origin - SPHERE_C
    b = rays @ oc
    a = np.sum(rays * rays, -1)
    disc = b * b - a * (oc @ oc - SPHERE_R ** 2)
    t_sphere = np.where(disc > 0, (-b - np.sqrt(np.maximum(disc, 0))) / a, np.inf)
    t = np.minimum(t_plane, t_sphere)
    return np.where(np.isfinite(t), t, 0.0)  # t is depth because rays_cam has z = 1


def synthetic_obs(shift=0.0):
    obs = {"robot0_eef_pos": np.array([0.0, 0.0, 1.0], np.float32),
           "robot0_eef_quat": np.array([1.0, 0, 0, 0], np.float32),
           "robot0_gripper_qpos": np.zeros(2, np.float32)}
    eyes = [np.array([0.8 + shift, 0.0, 1.4]), np.array([0.0, -0.9, 1.2 + shift])]
    for cam, eye in zip(CAMS, eyes):
        K = np.asarray(intrinsics_from_fovy(45.0, H, W), np.float64)
        w2c = np.asarray(look_at(jnp.asarray(eye), jnp.array([0.0, 0.0, 0.8])), np.float64)
        depth = raycast(K, w2c)
        rgb = np.zeros((H, W, 3), np.uint8)
        rgb[..., 0] = 200
        rgb[..., 1] = np.arange(W, dtype=np.uint8)[None] * 4
        obs[f"{cam}_image"] = rgb
        obs[f"{cam}_depth"] = depth.astype(np.float32)
        obs[f"{cam}_intrinsics"] = K.astype(np.float32)
        obs[f"{cam}_extrinsics"] = w2c.astype(np.float32)
    return obs


@pytest.fixture(scope="module")
def obs():
    return synthetic_obs()


def test_points_lie_on_rendered_surfaces(obs):
    values, mask = jax.jit(lambda o: fused_points(o, CAMS, BOX))(obs)
    values, mask = np.asarray(values), np.asarray(mask)
    assert mask.sum() > 0.15 * mask.size
    # float64 reference: pixel centre ray scaled by depth, then camera -> world
    ref = []
    for cam in CAMS:
        K, w2c = obs[f"{cam}_intrinsics"].astype(np.float64), obs[f"{cam}_extrinsics"].astype(np.float64)
        v, u = np.meshgrid(np.arange(H) + 0.5, np.arange(W) + 0.5, indexing="ij")
        p_cam = (np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K).T) * obs[f"{cam}_depth"][..., None]
        c2w = np.linalg.inv(w2c)
        ref.append((p_cam @ c2w[:3, :3].T + c2w[:3, 3]).reshape(-1, 3))
    ref = np.concatenate(ref)
    np.testing.assert_allclose(values[mask, :3], ref[mask], atol=1e-5)
    inside = np.all((ref >= np.array(BOX.low)) & (ref <= np.array(BOX.high)), 1)
    inside &= np.concatenate([obs[f"{c}_depth"].reshape(-1) > 0 for c in CAMS])
    assert np.sum(inside != mask) <= 2  # float32 vs float64 at the box faces
    xyz = values[mask, :3]
    on_plane = np.abs(xyz[:, 2] - TABLE_Z) < 2e-4
    on_sphere = np.abs(np.linalg.norm(xyz - SPHERE_C, axis=1) - SPHERE_R) < 2e-4
    assert np.all(on_plane | on_sphere)
    assert on_sphere.sum() > 10
    assert np.all((xyz >= np.array(BOX.low) - 1e-6) & (xyz <= np.array(BOX.high) + 1e-6))
    np.testing.assert_allclose(values[mask, 3], 200 / 255, rtol=1e-6)


def test_masked_sample_without_replacement_and_cyclic_fill():
    values = jnp.arange(20.0)[:, None]
    mask = jnp.arange(20) % 2 == 0  # 10 valid rows: the even numbers
    few, ok = masked_sample(jax.random.PRNGKey(0), values, mask, 6)
    few = np.asarray(few[:, 0])
    assert len(set(few)) == 6 and np.all(few % 2 == 0) and bool(ok.all())
    many, _ = masked_sample(jax.random.PRNGKey(1), values, mask, 25)
    many = np.asarray(many[:, 0])
    assert set(many) == set(range(0, 20, 2)) and np.all(many % 2 == 0)
    none, ok = masked_sample(jax.random.PRNGKey(2), values, jnp.zeros(20, bool), 4)
    assert not bool(ok.any()) and np.all(np.asarray(none) == 0)


def splat_reference(points, box, res):
    """Plain float64 loop over points and their 8 corners."""
    low, high = np.array(box.low), np.array(box.high)
    size = (high - low) / res
    mass = np.zeros((res,) * 3)
    color = np.zeros((res,) * 3 + (3,))
    for p in points.astype(np.float64):
        g = (p[:3] - low) / size - 0.5
        base = np.floor(g).astype(int)
        f = g - base
        for dx in (0, 1):
            for dy in (0, 1):
                for dz in (0, 1):
                    i = base + np.array([dx, dy, dz])
                    if np.any(i < 0) or np.any(i >= res):
                        continue
                    w = np.prod(np.where(np.array([dx, dy, dz]) == 1, f, 1 - f))
                    mass[tuple(i)] += w
                    color[tuple(i)] += w * p[3:6]
    occ = np.minimum(mass, 1.0)
    col = color / np.maximum(mass, 1e-8)[..., None]
    return np.concatenate([occ[..., None], col], -1)


def test_splat_matches_float64_reference():
    rng = np.random.default_rng(0)
    box = WorkspaceBox((-0.2, -0.2, 0.8), (0.2, 0.2, 1.2))
    pts = np.concatenate([rng.uniform(-0.25, 0.25, (300, 2)), rng.uniform(0.75, 1.25, (300, 1)),
                          rng.uniform(0, 1, (300, 3))], 1).astype(np.float32)
    got = np.asarray(jax.jit(lambda p: splat_voxels(p, box, 8))(pts))
    np.testing.assert_allclose(got, splat_reference(pts, box, 8), rtol=1e-4, atol=1e-5)


def test_voxel_occupancy_matches_points(obs):
    res = 32
    cfg = ModalityConfig(modality="voxels", camera_names=CAMS, voxel_resolution=res, workspace=BOX)
    grid = np.asarray(jax.jit(make_transform(cfg))(obs, jax.random.PRNGKey(0))["voxels"])
    assert grid.shape == (res, res, res, 4)
    values, mask = fused_points(obs, CAMS, BOX)
    xyz = np.asarray(values)[np.asarray(mask), :3].astype(np.float64)
    low, size = np.array(BOX.low), (np.array(BOX.high) - np.array(BOX.low)) / res
    cell = np.clip(np.floor((xyz - low) / size).astype(int), 0, res - 1)
    # every point's own voxel is occupied
    assert np.all(grid[cell[:, 0], cell[:, 1], cell[:, 2], 0] > 0)
    # every occupied voxel has a point within one cell (trilinear support is one cell wide)
    occupied = np.argwhere(grid[..., 0] > 1e-6)
    point_cells = set(map(tuple, cell))
    for idx in occupied:
        near = any((idx[0] + a, idx[1] + b, idx[2] + c) in point_cells
                   for a in (-1, 0, 1) for b in (-1, 0, 1) for c in (-1, 0, 1))
        assert near, idx
    # the table plane occupies the layer of voxels straddling z = 0.8, nothing far above the sphere
    top = int(np.floor((SPHERE_C[2] + SPHERE_R - low[2]) / size[2])) + 2
    assert grid[:, :, top:, 0].max() == 0


@pytest.mark.parametrize("modality", ["image", "points", "voxels", "gaussians"])
def test_transforms_under_vmap_and_jit(modality):
    batch = jax.tree.map(lambda *xs: np.stack(xs), synthetic_obs(0.0), synthetic_obs(0.05))

    def fake_encode(images, cameras):  # stands in for the frozen encoder: one Gaussian per pixel
        v = images.shape[0]
        n = v * H * W
        return Gaussians(means=jnp.zeros((n, 3)) + jnp.array([0.0, 0.0, 1.0]),  # inside BOX
                         quats=jnp.tile(jnp.array([1.0, 0, 0, 0]), (n, 1)),
                         scales=jnp.full((n, 3), 0.01), colors=images.reshape(n, 3),
                         opacities=jnp.linspace(0.0, 1.0, n)[:, None])

    cfg = ModalityConfig(modality=modality, camera_names=CAMS, num_points=256, voxel_resolution=16,
                         workspace=BOX)
    fn = jax.jit(jax.vmap(make_transform(cfg, fake_encode if modality == "gaussians" else None)))
    out = fn(batch, jax.random.split(jax.random.PRNGKey(0), 2))
    shape = {"image": (2, H, W, 6), "points": (2, 256, 6), "voxels": (2, 16, 16, 16, 4),
             "gaussians": (2, 256, 14)}[modality]
    assert out[modality].shape == shape
    assert out["robot0_eef_pos"].shape == (2, 3)
    if modality == "image":
        assert out["image"].dtype == jnp.uint8
        np.testing.assert_array_equal(out["image"][1, ..., 3:], batch["sideview_image"][1])
    if modality == "gaussians":
        assert float(out["gaussians"][..., -1].min()) > 0  # zero-opacity slots never drawn
    single = make_transform(cfg, fake_encode if modality == "gaussians" else None)(
        jax.tree.map(lambda x: x[0], batch), jax.random.split(jax.random.PRNGKey(0), 2)[0])
    np.testing.assert_allclose(np.asarray(single[modality], np.float32),
                               np.asarray(out[modality][0], np.float32), atol=1e-5)


LINE_N = 2 * H * W  # one Gaussian per pixel of the two cameras


def line_encode(images, cameras):
    """A stand-in encoder: LINE_N centres on a line through BOX (x from -1 to 1 m), every 7th
    with zero opacity, coloured by the images' pixels."""
    x = jnp.linspace(-1.0, 1.0, LINE_N)
    means = jnp.stack([x, jnp.zeros(LINE_N), jnp.full(LINE_N, 1.0)], -1)
    opacity = jnp.where(jnp.arange(LINE_N) % 7 == 0, 0.0, 0.5)[:, None]
    return Gaussians(means=means, quats=jnp.tile(jnp.array([1.0, 0, 0, 0]), (LINE_N, 1)),
                     scales=jnp.full((LINE_N, 3), 0.01), colors=images.reshape(LINE_N, 3), opacities=opacity)


def line_kept() -> np.ndarray:
    """(LINE_N,) which of line_encode's Gaussians the BOX crop keeps (inside, opacity > 0)."""
    x = np.linspace(-1.0, 1.0, LINE_N)
    return (x >= BOX.low[0]) & (x <= BOX.high[0]) & (np.arange(LINE_N) % 7 != 0)


@pytest.mark.parametrize("crop", [True, False])
def test_gaussians_cropped_to_workspace(crop):
    """Only Gaussians centred in the workspace box (and with opacity > 0) are drawn when cropping."""
    obs = synthetic_obs(0.0)
    cfg = ModalityConfig(modality="gaussians", camera_names=CAMS, num_points=128, workspace=BOX,
                         crop_gaussians=crop)
    out = np.asarray(jax.jit(make_transform(cfg, line_encode))(obs, jax.random.PRNGKey(3))["gaussians"])
    x = out[:, 0]
    assert np.all(out[:, -1] > 0)
    inside = (x >= BOX.low[0]) & (x <= BOX.high[0])
    if crop:
        assert inside.all()
        assert len(np.unique(x)) == 128  # drawn without replacement: 30% of 1536 are inside
    else:
        assert not inside.all()  # uniform over [-1, 1]: ~30% inside


def test_gaussians_crop_fill_empty_keeps_the_encoders_order():
    """crop_fill='empty': the encoder's Gaussians in their order, those the crop (or zero opacity)
    removes as zero rows; the same for every key; a count mismatch is refused."""
    obs = synthetic_obs(0.0)
    n = LINE_N
    cfg = ModalityConfig(modality="gaussians", camera_names=CAMS, num_points=n, workspace=BOX,
                         crop_fill="empty")
    fn = jax.jit(make_transform(cfg, line_encode))
    out = np.asarray(fn(obs, jax.random.PRNGKey(3))["gaussians"])
    np.testing.assert_array_equal(out, np.asarray(fn(obs, jax.random.PRNGKey(4))["gaussians"]))
    full = np.asarray(line_encode(jnp.zeros((2, H, W, 3)), None).features())
    kept = line_kept()
    np.testing.assert_allclose(out[kept, :3], full[kept, :3], atol=1e-6)
    assert np.all(out[~kept] == 0.0) and np.all(out[kept, -1] > 0)
    with pytest.raises(ValueError, match="num_points"):
        make_transform(ModalityConfig(modality="gaussians", camera_names=CAMS, num_points=128,
                                      workspace=BOX, crop_fill="empty"), line_encode)(obs, jax.random.PRNGKey(0))
    with pytest.raises(ValueError, match="crop_fill"):
        ModalityConfig(modality="gaussians", crop_fill="pad")


def test_gaussians_crop_fill_compact_crops_first_then_chooses():
    """crop_fill='compact': num_points of the kept Gaussians (a uniform subset, fixed by the mask
    alone), zero rows once fewer are kept; more than the encoder makes is refused."""
    obs = synthetic_obs(0.0)
    n = LINE_N
    kept = line_kept()
    full = np.asarray(line_encode(jnp.zeros((2, H, W, 3)), None).features())
    for num in (kept.sum() // 2, kept.sum() + 20):
        cfg = ModalityConfig(modality="gaussians", camera_names=CAMS, num_points=int(num), workspace=BOX,
                             crop_fill="compact")
        fn = jax.jit(make_transform(cfg, line_encode))
        out = np.asarray(fn(obs, jax.random.PRNGKey(3))["gaussians"])
        np.testing.assert_array_equal(out, np.asarray(fn(obs, jax.random.PRNGKey(4))["gaussians"]))
        live = out[:, -1] > 0
        assert live.sum() == min(num, kept.sum())  # every slot used while enough are kept
        assert np.all(out[~live] == 0.0)
        rows = {tuple(r) for r in np.round(full[kept, :3], 5)}  # centres: the colours come from obs
        assert all(tuple(r) in rows for r in np.round(out[live, :3], 5))  # only kept ones, none twice
        assert len({tuple(r) for r in np.round(out[live, :3], 5)}) == live.sum()
    half = out[:kept.sum() // 2]
    assert half[:, 0].min() < BOX.low[0] + 0.1 * (BOX.high[0] - BOX.low[0])  # spread over the box,
    assert half[:, 0].max() > BOX.high[0] - 0.1 * (BOX.high[0] - BOX.low[0])  # not its first rows
    with pytest.raises(ValueError, match="num_points must not exceed"):
        make_transform(ModalityConfig(modality="gaussians", camera_names=CAMS, num_points=n + 1,
                                      workspace=BOX, crop_fill="compact"), line_encode)(obs, jax.random.PRNGKey(0))
