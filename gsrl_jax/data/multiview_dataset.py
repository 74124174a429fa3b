"""Multi-view RGB-D data for pretraining the Gaussian encoder (paper Sec. IV-A).

States are drawn uniformly from a demo dataset's `states`; each is rendered from V views: the
task's cameras (agentview, eye-in-hand, ...) and `num_arc_views` cameras on a horizontal arc
around the workspace, jittered per state so the encoder sees varied baselines. A training
example is a target view and its two nearest source views (`nearest_source_views`).

File layout (hdf5; `load_multiview` returns the same names as numpy arrays):
    rgb           (S, V, H, W, 3) uint8, row 0 at the top
    depth         (S, V, H, W)    float32 metres along the optical axis
    K             (S, V, 3, 3)    float32 intrinsics
    world_to_cam  (S, V, 4, 4)    float32, OpenCV camera frame (gsrl_jax.types)
    is_hand       (V,)            bool, eye-in-hand cameras (they move with the arm)
    camera_names  (V,)            bytes
    source        (S, 2)          int64 (demo index, step) each state came from (where known)
    states        (S, D)          the flat simulator states rendered (robomimic `states` rows)
attrs: task, renderer, render_look (the RenderConfig look, JSON), dataset (source path).
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np

from gsrl_jax.data.robomimic_io import TASK_OF_ENV
from gsrl_jax.io_utils import atomic_path
from gsrl_jax.sim.render import RenderConfig, look_record, renderer_id
from gsrl_jax.sim.specs import is_eye_in_hand

MULTIVIEW_KEYS = ("rgb", "depth", "K", "world_to_cam", "is_hand", "camera_names")


@dataclass(frozen=True)
class MultiviewConfig:
    num_states: int = 500
    num_arc_views: int = 6
    image_size: int = 84
    # Arc around the table centre, on the side facing the robot (robosuite's agentview sits at
    # x = +0.5, z = 1.35 looking back at it); radius/height chosen to frame the tables.
    arc_center: tuple[float, float, float] = (0.0, 0.0, 0.85)
    arc_radius: float = 0.9
    arc_height: float = 0.55
    azimuth_range_deg: tuple[float, float] = (-80.0, 80.0)
    jitter_deg: float = 8.0  # per-state azimuth jitter of the arc cameras
    height_jitter: float = 0.1  # per-state height jitter (m)
    fovy_deg: float = 45.0  # robosuite cameras' fovy
    chunk: int = 8  # states per renderer call
    seed: int = 0
    # The views' look (gsrl_jax.sim.render.RenderConfig). None: build_multiview draws them as the
    # dataset's own images were drawn (observe.dataset_render_config), so that the encoder trains
    # on the look it later encodes; render_multiview draws them with the default.
    render: RenderConfig | None = None


def arc_views(key, config: MultiviewConfig):
    """(V, 4, 4) world-to-camera of jittered arc cameras looking at the arc centre."""
    import jax
    import jax.numpy as jnp

    from gsrl_jax.camera import look_at

    n = config.num_arc_views
    lo, hi = config.azimuth_range_deg
    base = jnp.linspace(lo, hi, n) if n > 1 else jnp.array([(lo + hi) / 2.0])
    k_az, k_h = jax.random.split(key)
    az = jnp.deg2rad(base + config.jitter_deg * jax.random.uniform(k_az, (n,), minval=-1, maxval=1))
    h = config.arc_height + config.height_jitter * jax.random.uniform(k_h, (n,), minval=-1, maxval=1)
    center = jnp.asarray(config.arc_center, jnp.float32)
    eyes = center + jnp.stack([config.arc_radius * jnp.cos(az), config.arc_radius * jnp.sin(az), h], -1)
    return jax.vmap(lambda e: look_at(e, center))(eyes).astype(jnp.float32)


def make_multiview_renderer(env, config: MultiviewConfig):
    """fn(flat_state, key) -> dict of (V, ...) arrays for one state; jit/vmap it."""
    import jax.numpy as jnp

    from gsrl_jax.camera import intrinsics_from_fovy
    from gsrl_jax.data.observe import render_scene
    from gsrl_jax.sim.render import camera_params, render_views
    from gsrl_jax.types import Camera

    look = config.render or RenderConfig()
    scene = render_scene(env, look)
    size = config.image_size
    task_cams = tuple(env.camera_names)
    K_arc = intrinsics_from_fovy(config.fovy_deg, size, size).astype(jnp.float32)

    def render(flat_state, key):
        state = env.state_from_flat(flat_state)
        data = state.data  # state_from_flat computes the camera poses
        cams = [camera_params(env.mj_model, data, c, size, size) for c in task_cams]
        K = jnp.concatenate([jnp.stack([c.K for c in cams]),
                             jnp.broadcast_to(K_arc, (config.num_arc_views, 3, 3))])
        w2c = jnp.concatenate([jnp.stack([c.world_to_cam for c in cams]), arc_views(key, config)])
        batch = Camera(K=K.astype(jnp.float32), world_to_cam=w2c.astype(jnp.float32),
                       height=size, width=size)
        rgb, depth, _ = render_views(scene, data, batch, look)
        return {"rgb": rgb, "depth": depth, "K": batch.K, "world_to_cam": batch.world_to_cam}

    names = task_cams + tuple(f"arc{i}" for i in range(config.num_arc_views))
    is_hand = np.array([is_eye_in_hand(n) for n in names])
    return render, names, is_hand


def select_states(dataset_path: str | os.PathLike, config: MultiviewConfig = MultiviewConfig()):
    """(task, flat states (S, D), source (S, 2) demo index and step) of the dataset states that
    `build_multiview` renders: config.num_states of them drawn without replacement by
    config.seed, in dataset order."""
    from gsrl_jax.data.robomimic_io import DatasetError, RobomimicDataset

    with RobomimicDataset(dataset_path) as ds:
        task = TASK_OF_ENV.get(ds.env_name)
        if task is None:
            raise DatasetError(f"{dataset_path}: env_name {ds.env_name!r} is not one of {sorted(TASK_OF_ENV)}")
        rng = np.random.default_rng(config.seed)
        names = ds.demo_names()
        lengths = np.array([ds.demos[n].length for n in names])
        flat_index = np.sort(rng.choice(lengths.sum(), size=min(config.num_states, lengths.sum()),
                                        replace=False))
        demo_of = np.searchsorted(np.cumsum(lengths), flat_index, side="right")
        step_of = flat_index - np.concatenate([[0], np.cumsum(lengths)[:-1]])[demo_of]
        states = np.stack([ds.read(names[d], "states", int(t)) for d, t in zip(demo_of, step_of)])
    return task, states, np.stack([demo_of, step_of], 1).astype(np.int64)


def build_multiview(dataset_path: str | os.PathLike, out: str | os.PathLike,
                    config: MultiviewConfig = MultiviewConfig(), env=None, progress: bool = True) -> dict:
    """Render config.num_states dataset states from all views into `out` (written atomically),
    with the dataset's own look unless config.render names one."""
    import dataclasses

    from gsrl_jax.data.observe import dataset_render_config

    if config.render is None:
        config = dataclasses.replace(config, render=dataset_render_config(dataset_path))
    task, states, source = select_states(dataset_path, config)
    return render_multiview(task, states, out, config, source=source, env=env, progress=progress,
                            dataset=str(dataset_path))


