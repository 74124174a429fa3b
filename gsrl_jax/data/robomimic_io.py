"""robomimic-format hdf5 datasets: writer, validating reader.

Layout (robomimic `scripts/dataset_states_to_obs.py`, `utils/file_utils.py`):

    data                       attrs: total (int, transitions over all demos),
                                      env_args (JSON: env_name, type, env_kwargs)
    data/demo_<i>              attrs: num_samples (int), model_file (MJCF xml string)
        states      (T, S)     flattened sim state [time, qpos, qvel] per step
        actions     (T, A)     in [-1, 1]
        rewards     (T,)       r(s') after each action
        dones       (T,)       done_mode 2: 1 at s' success and at the last step
        obs/<key>   (T, ...)   observation before the action
        next_obs/<key> (T, ...)
    mask/<filter>              1-D array of demo names as bytes (train, valid)

Observation keys written by this package (all optional for a reader):
    robot0_eef_pos (T, 3), robot0_eef_quat (T, 4), robot0_gripper_qpos (T, 2)  (robot1_* too
        on Transport), object (T, D)  -- robosuite's own low-dim keys;
    <camera>_image (T, H, W, 3) uint8, <camera>_depth (T, H, W) float32 metres along the
        optical axis;
    <camera>_intrinsics (T, 3, 3) float32 K, <camera>_extrinsics (T, 4, 4) float32
        world-to-camera in the OpenCV convention of `gsrl_jax.types`.

robomimic stores robosuite depth as (T, H, W, 1) normalized; real files may hold that shape, so the
reader accepts a trailing singleton channel on depth.
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator, Mapping, Sequence

import h5py
import numpy as np

from gsrl_jax.io_utils import atomic_path

# robomimic's EnvType.ROBOSUITE_TYPE (robomimic/envs/env_base.py).
ROBOSUITE_ENV_TYPE = 1
REQUIRED_DEMO_DATASETS = ("actions",)
PER_STEP_DATASETS = ("states", "actions", "rewards", "dones")


class DatasetError(ValueError):
    """A robomimic file that is unreadable, truncated or not in the expected layout."""


def demo_sort_key(name: str) -> tuple[int, str]:
    # robomimic orders demos by their integer suffix (demo_2 before demo_10).
    suffix = name.rsplit("_", 1)[-1]
    return (int(suffix), name) if suffix.isdigit() else (1 << 62, name)


def camera_keys(camera: str) -> dict[str, str]:
    """The observation keys this package stores for one camera."""
    return {
        "image": f"{camera}_image",
        "depth": f"{camera}_depth",
        "intrinsics": f"{camera}_intrinsics",
        "extrinsics": f"{camera}_extrinsics",
    }


def make_env_args(env_name: str, env_kwargs: Mapping[str, Any], **extra: Any) -> dict:
    """robomimic's serialized env metadata (EnvRobosuite.serialize)."""
    return {"env_name": env_name, "type": ROBOSUITE_ENV_TYPE, "env_kwargs": dict(env_kwargs), **extra}


# ---------------------------------------------------------------------------------------------
# Writing


def dones_mode_2(success: np.ndarray) -> np.ndarray:
    """robomimic done_mode 2: done where s' is a success state, and at the last step."""
    dones = np.asarray(success, dtype=bool).copy()
    if dones.size:
        dones[-1] = True
    return dones.astype(np.int64)


def _check_demo(name: str, demo: Mapping[str, Any]) -> int:
    for key in REQUIRED_DEMO_DATASETS + ("states", "rewards", "dones"):
        if key not in demo:
            raise DatasetError(f"{name}: missing '{key}' (a demo needs {PER_STEP_DATASETS})")
    length = int(np.shape(demo["actions"])[0])
    for key in PER_STEP_DATASETS:
        if np.shape(demo[key])[0] != length:
            raise DatasetError(
                f"{name}: '{key}' has {np.shape(demo[key])[0]} steps, 'actions' has {length}"
            )
    actions = np.asarray(demo["actions"])
    if actions.size and (np.abs(actions).max() > 1.0 + 1e-6 or not np.isfinite(actions).all()):
        raise DatasetError(f"{name}: 'actions' must be finite and in [-1, 1], max |a| = "
                           f"{np.abs(actions).max():.4g}")
    for group in ("obs", "next_obs"):
        for key, value in demo.get(group, {}).items():
            if np.shape(value)[0] != length:
                raise DatasetError(
                    f"{name}: '{group}/{key}' has {np.shape(value)[0]} steps, 'actions' has {length}"
                )
    return length


