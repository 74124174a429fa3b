#!/usr/bin/env python3
"""Score a finished run's policy in robosuite 1.5.1 itself, beside the MJX port, from the same states.

    python experiments/eval_robosuite.py RUN_DIR [--rollouts 24] [--workers 2] [--checkpoint final]

RUN_DIR is a folder `experiments/run.py` finished (it holds results.json and learner/ckpt). The
learner is restored from its checkpoint (the last one, `best` or a step), with the run's frozen
encoder for Gaussians. The MJX evaluation is run again at that step's evaluation key (so with the
run's own rollout count it reproduces the success rate the run recorded, rollout by rollout), and
its initial states and per-step keys drive N robosuite rollouts in worker processes
(gsrl_jax/robosuite_eval.py). Writes RUN_DIR/robosuite_eval.json: both success rates, the
per-rollout agreement table and the seconds per rollout.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path


import gsrl_jax  # noqa: E402,F401  (sets XLA flags before jax starts)

REPORT_NAME = "robosuite_eval.json"
# --images port: robosuite's physics with the port's renders, a report of its own
PORT_IMAGES_REPORT_NAME = "robosuite_eval_port_images.json"


class RunFolderError(ValueError):
    """A folder that is not a finished run, or lacks what the evaluation needs."""


def checkpoint_steps(ckpt_dir: Path) -> list[int]:
    """The steps orbax holds under ckpt_dir (one numbered folder per finished checkpoint)."""
    if not ckpt_dir.is_dir():
        return []
    return sorted(int(p.name) for p in ckpt_dir.iterdir() if p.is_dir() and p.name.isdigit())


def read_run(run_dir: Path) -> dict:
    """results.json of a finished run, checked for what the evaluation reads."""
    if not run_dir.is_dir():
        raise RunFolderError(f"{run_dir} is not a directory")
    path = run_dir / "results.json"
    if not path.is_file():
        raise RunFolderError(f"{run_dir} has no results.json: not a finished run.py folder")
    try:
        results = json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise RunFolderError(f"{path} is not valid JSON ({err})") from None
    missing = [k for k in ("task", "algo", "modality", "seed", "image_size", "evaluations", "config")
               if k not in results]
    if not missing and "preset" not in results["config"]:
        missing.append("config.preset")
    if missing:
        raise RunFolderError(f"{path} lacks {missing}: not written by experiments/run.py")
    if results["modality"] == "gaussians" and not (results.get("encoder") or {}).get("workdir"):
        raise RunFolderError(f"{path}: a Gaussians run without encoder.workdir (the frozen encoder)")
    return results


def choose_step(results: dict, steps: list[int], which: str, ckpt_dir: Path) -> int:
    if not steps:
        raise RunFolderError(f"no learner checkpoint under {ckpt_dir}")
    if which == "final":
        return steps[-1]
    if which == "best":
        step = int(results.get("best_step", -1))
    else:
        try:
            step = int(which)
        except ValueError:
            raise RunFolderError(f"--checkpoint {which!r}: expected final, best or a step number") from None
    if step not in steps:
        raise RunFolderError(f"--checkpoint {which}: no checkpoint of step {step} under {ckpt_dir} "
                             f"(kept: {steps})")
    return step


def evaluation_key(seed: int, step: int):
    """The key of the run's evaluation at `step` (learner_loop.train_and_evaluate's eval_key, folded
    with the step as run_eval folds it)."""
    import jax

    key = jax.random.PRNGKey(seed)
    _, eval_key, _ = jax.random.split(jax.random.fold_in(key, 1), 3)
    return jax.random.fold_in(eval_key, step)


def prepare(run_dir: Path, results: dict, step: int, rollouts: int | None = None, horizon: int | None = None,
            workers: int = 2, images: str = "robosuite"):
    """Everything both backends need for one run at one checkpoint step: the MJX rollout as the
    run's evaluation builds it (observer, transform, make_rollout), the restored learner, the
    evaluation key, and the robosuite side's picklable configs."""
    import types

    import jax

    from gsrl_jax import evaluate
    from gsrl_jax import robosuite_eval as rse
    from gsrl_jax.data.observe import make_observer
    from gsrl_jax.data.robomimic_io import camera_keys
    from gsrl_jax.rl import object_targets
    from gsrl_jax.sim.env import EnvConfig, make_env

    from experiments import learner_configs, learner_loop, pipeline
    from experiments.presets import preset_from_record, render_config

    try:
        preset = preset_from_record(results["config"]["preset"])
    except TypeError as err:
        raise RunFolderError(f"{run_dir}/results.json: config.preset is not a preset of this version ({err})") from None
    task, algo_name, modality, seed = results["task"], results["algo"], results["modality"], int(results["seed"])
    n = rollouts or preset.num_rollouts
    if n < 1 or workers < 0:
        raise ValueError(f"rollouts must be >= 1 and workers >= 0, got {n}, {workers}")
    env = make_env(task, EnvConfig(horizon=preset.horizon))
    horizon = horizon or preset.horizon or env.horizon
    cams = tuple(env.camera_names)
    size = int(results["image_size"])
    mod = learner_loop.modality_config(modality, task, cams, preset)
    encoder_dir = str(Path(results["encoder"]["workdir"]) / "encoder") if modality == "gaussians" else None
    is_hand = pipeline.encoder_is_hand(task) if modality == "gaussians" else None
    learner_config = learner_configs.learner_config(algo_name, preset)
    ckpt_dir = Path(run_dir) / "learner" / "ckpt"

    transform = rse.policy_transform(mod, encoder_dir, is_hand)
    look = render_config(preset)  # the run's own look, so the MJX side reproduces its evaluation
    observe = rse.make_mjx_observe(env, mod, transform, size, look)
    state0 = jax.eval_shape(env.reset, jax.random.PRNGKey(0))
    obs_spec = rse.obs_spec_of(jax.eval_shape(observe, state0, jax.random.PRNGKey(0)))
    recorded = {k: list(v) for k, v in results["config"].get("obs_spec", {}).items()}
    # training-only targets (the auxiliary object loss) are in the learner's spec, never observed
    trained, targets = object_targets.split(recorded)
    if trained and trained != {k: list(s) for k, s, _ in obs_spec}:
        raise RunFolderError(f"{run_dir}: the run trained on observations {trained}, but this code makes "
                             f"{ {k: list(s) for k, s, _ in obs_spec} }")
    obs_spec = tuple(sorted(obs_spec + tuple((k, tuple(v), "float32") for k, v in targets.items())))
    algo, state = rse.restore_learner(algo_name, learner_config, obs_spec, env.action_dim, str(ckpt_dir), step)
    frame_fn, video_envs = None, min(preset.video_envs, n)
    if video_envs:  # the run's rollout carried frames: the same program, so its compile cache serves
        frame_observer = make_observer(env, cams, size, size, depth=rse.needs_depth(mod), render=look)
        frame_fn = lambda s: frame_observer(env.flat_state(s))[camera_keys(cams[0])["image"]]  # noqa: E731
    rollout = evaluate.make_rollout(env, observe, algo.policy_step, algo.initial_policy_state,
                                    evaluate.EvalConfig(num_rollouts=n, horizon=horizon, video_envs=video_envs),
                                    frame_fn=frame_fn)
    spec = rse.LearnerPolicySpec(algo=algo_name, learner_config=learner_config, obs_spec=obs_spec,
                                 action_dim=env.action_dim, checkpoint_dir=str(ckpt_dir), step=step,
                                 modality=mod, encoder_dir=encoder_dir, encoder_is_hand=is_hand)
    backend = rse.BackendConfig(task=task, image_size=size, depth=rse.needs_depth(mod), horizon=horizon,
                                camera_names=cams, compilation_cache_dir=rse.default_compilation_cache(),
                                images=images, port_look=preset.render_look)
    return types.SimpleNamespace(preset=preset, task=task, algo=algo_name, modality=modality, seed=seed, n=n,
                                 horizon=horizon, env=env, cams=cams, size=size, state=state, rollout=rollout,
                                 key=evaluation_key(seed, step), spec=spec, backend=backend, step=step)


