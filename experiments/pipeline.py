"""The stages behind `experiments/run.py`: dataset -> encoder -> learner (+ evaluations) -> report.

Every stage caches its product on disk and resumes from it:
  <out>/cache/datasets/   generated robomimic hdf5 files (shared by every run of a task)
  <out>/cache/encoders/   multi-view data and trained Gaussian encoders (per task)
  <out>/<task>_<algo>_<modality>_seed<S>_<preset>/
      learner/ckpt        orbax checkpoints of the learner (params, optimizer, RNG)
      progress.json       per checkpoint: evaluations so far, the sampler's RNG, stage seconds
      run.lock            held (flock) by the process working on the folder
      processes.json      how many processes have worked on the folder
      metrics.csv, tb/    training curves (CSV and TensorBoard events)
      results.json        the run's record (what experiments/table.py reads)
      learning_curve.png, rollouts.gif

Resume. A kill at any point leaves a folder the same command continues, to the same learner and
evaluations as an uninterrupted run of the seed. Each checkpoint's progress record is written
before the checkpoint itself, so every checkpoint on disk has its record; a rerun restores the
latest checkpoint that has one, drops any checkpoint without one, and redoes the steps after it.
Work after that checkpoint is redone deterministically: an evaluation redone rewrites
rollouts.gif with the same frames, metrics.csv drops its rows past the resumed step, and the new
TensorBoard events file starts with a purge at the resumed step, so TensorBoard shows one series
(each process adds one events file; events past the purge step in older files are hidden).
`GSRL_JAX_CRASH_AT` injects a crash at a named point (see `crash_point`), for the tests.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import errno
import fcntl
import functools
import hashlib
import json
import os
import platform
import time
from importlib.metadata import version
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from gsrl_jax import evaluate, parallel
from gsrl_jax.compile_clock import CompileClock
from gsrl_jax.data import device_sampler, modalities
from gsrl_jax.data.robomimic_io import DatasetWriter, RobomimicDataset, camera_keys, require_obs
from gsrl_jax.data.sampler import OfflineSampler, SamplerConfig
from gsrl_jax.io_utils import atomic_path, atomic_write_text, current_umask
from gsrl_jax.nets.obs_encoder import EncoderConfig as ObsEncoderConfig
from gsrl_jax.rl import checkpoint
from gsrl_jax.rl.registry import learner
from gsrl_jax.sim.specs import TASK_SPECS
from gsrl_jax.types import Batch

from experiments.presets import PRESETS, Preset



def task_cameras(task: str) -> tuple[str, ...]:
    return TASK_SPECS[task].camera_names


# ------------------------------------------------------------------------------------ helpers
class InjectedCrash(BaseException):
    """Raised by `crash_point`; a BaseException, so no `except Exception` of a stage absorbs it."""


# The points `GSRL_JAX_CRASH_AT` may name: after each stage's product, in the learner's
# checkpoint sequence, inside an evaluation and before the run's record.
CRASH_POINTS = ("dataset", "encoder", "encode_dataset", "evaluate", "progress", "checkpoint", "report")


def crash_point(name: str, step: int | None = None) -> None:
    """Crash here when $GSRL_JAX_CRASH_AT names this point ("name" or "name@step", comma
    separated): with InjectedCrash, or with SIGKILL when $GSRL_JAX_CRASH_MODE is "kill"."""
    spec = os.environ.get("GSRL_JAX_CRASH_AT", "")
    if not spec:
        return
    for item in spec.split(","):
        point, _, at = item.strip().partition("@")
        if point not in CRASH_POINTS:
            raise ValueError(f"GSRL_JAX_CRASH_AT: unknown point {point!r}; one of {CRASH_POINTS}")
        if point == name and (not at or (step is not None and int(at) == step)):
            print(f"[run] injected crash at {name}" + (f" (step {step})" if step is not None else ""), flush=True)
            if os.environ.get("GSRL_JAX_CRASH_MODE") == "kill":
                import signal

                os.kill(os.getpid(), signal.SIGKILL)
            raise InjectedCrash(f"{name}@{step}")


class RunLockedError(RuntimeError):
    """Another live process holds the run folder's lock."""


class RunLock:
    """An exclusive flock on <workdir>/run.lock. The kernel drops it when its holder exits, so
    the file a killed process leaves behind never blocks a later run."""

    def __init__(self, workdir: Path):
        self.path = workdir / "run.lock"
        self.fd: int | None = None

    def __enter__(self) -> "RunLock":
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o666)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as err:
            holder = os.pread(fd, 64, 0).decode(errors="replace").strip() or "unknown"
            os.close(fd)
            if err.errno in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                raise RunLockedError(f"{self.path.parent} is in use by another run (pid {holder}); "
                                     "wait for it to finish or use another --out") from None
            raise
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        self.fd = fd
        return self

    def __exit__(self, *exc) -> None:
        if self.fd is not None:
            os.close(self.fd)  # closing releases the flock
            self.fd = None


