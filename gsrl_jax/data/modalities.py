"""The four observation modalities of the paper's comparison (Sec. V-A), as pure JAX transforms.

Each transform maps ONE observation dict (robomimic keys, see `robomimic_io`) to a new dict
holding the proprio keys plus exactly one modality key:

    "image"      (H, W, 3V) uint8   task cameras stacked along channels
    "points"     (N, 6)  float32    world-frame xyz + rgb in [0, 1], fused from GT depth
    "voxels"     (R, R, R, 4) float32  occupancy + rgb, points trilinearly splatted; axis order
                                     (x, y, z, channel) over the workspace box
    "gaussians"  (N, 14) float32    `Gaussians.features()` of the frozen encoder's output

They are written for a single observation; `jax.vmap` lifts them to a batch of env observations
or a dataset batch (leading axes (B,) or (B, T) via nested vmap), and they trace inside `jit`.
Shapes are static: every sampler draws a fixed N with masks, never a data-dependent count.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Any, Callable, Mapping, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from gsrl_jax.camera import unproject_depth
from gsrl_jax.data.robomimic_io import camera_keys
from gsrl_jax.sim.specs import TASK_SPECS, WorkspaceBox
from gsrl_jax.types import Camera, Gaussians

MODALITIES = ("image", "points", "voxels", "gaussians")
CROP_FILLS = ("resample", "empty", "compact")


# Each task's crop box (`TaskSpec.workspace`, where the tables it covers are measured).
WORKSPACES: dict[str, WorkspaceBox] = {task: spec.workspace for task, spec in TASK_SPECS.items()}


@dataclass(frozen=True)
class ModalityConfig:
    modality: str = "image"
    camera_names: tuple[str, ...] = TASK_SPECS["lift"].camera_names  # robomimic image PH
    proprio_keys: tuple[str, ...] = TASK_SPECS["lift"].proprio_keys
    num_points: int = 4096  # paper Table II: 2048 / 4096 / 8192; 4096 performs as well as 8192
    voxel_resolution: int = 64  # paper Sec. V-A: V in R^{64^3}
    workspace: WorkspaceBox = WORKSPACES["lift"]
    max_depth: float = 5.0  # beyond this the ray hit nothing useful (sky / far plane)
    # Keep only Gaussians whose centre lies in `workspace`, as the point-cloud baseline does.
    # The paper does not say; uncropped, a quarter of Lift's Gaussians are floor, walls and the
    # robot base, and fewer samples land on the cube (seed-1 cpu data: 10-18 of 512 within 3.5 cm).
    crop_gaussians: bool = True
    # What fills the slots of the Gaussians that the crop (or zero opacity) removes:
    #   "resample": draw num_points of the kept ones (masked_sample), repeating them when fewer
    #     are kept; each draw is random, so one state gives a different set every time;
    #   "empty": keep the encoder's own Gaussians in their fixed order and leave the removed ones
    #     as zero rows, which the policy's set encoder masks out (zero opacity): one state always
    #     gives the same set, and no Gaussian counts twice. Needs num_points equal to the
    #     encoder's Gaussian count.
    #   "compact": crop first, then choose: num_points of the kept Gaussians, by a fixed priority
    #     over the encoder's slots (`first_kept`), zero rows when fewer are kept. One state gives
    #     one set, as with "empty", but an encoder that makes more Gaussians than the policy
    #     reads spends the policy's slots on the workspace only.
    crop_fill: str = "resample"
    # Paper Table IV "real depth": the encoder places its Gaussians at the cameras' true depth
    # instead of its predicted depth (needs depth observations). An ablation, off by default.
    real_depth: bool = False

    def __post_init__(self):
        if self.modality not in MODALITIES:
            raise ValueError(f"modality must be one of {MODALITIES}, got {self.modality!r}")
        if self.num_points <= 0 or self.voxel_resolution <= 1:
            raise ValueError(f"num_points > 0 and voxel_resolution > 1 needed, got "
                             f"{self.num_points}, {self.voxel_resolution}")
        if not self.camera_names:
            raise ValueError("camera_names must name at least one camera")
        if self.crop_fill not in CROP_FILLS:
            raise ValueError(f"crop_fill must be one of {CROP_FILLS}, got {self.crop_fill!r}")


def proprio_keys_for(task: str) -> tuple[str, ...]:
    return TASK_SPECS[task].proprio_keys


def _require(obs: Mapping[str, Any], key: str) -> Any:
    if key not in obs:
        raise KeyError(f"observation lacks '{key}' (has {sorted(obs)})")
    return obs[key]


def cameras_from_obs(obs: Mapping[str, Any], camera_names: Sequence[str]) -> Camera:
    """A batched Camera (V leading) from the per-step <cam>_intrinsics / <cam>_extrinsics keys."""
    Ks, w2cs = [], []
    for cam in camera_names:
        keys = camera_keys(cam)
        Ks.append(jnp.asarray(_require(obs, keys["intrinsics"]), jnp.float32))
        w2cs.append(jnp.asarray(_require(obs, keys["extrinsics"]), jnp.float32))
    height, width = _require(obs, camera_keys(camera_names[0])["image"]).shape[-3:-1]
    return Camera(K=jnp.stack(Ks), world_to_cam=jnp.stack(w2cs), height=height, width=width)


def stack_images(obs: Mapping[str, Any], camera_names: Sequence[str]) -> jax.Array:
    """(H, W, 3V) uint8: the cameras' images concatenated along channels, in camera order."""
    images = [jnp.asarray(_require(obs, camera_keys(c)["image"])) for c in camera_names]
    return jnp.concatenate(images, axis=-1).astype(jnp.uint8)


