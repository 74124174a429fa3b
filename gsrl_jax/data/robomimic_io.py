"""robomimic-format hdf5 datasets: writer, validating reader.

Layout (robomimic `scripts/dataset_states_to_obs.py`, `utils/file_utils.py`):

    data                       attrs: total (int, transitions over all demos),
                                      env_args (JSON: env_name, env_version, type, env_kwargs)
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
    <camera>_image (T, H, W, 3) uint8, <camera>_depth (T, H, W, 1) float32 metres along the
        optical axis (robomimic's EnvRobosuite converts robosuite's normalised depth buffer
        with get_real_depth_map and keeps the channel);
    <camera>_intrinsics (T, 3, 3) float32 K, <camera>_extrinsics (T, 4, 4) float32
        world-to-camera in the OpenCV convention of `gsrl_jax.types`.

Depth is read as (T, H, W) whether the file holds (T, H, W) or (T, H, W, 1).

robomimic's published image files hold no camera matrices. When a demo has a camera's image or
depth but not its matrices, the reader lists <camera>_intrinsics / <camera>_extrinsics among the
demo's keys anyway and computes them on first read from the demo's `states` with the MJX port's
camera model of the file's task (`gsrl_jax.data.observe.cameras_from_states`, the observer's own
computation), so every consumer (sampler, modalities, dataset encoding) sees one set of keys.

Opening also reads the first, middle and last depth frames of the first demo and rejects depth
holding NaN or normalised to [0, 1] (robosuite's raw depth buffer) instead of metres; reading any
float dataset rejects NaN, naming the demo, key and step.
"""

from __future__ import annotations

import functools
import gc
import hashlib
import json
import os
import shutil
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator, Mapping, Sequence

import h5py
import numpy as np

from gsrl_jax.io_utils import DISK_FULL_ERRNOS, DiskFullError, atomic_path, disk_full

# robomimic's EnvType.ROBOSUITE_TYPE (robomimic/envs/env_base.py).
ROBOSUITE_ENV_TYPE = 1
# robomimic env_name -> the MJX port's task
TASK_OF_ENV = {"Lift": "lift", "PickPlaceCan": "can", "NutAssemblySquare": "square",
               "TwoArmTransport": "transport"}
# A depth map is taken as robosuite's normalised buffer, not metres, when all its values lie in
# [0, 1] and at least half exceed this. With robosuite's near plane (znear 0.001 x extent, about
# 1 cm) the buffer exceeds 0.9 beyond about 11 cm, so nearly every pixel does; in metres, half of
# a view would have to lie 0.9-1 m away with nothing beyond 1 m, which no table-top view does
# (robomimic's agentview sees the table at more than 1 m, the floor lies 0.8 m below the table).
NORMALISED_DEPTH_MEDIAN = 0.9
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


def robosuite_version() -> str:
    """The robosuite version the port's models are built from (robomimic's env_version)."""
    from gsrl_jax.sim.build import versions

    return versions()["robosuite"]


def make_env_args(env_name: str, env_kwargs: Mapping[str, Any], **extra: Any) -> dict:
    """robomimic's serialized env metadata (EnvRobosuite.serialize); robomimic warns when a
    file's env_args carries no env_version."""
    return {"env_name": env_name, "env_version": robosuite_version(), "type": ROBOSUITE_ENV_TYPE,
            "env_kwargs": dict(env_kwargs), **extra}


def derived_record(path: str | os.PathLike, attr: str) -> dict | None:
    """The JSON record a file derived from other inputs keeps in `data.attrs[attr]` (what it was
    made from), or None where `path` does not exist or has none; callers rebuild on a mismatch."""
    if not Path(path).exists():
        return None
    with h5py.File(path, "r") as f:
        record = f["data"].attrs.get(attr)
    return None if record is None else json.loads(record)


def camera_of_key(key: str) -> str | None:
    """'agentview_image' -> 'agentview' (any of the camera_keys suffixes); None otherwise."""
    for suffix in ("_image", "_depth", "_intrinsics", "_extrinsics"):
        if key.endswith(suffix) and len(key) > len(suffix):
            return key[: -len(suffix)]
    return None


def nan_report(value: np.ndarray, steps: Sequence[int] | None = None) -> str | None:
    """'N NaN values, first at step t' for a float array (steps leading) holding NaN; None
    otherwise. `steps`: the step of each leading row, when the rows are a sample."""
    value = np.asarray(value)
    if not np.issubdtype(value.dtype, np.floating) or value.ndim == 0:
        return None
    bad = np.isnan(value)
    if not bad.any():
        return None
    first = int(np.argmax(bad.reshape(len(bad), -1).any(axis=1)))
    return f"{int(bad.sum())} NaN values, first at step {first if steps is None else steps[first]}"