def render_multiview(task: str, states: np.ndarray, out: str | os.PathLike,
                     config: MultiviewConfig = MultiviewConfig(), source: np.ndarray | None = None, env=None,
                     progress: bool = True, dataset: str = "") -> dict:
    """Render flat simulator `states` (S, D) of `task` from all views into `out` (atomically).

    The file also keeps `states`, so the same renders can be made again from it alone. The arc
    cameras' jitter comes from config.seed and each state's position in `states`."""
    import jax
    import jax.numpy as jnp
    from tqdm import tqdm

    states = np.asarray(states)
    if states.ndim != 2 or len(states) == 0:
        raise ValueError(f"states must be a non-empty (S, D) array of flat simulator states, got {states.shape}")
    if source is not None and np.shape(source) != (len(states), 2):
        raise ValueError(f"source must be (S, 2) = ({len(states)}, 2), got {np.shape(source)}")
    if env is None:
        from gsrl_jax.sim.env import make_env
        env = make_env(task)
    render, cam_names, is_hand = make_multiview_renderer(env, config)
    render_batch = jax.jit(jax.vmap(render))
    S, V, H = len(states), len(cam_names), config.image_size
    key = jax.random.PRNGKey(config.seed)
    with atomic_path(out) as tmp, h5py.File(tmp, "w") as f:
        dsets = {
            "rgb": f.create_dataset("rgb", (S, V, H, H, 3), np.uint8, chunks=(1, V, H, H, 3)),
            "depth": f.create_dataset("depth", (S, V, H, H), np.float32, chunks=(1, V, H, H)),
            "K": f.create_dataset("K", (S, V, 3, 3), np.float32),
            "world_to_cam": f.create_dataset("world_to_cam", (S, V, 4, 4), np.float32),
        }
        for start in tqdm(range(0, S, config.chunk), desc=f"{task} multiview", disable=not progress):
            part = states[start:start + config.chunk]
            n = len(part)
            if n < config.chunk:
                part = np.concatenate([part, np.repeat(part[-1:], config.chunk - n, 0)])
            keys = jax.random.split(jax.random.fold_in(key, start), config.chunk)
            res = jax.device_get(render_batch(jnp.asarray(part), keys))
            for name, dset in dsets.items():
                dset[start:start + n] = np.asarray(res[name])[:n]
        f.create_dataset("is_hand", data=is_hand)
        f.create_dataset("camera_names", data=np.array(cam_names, dtype="S"))
        f.create_dataset("states", data=states)
        if source is not None:
            f.create_dataset("source", data=np.asarray(source, np.int64))
        f.attrs["task"] = task
        look = config.render or RenderConfig()
        f.attrs["renderer"] = renderer_id(look)[1]
        f.attrs["render_look"] = json.dumps(look_record(look))
        f.attrs["dataset"] = dataset
    return {"path": str(out), "states": S, "views": V, "bytes": Path(out).stat().st_size}


