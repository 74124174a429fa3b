"""Per-task logic (placement, reward, success, object observations), one module per task.

Each module defines `make(mj_model, meta) -> task`, where `task` has
`place(key, qpos) -> qpos`, `observations(d, eef_pos, eef_quat) -> dict`,
`success(d, eef_pos) -> bool` and `reward(d, eef_pos) -> float`: pure JAX functions of the mjx
Data and each robot's grip-site position and eef-body quaternion (w, x, y, z).
"""

from __future__ import annotations


def make_task(name: str, mj_model, meta: dict):
    if name == "lift":
        from gsrl_jax.sim.tasks import lift as module
    elif name == "can":
        from gsrl_jax.sim.tasks import can as module
    elif name == "square":
        from gsrl_jax.sim.tasks import square as module
    elif name == "transport":
        from gsrl_jax.sim.tasks import transport as module
    else:
        raise NotImplementedError(f"task logic for {name!r} is not ported yet")
    return module.make(mj_model, meta)