def fused_points(obs: Mapping[str, Any], camera_names: Sequence[str], workspace: WorkspaceBox,
                 max_depth: float = 5.0) -> tuple[jax.Array, jax.Array]:
    """All cameras' pixels lifted to the world: ((V*H*W, 6) xyz+rgb, (V*H*W,) valid mask)."""
    cameras = cameras_from_obs(obs, camera_names)
    xyz, rgb, valid = [], [], []
    for i, cam in enumerate(camera_names):
        keys = camera_keys(cam)
        depth = jnp.asarray(_require(obs, keys["depth"]), jnp.float32)
        if depth.ndim == 3:  # robosuite-style (H, W, 1)
            depth = depth[..., 0]
        camera = Camera(K=cameras.K[i], world_to_cam=cameras.world_to_cam[i],
                        height=cameras.height, width=cameras.width)
        pts = unproject_depth(depth, camera).reshape(-1, 3)
        col = jnp.asarray(_require(obs, keys["image"])).reshape(-1, 3).astype(jnp.float32) / 255.0
        ok = (depth.reshape(-1) > 1e-4) & (depth.reshape(-1) < max_depth)
        xyz.append(pts)
        rgb.append(col)
        valid.append(ok)
    xyz, rgb, valid = (jnp.concatenate(a, axis=0) for a in (xyz, rgb, valid))
    inside = in_workspace(xyz, workspace)
    return jnp.concatenate([xyz, rgb], axis=-1), valid & inside & jnp.all(jnp.isfinite(xyz), -1)


def in_workspace(xyz: jax.Array, workspace: WorkspaceBox) -> jax.Array:
    """(..., 3) world points -> (...) bool: inside the box, bounds included."""
    low, high = jnp.asarray(workspace.low), jnp.asarray(workspace.high)
    return jnp.all((xyz >= low) & (xyz <= high), axis=-1)


def masked_sample(key: jax.Array, values: jax.Array, mask: jax.Array, num: int
                  ) -> tuple[jax.Array, jax.Array]:
    """Draw `num` rows of `values` uniformly among rows where `mask` holds; static shapes.

    Without replacement while enough rows are valid (random scores, valid rows ranked first,
    `lax.top_k`); when fewer than `num` are valid the valid ones repeat cyclically; with none
    valid the rows are zeros. Returns (rows (num, D), row_is_valid (num,)).
    """
    count = jnp.sum(mask)
    scores = jax.random.uniform(key, mask.shape) + mask.astype(jnp.float32)  # valid in [1, 2)
    k = min(num, mask.shape[0])
    _, order = jax.lax.top_k(scores, k)
    slot = jnp.arange(num)
    take = jnp.where(slot < count, slot, slot % jnp.maximum(count, 1))
    picked = values[order[jnp.minimum(take, k - 1)]]
    ok = count > 0
    return jnp.where(ok, picked, 0.0), jnp.broadcast_to(ok, (num,))


