"""Stage 3 of a run: the learner's training loop with its evaluations, logging, checkpoints and
resume (see experiments/pipeline.py for the folder layout and the resume contract)."""

from __future__ import annotations

import csv
import dataclasses
import json
import os
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from gsrl_jax import evaluate, parallel
from gsrl_jax.data import device_sampler, modalities
from gsrl_jax.data.encoded_dataset import encode_dataset
from gsrl_jax.data.robomimic_io import camera_keys
from gsrl_jax.data.sampler import OfflineSampler, SamplerConfig
from gsrl_jax.data.scene_shift import shift_batch
from gsrl_jax.io_utils import atomic_path, atomic_write_text
from gsrl_jax.metrics_log import MetricsLog
from gsrl_jax.rl import checkpoint, object_targets
from gsrl_jax.rl.registry import learner
from gsrl_jax.sim.specs import TASK_SPECS
from gsrl_jax.types import Batch

from experiments.crash_points import crash_point
from experiments.learner_configs import learner_config, sequence_length
from experiments.presets import Preset, render_config
from experiments.run_keys import check_resumable, run_key
from experiments.stage_timer import Timer


def select_keys(keys: tuple[str, ...]):
    """The training-side transform of a pre-encoded dataset: pass the policy's keys through."""
    def transform(obs, key):
        del key
        return {k: jnp.asarray(obs[k], jnp.float32) for k in keys}

    return transform


def with_object_target(transform):
    """`transform` with the dataset's object state passed on as the training target
    object_targets.OBJECT_TARGET (the learner's auxiliary loss; the policy never sees it)."""
    def apply(obs, key):
        return {**transform(obs, key),
                object_targets.OBJECT_TARGET: jnp.asarray(obs[object_targets.DATASET_KEY], jnp.float32)}

    return apply


def make_batch_transform(transform, seq: bool, scene_shift: float = 0.0):
    """Raw dataset batch -> policy observations (the modality transform, vmapped, in a jit), then
    with `scene_shift` > 0 a random horizontal translation of each sample's scene (scene_shift)."""
    per_obs = jax.vmap(jax.vmap(transform)) if seq else jax.vmap(transform)

    def apply(batch: Batch, key) -> Batch:
        lead = batch.actions.shape[:2] if seq else batch.actions.shape[:1]
        k1, k2 = jax.random.split(key)
        keys1 = jax.random.split(k1, int(np.prod(lead))).reshape(lead + (-1,))
        keys2 = jax.random.split(k2, int(np.prod(lead))).reshape(lead + (-1,))
        batch = batch.replace(obs=per_obs(batch.obs, keys1), next_obs=per_obs(batch.next_obs, keys2))
        if scene_shift > 0:  # its own key, so that runs without it draw what they always drew
            batch = shift_batch(batch, jax.random.fold_in(key, 2), scene_shift)
        return batch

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


def batch_source(sampler: OfflineSampler, batch_transform, on_device: bool, prepare=None):
    """key -> a transformed training batch: drawn on the device (device_batches), or drawn in
    numpy and transformed by `prepare` (jit(batch_transform) unless given)."""
    if on_device:
        return device_batches(sampler, batch_transform)
    prepare = prepare or jax.jit(batch_transform)
    return lambda key: prepare(sampler.sample(), key)


def modality_config(modality: str, task: str, cameras: tuple, preset: Preset) -> modalities.ModalityConfig:
    """The policy's observation transform at this preset's sizes (points, Gaussians, voxels)."""
    return modalities.ModalityConfig(
        modality=modality, camera_names=cameras, proprio_keys=modalities.proprio_keys_for(task),
        num_points=preset.num_points if modality == "points" else preset.num_gaussians,
        voxel_resolution=preset.voxel_resolution, workspace=TASK_SPECS[task].workspace,
        real_depth=preset.real_depth and modality == "gaussians", crop_fill=preset.gaussian_crop_fill)


def evaluation_look(dataset: Path, preset: Preset):
    """The RenderConfig the evaluation draws its cameras with: the preset's look, which must be
    the one the dataset's images were drawn with where the file records it (a robomimic file
    from robosuite records none). Raises ValueError naming both where they differ."""
    from gsrl_jax.data.observe import recorded_render_config
    from gsrl_jax.data.robomimic_io import RobomimicDataset

    look = render_config(preset)
    with RobomimicDataset(dataset) as ds:
        recorded = recorded_render_config(ds.data_attrs)
    if recorded is not None and recorded != look:
        raise ValueError(f"{dataset}: its images were drawn with {recorded}, the preset's "
                         f"render_look={preset.render_look!r} draws {look}: the policy would be evaluated on "
                         "another look than it trained on")
    return look