def count_process(workdir: Path) -> int:
    """Add this process to <workdir>/processes.json (under the run lock); returns the count."""
    path = workdir / "processes.json"
    count = json.loads(path.read_text()).get("count", 0) if path.exists() else 0
    atomic_write_text(path, json.dumps({"count": count + 1}))
    return count + 1


class Timer:
    """Seconds per stage, this process's and (after a resume) those of the earlier processes."""

    def __init__(self, clock: CompileClock | None = None):
        self.seconds: dict[str, float] = {}
        self.t0 = time.time()
        self.previous: dict[str, float] = {}  # progress.json's record of the processes before
        self.clock = clock  # when given, compile seconds are booked to the running stage
        self.processes: int | None = None  # processes.json's count, this process included

    def totals(self, running: dict[str, float] | None = None) -> dict[str, float]:
        """Every process's seconds summed per stage, `total` and the number of `processes`.
        `running` adds stages still in progress (the learner's loop at a checkpoint)."""
        now = {**self.seconds, **(running or {}), "total": time.time() - self.t0}
        out = {k: v for k, v in self.previous.items() if k != "processes"}
        for k, v in now.items():
            out[k] = out.get(k, 0.0) + v
        # every process that worked on the folder, also those killed before their first checkpoint
        out["processes"] = self.processes or int(self.previous.get("processes", 0)) + 1
        return out

    def stage(self, name: str):
        timer = self

        class _Stage:
            def __enter__(self):
                self.t0 = time.time()
                if timer.clock is not None:
                    self.outer, timer.clock.label = timer.clock.label, name
                # the log alone says where a run's time went, also for a run killed mid-stage
                print(f"[run] stage {name} ... (at {self.t0 - timer.t0:.0f} s)", flush=True)

            def __exit__(self, *exc):
                seconds = time.time() - self.t0
                timer.seconds[name] = timer.seconds.get(name, 0.0) + seconds
                print(f"[run] stage {name} took {seconds:.1f} s", flush=True)
                if timer.clock is not None:
                    timer.clock.label = self.outer

        return _Stage()


def versions() -> dict:
    names = ("jax", "jaxlib", "flax", "optax", "orbax-checkpoint", "mujoco", "mujoco-mjx", "robosuite", "numpy")
    out = {}
    for n in names:
        try:
            out[n] = version(n)
        except Exception:
            out[n] = None
    out["python"] = platform.python_version()
    out["devices"] = [str(d) for d in jax.devices()]
    return out


class StaleRunError(RuntimeError):
    """A run folder holds a learner trained with other settings than the ones asked for."""


# Preset fields that only schedule training and evaluation: a rerun that changes them continues
# the same learner (e.g. more learner_steps resume from the last checkpoint).
SCHEDULE_FIELDS = ("learner_steps", "eval_every", "checkpoint_every", "video_envs")
# Preset fields the Gaussian encoder (and its multi-view data) depends on.
ENCODER_FIELDS = ("multiview_states", "multiview_arc_views", "encoder_image_size", "encoder_depth_steps",
                  "encoder_render_steps", "encoder_raster_capacity", "num_gaussians", "real_depth")


def fingerprint(value) -> str:
    return hashlib.sha1(json.dumps(value, sort_keys=True, default=str).encode()).hexdigest()[:10]


@functools.lru_cache(maxsize=8)
def _content_fingerprint(path: str, size: int, mtime_ns: int) -> str:
    with RobomimicDataset(path) as ds:
        return ds.content_fingerprint()


def dataset_fingerprint(path) -> str:
    """What a dataset holds (RobomimicDataset.content_fingerprint), so caches keyed by it survive
    copying or moving a --out folder or the dataset; memoized per file version."""
    stat = Path(path).stat()
    return _content_fingerprint(str(Path(path).resolve()), stat.st_size, stat.st_mtime_ns)


def run_key(args, preset: Preset) -> dict:
    """What a run folder's learner was trained with: the preset bar its schedule, the dataset."""
    fields = {k: v for k, v in dataclasses.asdict(preset).items() if k not in SCHEDULE_FIELDS}
    return {"preset": fields, "dataset": None if args.dataset is None else dataset_fingerprint(args.dataset)}


def check_resumable(old: dict, new: dict, workdir: Path) -> None:
    """Raise StaleRunError naming what differs when a run folder's learner was trained otherwise."""
    diff = {k: (old["preset"].get(k), v) for k, v in new["preset"].items() if old["preset"].get(k) != v}
    diff.update({k: (old.get(k), v) for k, v in new.items() if k != "preset" and old.get(k) != v})
    if diff:
        raise StaleRunError(f"{workdir} holds a learner trained with other settings {diff} (old, new); "
                            "use another --out or delete that folder")