def point_cloud(obs: Mapping[str, Any], key: jax.Array, config: ModalityConfig) -> jax.Array:
    """(N, 6) world xyz + rgb sampled from the fused, cropped GT-depth point cloud."""
    values, mask = fused_points(obs, config.camera_names, config.workspace, config.max_depth)
    points, _ = masked_sample(key, values, mask, config.num_points)
    return points


def splat_voxels(points: jax.Array, workspace: WorkspaceBox, resolution: int = 64,
                 weights: jax.Array | None = None) -> jax.Array:
    """Trilinear splat of (N, 6) xyz+rgb points into an (R, R, R, 4) occupancy+rgb grid.

    Voxel (i, j, k) is centred at low + (idx + 0.5) * size. Each point spreads unit mass over the
    8 nearest centres with trilinear weights; occupancy = min(1, mass), colour = mass-weighted
    mean colour (zero where empty).
    """
    low = jnp.asarray(workspace.low, jnp.float32)
    size = (jnp.asarray(workspace.high, jnp.float32) - low) / resolution
    xyz, rgb = points[:, :3], points[:, 3:6]
    w_pt = jnp.ones(points.shape[0]) if weights is None else weights.astype(jnp.float32)
    g = (xyz - low) / size - 0.5  # continuous index of the voxel centres
    base = jnp.floor(g)
    frac = g - base
    base = base.astype(jnp.int32)
    mass = jnp.zeros((resolution ** 3,), jnp.float32)
    color = jnp.zeros((resolution ** 3, 3), jnp.float32)
    for corner in range(8):
        offset = jnp.array([(corner >> 2) & 1, (corner >> 1) & 1, corner & 1], jnp.int32)
        idx = base + offset
        w = jnp.prod(jnp.where(offset == 1, frac, 1.0 - frac), axis=-1) * w_pt
        inside = jnp.all((idx >= 0) & (idx < resolution), axis=-1)
        w = jnp.where(inside, w, 0.0)
        flat = jnp.ravel_multi_index(tuple(jnp.clip(idx, 0, resolution - 1).T),
                                     (resolution,) * 3, mode="clip")
        mass = mass.at[flat].add(w)
        color = color.at[flat].add(w[:, None] * rgb)
    occupancy = jnp.minimum(mass, 1.0)
    mean_color = color / jnp.maximum(mass, 1e-8)[:, None]
    grid = jnp.concatenate([occupancy[:, None], mean_color], axis=-1)
    return grid.reshape(resolution, resolution, resolution, 4)


def voxel_grid(obs: Mapping[str, Any], key: jax.Array, config: ModalityConfig) -> jax.Array:
    """(R, R, R, 4): every valid fused point splatted (no subsampling: the grid has fixed size)."""
    del key
    values, mask = fused_points(obs, config.camera_names, config.workspace, config.max_depth)
    return splat_voxels(values, config.workspace, config.voxel_resolution, weights=mask)


EncodeFn = Callable[[jax.Array, Camera], Gaussians]


@functools.lru_cache(maxsize=16)
def slot_priority(total: int) -> np.ndarray:
    """(total,) a fixed random priority in [0, 1) per slot (seed 0): `first_kept`'s order."""
    return np.random.default_rng(0).random(total).astype(np.float32)