def train_and_evaluate(args, preset: Preset, dataset: Path, size: int, encode_fn, workdir: Path, timer: Timer,
                       encoder_id: str = "", replacements_ahead=None):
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
    raw_dataset = dataset
    if args.modality == "gaussians":
        train_keys = tuple(mod_config.proprio_keys) + ("gaussians",)
        with timer.stage("encode_dataset"):
            dataset = encode_dataset(dataset, workdir / "encoded_dataset.hdf5", mod_config, encode_fn,
                                     args.seed, encoder_id=encoder_id)
        crash_point("encode_dataset")
        train_transform = select_keys(train_keys)
    else:
        train_keys, train_transform = modalities.required_obs_keys(mod_config), transform
    if getattr(config, "aux_object_weight", 0.0) > 0:
        if object_targets.DATASET_KEY not in train_keys:
            train_keys = tuple(train_keys) + (object_targets.DATASET_KEY,)
        train_transform = with_object_target(train_transform)
    sampler_config = SamplerConfig(batch_size=batch_size, seq_length=seq_len, seed=args.seed)
    if preset.sample_on_device:
        sampler_config = dataclasses.replace(sampler_config, memory_budget_bytes=DEVICE_DATASET_BUDGET)
    sampler = OfflineSampler(dataset, train_keys, sampler_config)
    batch_transform = make_batch_transform(train_transform, seq_len > 1, preset.scene_shift)
    prepare = jax.jit(batch_transform)
    next_batch = batch_source(sampler, batch_transform, preset.sample_on_device, prepare)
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
                                                                & {camera_keys(c)["depth"] for c in cams}),
                             render=evaluation_look(raw_dataset, preset))

    def observe(env_state, k):
        return transform(observer(env.flat_state(env_state)), k)

    def frame(env_state):
        return observer(env.flat_state(env_state))[camera_keys(cams[0])["image"]]

    video_envs = min(preset.video_envs, preset.num_rollouts) if mesh is None else 0
    eval_config = evaluate.EvalConfig(num_rollouts=preset.num_rollouts, horizon=preset.horizon,
                                      video_envs=video_envs)
    rollout = evaluate.make_rollout(env, observe, algo.policy_step, algo.initial_policy_state, eval_config,
                                    frame_fn=frame if video_envs else None, mesh=mesh)
    if preset.compile_eval_ahead and start < preset.learner_steps:
        # the evaluation's compile runs beside the stages up to the first evaluation, on a state
        # of the structure it will be given
        if timer.clock is not None:
            timer.clock.thread_labels[evaluate.COMPILE_THREAD] = "evaluate"
        rollout.compile_ahead(state)
    pretraining = None
    if resume is None and preset.object_pretrain_steps > 0:
        replaced = None
        if preset.object_pretrain_replacements > 0:
            replaced = replaced_views(raw_dataset, workdir, preset, args.seed, mod_config, encode_fn, timer,
                                      encoder_id, replacements_ahead)
        state, pretraining = _pretrain(algo, state, config, dataset, train_keys, train_transform, sampler_config,
                                       seq_len, preset, obs_spec, jax.random.fold_in(init_key, 1), timer, args.task,
                                       replaced)
    elif resume is not None:
        # the pretraining ran in an earlier process, before its first checkpoint; its record
        # travels in the progress records so that results.json still reports it
        pretraining = records[resume].get("object_pretraining")

    if precomputes_features(preset, args.modality, config):
        # the encoder's inputs from a file's step: Gaussians are stored encoded, voxels are made
        # from the step's images and depth (a deterministic transform: its key is unused)
        inputs = None if args.modality == "gaussians" else (lambda obs: transform(obs, jax.random.PRNGKey(0)))
        with timer.stage("frozen_features"):
            sampler, batch_transform = frozen_feature_sampler(dataset, workdir, state, sampler, train_keys,
                                                              sampler_config, seq_len, preset, inputs)
        next_batch = batch_source(sampler, batch_transform, preset.sample_on_device)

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
    metrics_log = MetricsLog(csv_path)
    log_every = min(50, preset.checkpoint_every)  # every checkpoint interval has its rows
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
            metrics_log.write(row)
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
                             "evaluations": list(evaluations), "object_pretraining": pretraining,
                             "timings_s": timer.totals({"learner_train": learner_seconds()})}
            atomic_write_text(progress_path, json.dumps(
                {"step": step, "run_key": key, "records": {str(s): r for s, r in sorted(records.items())}}))
            crash_point("progress", step)
            checkpoint.save(ckpt_dir, step, state)
            crash_point("checkpoint", step)
    bar.close()
    tb.close()
    timer.seconds["learner_train"] = learner_seconds()

    video = str(video_path) if video_envs and video_path.exists() else None
    return evaluations, {"obs_spec": {k: list(v.shape) for k, v in obs_spec.items()}, "batch_size": batch_size,
                         "seq_length": seq_len, "learner_config": repr(config), "video": video,
                         **({"object_pretraining": pretraining} if pretraining else {})}