def load_multiview(path: str | os.PathLike) -> dict:
    """All arrays of a multi-view file as numpy (camera_names decoded to str)."""
    try:
        f = h5py.File(path, "r")
    except OSError as err:
        raise ValueError(f"{path}: cannot be opened as HDF5 (truncated or corrupt?): {err}") from None
    with f:
        missing = [k for k in MULTIVIEW_KEYS if k not in f]
        if missing:
            raise ValueError(f"{path}: multi-view file lacks {missing} (needs {MULTIVIEW_KEYS})")
        out = {k: f[k][()] for k in f.keys()}
        out["camera_names"] = np.array([n.decode() for n in out["camera_names"]])
        out.update({k: v for k, v in f.attrs.items()})
    S, V = out["rgb"].shape[:2]
    for key in ("depth", "K", "world_to_cam"):
        if out[key].shape[:2] != (S, V):
            raise ValueError(f"{path}: '{key}' has leading shape {out[key].shape[:2]}, rgb has {(S, V)}")
    return out


def save_multiview(path: str | os.PathLike, arrays: dict, **attrs) -> None:
    """Write arrays with the layout above (used for externally rendered views, e.g. robosuite)."""
    missing = [k for k in MULTIVIEW_KEYS if k not in arrays]
    if missing:
        raise ValueError(f"save_multiview needs {MULTIVIEW_KEYS}; missing {missing}")
    with atomic_path(path) as tmp, h5py.File(tmp, "w") as f:
        for key, value in arrays.items():
            value = np.asarray(value)
            if key == "camera_names":
                value = value.astype("S")
            f.create_dataset(key, data=value)
        for key, value in attrs.items():
            f.attrs[key] = value


def nearest_source_views(world_to_cam: np.ndarray, target: int, k: int = 2,
                         candidates: np.ndarray | None = None) -> np.ndarray:
    """Indices of the k views whose camera centres lie nearest the target's (target excluded).

    `world_to_cam` is (V, 4, 4) for one state; `candidates` an optional (V,) bool mask of views
    allowed as sources (e.g. ~is_hand to pair only fixed cameras).
    """
    rot, trans = world_to_cam[:, :3, :3], world_to_cam[:, :3, 3]
    centres = -np.einsum("vji,vj->vi", rot, trans)  # c = -R^T t
    dist = np.linalg.norm(centres - centres[target], axis=-1)
    allowed = np.ones(len(dist), bool) if candidates is None else np.asarray(candidates, bool).copy()
    allowed[target] = False
    if allowed.sum() < k:
        raise ValueError(f"view {target}: only {allowed.sum()} candidate source views, need {k}")
    dist = np.where(allowed, dist, np.inf)
    return np.argsort(dist, kind="stable")[:k]


def visible_from_sources(target_depth, target_K, target_world_to_cam, source_depth, source_K,
                         source_world_to_cam, rel_tol: float = 0.02, abs_tol: float = 0.01):
    """(H, W) bool: which target pixels' surfaces a source view also sees (jittable).

    Each target pixel is lifted to its surface point by the ground-truth depth, projected into
    every source (S, ...), and counts as seen where it lands inside a source image whose depth at
    that pixel agrees within max(abs_tol, rel_tol * z). The rest of the target (outside the
    sources' frusta, or occluded in them) no encoder fed those sources can know but by guessing.
    """
    import jax
    import jax.numpy as jnp

    from gsrl_jax.camera import project, unproject_depth
    from gsrl_jax.types import Camera

    h, w = target_depth.shape
    points = unproject_depth(target_depth, Camera(K=target_K, world_to_cam=target_world_to_cam,
                                                  height=h, width=w)).reshape(-1, 3)

    def seen_by(K, w2c, depth):
        sh, sw = depth.shape
        uv, z = project(points, Camera(K=K, world_to_cam=w2c, height=sh, width=sw))
        col = jnp.floor(uv[:, 0]).astype(jnp.int32)
        row = jnp.floor(uv[:, 1]).astype(jnp.int32)
        inside = (z > 0) & (col >= 0) & (col < sw) & (row >= 0) & (row < sh)
        d = depth[jnp.clip(row, 0, sh - 1), jnp.clip(col, 0, sw - 1)]
        return inside & (jnp.abs(d - z) <= jnp.maximum(abs_tol, rel_tol * z))

    seen = jax.vmap(seen_by)(source_K, source_world_to_cam, source_depth)
    return jnp.any(seen, axis=0).reshape(h, w) & jnp.isfinite(target_depth) & (target_depth > 0)