class DatasetWriter:
    """Streams demos into a robomimic hdf5 file that appears under its final name only when closed.

    with DatasetWriter(path, env_args) as w:
        w.add_demo(demo)   # demo: states, actions, rewards, dones, obs{}, next_obs{}, model_file
    """

    def __init__(self, path: str | os.PathLike, env_args: Mapping[str, Any], *,
                 valid_fraction: float = 0.1, compression: str | None = None,
                 attrs: Mapping[str, Any] | None = None,
                 masks: Mapping[str, Sequence[str]] | None = None):
        if "env_name" not in env_args:
            raise DatasetError(f"env_args needs 'env_name', got keys {sorted(env_args)}")
        if not 0.0 <= valid_fraction < 1.0:
            raise ValueError(f"valid_fraction must be in [0, 1), got {valid_fraction}")
        self.path = Path(path)
        self.env_args = dict(env_args)
        self.valid_fraction = valid_fraction
        self.compression = compression
        self.attrs = dict(attrs or {})
        self.masks = None if masks is None else {k: list(v) for k, v in masks.items()}
        self._names: list[str] = []
        self._total = 0

    def __enter__(self) -> "DatasetWriter":
        self._atomic = atomic_path(self.path)
        tmp = self._atomic.__enter__()
        self._file = h5py.File(tmp, "w")
        self._data = self._file.create_group("data")
        return self

    def add_demo(self, demo: Mapping[str, Any], name: str | None = None) -> str:
        name = name or f"demo_{len(self._names)}"
        if name in self._names:
            raise DatasetError(f"{self.path}: demo name {name!r} written twice")
        length = _check_demo(name, demo)
        grp = self._data.create_group(name)
        for key in PER_STEP_DATASETS:
            grp.create_dataset(key, data=np.asarray(demo[key]))
        for group in ("obs", "next_obs"):
            for key, value in demo.get(group, {}).items():
                value = np.asarray(value)
                big = value.ndim >= 3  # images and depth maps: chunk per step, compress if asked
                grp.create_dataset(
                    f"{group}/{key}", data=value,
                    chunks=(1,) + value.shape[1:] if big and length else None,
                    compression=self.compression if big else None,
                )
        grp.attrs["num_samples"] = length
        grp.attrs["model_file"] = demo.get("model_file", "")
        for key, value in demo.get("attrs", {}).items():
            grp.attrs[key] = value
        self._names.append(name)
        self._total += length
        return name

    def __exit__(self, exc_type, exc, tb) -> bool:
        try:
            if exc_type is None:
                self._data.attrs["total"] = self._total
                self._data.attrs["env_args"] = json.dumps(self.env_args, indent=4)
                for key, value in self.attrs.items():
                    self._data.attrs[key] = value
                masks = self.masks
                if masks is None:
                    num_valid = int(round(self.valid_fraction * len(self._names)))
                    # robomimic splits with a shuffled permutation; a fixed tail keeps resumed
                    # runs reproducible, and the demos are i.i.d. anyway.
                    masks = {"train": self._names[: len(self._names) - num_valid],
                             "valid": self._names[len(self._names) - num_valid:]}
                for key, names in masks.items():
                    unknown = [n for n in names if n not in self._names]
                    if unknown:
                        raise DatasetError(f"{self.path}: mask/{key} names unwritten demos {unknown[:5]}")
                    self._file.create_dataset(f"mask/{key}", data=np.array(names, dtype="S"))
        finally:
            self._file.close()
        return self._atomic.__exit__(exc_type, exc, tb)


def write_dataset(path: str | os.PathLike, demos: Sequence[Mapping[str, Any]],
                  env_args: Mapping[str, Any], **kwargs) -> Path:
    with DatasetWriter(path, env_args, **kwargs) as writer:
        for demo in demos:
            writer.add_demo(demo)
    return Path(path)


# ---------------------------------------------------------------------------------------------
# Reading


@dataclass(frozen=True)
class DemoInfo:
    name: str
    length: int
    obs_keys: tuple[str, ...]
    next_obs_keys: tuple[str, ...]
    shapes: Mapping[str, tuple[int, ...]] = field(default_factory=dict)  # "obs/<k>" -> shape


