"""Scripted closed-loop experts acting through OSC_POSE, one module per task.

    expert = make_expert("lift")
    es = expert.init(key, obs)                 # per-episode style and phase
    action, es = expert.act(es, obs, key)      # pure JAX, vmap over envs
"""

from __future__ import annotations

from gsrl_jax.sim.specs import TASKS

EXPERT_TASKS = TASKS  # every task has a scripted expert


def make_expert(task: str):
    if task == "lift":
        from gsrl_jax.data.experts.lift import LiftExpert as cls
    elif task == "can":
        from gsrl_jax.data.experts.can import CanExpert as cls
    elif task == "square":
        from gsrl_jax.data.experts.square import SquareExpert as cls
    elif task == "transport":
        from gsrl_jax.data.experts.transport import TransportExpert as cls
    else:
        raise ValueError(f"no expert for task {task!r}; expected one of {EXPERT_TASKS}")
    return cls()