def depth_problem(depth: np.ndarray, steps: Sequence[int] | None = None) -> str | None:
    """Why a depth sample is not metres along the optical axis (NaN, normalised); None if it is."""
    nan = nan_report(depth, steps)
    if nan:
        return f"holds {nan}"
    depth = np.asarray(depth, np.float64)
    if depth.size and depth.min() >= 0.0 and depth.max() <= 1.0 and np.median(depth) > NORMALISED_DEPTH_MEDIAN:
        return (f"looks normalised to [0, 1] (min {depth.min():.4g}, median {np.median(depth):.4g}, "
                f"max {depth.max():.4g}), not metres along the optical axis; convert robosuite's depth "
                "buffer with robosuite.utils.camera_utils.get_real_depth_map before storing it")
    return None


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
            if key.endswith("_image") and np.asarray(value).dtype != np.uint8:
                nan = nan_report(value)
                raise DatasetError(f"{name}: '{group}/{key}' must be uint8 (0-255), got "
                                   f"{np.asarray(value).dtype}" + (f" holding {nan}" if nan else ""))
            if key.endswith("_depth"):
                problem = depth_problem(value)
                if problem:
                    raise DatasetError(f"{name}: '{group}/{key}' {problem}")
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
        # robomimic warns on files without env_version; a copied env_args keeps its own
        self.env_args = {"env_version": robosuite_version(), **env_args}
        self.valid_fraction = valid_fraction
        self.compression = compression
        self.attrs = dict(attrs or {})
        self.masks = None if masks is None else {k: list(v) for k, v in masks.items()}
        self._names: list[str] = []
        self._total = 0

    def __enter__(self) -> "DatasetWriter":
        self._atomic = atomic_path(self.path)
        self._tmp = self._atomic.__enter__()
        self._file = h5py.File(self._tmp, "w")
        self._data = self._file.create_group("data")
        return self

    def add_demo(self, demo: Mapping[str, Any], name: str | None = None) -> str:
        name = name or f"demo_{len(self._names)}"
        if name in self._names:
            raise DatasetError(f"{self.path}: demo name {name!r} written twice")
        length = _check_demo(name, demo)
        # a demo that cannot fit stops here, before HDF5 meets the full disk mid-write
        need = sum(np.asarray(demo[k]).nbytes for k in PER_STEP_DATASETS) + sum(
            np.asarray(v).nbytes for g in ("obs", "next_obs") for v in demo.get(g, {}).values())
        free = _free_bytes(self._tmp.parent)
        if free is not None and need + need // 16 + 2**20 > free:  # HDF5 metadata needs a little more
            raise self._disk_full(f"a demo needs {need / 2**20:.1f} MiB")
        hook, sys.unraisablehook = sys.unraisablehook, _count_unraisable
        try:
            self._write_demo(name, demo, length)
            # HDF5 writes cached chunks and metadata later, where a failed write is only printed
            # as each object is freed: flushing here raises it now
            self._file.flush()
        except (OSError, RuntimeError) as err:
            if _is_disk_full(err):
                _close_quietly(self._file)  # HDF5 can do nothing more with this file
                raise self._disk_full(_first_line(err)) from None
            raise
        finally:
            sys.unraisablehook = hook
        self._names.append(name)
        self._total += length
        return name

    def _disk_full(self, detail: str) -> DiskFullError:
        return disk_full(self.path, detail)

    def _write_demo(self, name: str, demo: Mapping[str, Any], length: int) -> None:
        grp = self._data.create_group(name)
        for key in PER_STEP_DATASETS:
            grp.create_dataset(key, data=np.asarray(demo[key]))
        for group in ("obs", "next_obs"):
            for key, value in demo.get(group, {}).items():
                value = np.asarray(value)
                if key.endswith("_depth") and value.ndim == 3:
                    value = value[..., None]  # robomimic's (T, H, W, 1)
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

    def __exit__(self, exc_type, exc, tb) -> bool:
        error = exc
        if exc_type is None:
            try:
                self._write_index()
            except BaseException as err:  # noqa: BLE001  (re-raised below, after the cleanup)
                error = err
        if error is None:
            try:
                self._file.close()
            except OSError as err:
                error = err
        else:
            _close_quietly(self._file)
        if error is None:
            return self._atomic.__exit__(None, None, None)
        if _is_disk_full(error) and not isinstance(error, DiskFullError):
            error = self._disk_full(_first_line(error))
        if isinstance(error, DiskFullError):
            # HDF5 may keep the file's descriptor after a failed close: emptying the file frees its
            # blocks even then, so a full disk is never left full by this writer
            try:
                os.truncate(self._tmp, 0)
            except OSError:
                pass
        self._atomic.__exit__(type(error), error, error.__traceback__)  # removes the partial file
        if error is exc:
            return False
        raise error

    def _write_index(self) -> None:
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


