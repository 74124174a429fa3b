"""Batched expert demonstrations in the MJX port, written as a robomimic hdf5 dataset.

    python -m gsrl_jax.data.generate --task lift --num-demos 200 --out lift.hdf5 \
        [--image-size 84] [--multiview] [--batch-size 32]

1. A batch of envs is reset and driven by the task's scripted expert for at most `horizon`
   steps in one jit(vmap(lax.while_loop)), which stops once every env of the batch has succeeded
   and held. An episode counts when the task succeeds; it is kept up to its first success plus a
   short random hold (human PH demos stop soon after success), and episodes that went unstable
   or did not succeed within the horizon are dropped.
2. The kept episodes' states are re-rendered (robomimic `dataset_states_to_obs`: obs[t] from
   states[t], next_obs[t] from states[t + 1], the last one from the real final step) with the
   batched renderer, and saved as one part file per batch under `<out>.parts/` (each written
   atomically). A rerun resumes from the parts; batch i always uses key fold_in(seed, i).
3. With enough demos, the parts are assembled into `<out>` through `DatasetWriter` (temporary
   file, renamed when complete) and the parts folder is removed.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import shutil
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

import gsrl_jax  # noqa: F401  (XLA flags before jax starts)
import jax
import jax.numpy as jnp

from gsrl_jax.data.experts import make_expert
from gsrl_jax.data.experts.base import add_noise
from gsrl_jax.data.observe import batched_observer, observe_states
from gsrl_jax.data.robomimic_io import (
    DatasetError,
    DatasetWriter,
    RobomimicDataset,
    dones_mode_2,
    make_env_args,
)
from gsrl_jax.io_utils import atomic_path
from gsrl_jax.sim.render import RenderConfig, look_record, renderer_id
from gsrl_jax.sim.specs import TASKS


def _split_per_env(keys):
    """(B, 2) keys -> two (B, 2) key arrays: each env's key split in two."""
    return jnp.moveaxis(jax.vmap(lambda k: jax.random.split(k, 2))(keys), 1, 0)


def perturbation_scales(style_keys: jax.Array, perturbation: float) -> jax.Array:
    """Each env's DART noise scale, uniform in [0, perturbation], from its expert-style key (B, 2)
    -> (B,). Drawn from keys of their own, so the experts' draws are those of an unperturbed run."""
    return perturbation * jax.vmap(lambda k: jax.random.uniform(jax.random.fold_in(k, 1)))(style_keys)


@dataclass(frozen=True)
class GenerateConfig:
    task: str = "lift"
    num_demos: int = 200  # robomimic PH: 200 successful demos per task (paper Sec. V)
    batch_size: int = 16  # envs per batched rollout
    image_size: int = 84  # robomimic image datasets: 84 x 84
    camera_names: tuple[str, ...] | None = None  # None: the task's robomimic cameras
    depth: bool = True  # store <camera>_depth (the points/voxels baselines need GT depth)
    hold_steps: tuple[int, int] = (5, 15)  # steps kept after the first success
    render_chunk: int = 16  # states per renderer call
    compression: str | None = None  # e.g. "gzip" (robomimic --compress)
    seed: int = 0
    max_batches: int = 1000  # give up if the expert keeps failing
    # Control steps an expert episode may take; None: the task's robomimic horizon (400,
    # Transport 700). A scripted Lift demo succeeds in ~40-100 steps, so a short horizon only
    # cuts the batches where some expert fails (they otherwise run to the full horizon).
    horizon: int | None = None
    # DART's noise injection (Rollout): the largest per-episode scale of the noise added to the
    # executed arm deltas, in action units; 0 records the experts' own paths, as robomimic's
    # human demos are.
    perturbation: float = 0.0
    # The look of the stored images (gsrl_jax.sim.render.RenderConfig); the file records it, and
    # re-renderings of its states (training views, re-placed objects) follow it.
    render: RenderConfig = RenderConfig()

    def __post_init__(self):
        if not self.perturbation >= 0.0:
            raise ValueError(f"perturbation must be >= 0, got {self.perturbation}")
        if self.horizon is not None and self.horizon <= self.hold_steps[1]:
            raise ValueError(f"horizon must exceed the longest hold ({self.hold_steps[1]} steps), "
                             f"got {self.horizon}")


