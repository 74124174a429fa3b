"""Where a Lift policy's failed rollouts fail: reach, grasp or lift.

A finished run's policy (run.py's RUN_DIR, a learner checkpoint) is rolled out in the MJX port
at the run's evaluation key, as the run's own evaluation does, and each rollout's path is kept:
the hand's distance to the cube, the gripper's opening and the cube's height. Each rollout is
then put in the first of these that holds:
  - "success": the cube was lifted (the task's success);
  - "lifted_some": the cube rose >= 1 cm above where it started, but not to success height;
  - "closed_at_cube": the gripper closed (finger opening below `--closed`) while the hand was
    within `--reach` of the cube, and the cube never rose;
  - "reached": the hand came within `--reach` of the cube and never closed there;
  - "never_reached": the hand never came within `--reach` of the cube.
The hand is robosuite's grip site (robot0_eef_pos), the cube's centre is `cube_pos`.

    python benchmarks/rollout_outcomes.py RUN_DIR [--checkpoint final|best|STEP] [--out FILE]
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path

import gsrl_jax  # noqa: F401  (XLA flags before jax starts)

import jax
import jax.numpy as jnp
import numpy as np

from experiments import eval_robosuite
from harness import write_results

OUTCOMES = ("success", "lifted_some", "closed_at_cube", "reached", "never_reached")


def classify(dist: np.ndarray, opening: np.ndarray, rise: np.ndarray, success: np.ndarray,
             reach: float, closed: float) -> list[str]:
    """Per rollout (rows of the (N, T) paths) the first outcome of OUTCOMES that holds."""
    near = dist < reach
    out = []
    for i in range(dist.shape[0]):
        if success[i]:
            out.append("success")
        elif rise[i].max() >= 0.01:
            out.append("lifted_some")
        elif np.any(near[i] & (opening[i] < closed)):
            out.append("closed_at_cube")
        elif near[i].any():
            out.append("reached")
        else:
            out.append("never_reached")
    return out


def paths(run_dir: Path, checkpoint: str, readout=None, readout_for=None):
    """The run's final-policy rollouts: (results, step, prepared run, cube at reset, then per
    rollout and step the cube, hand, gripper and success, seconds). `readout(state, obs)`, where
    given, is also recorded at every step (from the batched policy observation), and returned
    after the seconds; `readout_for(state)` makes that readout from the restored learner state."""
    from gsrl_jax import robosuite_eval as rse
    from gsrl_jax.rl.registry import learner

    results = eval_robosuite.read_run(run_dir)
    if results["task"] != "lift":
        raise SystemExit(f"{run_dir}: rollout outcomes are defined for Lift, not {results['task']}")
    ckpt_dir = run_dir / "learner" / "ckpt"
    step = eval_robosuite.choose_step(results, eval_robosuite.checkpoint_steps(ckpt_dir), checkpoint, ckpt_dir)
    p = eval_robosuite.prepare(run_dir, results, step, workers=0)
    if readout_for is not None:
        readout = readout_for(p.state)
    env = p.env
    algo = learner(p.algo)
    observe = rse.make_mjx_observe(env, p.spec.modality, rse.policy_transform(
        p.spec.modality, p.spec.encoder_dir, p.spec.encoder_is_hand), p.size)

    # The same keys and order of draws as evaluate.make_rollout, so successes match the run's.
    @jax.jit
    def unroll(state, key):
        env_keys = jax.random.split(key, p.n)
        reset_keys, step_keys = jax.vmap(lambda k: jax.random.split(k))(env_keys).swapaxes(0, 1)
        env_state = jax.vmap(env.reset)(reset_keys)
        carry0 = algo.initial_policy_state(state)
        pcarry = jax.tree.map(lambda x: jnp.broadcast_to(x, (p.n,) + jnp.shape(x)), carry0)

        def body(carry, t):
            env_state, pcarry = carry
            keys = jax.vmap(lambda k: jax.random.split(jax.random.fold_in(k, t), 2))(step_keys)
            obs = jax.vmap(observe)(env_state, keys[:, 0])
            extra = () if readout is None else (readout(state, obs),)
            action, pcarry = jax.vmap(algo.policy_step, in_axes=(None, 0, 0, 0))(state, obs, pcarry, keys[:, 1])
            env_state = jax.vmap(env.step)(env_state, jnp.clip(action, -1.0, 1.0))
            o = env_state.obs
            rec = (o["cube_pos"], o["robot0_eef_pos"], o["robot0_gripper_qpos"],
                   env_state.success & ~env_state.info["unstable"]) + extra
            return (env_state, pcarry), rec

        cube0 = env_state.obs["cube_pos"]
        _, rec = jax.lax.scan(body, (env_state, pcarry), jnp.arange(p.horizon))
        return cube0, rec

    t0 = time.time()
    cube0, recorded = jax.device_get(unroll(p.state, p.key))
    seconds = time.time() - t0
    cube, eef, grip, success, *extra = (np.swapaxes(a, 0, 1) for a in recorded)  # (N, T, ...)
    return (results, step, p, cube0, cube, eef, grip, success, seconds, *extra)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("run_dir", type=Path)
    ap.add_argument("--checkpoint", default="final")
    ap.add_argument("--reach", type=float, default=0.02, help="hand-to-cube distance that counts as reached (m)")
    ap.add_argument("--closed", type=float, default=0.06,
                    help="finger opening (the two gripper_qpos apart, m) below which the gripper counts as closed")
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()
    results, step, p, cube0, cube, eef, grip, success, seconds = paths(args.run_dir, args.checkpoint)
    dist = np.linalg.norm(eef - cube, axis=-1)
    opening = grip[..., 0] - grip[..., 1]
    rise = cube[..., 2] - cube0[:, None, 2]
    done = success.any(axis=1)
    outcomes = classify(dist, opening, rise, done, args.reach, args.closed)
    counts = {k: outcomes.count(k) for k in OUTCOMES}
    rows = [{"rollout": i, "outcome": o, "min_hand_to_cube_m": float(dist[i].min()),
             "first_within_reach_step": int(np.argmax(dist[i] < args.reach)) if (dist[i] < args.reach).any() else None,
             "max_cube_rise_m": float(rise[i].max()), "min_opening_m": float(opening[i].min()),
             "cube_start_xy": [float(v) for v in cube0[i, :2]]} for i, o in enumerate(outcomes)]
    print(json.dumps(counts), f"success {done.mean():.3f} (the run recorded "
          f"{next((e['success_rate'] for e in results['evaluations'] if e['step'] == step), None)})")
    if args.out:
        write_results(args.out, {"run_dir": str(args.run_dir), "step": step, "rollouts": p.n, "horizon": p.horizon,
                                 "reach_m": args.reach, "closed_m": args.closed, "counts": counts, "rows": rows,
                                 "seconds": seconds, "machine": platform.processor() or platform.machine(),
                                 "date": time.strftime("%Y-%m-%d")})


if __name__ == "__main__":
    main()
