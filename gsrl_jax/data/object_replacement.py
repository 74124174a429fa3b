"""A dataset's scenes rendered again with their untouched objects placed anew.

A set encoder pretrained to read the object state (gsrl_jax.rl.object_pretraining) from a few
dozen demos learns those demos' few placements: it reads the demos' cubes to about 1 cm and a
new rollout's to 3-5 cm, no better than the spread of the starts. What it lacks is views of the
same robot poses with the object elsewhere. The simulator makes them exactly: take a recorded
state whose objects still sit where the reset put them, draw a new placement from the task's own
reset sampler (`task_logic.place`, robosuite's UniformRandomSampler), keep each object's
settled height, and render the task's cameras again. The object's label (`obs/object`) is
recomputed from the new state, so image and label agree.

These views carry no actions: they label observations for the object-state pretraining only,
and no learner clones or evaluates on them. The file they go to is robomimic-shaped (one
"demo" per source demo, holding its re-placed steps as independent frames, actions zero and
`data.attrs["object_replacements"]` set), so the encoder and the samplers read it as any
dataset.
"""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from gsrl_jax.data.robomimic_io import (DatasetError, DatasetWriter, RobomimicDataset, dataset_fingerprint,
                                       derived_record)


@dataclasses.dataclass(frozen=True)
class ReplacementConfig:
    # New placements drawn per eligible recorded state.
    per_state: int = 1
    # A state is eligible while each placed object's centre lies within this of where it was at
    # the demo's first step horizontally, and no higher (metres), i.e. before the robot has
    # moved it. Height alone may fall: the reset drops objects from 1 cm above the table.
    still_tolerance: float = 0.003
    # Draws per placement before giving up on one that clears the robot.
    tries: int = 8
    seed: int = 0
    chunk: int = 16  # states per renderer call

    def __post_init__(self):
        if self.per_state < 1:
            raise ValueError(f"per_state must be >= 1, got {self.per_state}")
        if not self.still_tolerance > 0:
            raise ValueError(f"still_tolerance must be > 0 m, got {self.still_tolerance}")
        if self.tries < 1:
            raise ValueError(f"tries must be >= 1, got {self.tries}")


def placed_qpos(env) -> np.ndarray:
    """Indices of the qpos entries the task's reset sampler sets: those two draws disagree on."""
    q = jnp.asarray(env.mj_model.qpos0, jnp.float32)
    a = np.asarray(env.task_logic.place(jax.random.PRNGKey(1), q))
    b = np.asarray(env.task_logic.place(jax.random.PRNGKey(2), q))
    index = np.flatnonzero(np.abs(a - b) > 1e-7)
    if index.size == 0:
        raise ValueError(f"{env.task}: its reset places no object")
    return index


def free_joints(m, index: np.ndarray) -> list[int]:
    """qpos addresses of the free joints among the placed entries (position 3 + quaternion 4)."""
    import mujoco

    placed = set(index.tolist())
    starts = [int(m.jnt_qposadr[j]) for j in range(m.njnt) if m.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE]
    return [a for a in starts if a in placed]


def robot_geoms(m) -> np.ndarray:
    """Mask over geoms of the robots, their grippers and mounts (robosuite's name prefixes)."""
    import mujoco

    names = [mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, int(m.geom_bodyid[g])) or "" for g in range(m.ngeom)]
    return np.array([n.startswith(("robot", "gripper", "mount")) for n in names])


def object_geoms(m, joints: list[int]) -> np.ndarray:
    """Mask over geoms of the bodies the placed free joints move (and their children)."""
    bodies = {int(m.jnt_bodyid[j]) for j in range(m.njnt) if int(m.jnt_qposadr[j]) in joints}
    mask = np.zeros(m.ngeom, bool)
    for g in range(m.ngeom):
        b = int(m.geom_bodyid[g])
        while b > 0 and b not in bodies:
            b = int(m.body_parentid[b])
        mask[g] = b in bodies
    return mask


def touches_robot(m, d, qpos: np.ndarray, robot: np.ndarray, objects: np.ndarray) -> bool:
    """Does any placed object's geom penetrate a robot geom at `qpos` (MuJoCo's own collision)?"""
    import mujoco

    d.qpos[:] = qpos
    d.qvel[:] = 0.0
    mujoco.mj_forward(m, d)
    for i in range(d.ncon):
        c = d.contact[i]
        g1, g2 = int(c.geom1), int(c.geom2)
        if c.dist < 0 and ((objects[g1] and robot[g2]) or (objects[g2] and robot[g1])):
            return True
    return False


def eligible_steps(states: np.ndarray, joints: list[int], tolerance: float) -> np.ndarray:
    """Steps of one demo's flat states [time, qpos, qvel] whose placed objects lie within
    `tolerance` of their first-step position horizontally and no higher than it."""
    moved = np.zeros(len(states))
    for a in joints:
        pos = states[:, 1 + a:1 + a + 3]
        moved = np.maximum(moved, np.linalg.norm(pos[:, :2] - pos[:1, :2], axis=-1))
        moved = np.maximum(moved, pos[:, 2] - pos[0, 2])
    return np.flatnonzero(moved <= tolerance)


