"""Run an expert closed-loop in robosuite itself (native MuJoCo), the cross-check of the port."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from tqdm import tqdm

from gsrl_jax.data.experts import make_expert


def robosuite_success_rate(task: str, num_episodes: int, seed: int = 0, horizon: int | None = None,
                           progress: bool = True) -> dict:
    """Closed-loop success of the task's expert in robosuite; success = task success at any step."""
    env = make_robosuite_task(task, seed)
    horizon = horizon or HORIZONS[task]
    expert = make_expert(task)
    init = jax.jit(expert.init)
    act = jax.jit(expert.act)
    key = jax.random.PRNGKey(seed)
    successes, lengths = [], []
    for _ in tqdm(range(num_episodes), desc=f"robosuite {task}", disable=not progress):
        obs = env.reset()
        key, k_init = jax.random.split(key)
        state = init(k_init, _to_jax(obs))
        done_at = None
        for t in range(horizon):
            key, k_act = jax.random.split(key)
            action, state = act(state, _to_jax(obs), k_act)
            obs, _, _, _ = env.step(np.asarray(action, np.float64))
            if env._check_success():
                done_at = t + 1
                break
        successes.append(done_at is not None)
        lengths.append(done_at or horizon)
    env.close()
    return {"task": task, "episodes": num_episodes, "success_rate": float(np.mean(successes)),
            "mean_length": float(np.mean(lengths)), "backend": "robosuite"}


# robomimic's env names and rollout horizons for the image datasets.
ENV_NAMES = {"lift": "Lift", "can": "PickPlaceCan", "square": "NutAssemblySquare",
             "transport": "TwoArmTransport"}
HORIZONS = {"lift": 400, "can": 400, "square": 400, "transport": 700}


def make_robosuite_task(task: str, seed: int = 0):
    """robosuite's environment for the task, via the port's builder where the task is ported."""
    from gsrl_jax.sim import build

    if task in build.TASK_SPECS:
        return build.make_robosuite_env(task, seed=seed)
    import robosuite

    np.random.seed(seed)
    robots = ["Panda", "Panda"] if task == "transport" else ["Panda"]
    extra = {"env_configuration": "single-arm-opposed"} if task == "transport" else {}
    return robosuite.make(ENV_NAMES[task], robots=robots, controller_configs=build.controller_config(),
                          has_renderer=False, has_offscreen_renderer=False, use_camera_obs=False,
                          ignore_done=True, reward_shaping=False, control_freq=20, hard_reset=False,
                          **extra)


def _to_jax(obs: dict) -> dict:
    return {k: jnp.asarray(v, jnp.float32) for k, v in obs.items()
            if isinstance(v, np.ndarray) and v.dtype != np.uint8}
