"""Diagnose the cpu preset by stage: train a learner on a dataset's low-dim state (proprio +
robosuite's object state, no rendering) or on a pre-encoded Gaussians dataset, then score it
with batched MJX rollouts. State-based runs separate "does the learner learn from this data at
this scale" from "is the observation informative".

    python benchmarks/cpu_preset_diag.py --dataset D.hdf5 --algo iris --modality object \
        --steps 1500 --rollouts 16 --horizon 120 [--set actor_lr=1e-3] [--set value.critic_lr=...]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path


import gsrl_jax  # noqa: E402,F401

import jax  # noqa: E402
import numpy as np  # noqa: E402

from gsrl_jax import evaluate  # noqa: E402
from gsrl_jax.data import modalities  # noqa: E402
from gsrl_jax.data.sampler import OfflineSampler, SamplerConfig  # noqa: E402
from gsrl_jax.rl.registry import learner  # noqa: E402


def override(config, item: str):
    path, _, text = item.partition("=")
    names = path.split(".")
    if len(names) > 1:
        inner = override(getattr(config, names[0]), ".".join(names[1:]) + "=" + text)
        return dataclasses.replace(config, **{names[0]: inner})
    current = getattr(config, names[0])
    if isinstance(current, bool):  # bool("False") is True
        if text.lower() not in ("true", "false", "1", "0"):
            raise SystemExit(f"--set {item}: expected true or false")
        value = text.lower() in ("true", "1")
    else:
        value = type(current)(eval(text)) if isinstance(current, tuple) else type(current)(text)
    return dataclasses.replace(config, **{names[0]: value})


def probe(state, sampler, algo, key):
    """IRIS offline checks on a data batch: the actor's MSE to the data's actions given the true
    10-step-ahead subgoal, the planner's pick (best of 100 by BCQ value), one cVAE sample, the
    mean of 100 samples, and zeros; and how far (first 3 features = eef_pos for state runs) the
    planned and sampled subgoals are from the true one."""
    import jax.numpy as jnp
    from gsrl_jax.rl import iris

    batch = sampler.sample(256)
    obs = {k: jnp.asarray(v, jnp.float32) for k, v in batch.obs.items()}
    nxt = {k: jnp.asarray(v, jnp.float32) for k, v in batch.next_obs.items()}
    c = state.config
    h = c.subgoal_horizon
    o0 = jax.tree.map(lambda x: x[:, 0], obs)
    true_goal = iris.subgoal_of(state, iris.features(state, jax.tree.map(lambda x: x[:, h - 1], nxt)))
    planned = iris.plan(state, o0, key)
    gdim = state.subgoal_dim
    z_now = iris.features(state, o0)
    samples = iris.sample_subgoals(state, z_now, key)
    # subgoals live in IRIS's standardized feature space (its first gdim dims): back to metres
    from gsrl_jax.rl import moments

    lead = moments.Moments(mean=state.moments.mean[:gdim], var=state.moments.var[:gdim], count=state.moments.count)
    metres = ((lambda z: moments.unstandardize(lead, z)) if c.standardize_features else (lambda z: z))
    samples_m, true_m, planned_m = metres(samples), metres(true_goal), metres(planned)
    err = jnp.linalg.norm(samples_m[..., :3] - true_m[:, None, :3], axis=-1)  # (B, 100)
    print("PROBE_SAMPLES", json.dumps({"one_sample_err_m": float(err[:, 0].mean()),
                                       "best_of_100_err_m": float(err.min(1).mean()),
                                       "median_err_m": float(jnp.median(err))}), flush=True)
    mean_goal = samples.mean(1)
    encoder, _, actor = iris._nets(c, state.obs_info, state.action_dim, gdim)
    feats = iris.features(state, obs)
    out = {}
    goals = {"true": true_goal, "planned": planned, "zero": jnp.zeros_like(true_goal),
             "sample": samples[:, 0], "mean": mean_goal}
    for name, goal in goals.items():
        g = jnp.broadcast_to(goal[:, None], feats.shape[:2] + (gdim,))
        pred, _ = actor.apply({"params": state.actor.params["head"]}, jnp.concatenate([feats, g], -1),
                              actor.initial_carry(feats.shape[:1]))
        out[f"actor_mse_{name}"] = float(jnp.mean((pred - batch.actions) ** 2))
        out[f"actor_mse_{name}_t0"] = float(jnp.mean((pred[:, 0] - batch.actions[:, 0]) ** 2))
    out["goal_err_eef_m"] = float(jnp.mean(jnp.linalg.norm(planned_m[:, :3] - true_m[:, :3], axis=-1)))
    out["goal_err_feat_rms"] = float(jnp.sqrt(jnp.mean((planned - true_goal) ** 2)))
    out["true_goal_move_m"] = float(jnp.mean(jnp.linalg.norm(
        true_m[:, :3] - metres(iris.subgoal_of(state, feats[:, 0]))[:, :3], axis=-1)))
    print("PROBE", json.dumps(out), flush=True)


def misplace_cube(obj, bias_m: float, beyond_m: float = 0.0):
    """Lift's object state (cube_pos 3, cube_quat 4, gripper_to_cube 3) with the cube moved
    `bias_m` horizontally, in both positions, in a direction hashed from its true x, y; only
    while the hand is farther than `beyond_m` from the cube."""
    import jax.numpy as jnp

    from gsrl_jax.data.object_shift import layout_for

    layout = layout_for("lift")
    (p0, p1), (o0, o1) = layout.position, layout.offsets[0]
    x, y = obj[p0], obj[p0 + 1]
    angle = 2 * jnp.pi * jnp.mod(jnp.sin(x * 1271.0 + y * 3117.0) * 43758.5453, 1.0)
    far = jnp.linalg.norm(obj[o0:o1]) > beyond_m
    shift = jnp.where(far, bias_m, 0.0) * jnp.array([jnp.cos(angle), jnp.sin(angle), 0.0])
    return obj.at[p0:p1].add(shift).at[o0:o1].add(shift)


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--dataset", type=Path, required=True)
    p.add_argument("--algo", default="iris")
    # gaussians: a run's encoded_dataset.hdf5, offline probes only (--rollouts 0): rollouts need
    # the live encoder, which run.py's evaluation has
    p.add_argument("--modality", default="object", choices=("object", "gaussians"))
    p.add_argument("--steps", type=int, default=1500)
    p.add_argument("--eval-every", type=int, default=0)
    p.add_argument("--batch", type=int, default=32)
    p.add_argument("--rollouts", type=int, default=16)
    p.add_argument("--horizon", type=int, default=120)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--filter", default="train")
    p.add_argument("--set", dest="sets", action="append", default=[])
    p.add_argument("--egocentric", action="store_true",
                   help="object runs: drop the hand's world position and the cube's, keep the cube's "
                        "quaternion and its offset from the hand")
    p.add_argument("--cube-bias-cm", type=float, action="append", default=[],
                   help="object runs: also score each evaluation with the observed cube misplaced by this "
                        "many cm, horizontally, in a direction hashed from where the cube lies (so fixed "
                        "while it rests, as a perception error per placement is); repeatable")
    p.add_argument("--cube-bias-beyond-cm", type=float, default=0.0,
                   help="misplace the cube only while the hand is farther than this from it (0: always)")
    p.add_argument("--probe", action="store_true", help="IRIS: offline checks of planner and actor")
    p.add_argument("--save-checkpoints", type=Path, default=None,
                   help="save the learner state here every --eval-every steps (policy_feature_probe.py --ckpt-dir)")
    args = p.parse_args()
    from gsrl_jax.io_utils import cache_dir

    jax.config.update("jax_compilation_cache_dir", str(cache_dir("xla")))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 2.0)

    from experiments import learner_configs
    from experiments.presets import CPU
    from gsrl_jax.sim.env import EnvConfig, make_env

    algo = learner(args.algo)
    config = learner_configs.learner_config(args.algo, CPU)
    for item in args.sets:
        config = override(config, item)
    seq = learner_configs.sequence_length(args.algo, config)
    keys = modalities.proprio_keys_for("lift") + (args.modality,)
    if args.modality == "gaussians" and args.rollouts:
        raise SystemExit("--modality gaussians runs offline probes only: pass --rollouts 0")
    filter_key = None if args.filter == "none" else args.filter
    sampler = OfflineSampler(args.dataset, keys, SamplerConfig(batch_size=args.batch, seq_length=seq,
                                                               seed=args.seed, filter_key=filter_key))

    def view(obs):
        if not args.egocentric:
            return obs
        obs = {k: v for k, v in obs.items() if k != "robot0_eef_pos"}
        obs["object"] = obs["object"][..., 3:10]
        return obs

    example = jax.tree.map(lambda x: x[0, 0] if seq > 1 else x[0], view(sampler.sample(2).obs))
    spec = {k: jax.ShapeDtypeStruct(v.shape, np.float32) for k, v in example.items()}
    key = jax.random.PRNGKey(args.seed)
    state = algo.init(key, spec, 7, config)
    env = make_env("lift", EnvConfig(horizon=args.horizon))

    def observer(bias_m: float):
        def observe(env_state, k):
            del k
            obs = {kk: env_state.obs[kk].astype(np.float32) for kk in keys}
            if bias_m:
                obs["object"] = misplace_cube(obs["object"], bias_m, args.cube_bias_beyond_cm / 100)
            return view(obs)
        return observe

    eval_config = evaluate.EvalConfig(num_rollouts=max(args.rollouts, 1), horizon=args.horizon)
    rollout = evaluate.make_rollout(env, observer(0.0), algo.policy_step, algo.initial_policy_state, eval_config)
    biased = {b: evaluate.make_rollout(env, observer(b / 100), algo.policy_step, algo.initial_policy_state,
                                       eval_config) for b in args.cube_bias_cm}
    t0 = time.time()
    log = []
    every = args.eval_every or args.steps
    for step in range(1, args.steps + 1):
        batch = sampler.sample()
        batch = batch.replace(obs=view({k: np.asarray(v, np.float32) for k, v in batch.obs.items()}),
                              next_obs=view({k: np.asarray(v, np.float32) for k, v in batch.next_obs.items()}))
        state, metrics = algo.update(state, batch)
        if step % 250 == 0:
            print(step, {k: round(float(v), 4) for k, v in metrics.items()}, f"{time.time() - t0:.0f}s", flush=True)
        if step % every == 0 and args.save_checkpoints:
            from gsrl_jax.rl import checkpoint

            checkpoint.save(args.save_checkpoints, step, state, max_to_keep=None)
        if step % every == 0 and args.probe:
            probe(state, sampler, algo, key)
        if step % every == 0 and args.rollouts:
            t1 = time.time()
            res = evaluate.summarize(rollout(state, jax.random.fold_in(key, step)))
            res.update(step=step, eval_s=time.time() - t1)
            for b, biased_rollout in biased.items():  # the same keys, so the same initial states
                out = evaluate.summarize(biased_rollout(state, jax.random.fold_in(key, step)))
                res[f"cube_bias_{b:g}cm"] = {"success_rate": out["success_rate"], "successes": out["successes"]}
            log.append(res)
            print("EVAL", json.dumps(res), flush=True)
    print("RESULT", json.dumps({"args": vars(args) | {"dataset": str(args.dataset)}, "evals": log,
                                "train_s": time.time() - t0}, default=str))


if __name__ == "__main__":
    main()