class Rollout:
    """Batched closed-loop rollouts of the expert, or replays of stored actions, in ONE compile.

    `run(keys, flat0, replay_actions, replay)` starts every env from its flat state `flat0`
    (robomimic `states` row) and steps it with the expert's action, or with
    `replay_actions[:, t]` where `replay` is set. The batch is stepped in a `lax.while_loop`
    that ends once every env has succeeded at least `stop_after` steps ago (None: the full
    horizon); entries past the stop stay zero. Sharing one traced function between generation,
    evaluation and replay avoids compiling the physics twice.

    With `perturbation` > 0 the expert's episodes are perturbed the way DART (Laskey et al., 2017,
    "DART: Noise Injection for Robust Imitation Learning") does it: each env draws a noise scale
    uniform in [0, perturbation], the env executes the expert's arm deltas plus Gaussian noise of
    that scale, and the expert's own action is what is recorded. The states then stray from the
    expert's path and the labels say how the expert steers back, which is what a cloned policy
    needs once its own errors move it off the demos. Replayed actions are never perturbed.

    Returns (states (B, H+1, S), actions (B, H, A), rewards (B, H), success (B, H), unstable (B,)).
    """

    def __init__(self, env, expert, horizon: int, stop_after: int | None = 0, perturbation: float = 0.0):
        if not perturbation >= 0.0:
            raise ValueError(f"perturbation must be >= 0 (a noise scale in action units), got {perturbation}")
        self.env, self.expert, self.horizon, self.stop_after = env, expert, horizon, stop_after
        self.perturbation = float(perturbation)
        self._reset = jax.jit(jax.vmap(lambda k: env.flat_state(env.reset(k))))
        self._run = jax.jit(self._run_impl)

    def _run_impl(self, keys, flat0, replay_actions, replay):
        env, expert, horizon, stop_after = self.env, self.expert, self.horizon, self.stop_after
        B = keys.shape[0]
        s = jax.vmap(env.state_from_flat)(flat0)  # == env.reset(k) for flat0 = reset_flats(k)
        k_style, k_loop = _split_per_env(keys)
        es = jax.vmap(expert.init)(k_style, s.obs)
        scale = perturbation_scales(k_style, self.perturbation) if self.perturbation > 0.0 else jnp.zeros((B,))
        bufs = {
            "flats": jnp.zeros((B, horizon + 1, flat0.shape[-1]), flat0.dtype).at[:, 0].set(flat0),
            "actions": jnp.zeros((B, horizon, env.action_dim), jnp.float32),
            "rewards": jnp.zeros((B, horizon), jnp.float32),
            "success": jnp.zeros((B, horizon), bool),
        }
        first = jnp.full((B,), horizon, jnp.int32)  # first success step per env
        unstable = jnp.zeros((B,), bool)

        def one_step(s, es, key, stored, use_stored, scale):
            key, k_act = jax.random.split(key)
            action, es = expert.act(es, s.obs, k_act)
            action = jnp.where(use_stored, stored.astype(action.dtype), action)
            executed = action
            if self.perturbation > 0.0:  # the experts' own jitter, on the executed action only
                executed = jnp.where(use_stored, action, add_noise(jax.random.fold_in(k_act, 1), action, scale))
            return env.step(s, executed), es, key, action

        def cond(carry):
            t, first = carry[0], carry[5]
            if stop_after is None:
                return t < horizon
            return (t < horizon) & ~jnp.all(first + stop_after < t)

        def body(carry):
            t, s, es, k, bufs, first, unstable = carry
            s, es, k, action = jax.vmap(one_step)(s, es, k, replay_actions[:, t], replay, scale)
            bufs = {
                "flats": bufs["flats"].at[:, t + 1].set(jax.vmap(env.flat_state)(s)),
                "actions": bufs["actions"].at[:, t].set(action.astype(jnp.float32)),
                "rewards": bufs["rewards"].at[:, t].set(s.reward.astype(jnp.float32)),
                "success": bufs["success"].at[:, t].set(s.success),
            }
            first = jnp.where(s.success & (first == horizon), t, first)
            return t + 1, s, es, k, bufs, first, unstable | s.info["unstable"]

        carry = (jnp.int32(0), s, es, k_loop, bufs, first, unstable)
        _, _, _, _, bufs, _, unstable = jax.lax.while_loop(cond, body, carry)
        return bufs["flats"], bufs["actions"], bufs["rewards"], bufs["success"], unstable

    def run_expert(self, keys):
        """Closed-loop expert episodes from robosuite-distributed resets drawn with `keys`."""
        k_reset, k_run = _split_per_env(keys)
        flat0 = self._reset(k_reset)
        B = keys.shape[0]
        zeros = jnp.zeros((B, self.horizon, self.env.action_dim), jnp.float32)
        return self._run(k_run, flat0, zeros, jnp.zeros((B,), bool))

    def compile_expert(self, batch_size: int):
        """`run_expert` for `batch_size` envs, compiled ahead of time (benchmarks time the
        compile apart from the run). Returns (fn(keys) -> run_expert's outputs, compile seconds)."""
        t0 = time.perf_counter()
        keys = jax.random.split(jax.random.PRNGKey(0), batch_size)
        k_reset, k_run = _split_per_env(keys)
        flat0 = jax.block_until_ready(self._reset(k_reset))  # compiles the reset too
        zeros = jnp.zeros((batch_size, self.horizon, self.env.action_dim), jnp.float32)
        no_replay = jnp.zeros((batch_size,), bool)
        run = self._run.lower(k_run, flat0, zeros, no_replay).compile()
        seconds = time.perf_counter() - t0

        def fn(keys):
            k_reset, k_run = _split_per_env(keys)
            return run(k_run, self._reset(k_reset), zeros, no_replay)

        return fn, seconds

    def replay(self, flat0, actions):
        """Stored actions (B, T, A) from stored first states (B, S); zeros after T."""
        flat0 = jnp.asarray(flat0, jnp.float32)
        B, T = actions.shape[:2]
        if T > self.horizon:
            raise ValueError(f"replay of {T} actions exceeds the horizon {self.horizon}")
        padded = np.zeros((B, self.horizon, self.env.action_dim), np.float32)
        padded[:, :T] = actions
        keys = jax.random.split(jax.random.PRNGKey(0), B)
        return self._run(keys, flat0, jnp.asarray(padded), jnp.ones((B,), bool))