def encoder_is_hand(task: str) -> tuple[bool, ...]:
    """Per task camera: is it an eye-in-hand view (the encoder's hand depth net)?"""
    return TASK_SPECS[task].eye_in_hand


def run_dir(args, preset: Preset) -> Path:
    return args.out / f"{args.task}_{args.algo}_{args.modality}_seed{args.seed}_{preset.name}"


def obs_image_size(modality: str, preset: Preset) -> int:
    """The encoder's convolutions need sizes divisible by 16, so the Gaussians modality renders
    its cameras at the encoder's training resolution; the others at robomimic's 84."""
    return preset.encoder_image_size if modality == "gaussians" else preset.image_size


# ------------------------------------------------------------------------------------ stage 1
def ensure_dataset(args, preset: Preset, size: int) -> Path:
    """A robomimic hdf5 with this run's cameras at `size` px: the user's, or generated once."""
    if args.dataset is not None:
        with RobomimicDataset(args.dataset) as ds:  # validates layout; DatasetError names the problem
            require_obs(ds, [camera_keys(c)["image"] for c in task_cameras(args.task)], "obs")
            ds.check_task(args.task)
        return args.dataset
    from gsrl_jax.data.generate import GenerateConfig, generate
    from gsrl_jax.sim.render import RENDER_VERSION

    tag = "" if preset.demo_horizon is None else f"_h{preset.demo_horizon}"
    # the renderer's version is in the name: images from an older renderer are never reused
    name = f"{args.task}_{preset.num_demos}demos_{size}px{tag}_r{RENDER_VERSION}_seed{args.seed}.hdf5"
    path = args.out / "cache" / "datasets" / name
    stats = generate(GenerateConfig(task=args.task, num_demos=preset.num_demos, image_size=size,
                                    batch_size=preset.demo_batch_size, seed=args.seed,
                                    horizon=preset.demo_horizon), path)
    print(f"[run] dataset {path} ({json.dumps({k: v for k, v in stats.items() if k != 'path'})})", flush=True)
    return path


# ------------------------------------------------------------------------------------ stage 2
def encoder_dir(args, preset: Preset, dataset: Path, size: int) -> Path:
    """Keyed by what the encoder is trained with, so another preset's (or --set's) encoder is
    never loaded in its place."""
    key = fingerprint({**{k: getattr(preset, k) for k in ENCODER_FIELDS}, "dataset": dataset_fingerprint(dataset)})
    return args.out / "cache" / "encoders" / f"{args.task}_{size}px_seed{args.seed}_{preset.name}-{key}"


