"""The stages behind `experiments/run.py`: dataset -> encoder -> learner (+ evaluations) -> report.

This module runs them in order under the run folder's lock and writes the record. The learner's
stage is `experiments/learner_loop.py` (its config: `learner_configs.py`); what a folder was made
from is `run_keys.py`; dataset encoding is `gsrl_jax/data/encoded_dataset.py`; seconds per stage
are `stage_timer.py`; the crash points of the resume tests are `crash_points.py`.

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
`GSRL_JAX_CRASH_AT` injects a crash at a named point (`crash_points.crash_point`), for the tests.
"""

from __future__ import annotations

import argparse
import dataclasses
import errno
import fcntl
import functools
import json
import os
import platform
from importlib.metadata import version
from pathlib import Path

import jax

from gsrl_jax.compile_clock import CompileClock
from gsrl_jax.data.robomimic_io import RobomimicDataset, camera_keys, require_obs
from gsrl_jax.io_utils import atomic_path, atomic_write_text
from gsrl_jax.sim.specs import TASK_SPECS

from experiments.crash_points import crash_point
from experiments.learner_loop import (pretrains_on_replacements, replacement_config, replacements_path,
                                     train_and_evaluate)
from experiments.presets import PRESETS, Preset, render_config
from experiments.replacements_ahead import THREAD as REPLACEMENTS_THREAD, ReplacementsAhead
from experiments.run_keys import ENCODER_FIELDS, dataset_fingerprint, fingerprint, params_fingerprint, run_key
from experiments.stage_timer import Timer



def task_cameras(task: str) -> tuple[str, ...]:
    return TASK_SPECS[task].camera_names


# ------------------------------------------------------------------------------------ helpers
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
    from gsrl_jax.sim.render import renderer_tag

    tag = "" if preset.demo_horizon is None else f"_h{preset.demo_horizon}"
    if preset.demo_perturbation:
        tag += f"_dart{preset.demo_perturbation:g}"
    render = render_config(preset)
    # the renderer's version and look are in the name: images drawn otherwise are never reused
    name = f"{args.task}_{preset.num_demos}demos_{size}px{tag}_{renderer_tag(render)}_seed{args.seed}.hdf5"
    path = args.out / "cache" / "datasets" / name
    stats = generate(GenerateConfig(task=args.task, num_demos=preset.num_demos, image_size=size,
                                    batch_size=preset.demo_batch_size, seed=args.seed,
                                    horizon=preset.demo_horizon,
                                    perturbation=preset.demo_perturbation, render=render), path)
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
                           num_gaussians=preset.encoder_gaussians or None)
    train = TrainConfig(stage1_steps=preset.encoder_depth_steps, stage2_steps=preset.encoder_render_steps,
                        seed=args.seed, real_depth=preset.real_depth, eval_every=max(preset.encoder_render_steps // 4, 1),
                        ckpt_every=max(preset.encoder_render_steps // 4, 1),
                        raster=RasterConfig(capacity=preset.encoder_raster_capacity))
    params, curve = train_encoder(train_data, config, train, root, heldout)
    return params, {"workdir": str(root), "steps": preset.encoder_depth_steps + preset.encoder_render_steps,
                    "psnr": (curve[-1].get("psnr") if curve else None), "fingerprint": params_fingerprint(params)}


# ------------------------------------------------------------------------------------ stage 3
# ------------------------------------------------------------------------------------ stage 4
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
    ahead = None
    if (preset.replacements_ahead and pretrains_on_replacements(preset)
            and not (workdir / "progress.json").exists()):  # a resumed run may be past the pretraining
        if timer.clock is not None:
            timer.clock.thread_labels[REPLACEMENTS_THREAD] = "object_replacements"
        ahead = ReplacementsAhead(dataset, replacements_path(workdir), replacement_config(preset, args.seed))
    encode_fn, encoder_info = None, None
    if args.modality == "gaussians":
        with timer.stage("encoder"):
            params, encoder_info = ensure_encoder(args, preset, dataset, size)
        crash_point("encoder")
        from gsrl_jax.encoder.model import encode

        encode_fn = functools.partial(encode, params, is_hand=encoder_is_hand(args.task))
    evaluations, info = train_and_evaluate(args, preset, dataset, size, encode_fn, workdir, timer,
                                           encoder_id=encoder_info["fingerprint"] if encoder_info else "",
                                           replacements_ahead=ahead)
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