def keep_length(success: np.ndarray, unstable: bool, hold: int) -> int:
    """Demo length: first success + 1 + hold steps (capped at the horizon); 0 to drop it."""
    hits = np.flatnonzero(success)
    if unstable or hits.size == 0:
        return 0
    return int(min(hits[0] + 1 + hold, success.shape[0]))


def _save_part(path: Path, demos: list[dict], meta: dict) -> None:
    arrays: dict[str, np.ndarray] = {"meta": np.array(json.dumps(meta))}
    for j, demo in enumerate(demos):
        for key in ("states", "actions", "rewards", "dones"):
            arrays[f"{j}/{key}"] = demo[key]
        for group in ("obs", "next_obs"):
            for key, value in demo[group].items():
                arrays[f"{j}/{group}/{key}"] = value
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            np.savez(f, **arrays)


def _load_part(path: Path) -> tuple[list[dict], dict]:
    with np.load(path) as z:
        meta = json.loads(str(z["meta"]))
        demos: dict[int, dict] = {}
        for name in z.files:
            if name == "meta":
                continue
            parts = name.split("/")
            demo = demos.setdefault(int(parts[0]), {"obs": {}, "next_obs": {}})
            if len(parts) == 2:
                demo[parts[1]] = z[name]
            else:
                demo[parts[1]][parts[2]] = z[name]
    return [demos[j] for j in sorted(demos)], meta


def _config_record(config: GenerateConfig) -> dict:
    rec = dataclasses.asdict(config)
    rec.pop("num_demos")  # asking for more demos later continues the same stream
    rec.pop("max_batches")
    rec.pop("render")
    rec["renderer"] = renderer_id(config.render)[1]  # parts rendered by another renderer do not resume
    if config.render != RenderConfig():
        rec["render_look"] = look_record(config.render)  # the default's record predates the field
    if rec["horizon"] is None:
        rec.pop("horizon")  # parts written before the field existed stay resumable
    if rec["perturbation"] == 0.0:
        rec.pop("perturbation")
    return json.loads(json.dumps(rec))


