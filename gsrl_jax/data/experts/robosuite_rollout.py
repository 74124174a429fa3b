"""Run an expert closed-loop in robosuite itself (native MuJoCo), the cross-check of the port."""

from __future__ import annotations

import time

import jax
import jax.numpy as jnp
import numpy as np
from tqdm import tqdm

from gsrl_jax.data.experts import make_expert
from gsrl_jax.sim.specs import TASK_SPECS


def robosuite_success_rate(task: str, num_episodes: int, seed: int = 0, horizon: int | None = None,
                           progress: bool = True, on_episode=None, time_limit_s: float | None = None
                           ) -> dict:
    """Closed-loop success of the task's expert in robosuite; success = task success at any step.

    `on_episode(i, success, length, seconds)` is called after each episode; with `time_limit_s`
    no new episode starts once that much wall time has passed (`episodes` then counts the ones
    that ran). `seconds` is the episodes' wall time (the expert's jit compiles in the first one),
    `setup_s` building the environment.
    """
    t_setup = time.perf_counter()
    env = make_robosuite_task(task, seed)
    setup_s = time.perf_counter() - t_setup
    horizon = horizon or HORIZONS[task]
    expert = make_expert(task)
    init = jax.jit(expert.init)
    act = jax.jit(expert.act)
    key = jax.random.PRNGKey(seed)
    successes, lengths, steps = [], [], 0
    t_start = time.perf_counter()
    for i in tqdm(range(num_episodes), desc=f"robosuite {task}", disable=not progress):
        if time_limit_s is not None and time.perf_counter() - t_start > time_limit_s:
            break
        t_ep = time.perf_counter()
        key, episode = run_robosuite_episode(env, init, act, key, horizon)
        successes.append(episode["success"])
        lengths.append(len(episode["actions"]))
        steps += lengths[-1]
        if on_episode is not None:
            on_episode(i, successes[-1], lengths[-1], time.perf_counter() - t_ep)
    seconds = time.perf_counter() - t_start
    env.close()
    ok = [n for n, s in zip(lengths, successes) if s]
    return {"task": task, "episodes": len(successes), "successes": int(sum(successes)),
            "success_rate": float(np.mean(successes)) if successes else float("nan"),
            "mean_length": float(np.mean(lengths)) if lengths else float("nan"),
            "mean_success_length": float(np.mean(ok)) if ok else None,
            "median_success_length": float(np.median(ok)) if ok else None,
            "lengths": lengths, "success": successes, "env_steps": steps, "seconds": seconds,
            "setup_s": setup_s, "horizon": horizon, "seed": seed, "backend": "robosuite"}


def run_robosuite_episode(env, init, act, key, horizon: int) -> tuple[jax.Array, dict]:
    """One closed-loop expert episode from `env.reset()`, ended at the first successful step (as
    a robomimic demo is recorded). `init`/`act` are the expert's jitted functions; returns the
    advanced key and the flat initial state, the actions, success and the last observations."""
    obs = env.reset()
    flat0 = env.sim.get_state().flatten()
    key, k_init = jax.random.split(key)
    state = init(k_init, _to_jax(obs))
    actions, success = [], False
    for _ in range(horizon):
        key, k_act = jax.random.split(key)
        action, state = act(state, _to_jax(obs), k_act)
        actions.append(np.asarray(action, np.float64))
        obs, _, _, _ = env.step(actions[-1])
        if env._check_success():
            success = True
            break
    return key, {"flat0": flat0, "actions": np.stack(actions), "success": success, "last_obs": obs}


# robomimic's env names and rollout horizons for the image datasets.
ENV_NAMES = {task: spec.env_name for task, spec in TASK_SPECS.items()}
HORIZONS = {task: spec.horizon for task, spec in TASK_SPECS.items()}


def make_robosuite_task(task: str, seed: int = 0):
    """robosuite's environment for the task, via the port's builder where the task is ported."""
    from gsrl_jax.sim import build

    if task in build.PORT_PATCHES:
        return build.make_robosuite_env(task, seed=seed)
    import robosuite

    np.random.seed(seed)
    two_arms = TASK_SPECS[task].num_robots == 2
    robots = ["Panda"] * TASK_SPECS[task].num_robots
    extra = {"env_configuration": "single-arm-opposed"} if two_arms else {}
    return robosuite.make(ENV_NAMES[task], robots=robots, controller_configs=build.controller_config(),
                          has_renderer=False, has_offscreen_renderer=False, use_camera_obs=False,
                          ignore_done=True, reward_shaping=False, control_freq=20, hard_reset=False,
                          **extra)


def _to_jax(obs: dict) -> dict:
    return {k: jnp.asarray(v, jnp.float32) for k, v in obs.items()
            if isinstance(v, np.ndarray) and v.dtype != np.uint8}