def first_kept(values: jax.Array, mask: jax.Array, num: int) -> jax.Array:
    """(num, D): the `num` rows of `values` where `mask` holds that rank first in the fixed
    `slot_priority`, so the choice is a uniform subset of the kept rows that depends on the
    mask alone (no key). Fewer kept rows than `num` leave zero rows; static shapes."""
    if num > values.shape[0]:
        raise ValueError(f"crop_fill='compact' chooses {num} of the encoder's {values.shape[0]} "
                         f"Gaussians: num_points must not exceed that")
    scores = mask.astype(jnp.float32) + jnp.asarray(slot_priority(values.shape[0]))
    _, index = jax.lax.top_k(scores, num)
    return jnp.where(mask[index, None], values[index], 0.0)


def gaussian_features(obs: Mapping[str, Any], key: jax.Array, config: ModalityConfig,
                      encode_fn: EncodeFn) -> jax.Array:
    """(N, 14) features of N Gaussians drawn from the frozen encoder's output.

    `encode_fn(images (V, H, W, 3) float32 in [0, 1], cameras: Camera with V leading) ->
    Gaussians (M leading)` is the user's closure over frozen parameters, e.g.
    `functools.partial(gsrl_jax.encoder.model.encode, params)`; only it knows the encoder.
    With `config.real_depth` it is called with `depths=` (V, H, W) metres as well.
    Gaussians with zero opacity are treated as empty slots, and with `config.crop_gaussians`
    so are those outside the workspace box; `config.crop_fill` says what fills them; with none
    left the rows are zeros.
    """
    images = jnp.stack([jnp.asarray(_require(obs, camera_keys(c)["image"]))
                        for c in config.camera_names]).astype(jnp.float32) / 255.0
    cameras = cameras_from_obs(obs, config.camera_names)
    if config.real_depth:
        depths = jnp.stack([jnp.asarray(_require(obs, camera_keys(c)["depth"]), jnp.float32).reshape(images.shape[1:3])
                            for c in config.camera_names])
        gaussians = encode_fn(images, cameras, depths=depths)
    else:
        gaussians = encode_fn(images, cameras)
    features = gaussians.features().reshape(-1, 14)
    mask = features[:, -1] > 0.0
    if config.crop_gaussians:
        mask &= in_workspace(features[:, :3], config.workspace)
    if config.crop_fill == "empty":
        if features.shape[0] != config.num_points:
            raise ValueError(f"crop_fill='empty' keeps the encoder's {features.shape[0]} Gaussians, but "
                             f"num_points is {config.num_points}: make them equal")
        return jnp.where(mask[:, None], features, 0.0)
    if config.crop_fill == "compact":
        return first_kept(features, mask, config.num_points)
    sampled, _ = masked_sample(key, features, mask, config.num_points)
    return sampled


def make_transform(config: ModalityConfig, encode_fn: EncodeFn | None = None
                   ) -> Callable[[Mapping[str, Any], jax.Array], dict]:
    """fn(obs, key) -> {proprio keys..., config.modality: array}; vmap/jit-able."""
    if config.modality == "gaussians" and encode_fn is None:
        raise ValueError("modality 'gaussians' needs encode_fn (the frozen encoder closure)")

    def transform(obs: Mapping[str, Any], key: jax.Array) -> dict:
        out = {k: jnp.asarray(_require(obs, k), jnp.float32) for k in config.proprio_keys}
        if config.modality == "image":
            out["image"] = stack_images(obs, config.camera_names)
        elif config.modality == "points":
            out["points"] = point_cloud(obs, key, config)
        elif config.modality == "voxels":
            out["voxels"] = voxel_grid(obs, key, config)
        else:
            out["gaussians"] = gaussian_features(obs, key, config, encode_fn)
        return out

    return transform


def required_obs_keys(config: ModalityConfig) -> tuple[str, ...]:
    """The raw dataset keys a transform reads (so a sampler loads only those)."""
    keys = list(config.proprio_keys)
    for cam in config.camera_names:
        ck = camera_keys(cam)
        keys.append(ck["image"])
        if config.modality != "image":
            keys += [ck["intrinsics"], ck["extrinsics"]]
        if config.modality in ("points", "voxels") or (config.modality == "gaussians" and config.real_depth):
            keys.append(ck["depth"])
    return tuple(keys)