def precomputes_features(preset: Preset, modality: str, config) -> bool:
    """Does the learner train on its frozen encoder's features computed once
    (experiments/frozen_features.py)? For a learner with a frozen pretrained encoder whose
    inputs are the same at every draw of a step, and whose batches no transform changes (no
    scene shift): pre-encoded Gaussians, and voxels (a fixed function of the step's images and
    depth). Point clouds are a fresh random sample of the step's points at every draw, and
    images are randomly cropped in training, so theirs are computed per batch."""
    return (getattr(config, "freeze_encoder", False) and preset.object_pretrain_steps > 0
            and modality in ("gaussians", "voxels") and preset.scene_shift == 0)


def frozen_feature_sampler(dataset: Path, workdir: Path, state, sampler: OfflineSampler, train_keys,
                           sampler_config: SamplerConfig, seq_len: int, preset: Preset, inputs=None):
    """-> (a sampler over the dataset's frozen features that continues `sampler`'s random
    stream, so that it draws the same steps, and its batch transform). `inputs(obs of one step)
    -> the encoder's inputs` (default: the file's keys as they are, as float32)."""
    from experiments.frozen_features import write_frozen_features
    from gsrl_jax.rl.common import FROZEN_FEATURES_KEY

    kept = tuple(k for k in train_keys if k == object_targets.DATASET_KEY)
    path = write_frozen_features(dataset, workdir / "frozen_features.hdf5", state,
                                 tuple(k for k in train_keys if k not in kept), kept, obs_transform=inputs)
    keys = (FROZEN_FEATURES_KEY,) + kept
    features = OfflineSampler(path, keys, sampler_config)
    features.set_rng_state(sampler.rng_state())
    transform = select_keys((FROZEN_FEATURES_KEY,))
    if kept:
        transform = with_object_target(transform)
    return features, make_batch_transform(transform, seq_len > 1)


def pretrains_on_replacements(preset: Preset) -> bool:
    """Does this run's object pretraining read re-placed views? Every learner's does where the
    preset asks for them."""
    return preset.object_pretrain_steps > 0 and preset.object_pretrain_replacements > 0


def replacements_path(workdir: Path) -> Path:
    return workdir / "object_replacements.hdf5"


def replacement_config(preset: Preset, seed: int):
    from gsrl_jax.data.object_replacement import ReplacementConfig

    return ReplacementConfig(per_state=preset.object_pretrain_replacements, seed=seed)


def replaced_views(raw_dataset: Path, workdir: Path, preset: Preset, seed: int, mod_config, encode_fn,
                   timer: Timer, encoder_id: str, ahead=None) -> Path:
    """The dataset's states re-rendered with their objects placed anew
    (gsrl_jax.data.object_replacement), in the learner's observation keys: for Gaussians
    encoded by the same frozen encoder as the dataset. `ahead` (replacements_ahead.ReplacementsAhead)
    is the same build already running on a background thread: this waits for it."""
    from gsrl_jax.data.object_replacement import build_replacements

    with timer.stage("object_replacements"):
        if ahead is not None:
            record = ahead.result()
        else:
            record = build_replacements(raw_dataset, replacements_path(workdir), replacement_config(preset, seed))
        print(f"[run] object replacements: {json.dumps(record)}", flush=True)
    path = Path(record["path"])
    if encode_fn is not None:
        with timer.stage("encode_replacements"):
            path = encode_dataset(path, workdir / "encoded_replacements.hdf5", mod_config, encode_fn, seed + 1,
                                  encoder_id=encoder_id)
    return path


def _pretrain(algo, state, config, dataset, train_keys, train_transform, sampler_config, seq_len, preset,
              obs_spec, key, timer, task: str, replaced: Path | None = None):
    """The learner's state with its observation encoder pretrained on the object state."""
    from experiments.object_pretraining_stage import pretrain_encoder
    from gsrl_jax.data.object_shift import layout_for

    keys = tuple(train_keys)
    transform = train_transform
    if object_targets.DATASET_KEY not in keys:
        keys += (object_targets.DATASET_KEY,)
    if not getattr(config, "aux_object_weight", 0.0) > 0:  # the target is not yet passed on
        transform = with_object_target(train_transform)
    with timer.stage("object_pretrain"):
        params, record = pretrain_encoder(
            dataset, keys, sampler_config, make_batch_transform(transform, False),  # object positions do not shift
            obs_spec, config.encoder, config.encoder_lr, preset.object_pretrain_steps, key,
            set_key=state.obs_info.modality if state.obs_info.modality in ("points", "gaussians") else None,
            shift=(layout_for(task), preset.object_pretrain_shift) if preset.object_pretrain_shift > 0 else None,
            replaced=None if replaced is None else (replaced, preset.object_pretrain_replaced_share),
            batch=preset.object_pretrain_batch)
    return algo.load_encoder(state, params), record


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


def write_video(path: Path, frames: np.ndarray) -> str:
    """Tile the envs' episodes side by side into one gif (frames (E, T, H, W, 3))."""
    import imageio.v2 as imageio

    tiled = np.concatenate(list(frames), axis=2)  # (T, H, E*W, 3)
    with atomic_path(path) as tmp:
        imageio.mimsave(tmp, list(tiled), format="GIF", duration=0.05)
    return str(path)