def replace_objects(place, nq: int, flat: np.ndarray, key: jax.Array, joints: list[int]) -> np.ndarray:
    """`flat` with each placed object moved to a fresh draw of the reset sampler `place`
    (key, qpos) -> qpos, at its own height (its settled z, not the sampler's drop height);
    velocities zero."""
    qpos = np.asarray(flat[1:1 + nq], np.float64)
    drawn = np.asarray(place(key, jnp.asarray(qpos, jnp.float32)), np.float64)
    new = qpos.copy()
    for a in joints:
        new[a:a + 2] = drawn[a:a + 2]
        new[a + 3:a + 7] = drawn[a + 3:a + 7] / np.linalg.norm(drawn[a + 3:a + 7])
    out = np.array(flat, np.float64)
    out[1:1 + nq] = new
    out[1 + nq:] = 0.0
    return out


def build_replacements(dataset_path: str | os.PathLike, out: str | os.PathLike,
                       config: ReplacementConfig = ReplacementConfig(), env=None, progress: bool = True) -> dict:
    """Write `out`: for every demo of `dataset_path`, each eligible step re-placed
    `config.per_state` times and rendered with the dataset's cameras at its image size, in the
    look its images were drawn with (observe.recorded_render_config). An existing `out` made from
    the same dataset and config is reused. -> a record of the build."""
    import mujoco

    from gsrl_jax.data.observe import batched_observer, observe_states, recorded_render_config
    from gsrl_jax.sim.render import RenderConfig
    from gsrl_jax.data.robomimic_io import TASK_OF_ENV, camera_of_key

    out = Path(out)
    made_from = {"source": dataset_fingerprint(dataset_path), "config": dataclasses.asdict(config)}
    if derived_record(out, "object_replacements") == made_from:
        with RobomimicDataset(out) as ds:
            return {"path": str(out), "reused": True, "frames": ds.total}
    with RobomimicDataset(dataset_path) as src:
        task = TASK_OF_ENV.get(src.env_name)
        if task is None:
            raise DatasetError(f"{dataset_path}: env_name {src.env_name!r} is not one of {sorted(TASK_OF_ENV)}")
        names = src.demo_names()
        first = src.read_demo(names[0])
        if "states" not in first:
            raise DatasetError(f"{dataset_path}: object replacements re-render recorded states, and the file has none")
        image_keys = sorted(k for k in first["obs"] if k.endswith("_image"))
        if not image_keys:
            raise DatasetError(f"{dataset_path}: no camera images to render again (obs keys {sorted(first['obs'])})")
        cams = tuple(camera_of_key(k) for k in image_keys)
        size = int(first["obs"][image_keys[0]].shape[1])
        depth = all(f"{c}_depth" in first["obs"] for c in cams)
        if env is None:
            from gsrl_jax.sim.env import make_env
            env = make_env(task)
        m = env.mj_model
        d = mujoco.MjData(m)
        joints = free_joints(m, placed_qpos(env))
        robot, objects = robot_geoms(m), object_geoms(m, joints)
        look = recorded_render_config(src.data_attrs) or RenderConfig()
        observe = batched_observer(env, cams, size, size, depth, look)
        place = jax.jit(env.task_logic.place)
        base = jax.random.PRNGKey(config.seed)
        record = {"demos": 0, "frames": 0, "eligible": 0, "rejected_draws": 0, "unplaced": 0}
        attrs = {"source": str(dataset_path), "object_replacements": json.dumps(made_from)}
        from tqdm import tqdm

        with DatasetWriter(out, src.env_args, attrs=attrs) as dst:
            for i, name in enumerate(tqdm(names, desc="object replacements", unit="demo", disable=not progress)):
                states = np.asarray(src.read(name, "states"), np.float64)
                steps = eligible_steps(states, joints, config.still_tolerance)
                record["eligible"] += len(steps)
                flats = []
                for j, t in enumerate(np.repeat(steps, config.per_state)):
                    for attempt in range(config.tries):
                        key = jax.random.fold_in(base, (i * 100_000 + j) * config.tries + attempt)
                        flat = replace_objects(place, m.nq, states[t], key, joints)
                        if not touches_robot(m, d, flat[1:1 + m.nq], robot, objects):
                            flats.append(flat)
                            break
                        record["rejected_draws"] += 1
                    else:
                        record["unplaced"] += 1
                if not flats:
                    continue
                flats = np.stack(flats)
                frames = observe_states(observe, flats, config.chunk)
                n = len(flats)
                dst.add_demo({"states": flats, "actions": np.zeros((n, env.action_dim)),
                              "rewards": np.zeros(n), "dones": np.zeros(n, np.int64),
                              "obs": frames, "next_obs": frames}, name=name)
                record["demos"] += 1
                record["frames"] += n
    return {"path": str(out), "reused": False, **record}