def generate(config: GenerateConfig, out: str | Path, progress: bool = True, env=None,
             rollout: "Rollout | None" = None) -> dict:
    """Write `out` with config.num_demos successful expert demos; returns generation stats."""
    from gsrl_jax.sim.env import make_env
    from gsrl_jax.sim.build import robosuite_xml

    out = Path(out)
    if rollout is not None and rollout.horizon != (config.horizon or rollout.env.horizon):
        raise ValueError(f"the given rollout runs {rollout.horizon} steps, the config asks for "
                         f"{config.horizon or rollout.env.horizon}")
    if rollout is not None and rollout.perturbation != config.perturbation:
        raise ValueError(f"the given rollout perturbs by {rollout.perturbation}, the config asks for "
                         f"{config.perturbation}")
    if out.exists():
        with RobomimicDataset(out) as existing:
            made_by = existing.data_attrs.get("renderer")
            wanted = renderer_id(config.render)[1]
            if made_by is not None and made_by != wanted:
                raise DatasetError(f"{out}: its images come from another renderer ({made_by!r}, now "
                                   f"{wanted!r}); remove it to regenerate")
            if len(existing.demos) >= config.num_demos:
                return {"path": str(out), "reused": True, "demos": len(existing.demos)}
        raise DatasetError(f"{out}: exists with fewer than {config.num_demos} demos; remove it "
                           "to regenerate")
    parts_dir = out.with_name(out.name + ".parts")
    parts_dir.mkdir(parents=True, exist_ok=True)
    record = _config_record(config)
    record_path = parts_dir / "config.json"
    if record_path.exists():
        old = json.loads(record_path.read_text())
        diff = {k: (old.get(k), v) for k, v in record.items() if old.get(k) != v}
        if diff:
            raise ValueError(f"{parts_dir}: holds parts made with other settings {diff} "
                             "(old, new); remove the folder or use the old settings")
    else:
        with atomic_path(record_path) as tmp:
            tmp.write_text(json.dumps(record, indent=2))

    env = env or make_env(config.task)
    expert = make_expert(config.task)
    cams = tuple(config.camera_names or env.camera_names)
    rollout = rollout or Rollout(env, expert, config.horizon or env.horizon, stop_after=config.hold_steps[1],
                                 perturbation=config.perturbation)
    observe = batched_observer(env, cams, config.image_size, config.image_size, config.depth, config.render)
    base_key = jax.random.PRNGKey(config.seed)

    parts = sorted(parts_dir.glob("batch_*.npz"))
    kept = attempts = 0
    for part in parts:
        with np.load(part) as z:
            meta = json.loads(str(z["meta"]))
        kept += meta["kept"]
        attempts += meta["attempts"]
    from tqdm import tqdm

    bar = tqdm(total=config.num_demos, initial=min(kept, config.num_demos), unit="demo",
               desc=f"{config.task} demos", disable=not progress)
    t_start = time.time()
    batch_index = len(parts)
    timing = {"rollout_s": 0.0, "render_s": 0.0}
    while kept < config.num_demos:
        if batch_index >= config.max_batches:
            raise RuntimeError(f"{config.task}: only {kept} successful demos after "
                               f"{batch_index} batches ({attempts} episodes)")
        keys = jax.random.split(jax.random.fold_in(base_key, batch_index), config.batch_size)
        t0 = time.time()
        flats, actions, rewards, success, unstable = jax.device_get(rollout.run_expert(keys))
        timing["rollout_s"] += time.time() - t0
        batch_rng = np.random.default_rng([config.seed, batch_index])
        demos = []
        t0 = time.time()
        for b in range(config.batch_size):
            length = keep_length(success[b], bool(unstable[b]),
                                 int(batch_rng.integers(config.hold_steps[0], config.hold_steps[1] + 1)))
            if not length:
                continue
            frames = observe_states(observe, flats[b, : length + 1], config.render_chunk)
            demos.append({
                "states": flats[b, :length].astype(np.float64),
                "actions": np.clip(actions[b, :length], -1, 1).astype(np.float64),
                "rewards": rewards[b, :length].astype(np.float64),
                "dones": dones_mode_2(success[b, :length]),
                "obs": {k: v[:-1] for k, v in frames.items()},
                "next_obs": {k: v[1:] for k, v in frames.items()},
            })
        timing["render_s"] += time.time() - t0
        meta = {"batch": batch_index, "attempts": config.batch_size, "kept": len(demos)}
        _save_part(parts_dir / f"batch_{batch_index:05d}.npz", demos, meta)
        attempts += config.batch_size
        kept += len(demos)
        bar.update(min(kept, config.num_demos) - bar.n)
        bar.set_postfix(success=f"{kept / max(attempts, 1):.2f}")
        batch_index += 1
    bar.close()

    env_kwargs = dict(env.env_kwargs)
    env_kwargs.update(camera_names=list(cams), camera_heights=config.image_size,
                      camera_widths=config.image_size, camera_depths=config.depth)
    env_args = make_env_args(env.env_name, env_kwargs)
    model_xml = robosuite_xml(config.task)
    with DatasetWriter(out, env_args, compression=config.compression,
                       attrs={"renderer": renderer_id(config.render)[1],
                              "render_look": json.dumps(look_record(config.render)),
                              "generator": "gsrl_jax.data.generate",
                              "generate_config": json.dumps(record)}) as writer:
        written = 0
        for part in sorted(parts_dir.glob("batch_*.npz")):
            demos, _ = _load_part(part)
            for demo in demos:
                if written == config.num_demos:
                    break
                writer.add_demo({**demo, "model_file": model_xml})
                written += 1
    shutil.rmtree(parts_dir)
    seconds = time.time() - t_start
    return {"path": str(out), "reused": False, "demos": config.num_demos, "episodes": attempts,
            "expert_success_rate": kept / max(attempts, 1), "seconds": seconds,
            "demos_per_min": 60.0 * config.num_demos / max(seconds, 1e-9), **timing}