def _is_disk_full(err: BaseException) -> bool:
    # h5py reports a failed write as OSError or RuntimeError whose text carries the driver's errno
    if isinstance(err, OSError) and err.errno in DISK_FULL_ERRNOS:
        return True
    text = str(err)
    return isinstance(err, (OSError, RuntimeError)) and (
        "No space left" in text or any(f"errno = {n}," in text for n in DISK_FULL_ERRNOS))


def _count_unraisable(info) -> None:
    """While a demo is written, HDF5 errors from freed objects are dropped: the flush that
    follows raises the same error once."""
    del info


def _first_line(err: BaseException) -> str:
    text = str(err).strip().splitlines()
    return text[0] if text else type(err).__name__


def _free_bytes(folder: Path) -> int | None:
    try:
        return shutil.disk_usage(folder).free
    except OSError:
        return None


def _close_quietly(file: h5py.File) -> None:
    """Close after a failed write: HDF5's flush of a file on a full disk fails again, and each of
    its open objects reports that as an 'Exception ignored' traceback while it is freed."""
    hook, sys.unraisablehook = sys.unraisablehook, lambda *_: None
    try:
        file.close()
    except Exception:  # noqa: BLE001  (the write has already failed; its error is the one raised)
        pass
    finally:
        gc.collect()
        sys.unraisablehook = hook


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
    # "obs/<cam>_intrinsics"-like keys the file lacks, computed from the states on read
    derived: frozenset[str] = frozenset()


