"""Per-task logic (placement, reward, success, object observations), one module per task.

Each module defines `make(mj_model, meta) -> task`, where `task` has
`place(key, qpos) -> qpos`, `observations(d, eef_pos) -> dict`, `success(d) -> bool`,
`reward(d) -> float`, all pure JAX functions of the mjx Data.
"""

from __future__ import annotations


def make_task(name: str, mj_model, meta: dict):
    if name == "lift":
        from gsrl_jax.sim.tasks import lift as module
    else:
        raise NotImplementedError(f"task logic for {name!r} is not ported yet")
    return module.make(mj_model, meta)