class RobomimicDataset:
    """A validated, lazily read robomimic hdf5 file.

    Opening checks the whole layout from metadata only (no bulk reads): every failure names the
    demo and the key. Data are read per demo and per key, so memory stays bounded.
    """

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)
        if not self.path.exists():
            raise DatasetError(f"{self.path}: no such file")
        try:
            self._file = h5py.File(self.path, "r")
        except OSError as err:
            raise DatasetError(
                f"{self.path}: cannot be opened as HDF5 (truncated or corrupt file?): {err}"
            ) from None
        try:
            self._validate()
        except Exception:
            self._file.close()
            raise

    # -- validation ------------------------------------------------------------------------
    def _validate(self) -> None:
        f = self._file
        if "data" not in f:
            raise DatasetError(f"{self.path}: no 'data' group (top level holds {sorted(f.keys())})")
        data = f["data"]
        raw_args = data.attrs.get("env_args")
        if raw_args is None:
            raise DatasetError(f"{self.path}: 'data' has no 'env_args' attribute")
        try:
            self.env_args = json.loads(raw_args)
        except (TypeError, json.JSONDecodeError) as err:
            raise DatasetError(f"{self.path}: data.attrs['env_args'] is not JSON: {err}") from None
        if "env_name" not in self.env_args:
            raise DatasetError(f"{self.path}: env_args lacks 'env_name' (keys {sorted(self.env_args)})")
        names = sorted((k for k in data.keys() if k.startswith("demo")), key=demo_sort_key)
        if not names:
            raise DatasetError(f"{self.path}: 'data' holds no demo_* groups")
        self.demos: dict[str, DemoInfo] = {}
        total = 0
        for name in names:
            info = self._validate_demo(name, data[name])
            self.demos[name] = info
            total += info.length
        if "total" in data.attrs and int(data.attrs["total"]) != total:
            raise DatasetError(
                f"{self.path}: data.attrs['total'] = {int(data.attrs['total'])} but the demos hold "
                f"{total} transitions"
            )
        self.masks: dict[str, list[str]] = {}
        if "mask" in f:
            for key in f["mask"].keys():
                members = [m.decode() if isinstance(m, bytes) else str(m) for m in f["mask"][key][:]]
                unknown = [m for m in members if m not in self.demos]
                if unknown:
                    raise DatasetError(f"{self.path}: mask/{key} names unknown demos {unknown[:5]}")
                self.masks[key] = members

    def _validate_demo(self, name: str, grp: h5py.Group) -> DemoInfo:
        where = f"{self.path}: data/{name}"
        if not isinstance(grp, h5py.Group):
            raise DatasetError(f"{where}: is not a group")
        if "actions" not in grp:
            raise DatasetError(f"{where}: missing 'actions' (holds {sorted(grp.keys())})")
        actions = grp["actions"]
        if actions.ndim != 2:
            raise DatasetError(f"{where}/actions: expected shape (T, A), got {actions.shape}")
        length = actions.shape[0]
        num_samples = grp.attrs.get("num_samples")
        if num_samples is not None and int(num_samples) != length:
            raise DatasetError(
                f"{where}: attrs num_samples = {int(num_samples)} but 'actions' has {length} steps"
            )
        shapes: dict[str, tuple[int, ...]] = {"actions": actions.shape}
        for key in ("states", "rewards", "dones"):
            if key in grp:
                shapes[key] = grp[key].shape
        groups: dict[str, tuple[str, ...]] = {}
        for group in ("obs", "next_obs"):
            keys = tuple(sorted(grp[group].keys())) if group in grp else ()
            groups[group] = keys
            for key in keys:
                shapes[f"{group}/{key}"] = grp[group][key].shape
        for key, shape in shapes.items():
            if len(shape) == 0 or shape[0] != length:
                raise DatasetError(
                    f"{where}/{key}: has {shape[0] if shape else 'no'} steps, 'actions' has {length} "
                    "(mismatched lengths)"
                )
        for key in ("rewards", "dones"):
            if key in shapes and len(shapes[key]) != 1:
                raise DatasetError(f"{where}/{key}: expected shape (T,), got {shapes[key]}")
        for group in ("obs", "next_obs"):
            for key in groups[group]:
                shape = shapes[f"{group}/{key}"]
                if key.endswith("_image") and (len(shape) != 4 or shape[-1] != 3):
                    raise DatasetError(f"{where}/{group}/{key}: expected (T, H, W, 3), got {shape}")
                if key.endswith("_image") and grp[group][key].dtype != np.uint8:
                    raise DatasetError(
                        f"{where}/{group}/{key}: expected uint8, got {grp[group][key].dtype}"
                    )
                if key.endswith("_depth") and not (
                    len(shape) == 3 or (len(shape) == 4 and shape[-1] == 1)
                ):
                    raise DatasetError(f"{where}/{group}/{key}: expected (T, H, W[, 1]), got {shape}")
                if key.endswith("_intrinsics") and shape[1:] != (3, 3):
                    raise DatasetError(f"{where}/{group}/{key}: expected (T, 3, 3), got {shape}")
                if key.endswith("_extrinsics") and shape[1:] != (4, 4):
                    raise DatasetError(f"{where}/{group}/{key}: expected (T, 4, 4), got {shape}")
        return DemoInfo(name, length, groups["obs"], groups["next_obs"], shapes)

    # -- access ----------------------------------------------------------------------------
    @property
    def env_name(self) -> str:
        return self.env_args["env_name"]

    @property
    def env_kwargs(self) -> dict:
        return dict(self.env_args.get("env_kwargs", {}))

    @property
    def data_attrs(self) -> dict:
        """The `data` group's attributes (robomimic's total/env_args, plus ours, e.g. renderer)."""
        return {k: (v.decode() if isinstance(v, bytes) else v) for k, v in self._file["data"].attrs.items()}

    @property
    def total(self) -> int:
        return sum(d.length for d in self.demos.values())

    def demo_names(self, filter_key: str | None = None) -> list[str]:
        if filter_key is None:
            return list(self.demos)
        if filter_key not in self.masks:
            raise DatasetError(
                f"{self.path}: no mask/{filter_key} (available filters: {sorted(self.masks)})"
            )
        return sorted(self.masks[filter_key], key=demo_sort_key)

    def _dataset(self, name: str, key: str) -> h5py.Dataset:
        if name not in self.demos:
            raise DatasetError(f"{self.path}: no demo '{name}' (have {len(self.demos)} demos)")
        grp = self._file["data"][name]
        if key not in grp:
            raise DatasetError(f"{self.path}: data/{name}: missing '{key}'")
        return grp[key]

    def read(self, name: str, key: str, index: Any = slice(None)) -> np.ndarray:
        """One dataset of one demo ('actions', 'obs/agentview_image', ...), optionally indexed."""
        dset = self._dataset(name, key)
        try:
            value = dset[index]
        except OSError as err:  # a truncated or corrupted chunk
            raise DatasetError(f"{self.path}: data/{name}/{key}: unreadable ({err})") from None
        if key.endswith("_depth") and value.ndim >= 1 and dset.ndim == 4:
            value = value[..., 0]
        return value

    def attrs(self, name: str) -> dict:
        return dict(self._file["data"][name].attrs)

    def content_fingerprint(self) -> str:
        """A hash of what the file holds, not where it is: a copied or moved file keeps it.

        It covers the `data` attributes (env_args, renderer), the masks, every demo's states,
        actions, rewards and dones in full (a relabelled reward is another dataset to a learner),
        every low-dimensional observation in full, and for image-like observations (2+ dims a
        step) their shape and first, middle and last frames: enough to tell another renderer or
        size apart without reading gigabytes of pixels.
        """
        digest = hashlib.sha1(json.dumps(self.data_attrs, sort_keys=True, default=str).encode())
        digest.update(json.dumps(self.masks, sort_keys=True).encode())
        for name, info in self.demos.items():
            digest.update(name.encode())
            grp = self._file["data"][name]
            for key in PER_STEP_DATASETS:
                if key in grp:
                    digest.update(key.encode())
                    digest.update(np.ascontiguousarray(self.read(name, key)).tobytes())
            for group, keys in (("obs", info.obs_keys), ("next_obs", info.next_obs_keys)):
                for key in keys:
                    dset = self._dataset(name, f"{group}/{key}")
                    digest.update(f"{group}/{key}{dset.shape}{dset.dtype}".encode())
                    steps = dset.shape[0]
                    index = (slice(None) if dset.ndim <= 2 else
                             sorted({0, steps // 2, steps - 1}))
                    digest.update(np.ascontiguousarray(self.read(name, f"{group}/{key}", index)).tobytes())
        return digest.hexdigest()[:16]

    def read_demo(self, name: str, obs_keys: Sequence[str] | None = None) -> dict:
        """Everything of one demo as numpy: states, actions, rewards, dones, obs{}, next_obs{}."""
        info = self.demos.get(name)
        if info is None:
            raise DatasetError(f"{self.path}: no demo '{name}'")
        out: dict[str, Any] = {}
        grp = self._file["data"][name]
        for key in PER_STEP_DATASETS:
            if key in grp:
                out[key] = self.read(name, key)
        for group, available in (("obs", info.obs_keys), ("next_obs", info.next_obs_keys)):
            keys = available if obs_keys is None else [k for k in obs_keys if k in available]
            out[group] = {k: self.read(name, f"{group}/{k}") for k in keys}
        out["model_file"] = grp.attrs.get("model_file", "")
        return out

    def iter_demos(self, filter_key: str | None = None, obs_keys: Sequence[str] | None = None
                   ) -> Iterator[tuple[str, dict]]:
        for name in self.demo_names(filter_key):
            yield name, self.read_demo(name, obs_keys)

    def close(self) -> None:
        self._file.close()

    def __enter__(self) -> "RobomimicDataset":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def open_dataset(path: str | os.PathLike) -> RobomimicDataset:
    return RobomimicDataset(path)


def require_obs(dataset: RobomimicDataset, keys: Sequence[str], group: str = "obs") -> None:
    """Raise naming the first demo and key that lacks one of `keys`."""
    for info in dataset.demos.values():
        available = info.obs_keys if group == "obs" else info.next_obs_keys
        for key in keys:
            if key not in available:
                raise DatasetError(
                    f"{dataset.path}: data/{info.name}: missing '{group}/{key}' "
                    f"(has {list(available)})"
                )