def ensure_encoder(args, preset: Preset, dataset: Path, size: int):
    """Train (or load) the task's Gaussian encoder on multi-view renders of the dataset's states."""
    from gsrl_jax.data.multiview_dataset import MultiviewConfig, build_multiview
    from gsrl_jax.encoder.model import GaussianEncoderConfig
    from gsrl_jax.encoder.training_views import MultiViewData, load_multiview
    from gsrl_jax.encoder.train import TrainConfig, train_encoder
    from gsrl_jax.splat.config import RasterConfig

    root = encoder_dir(args, preset, dataset, size)
    mv_path = root / "multiview.hdf5"
    if not mv_path.exists():
        build_multiview(dataset, mv_path, MultiviewConfig(
            num_states=preset.multiview_states, num_arc_views=preset.multiview_arc_views,
            image_size=size, seed=args.seed))
    data = MultiViewData.from_dict(load_multiview(mv_path))
    train_data, heldout = data.split(0.1)
    lo, hi = data.depth_range()
    config = GaussianEncoderConfig(height=size, width=size, depth_min=lo, depth_max=hi,
                           num_gaussians=preset.num_gaussians)
    train = TrainConfig(stage1_steps=preset.encoder_depth_steps, stage2_steps=preset.encoder_render_steps,
                        seed=args.seed, real_depth=preset.real_depth, eval_every=max(preset.encoder_render_steps // 4, 1),
                        ckpt_every=max(preset.encoder_render_steps // 4, 1),
                        raster=RasterConfig(capacity=preset.encoder_raster_capacity))
    params, curve = train_encoder(train_data, config, train, root, heldout)
    return params, {"workdir": str(root), "steps": preset.encoder_depth_steps + preset.encoder_render_steps,
                    "psnr": (curve[-1].get("psnr") if curve else None), "fingerprint": params_fingerprint(params)}


def params_fingerprint(params) -> str:
    """A short hash of every parameter array (which encoder made a pre-encoded dataset)."""
    digest = hashlib.sha1()
    for leaf in jax.tree.leaves(params):
        digest.update(np.ascontiguousarray(np.asarray(leaf)).tobytes())
    return digest.hexdigest()[:16]


def encode_dataset(dataset: Path, out: Path, mod: modalities.ModalityConfig, encode_fn, seed: int,
                   chunk: int = 16, encoder_id: str = "") -> Path:
    """A copy of `dataset` whose observations are the frozen encoder's Gaussians (N, 14).

    The encoder is frozen, so its output for a dataset step never changes: computing it once
    here (rather than inside every gradient step) is exact and makes training as cheap as for
    point clouds. Evaluation runs the encoder live, inside the rollout's jit. An existing `out`
    is reused only if it was made from the same dataset, encoder (`encoder_id`), Gaussian
    count, workspace crop and depth source; otherwise it is encoded again.
    """
    crop = [list(mod.workspace.low), list(mod.workspace.high)] if mod.crop_gaussians else None
    made_from = {"source": dataset_fingerprint(dataset), "encoder_id": encoder_id, "num_gaussians": mod.num_points,
                 "seed": seed, "cropped_to": crop, "real_depth": mod.real_depth, "crop_fill": mod.crop_fill}
    if out.exists():
        import h5py

        with h5py.File(out, "r") as f:
            previous = f["data"].attrs.get("made_from")
        if previous is not None and json.loads(previous) == made_from:
            return out
        print(f"[run] {out} was encoded from other inputs; encoding again", flush=True)
    features = jax.jit(jax.vmap(lambda o, k: modalities.gaussian_features(o, k, mod, encode_fn)))
    raw_keys = [k for k in modalities.required_obs_keys(mod) if k not in mod.proprio_keys]
    key = jax.random.PRNGKey(seed)
    from tqdm import tqdm

    attrs = {"source": str(dataset), "encoded_with": "gsrl_jax.encoder (frozen)", "made_from": json.dumps(made_from)}
    with RobomimicDataset(dataset) as src, DatasetWriter(out, src.env_args, attrs=attrs) as dst:
        for i, name in enumerate(tqdm(src.demo_names(), desc="encode dataset", unit="demo")):
            demo = src.read_demo(name)
            steps = {k: np.concatenate([demo["obs"][k], demo["next_obs"][k][-1:]]) for k in raw_keys}
            n = len(demo["actions"]) + 1
            outs = []
            for start in range(0, n, chunk):
                part = {k: v[start:start + chunk] for k, v in steps.items()}
                pad = chunk - len(next(iter(part.values())))
                part = {k: np.concatenate([v, np.repeat(v[-1:], pad, 0)]) if pad else v for k, v in part.items()}
                keys = jax.random.split(jax.random.fold_in(key, i * 100_000 + start), chunk)
                outs.append(np.asarray(features(part, keys))[: chunk - pad])
            g = np.concatenate(outs).astype(np.float32)
            proprio = {k: demo["obs"][k] for k in mod.proprio_keys}
            next_proprio = {k: demo["next_obs"][k] for k in mod.proprio_keys}
            dst.add_demo({**{k: demo[k] for k in ("states", "actions", "rewards", "dones")},
                          "obs": {**proprio, "gaussians": g[:-1]},
                          "next_obs": {**next_proprio, "gaussians": g[1:]},
                          "model_file": demo.get("model_file", "")})
    return out


def select_keys(keys: tuple[str, ...]):
    """The training-side transform of a pre-encoded dataset: pass the policy's keys through."""
    def transform(obs, key):
        del key
        return {k: jnp.asarray(obs[k], jnp.float32) for k in keys}

    return transform


# ------------------------------------------------------------------------------------ stage 3
def _rewrite_fields(config, rewrite):
    """`config` with `rewrite(name, value)` applied to each of its fields, descending into nested
    config dataclasses wherever `rewrite` leaves a field as it was."""
    changes = {}
    for field in dataclasses.fields(config):
        value = getattr(config, field.name)
        new = rewrite(field.name, value)
        if new is value and dataclasses.is_dataclass(value) and not isinstance(value, type):
            new = _rewrite_fields(value, rewrite)
        if new is not value:
            changes[field.name] = new
    return dataclasses.replace(config, **changes) if changes else config


def _raise_learning_rates(config, floor: float):
    """Every `*_lr` field of a learner config (nested configs included) raised to >= floor."""
    return _rewrite_fields(config, lambda name, value: floor
                           if name.endswith("_lr") and isinstance(value, float) and value < floor else value)


# robomimic's image crop: 76x76 random crops of 84x84 images (CropRandomizer), a 76/84 ratio.
ROBOMIMIC_CROP_RATIO = 76 / 84


def _crop_for(config, image_size: int):
    """`config` with every observation encoder's crop scaled to `image_size` by robomimic's
    ratio (84 -> 76, the cpu preset's 32 -> 29); a fixed 76 cannot crop smaller images."""
    crop = round(image_size * ROBOMIMIC_CROP_RATIO)
    return _rewrite_fields(config, lambda name, value: dataclasses.replace(value, crop_size=crop)
                           if isinstance(value, ObsEncoderConfig) else value)


def _set_encoder_for(config, preset: Preset):
    """`config` with every observation encoder's set keypoints, precision and (unless 0) width the
    preset's."""
    sizes = {"set_keypoints": preset.set_keypoints, "set_compute_dtype": preset.set_compute_dtype,
             **({"set_dim": preset.set_width} if preset.set_width else {})}
    return _rewrite_fields(config, lambda name, value: dataclasses.replace(value, **sizes)
                           if isinstance(value, ObsEncoderConfig) else value)


def learner_config(algo: str, preset: Preset):
    config = _crop_for(_network_config(algo, preset), preset.image_size)
    config = _set_encoder_for(config, preset)
    if preset.learner_lr_floor > 0:
        config = _raise_learning_rates(config, preset.learner_lr_floor)
    if algo == "iris":
        config = dataclasses.replace(config, planner_vae=dataclasses.replace(
            config.planner_vae, kl_weight=preset.planner_kl_weight))
    return config


def _network_config(algo: str, preset: Preset):
    config = learner(algo).Config()
    if not preset.small_networks:
        return config
    small = config.encoder.small()
    if algo == "bcq":
        return dataclasses.replace(config, encoder=small, critic_dims=(64, 64), vae=dataclasses.replace(
            config.vae, encoder_dims=(128, 128), decoder_dims=(128, 128)))
    if algo == "iql":
        return dataclasses.replace(config, encoder=small, critic_dims=(64, 64), actor_dims=(64, 64))
    value = dataclasses.replace(config.value, encoder=small, critic_dims=(64, 64), vae=dataclasses.replace(
        config.value.vae, encoder_dims=(128, 128), decoder_dims=(128, 128)))
    return dataclasses.replace(config, encoder=small, value=value, rnn_hidden=64, actor_dims=(64, 64),
                               planner_vae=dataclasses.replace(config.planner_vae, encoder_dims=(128, 128),
                                                               decoder_dims=(128, 128)))


def sequence_length(algo: str, config) -> int:
    if algo == "iris":
        return max(config.subgoal_horizon, config.rnn_horizon)
    return 1


def make_batch_transform(transform, seq: bool):
    """Raw dataset batch -> policy observations (the modality transform, vmapped, in a jit)."""
    per_obs = jax.vmap(jax.vmap(transform)) if seq else jax.vmap(transform)

    def apply(batch: Batch, key) -> Batch:
        lead = batch.actions.shape[:2] if seq else batch.actions.shape[:1]
        k1, k2 = jax.random.split(key)
        keys1 = jax.random.split(k1, int(np.prod(lead))).reshape(lead + (-1,))
        keys2 = jax.random.split(k2, int(np.prod(lead))).reshape(lead + (-1,))
        return batch.replace(obs=per_obs(batch.obs, keys1), next_obs=per_obs(batch.next_obs, keys2))

    return apply


# A dataset sampled on the device stays in its memory beside the learner; at most this much.
DEVICE_DATASET_BUDGET = 16 << 30


def device_batches(sampler: OfflineSampler, batch_transform):
    """key -> a transformed batch drawn and gathered on the device from the sampler's demos,
    which move there once (gsrl_jax.data.device_sampler)."""
    data = device_sampler.to_device(sampler)
    size, seq = sampler.config.batch_size, sampler.config.seq_length

    @jax.jit
    def draw(data, key):
        sample_key, transform_key = jax.random.split(key)
        return batch_transform(device_sampler.sample(data, sample_key, size, seq), transform_key)

    return lambda key: draw(data, key)


def modality_config(modality: str, task: str, cameras: tuple, preset: Preset) -> modalities.ModalityConfig:
    """The policy's observation transform at this preset's sizes (points, Gaussians, voxels)."""
    return modalities.ModalityConfig(
        modality=modality, camera_names=cameras, proprio_keys=modalities.proprio_keys_for(task),
        num_points=preset.num_points if modality == "points" else preset.num_gaussians,
        voxel_resolution=preset.voxel_resolution, workspace=TASK_SPECS[task].workspace,
        real_depth=preset.real_depth and modality == "gaussians", crop_fill=preset.gaussian_crop_fill)


def train_and_evaluate(args, preset: Preset, dataset: Path, size: int, encode_fn, workdir: Path, timer: Timer,
                       encoder_id: str = ""):
    from gsrl_jax.data.observe import make_observer
    from gsrl_jax.sim.env import EnvConfig, make_env

    algo = learner(args.algo)
    config = learner_config(args.algo, preset)
    seq_len = sequence_length(args.algo, config)
    env = make_env(args.task, EnvConfig(horizon=preset.horizon))
    cams = tuple(env.camera_names)
    mod_config = modality_config(args.modality, args.task, cams, preset)
    transform = modalities.make_transform(mod_config, encode_fn)
    batch_size = preset.voxel_batch_size if args.modality == "voxels" else preset.batch_size
    if args.modality == "gaussians":
        train_keys = tuple(mod_config.proprio_keys) + ("gaussians",)
        with timer.stage("encode_dataset"):
            dataset = encode_dataset(dataset, workdir / "encoded_dataset.hdf5", mod_config, encode_fn,
                                     args.seed, encoder_id=encoder_id)
        crash_point("encode_dataset")
        train_transform = select_keys(train_keys)
    else:
        train_keys, train_transform = modalities.required_obs_keys(mod_config), transform
    sampler_config = SamplerConfig(batch_size=batch_size, seq_length=seq_len, seed=args.seed)
    if preset.sample_on_device:
        sampler_config = dataclasses.replace(sampler_config, memory_budget_bytes=DEVICE_DATASET_BUDGET)
    sampler = OfflineSampler(dataset, train_keys, sampler_config)
    batch_transform = make_batch_transform(train_transform, seq_len > 1)
    prepare = jax.jit(batch_transform)
    next_batch = (device_batches(sampler, batch_transform) if preset.sample_on_device else
                  lambda key: prepare(sampler.sample(), key))
    mesh = parallel.make_mesh(args.devices) if args.devices > 1 else None
    update = parallel.data_parallel_update(algo.update_step, mesh)

    # Observation spec from one transformed sample.
    key = jax.random.PRNGKey(args.seed)
    example = jax.tree.map(lambda x: x[0], prepare(sampler.sample(2), key).obs)
    if seq_len > 1:
        example = jax.tree.map(lambda x: x[0], example)
    obs_spec = {k: jax.ShapeDtypeStruct(v.shape, v.dtype) for k, v in example.items()}
    init_key, eval_key, data_key = jax.random.split(jax.random.fold_in(key, 1), 3)
    state = algo.init(init_key, obs_spec, env.action_dim, config)

    # Resume.
    ckpt_dir = workdir / "learner" / "ckpt"
    progress_path = workdir / "progress.json"
    start, evaluations = 0, []
    key = {**run_key(args, preset), "encoder_id": encoder_id}
    records = {}
    if progress_path.exists():
        progress = json.loads(progress_path.read_text())
        check_resumable(progress.get("run_key", key), key, workdir)
        records = progress_records(progress)
    resume = resume_step(ckpt_dir, records)
    if resume is not None:
        record = records[resume]
        state = checkpoint.restore(ckpt_dir, state, resume)
        if record["sampler_rng"] is not None:  # None: draws on the device, keyed by the step
            sampler.set_rng_state(record["sampler_rng"])
        start, evaluations = resume, record["evaluations"]
        timer.previous = record.get("timings_s", {})
        print(f"[run] resumed learner at step {start} ({len(evaluations)} evaluations so far)", flush=True)
    records = {s: r for s, r in records.items() if s <= start}

    observer = make_observer(env, cams, size, size, depth=bool(set(modalities.required_obs_keys(mod_config))
                                                                & {camera_keys(c)["depth"] for c in cams}))

    def observe(env_state, k):
        return transform(observer(env.flat_state(env_state)), k)

    def frame(env_state):
        return observer(env.flat_state(env_state))[camera_keys(cams[0])["image"]]

    video_envs = min(preset.video_envs, preset.num_rollouts) if mesh is None else 0
    eval_config = evaluate.EvalConfig(num_rollouts=preset.num_rollouts, horizon=preset.horizon,
                                      video_envs=video_envs)
    rollout = evaluate.make_rollout(env, observe, algo.policy_step, algo.initial_policy_state, eval_config,
                                    frame_fn=frame if video_envs else None, mesh=mesh)
    video_path = workdir / "rollouts.gif"

    def run_eval(step: int):
        t0 = time.time()
        result = rollout(state, jax.random.fold_in(eval_key, step))
        record = {"step": step, **evaluate.summarize(result), "seconds": time.time() - t0,
                  # the first evaluation of a process also compiles the rollout
                  "includes_compile": not any(e.get("process") == os.getpid() for e in evaluations),
                  "process": os.getpid()}
        record["env_steps_per_s"] = preset.num_rollouts * (preset.horizon or env.horizon) / record["seconds"]
        evaluations.append(record)
        if result.frames is not None:
            # written with its evaluation, before the checkpoint of this step, so a process that
            # resumes after the last evaluation still has the video
            write_video(video_path, np.asarray(result.frames))
        crash_point("evaluate", step)
        print(f"[run] eval @ {step}: success {record['success_rate']:.2f} "
              f"({record['num_rollouts']} rollouts, {record['seconds']:.1f}s)", flush=True)

    from tensorboardX import SummaryWriter
    from tqdm import tqdm

    csv_path = workdir / "metrics.csv"
    truncate_metrics(csv_path, start)
    tb_dir = workdir / "tb"
    # events past the resumed step, logged by a process that died before its next checkpoint,
    # are purged (hidden by TensorBoard) from the older events files
    resumed_tb = tb_dir.is_dir() and any(tb_dir.iterdir())
    tb = SummaryWriter(str(tb_dir), purge_step=start + 1 if resumed_tb else None)
    csv_file = open(csv_path, "a", newline="")
    log_every = min(50, preset.checkpoint_every)  # every checkpoint interval has its rows
    writer = None
    bar = tqdm(total=preset.learner_steps, initial=start, desc=f"{args.algo}/{args.modality}", unit="step")
    t_train = time.time()
    if timer.clock is not None:
        timer.clock.label = "learner"

    def learner_seconds():  # this process's training loop so far, on top of earlier calls
        return timer.seconds.get("learner_train", 0.0) + time.time() - t_train

    for step in range(start + 1, preset.learner_steps + 1):
        batch = next_batch(jax.random.fold_in(data_key, step))
        state, metrics = update(state, batch)
        if step % log_every == 0 or step == preset.learner_steps:
            row = {"step": step, **{k: float(v) for k, v in metrics.items()}}
            if writer is None:
                writer = csv.DictWriter(csv_file, fieldnames=list(row))
                if csv_file.tell() == 0:
                    writer.writeheader()
            writer.writerow({k: row.get(k) for k in writer.fieldnames})
            csv_file.flush()
            for k, v in row.items():
                if k != "step":
                    tb.add_scalar(k, v, step)
        bar.update(1)
        if step % preset.eval_every == 0 or step == preset.learner_steps:
            with timer.stage("evaluate"):
                run_eval(step)
            tb.add_scalar("eval/success_rate", evaluations[-1]["success_rate"], step)
        if step % preset.checkpoint_every == 0 or step == preset.learner_steps:
            tb.flush()  # the curves up to a checkpoint survive a kill after it
            # the record first, then the checkpoint: every checkpoint on disk has its record
            records = {s: r for s, r in records.items() if s in set(checkpoint.all_steps(ckpt_dir))}
            records[step] = {"step": step, "sampler_rng": None if preset.sample_on_device else sampler.rng_state(),
                             "evaluations": list(evaluations),
                             "timings_s": timer.totals({"learner_train": learner_seconds()})}
            atomic_write_text(progress_path, json.dumps(
                {"step": step, "run_key": key, "records": {str(s): r for s, r in sorted(records.items())}}))
            crash_point("progress", step)
            checkpoint.save(ckpt_dir, step, state)
            crash_point("checkpoint", step)
    bar.close()
    csv_file.close()
    tb.close()
    timer.seconds["learner_train"] = learner_seconds()

    video = str(video_path) if video_envs and video_path.exists() else None
    return evaluations, {"obs_spec": {k: list(v.shape) for k, v in obs_spec.items()}, "batch_size": batch_size,
                         "seq_length": seq_len, "learner_config": repr(config), "video": video}


def progress_records(progress: dict) -> dict[int, dict]:
    """progress.json's record per checkpoint step (a single-record file counts as one record)."""
    if "records" in progress:
        return {int(s): r for s, r in progress["records"].items()}
    if "step" in progress and "sampler_rng" in progress:
        return {int(progress["step"]): progress}
    return {}


def resume_step(ckpt_dir: Path, records: dict[int, dict]) -> int | None:
    """The latest checkpoint with a progress record. Checkpoints after it (left by a process
    killed between a checkpoint and its record) are deleted: the rerun makes them again."""
    steps = checkpoint.all_steps(ckpt_dir)
    usable = [s for s in steps if s in records]
    resume = max(usable) if usable else None
    stale = [s for s in steps if resume is None or s > resume]
    if stale:
        print(f"[run] checkpoints {stale} have no progress record; redoing the steps after "
              f"{resume or 0}", flush=True)
        for s in stale:
            checkpoint.delete(ckpt_dir, s)
    return resume


def truncate_metrics(path: Path, step: int) -> None:
    """Drop metrics.csv's rows past `step` (logged after the checkpoint a run resumes from)."""
    if not path.exists():
        return
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    if not rows:
        return
    header, body = rows[0], rows[1:]
    kept = [r for r in body if r and int(float(r[0])) <= step]
    if len(kept) == len(body):
        return
    if step == 0 or not kept:
        path.unlink()
        return
    import io

    buf = io.StringIO()
    csv.writer(buf).writerows([header, *kept])
    atomic_write_text(path, buf.getvalue())


# ------------------------------------------------------------------------------------ stage 4
def write_video(path: Path, frames: np.ndarray) -> str:
    """Tile the envs' episodes side by side into one gif (frames (E, T, H, W, 3))."""
    import imageio.v2 as imageio

    tiled = np.concatenate(list(frames), axis=2)  # (T, H, E*W, 3)
    with atomic_path(path) as tmp:
        imageio.mimsave(tmp, list(tiled), format="GIF", duration=0.05)
    return str(path)


def plot_curve(path: Path, evaluations: list, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 3.2))
    ax.plot([e["step"] for e in evaluations], [100 * e["success_rate"] for e in evaluations], "o-")
    ax.set_xlabel("gradient steps")
    ax.set_ylabel("success rate (%)")
    ax.set_ylim(-5, 105)
    ax.set_title(title)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=100)
    plt.close(fig)