def evaluate_run(run_dir: Path, rollouts: int | None = None, workers: int = 2, checkpoint: str = "final",
                 horizon: int | None = None, write: bool = True, images: str = "robosuite") -> dict:
    """Both backends on one finished run; returns (and writes) the report. `images="port"` feeds
    the robosuite rollouts the port's renders of robosuite's state (the run's look), so that
    only the physics differs from the MJX side."""
    import threading

    import numpy as np

    from gsrl_jax import evaluate
    from gsrl_jax import robosuite_eval as rse
    from gsrl_jax.io_utils import atomic_write_text

    from experiments import learner_configs, learner_loop, pipeline

    run_dir = Path(run_dir)
    results = read_run(run_dir)
    ckpt_dir = run_dir / "learner" / "ckpt"
    step = choose_step(results, checkpoint_steps(ckpt_dir), checkpoint, ckpt_dir)
    ctx = prepare(run_dir, results, step, rollouts, horizon, workers, images)
    n, horizon = ctx.n, ctx.horizon
    print(f"[eval_robosuite] {run_dir.name}: step {step}, {n} rollouts of {horizon} steps, {workers} workers, "
          f"images drawn by {images}", flush=True)

    # robosuite, from the MJX evaluation's initial states and per-step keys; its workers start
    # (build, compile) while this process compiles and runs the MJX rollout
    flats, keys = rse.initial_states(ctx.env, ctx.key, n)
    box: dict = {}

    def robosuite_side():
        t1 = time.time()
        try:
            box["rows"] = rse.run_rollouts(ctx.backend, ctx.spec, flats, keys, workers=workers, progress=lambda r: print(
                f"[eval_robosuite] robosuite rollout {r['index']}: success {r['success']} "
                f"({r['episode_length']} steps, {r['seconds']:.1f} s)", flush=True))
        except BaseException as err:  # re-raised in the main thread
            box["error"] = err
        box["wall_s"] = time.time() - t1

    thread = threading.Thread(target=robosuite_side, daemon=True)
    thread.start()
    t0 = time.time()
    mjx = ctx.rollout(ctx.state, ctx.key)
    mjx_success = np.asarray(mjx.success)
    mjx_s = time.time() - t0
    recorded = next((e for e in results["evaluations"] if e.get("step") == step), None)
    reproduces = None
    if recorded is not None and n == ctx.preset.num_rollouts and horizon == (ctx.preset.horizon or ctx.env.horizon):
        reproduces = bool(abs(recorded["success_rate"] - float(mjx_success.mean())) < 1e-9)
    print(f"[eval_robosuite] mjx: {int(mjx_success.sum())}/{n} ({mjx_s:.0f} s incl. compile); the run recorded "
          f"{recorded['success_rate'] if recorded else None} at step {step}", flush=True)
    thread.join()
    if "error" in box:
        raise box["error"]
    rows = box["rows"]
    rs_summary = rse.summarize(rows)
    agree = rse.agreement(mjx_success, [r["success"] for r in rows])
    for row, r, length in zip(agree["table"], rows, np.asarray(mjx.episode_length)):
        row.update(mjx_episode_length=int(length), robosuite_episode_length=int(r["episode_length"]),
                   robosuite_seconds=round(float(r["seconds"]), 3))
    report = {
        "run_dir": str(run_dir.resolve()), "task": ctx.task, "algo": ctx.algo, "modality": ctx.modality,
        "seed": ctx.seed, "preset": ctx.preset.name, "checkpoint_step": step, "num_rollouts": n, "horizon": horizon,
        "image_size": ctx.size, "cameras": list(ctx.cams), "evaluation_key": np.asarray(ctx.key).tolist(),
        "robosuite_images": images, "render_look": ctx.preset.render_look,
        "mjx": {**evaluate.summarize(mjx), "seconds_incl_compile": mjx_s,
                "recorded_success_rate_at_step": recorded["success_rate"] if recorded else None,
                "reproduces_recorded": reproduces},
        "robosuite": {**rs_summary, "wall_s": box["wall_s"], "workers_requested": workers},
        "agreement": agree,
        "versions": {**pipeline.versions(), **rse.robosuite_versions()},
        "date_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }
    print(rse.format_table(agree), flush=True)
    print(f"[eval_robosuite] success: mjx {report['mjx']['success_rate']:.3f}, robosuite "
          f"{rs_summary['success_rate']:.3f}; {rs_summary['seconds_per_rollout']:.1f} s per robosuite rollout",
          flush=True)
    if write:
        out = run_dir / (PORT_IMAGES_REPORT_NAME if images == "port" else REPORT_NAME)
        atomic_write_text(out, json.dumps(report, indent=2, default=str))
        print(f"[eval_robosuite] -> {out}", flush=True)
    return report


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="eval_robosuite.py", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("run_dir", type=Path, help="a finished experiments/run.py folder")
    p.add_argument("--rollouts", type=int, default=None, help="episodes (default: the run's evaluation count)")
    p.add_argument("--workers", type=int, default=2, help="robosuite worker processes (0: this process)")
    p.add_argument("--checkpoint", default="final", help="final, best (if its checkpoint is kept) or a step")
    p.add_argument("--horizon", type=int, default=None, help="control steps (default: the run's evaluation horizon)")
    p.add_argument("--images", choices=("robosuite", "port"), default="robosuite",
                   help="who draws the robosuite rollouts' camera images: robosuite's renderer, or the port's "
                        "from robosuite's state (then only the physics differs from the MJX side; the report "
                        f"goes to {PORT_IMAGES_REPORT_NAME})")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.rollouts is not None and args.rollouts < 1:
        print(f"eval_robosuite.py: error: --rollouts must be >= 1, got {args.rollouts}", file=sys.stderr)
        return 2
    if args.workers < 0:
        print(f"eval_robosuite.py: error: --workers must be >= 0, got {args.workers}", file=sys.stderr)
        return 2
    try:
        read_run(args.run_dir)  # a bad folder is named before jax or robosuite start
    except RunFolderError as err:
        print(f"eval_robosuite.py: error: {err}", file=sys.stderr)
        return 2
    import os

    import jax

    from gsrl_jax.io_utils import cache_dir

    if "JAX_COMPILATION_CACHE_DIR" not in os.environ:  # run.py's cache: its compiled rollout is reused
        jax.config.update("jax_compilation_cache_dir", str(cache_dir("xla")))
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 2.0)
    try:
        evaluate_run(args.run_dir, args.rollouts, args.workers, args.checkpoint, args.horizon, images=args.images)
    except RunFolderError as err:
        print(f"eval_robosuite.py: error: {err}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