class RobomimicDataset:
    """A validated, lazily read robomimic hdf5 file.

    Opening checks the whole layout from metadata (plus a depth sample, see the module
    docstring): every failure names the demo and the key. Data are read per demo and per key, so
    memory stays bounded. `env`: the MJX env whose camera model computes missing camera matrices
    (default: `gsrl_jax.data.observe.port_env` of the file's task, built on first need).
    """

    def __init__(self, path: str | os.PathLike, env=None):
        self.path = Path(path)
        self._camera_env = env
        self._derived_cache: dict[str, dict[str, np.ndarray]] = {}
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
        self.task = TASK_OF_ENV.get(self.env_args["env_name"])
        names = sorted((k for k in data.keys() if k.startswith("demo")), key=demo_sort_key)
        if not names:
            raise DatasetError(f"{self.path}: 'data' holds no demo_* groups")
        self.demos: dict[str, DemoInfo] = {}
        total = 0
        for name in names:
            info = self._validate_demo(name, data[name])
            self.demos[name] = info
            total += info.length
        self._check_depth_sample(names[0])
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
                    nan = nan_report(grp[group][key][()])
                    raise DatasetError(
                        f"{where}/{group}/{key}: expected uint8, got {grp[group][key].dtype}"
                        + (f"; it holds {nan}" if nan else "")
                    )
                if key.endswith("_depth") and not (
                    len(shape) == 3 or (len(shape) == 4 and shape[-1] == 1)
                ):
                    raise DatasetError(f"{where}/{group}/{key}: expected (T, H, W[, 1]), got {shape}")
                if key.endswith("_intrinsics") and shape[1:] != (3, 3):
                    raise DatasetError(f"{where}/{group}/{key}: expected (T, 3, 3), got {shape}")
                if key.endswith("_extrinsics") and shape[1:] != (4, 4):
                    raise DatasetError(f"{where}/{group}/{key}: expected (T, 4, 4), got {shape}")
        derived = set()
        if "states" in grp and self.task is not None:
            for group in ("obs", "next_obs"):
                stored = set(groups[group])
                cams = {camera_of_key(k) for k in stored if k.endswith(("_image", "_depth"))}
                for cam in sorted(cams):
                    keys = camera_keys(cam)
                    for kind, size in (("intrinsics", (3, 3)), ("extrinsics", (4, 4))):
                        if keys[kind] not in stored:
                            derived.add(f"{group}/{keys[kind]}")
                            shapes[f"{group}/{keys[kind]}"] = (length,) + size
                groups[group] = tuple(sorted(stored | {k.split("/", 1)[1] for k in derived
                                                       if k.startswith(group + "/")}))
        return DemoInfo(name, length, groups["obs"], groups["next_obs"], shapes, frozenset(derived))

    def _check_depth_sample(self, name: str) -> None:
        """Reject depth in the wrong units or holding NaN from three frames of one demo, before
        any learner trains on it."""
        info = self.demos[name]
        grp = self._file["data"][name]
        steps = sorted({0, info.length // 2, max(info.length - 1, 0)})
        for key in info.obs_keys:
            if key.endswith("_depth") and info.length:
                problem = depth_problem(grp["obs"][key][steps], steps)
                if problem:
                    raise DatasetError(f"{self.path}: data/{name}/obs/{key}: {problem}")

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

    def dtype(self, name: str, key: str) -> np.dtype:
        """The dtype `read` returns for one dataset of one demo."""
        if name in self.demos and key in self.demos[name].derived:
            return np.dtype(np.float32)
        return self._dataset(name, key).dtype

    def _dataset(self, name: str, key: str) -> h5py.Dataset:
        if name not in self.demos:
            raise DatasetError(f"{self.path}: no demo '{name}' (have {len(self.demos)} demos)")
        grp = self._file["data"][name]
        if key not in grp:
            raise DatasetError(f"{self.path}: data/{name}: missing '{key}'")
        return grp[key]

    def read(self, name: str, key: str, index: Any = slice(None)) -> np.ndarray:
        """One dataset of one demo ('actions', 'obs/agentview_image', ...), optionally indexed.

        Depth comes back as (T, H, W); camera matrices the file lacks are computed from the
        demo's states (module docstring). NaN in a float dataset raises, naming the step.
        """
        if name in self.demos and key in self.demos[name].derived:
            return self._derived_matrices(name, key)[index]
        dset = self._dataset(name, key)
        try:
            value = dset[index]
        except OSError as err:  # a truncated or corrupted chunk
            raise DatasetError(f"{self.path}: data/{name}/{key}: unreadable ({err})") from None
        if key.endswith("_depth") and value.ndim >= 1 and dset.ndim == 4:
            value = value[..., 0]
        if np.issubdtype(value.dtype, np.floating) and np.isnan(value).any():
            try:  # the file's step of each row read (int, slice or index list along steps)
                steps = np.arange(dset.shape[0])[index].reshape(-1)
            except (IndexError, TypeError, ValueError):
                steps = None
            rows = value.reshape((len(steps),) + dset.shape[1:]) if steps is not None else value
            raise DatasetError(f"{self.path}: data/{name}/{key}: holds {nan_report(rows, steps) or 'NaN'}")
        return value

    def _camera_env_for_file(self):
        if self._camera_env is None:
            from gsrl_jax.data.observe import port_env

            self._camera_env = port_env(self.task)
        return self._camera_env

    def _derived_matrices(self, name: str, key: str) -> np.ndarray:
        """All steps of one computed camera-matrix key: obs[t] from states[t], next_obs[t] from
        states[t + 1]. The file holds no state after the last action, so the last next_obs uses
        the last state: exact for fixed cameras, one control step behind for an eye-in-hand
        camera, on a transition that robomimic's done_mode 2 marks done."""
        info = self.demos[name]
        if name not in self._derived_cache:
            from gsrl_jax.data.observe import cameras_from_states

            cams = sorted({camera_of_key(k.split("/", 1)[1]) for k in info.derived})
            sizes = {}
            for cam in cams:
                keys = camera_keys(cam)
                shape = next((info.shapes[f"{g}/{keys[kind]}"] for kind in ("image", "depth")
                              for g in ("obs", "next_obs") if f"{g}/{keys[kind]}" in info.shapes), None)
                sizes[cam] = (int(shape[1]), int(shape[2]))
            states = self.read(name, "states")
            env = self._camera_env_for_file()
            if states.ndim != 2 or states.shape[1] != 1 + env.mj_model.nq + env.mj_model.nv:
                raise DatasetError(
                    f"{self.path}: data/{name}/states: shape {states.shape}, but env_name "
                    f"{self.env_name!r} is the port's {self.task!r} task, whose states are "
                    f"1 + nq + nv = {1 + env.mj_model.nq + env.mj_model.nv} wide (a file of another task?)")
            out: dict[str, np.ndarray] = {}
            for (height, width), group_cams in _group_by_size(sizes).items():
                try:
                    out.update(cameras_from_states(env, states, group_cams, height, width))
                except ValueError as err:  # a camera the task's model lacks
                    raise DatasetError(f"{self.path}: data/{name}: cannot compute camera matrices: {err}") from None
            self._derived_cache[name] = out
        group, obs_key = key.split("/", 1)
        value = self._derived_cache[name][obs_key]
        return value if group == "obs" else np.concatenate([value[1:], value[-1:]])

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
                    if f"{group}/{key}" in info.derived:
                        continue  # a function of the states hashed above and the camera model below
                    dset = self._dataset(name, f"{group}/{key}")
                    digest.update(f"{group}/{key}{dset.shape}{dset.dtype}".encode())
                    steps = dset.shape[0]
                    index = (slice(None) if dset.ndim <= 2 else
                             sorted({0, steps // 2, steps - 1}))
                    digest.update(np.ascontiguousarray(self.read(name, f"{group}/{key}", index)).tobytes())
        if any(info.derived for info in self.demos.values()):
            from gsrl_jax.sim.build import versions

            # computed camera matrices change with the port's model
            digest.update(json.dumps({"camera_model": self.task, **versions()}, sort_keys=True).encode())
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

    def check_task(self, task: str) -> None:
        """Raise naming the mismatch when this file is not of `task` (its env_name, its states'
        width against the task model's 1 + nq + nv, its action width)."""
        from gsrl_jax.sim import build
        from gsrl_jax.sim.specs import TASK_SPECS

        build.check_task(task)
        spec = TASK_SPECS[task]
        if self.env_name != spec.env_name:
            raise DatasetError(f"{self.path}: a file of another task: env_name {self.env_name!r} "
                               f"(task {self.task!r}), not {spec.env_name!r} of the {task!r} task")
        model, _ = build.load_model(task)
        width = 1 + model.nq + model.nv
        actions = spec.action_dim
        for info in self.demos.values():
            states = info.shapes.get("states")
            if states is not None and (len(states) != 2 or states[1] != width):
                raise DatasetError(f"{self.path}: data/{info.name}/states: shape {states}, but the "
                                   f"{task!r} model's states are 1 + nq + nv = {width} wide (a file of another task?)")
            if info.shapes["actions"][1] != actions:
                raise DatasetError(f"{self.path}: data/{info.name}/actions: shape {info.shapes['actions']}, "
                                   f"but {task!r} acts with {actions} (a file of another task?)")

    def close(self) -> None:
        self._file.close()

    def __enter__(self) -> "RobomimicDataset":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def open_dataset(path: str | os.PathLike, env=None) -> RobomimicDataset:
    return RobomimicDataset(path, env=env)


def _group_by_size(sizes: Mapping[str, tuple[int, int]]) -> dict[tuple[int, int], tuple[str, ...]]:
    out: dict[tuple[int, int], list[str]] = {}
    for cam, size in sizes.items():
        out.setdefault(size, []).append(cam)
    return {k: tuple(v) for k, v in out.items()}


def require_obs(dataset: RobomimicDataset, keys: Sequence[str], group: str = "obs") -> None:
    """Raise naming the first demo and key that lacks one of `keys`."""
    for info in dataset.demos.values():
        available = info.obs_keys if group == "obs" else info.next_obs_keys
        for key in keys:
            if key not in available:
                why = ""
                if key.endswith(("_intrinsics", "_extrinsics")):
                    why = ("; camera matrices are computed only for a camera with an image or depth "
                           f"key, in a demo with 'states', of a file whose env_name is one of "
                           f"{sorted(TASK_OF_ENV)} (this one: {dataset.env_name!r})")
                raise DatasetError(
                    f"{dataset.path}: data/{info.name}: missing '{group}/{key}' "
                    f"(has {list(available)}){why}"
                )


@functools.lru_cache(maxsize=8)
def _content_fingerprint(path: str, size: int, mtime_ns: int) -> str:
    with RobomimicDataset(path) as ds:
        return ds.content_fingerprint()


def dataset_fingerprint(path) -> str:
    """What a dataset holds (RobomimicDataset.content_fingerprint), so caches keyed by it survive
    copying or moving a --out folder or the dataset; memoized per file version."""
    stat = Path(path).stat()
    return _content_fingerprint(str(Path(path).resolve()), stat.st_size, stat.st_mtime_ns)