def expert_success_rate(task: str, num_episodes: int, batch_size: int = 16, seed: int = 0,
                        env=None, rollout: Rollout | None = None) -> dict:
    """Closed-loop success of the task's expert in the MJX port (success at any step)."""
    from gsrl_jax.sim.env import make_env

    env = env or (rollout.env if rollout else make_env(task))
    rollout = rollout or Rollout(env, make_expert(task), env.horizon, stop_after=0)
    successes, lengths, t0 = [], [], time.time()
    for i in range(-(-num_episodes // batch_size)):
        keys = jax.random.split(jax.random.fold_in(jax.random.PRNGKey(seed), 10_000 + i), batch_size)
        _, _, _, success, unstable = jax.device_get(rollout.run_expert(keys))
        for s, u in zip(success, unstable):
            hit = np.flatnonzero(s)
            successes.append(bool(hit.size) and not bool(u))
            lengths.append(int(hit[0] + 1) if hit.size else rollout.horizon)
    successes, lengths = successes[:num_episodes], lengths[:num_episodes]
    return {"task": task, "episodes": num_episodes, "success_rate": float(np.mean(successes)),
            "mean_length": float(np.mean(lengths)), "backend": "mjx",
            "seconds": time.time() - t0}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--task", required=True, choices=TASKS)
    p.add_argument("--num-demos", type=int, default=GenerateConfig.num_demos)
    p.add_argument("--out", required=True)
    p.add_argument("--image-size", type=int, default=GenerateConfig.image_size)
    p.add_argument("--batch-size", type=int, default=GenerateConfig.batch_size)
    p.add_argument("--cameras", nargs="*", default=None)
    p.add_argument("--no-depth", action="store_true")
    p.add_argument("--compress", action="store_true", help="gzip images and depth")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--horizon", type=int, default=None,
                   help="max control steps per expert episode (default: the task's horizon)")
    p.add_argument("--perturbation", type=float, default=0.0,
                   help="DART noise: the largest per-episode noise scale on the executed arm deltas")
    p.add_argument("--multiview", action="store_true",
                   help="also write <out stem>_multiview.hdf5 for the Gaussian encoder")
    p.add_argument("--multiview-states", type=int, default=500)
    p.add_argument("--arc-views", type=int, default=6)
    args = p.parse_args(argv)
    if args.num_demos <= 0 or args.image_size <= 0 or args.batch_size <= 0:
        p.error("--num-demos, --image-size and --batch-size must be positive")
    if args.horizon is not None and args.horizon <= GenerateConfig.hold_steps[1]:
        p.error(f"--horizon must exceed {GenerateConfig.hold_steps[1]} (the longest hold after success)")
    config = GenerateConfig(task=args.task, num_demos=args.num_demos, batch_size=args.batch_size,
                            image_size=args.image_size,
                            camera_names=tuple(args.cameras) if args.cameras else None,
                            depth=not args.no_depth, compression="gzip" if args.compress else None,
                            seed=args.seed, horizon=args.horizon, perturbation=args.perturbation)
    stats = generate(config, args.out)
    print(json.dumps(stats, indent=2))
    if args.multiview:
        from gsrl_jax.data.multiview_dataset import MultiviewConfig, build_multiview

        mv_out = Path(args.out).with_name(Path(args.out).stem + "_multiview.hdf5")
        mv = build_multiview(args.out, mv_out, MultiviewConfig(
            num_states=args.multiview_states, num_arc_views=args.arc_views,
            image_size=args.image_size, seed=args.seed))
        print(json.dumps(mv, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