def run(args: argparse.Namespace) -> int:
    preset = getattr(args, "preset_obj", None) or PRESETS[args.preset]
    workdir = run_dir(args, preset)
    workdir.mkdir(parents=True, exist_ok=True)
    with RunLock(workdir):
        done = workdir / "results.json"
        if done.exists():
            previous = json.loads(done.read_text())
            if (previous.get("config", {}).get("preset") == dataclasses.asdict(preset)
                    and previous.get("config", {}).get("dataset_arg") == run_key(args, preset)["dataset"]):
                print(f"[run] already complete: best success {100 * previous['best_success_rate']:.1f}% "
                      f"-> {done} (delete it to rerun)", flush=True)
                return 0
        with CompileClock() as clock:
            timer = Timer(clock)
            timer.processes = count_process(workdir)
            return _run(args, preset, workdir, timer)


def _run(args, preset: Preset, workdir: Path, timer: Timer) -> int:
    size = obs_image_size(args.modality, preset)
    with timer.stage("dataset"):
        dataset = ensure_dataset(args, preset, size)
    crash_point("dataset")
    encode_fn, encoder_info = None, None
    if args.modality == "gaussians":
        with timer.stage("encoder"):
            params, encoder_info = ensure_encoder(args, preset, dataset, size)
        crash_point("encoder")
        from gsrl_jax.encoder.model import encode

        encode_fn = functools.partial(encode, params, is_hand=encoder_is_hand(args.task))
    evaluations, info = train_and_evaluate(args, preset, dataset, size, encode_fn, workdir, timer,
                                           encoder_id=encoder_info["fingerprint"] if encoder_info else "")
    best = max(evaluations, key=lambda e: e["success_rate"])
    results = {
        "task": args.task, "algo": args.algo, "modality": args.modality, "seed": args.seed,
        "preset": preset.name, "dataset": str(dataset), "image_size": size,
        "num_gaussians": preset.num_gaussians if args.modality == "gaussians" else None,
        "encoder": encoder_info,
        "evaluations": evaluations,
        "best_success_rate": best["success_rate"], "best_step": best["step"],
        "final_success_rate": evaluations[-1]["success_rate"],
        "config": {"preset": dataclasses.asdict(preset), "dataset_arg": run_key(args, preset)["dataset"],
                   **{k: v for k, v in info.items() if k != "video"}},
        "versions": versions(),
        # summed over the processes of a resumed run (each process's stages up to its last checkpoint)
        "timings_s": timer.totals(),
        # this process's compiles (tracing, lowering, backend), by stage and by jitted function
        "compile_s": {"per_stage": timer.clock.per_label(), "top_functions": timer.clock.top_functions()},
        "artifacts": {"video": info["video"], "curve": str(workdir / "learning_curve.png"),
                      "metrics_csv": str(workdir / "metrics.csv"), "tensorboard": str(workdir / "tb")},
    }
    plot_curve(workdir / "learning_curve.png", evaluations, f"{args.task} {args.algo} {args.modality}")
    crash_point("report")
    atomic_write_text(workdir / "results.json", json.dumps(results, indent=2, default=str))
    print(f"[run] {args.task}/{args.algo}/{args.modality} seed {args.seed}: best success "
          f"{100 * best['success_rate']:.1f}% (step {best['step']}), final "
          f"{100 * evaluations[-1]['success_rate']:.1f}%, {results['timings_s']['total'] / 60:.1f} min -> "
          f"{workdir / 'results.json'}", flush=True)
    return 0
