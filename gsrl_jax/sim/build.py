"""robosuite 1.5.1 task -> MJX-ready MjModel, cached on disk.

robosuite writes the MJCF (robot, gripper, arena, objects, cameras) and we keep it as it is,
except for collision properties and solver options, because robosuite's full model neither
loads in MJX (cylinder-box/mesh pairs are unsupported) nor runs fast (every link mesh collides
with everything). The changes, all made here and nowhere else:

  1. Collision filtering by category bits. Every geom robosuite makes collidable is put in one
     of the task's categories below; anything not listed (the seven arm link meshes, the mount's
     pedestal cylinder, controller box and feet) leaves collision. contype/conaffinity encode
     which category pairs may touch, so MJX's static pair list holds only those pairs.
     Contact parameters (friction, solref, solimp, condim) stay robosuite's, mixed per pair by
     MuJoCo exactly as in robosuite.
  2. Colliding cylinders MJX cannot pair with boxes/meshes become boxes with the same extent
     (listed per task in `CYLINDERS_TO_BOXES`); visual geoms are untouched.
  3. Solver: `SOLVER_ITERATIONS` Newton iterations and `LS_ITERATIONS` line-search steps
     instead of robosuite's 100/50; same timestep (2 ms), Euler integrator, elliptic cone,
     impratio 20.

Building needs robosuite (a few seconds); the result is cached under
cache_dir("models") keyed by the robosuite and mujoco versions and `BUILD_VERSION`,
so later runs load the binary model without importing robosuite.
"""

from __future__ import annotations

import dataclasses
import json
import re
from importlib import metadata
from pathlib import Path

import mujoco
import numpy as np

from gsrl_jax.io_utils import atomic_path, atomic_write_text, cache_dir

TASKS = ("lift", "can", "square", "transport")

# Bump when any patch below changes, so stale cached models are rebuilt.
BUILD_VERSION = 1

# Solver iterations for MJX (robosuite: 100 / 50). 10 measured sufficient in ../shared/DESIGN.md.
SOLVER_ITERATIONS = 10
LS_ITERATIONS = 10

# Category bits. Pairs that collide: object-{object, static, ground, gripper}, gripper-static.
_STATIC, _OBJECT, _GRIPPER, _GROUND = 1, 2, 4, 8
_BITS = {
    # category: (contype, conaffinity)
    "static": (_STATIC, 0),
    "ground": (_GROUND, 0),
    "object": (_OBJECT, _STATIC | _OBJECT | _GRIPPER | _GROUND),
    "gripper": (_GRIPPER, _STATIC),
}

# Gripper collision geoms robosuite's Panda gripper defines (finger meshes, fingertip pads, hand).
_GRIPPER_GEOMS = [r"gripper\d_right_(hand|finger1|finger2|finger1_pad|finger2_pad)_collision"]


@dataclasses.dataclass(frozen=True)
class TaskSpec:
    """How robosuite makes a task, and which of its geoms collide in the port."""

    env_name: str  # robosuite environment class (robomimic's env_name)
    num_robots: int
    camera_names: tuple[str, ...]  # robomimic's cameras for the task
    horizon: int  # robomimic evaluation horizon
    collision: dict[str, list[str]]  # category -> regexes over geom names (full match)
    extra_kwargs: dict = dataclasses.field(default_factory=dict)


# Horizons and cameras: robomimic's image datasets (ARISE-Initiative/robomimic, dataset env_args).
TASK_SPECS: dict[str, TaskSpec] = {
    "lift": TaskSpec(
        env_name="Lift",
        num_robots=1,
        camera_names=("agentview", "robot0_eye_in_hand"),
        horizon=400,
        collision={
            "ground": ["floor"],
            "static": ["table_collision"],
            "object": ["cube_g0"],
            "gripper": _GRIPPER_GEOMS,
        },
    ),
}

CYLINDERS_TO_BOXES: dict[str, list[str]] = {"lift": []}


def check_task(task: str) -> None:
    if task not in TASKS:
        raise ValueError(f"unknown task {task!r}; expected one of {TASKS}")
    if task not in TASK_SPECS:
        raise NotImplementedError(f"task {task!r} is not ported yet; ported: {tuple(TASK_SPECS)}")


def controller_config() -> dict:
    """robosuite's default Panda composite controller: OSC_POSE arm + GRIP gripper."""
    from robosuite.controllers import load_composite_controller_config

    return load_composite_controller_config(controller="BASIC", robot="Panda")


def robosuite_env_kwargs(task: str, image_size: int = 84) -> dict:
    """robomimic's env_kwargs for the task's image datasets (env_args JSON)."""
    check_task(task)
    spec = TASK_SPECS[task]
    return dict(
        robots=["Panda"] * spec.num_robots,
        controller_configs=controller_config(),
        has_renderer=False,
        has_offscreen_renderer=True,
        ignore_done=True,
        use_object_obs=True,
        use_camera_obs=True,
        control_freq=20,
        camera_names=list(spec.camera_names),
        camera_heights=image_size,
        camera_widths=image_size,
        camera_depths=False,
        reward_shaping=False,
        **spec.extra_kwargs,
    )


def make_robosuite_env(task: str, seed: int = 0, **overrides):
    """robosuite's own environment for `task` (the cross-check reference).

    hard_reset=False keeps the model robosuite sampled at construction (Lift's cube size is
    drawn when the model is built), so it stays the model the port was built from.
    """
    import robosuite

    kwargs = robosuite_env_kwargs(task)
    kwargs.update(has_offscreen_renderer=False, use_camera_obs=False, hard_reset=False)
    kwargs.update(overrides)
    np.random.seed(seed)  # robosuite draws model and placement randomness from np.random
    return robosuite.make(TASK_SPECS[task].env_name, **kwargs)


def versions() -> dict:
    return {
        "robosuite": metadata.version("robosuite"),
        "mujoco": mujoco.__version__,
        "build": BUILD_VERSION,
    }


def _cache_paths(task: str) -> tuple[Path, Path, Path]:
    v = versions()
    key = f"{task}-rs{v['robosuite']}-mj{v['mujoco']}-b{v['build']}"
    root = cache_dir("models")
    return root / f"{key}.mjb", root / f"{key}.robosuite.xml", root / f"{key}.json"


def _category(name: str, collision: dict[str, list[str]]) -> str | None:
    for category, patterns in collision.items():
        if any(re.fullmatch(p, name) for p in patterns):
            return category
    return None


def patch_spec(spec: mujoco.MjSpec, task: str) -> dict:
    """Apply the MJX changes to robosuite's MjSpec in place; return a record of them."""
    collision = TASK_SPECS[task].collision
    kept, removed = {}, []
    cyl_to_box = set(CYLINDERS_TO_BOXES.get(task, []))
    for geom in spec.geoms:
        if geom.contype == 0 and geom.conaffinity == 0:
            continue  # visual geom: untouched
        category = _category(geom.name, collision)
        if category is None:
            geom.contype, geom.conaffinity = 0, 0
            removed.append(geom.name)
            continue
        geom.contype, geom.conaffinity = _BITS[category]
        kept[geom.name] = category
        if geom.name in cyl_to_box:
            if geom.type != mujoco.mjtGeom.mjGEOM_CYLINDER:
                raise ValueError(f"{task}: geom {geom.name!r} listed as cylinder but is {geom.type}")
            radius, half_height = geom.size[0], geom.size[1]
            geom.type = mujoco.mjtGeom.mjGEOM_BOX
            geom.size = [radius, radius, half_height]
    missing = [
        p for patterns in collision.values() for p in patterns if not any(re.fullmatch(p, n) for n in kept)
    ]
    if missing:
        raise ValueError(f"{task}: collision patterns matched no geom: {missing}")
    spec.option.iterations = SOLVER_ITERATIONS
    spec.option.ls_iterations = LS_ITERATIONS
    return {"kept": kept, "removed": removed, "cylinders_to_boxes": sorted(cyl_to_box)}


def _robot_names(env, robot) -> dict:
    """MuJoCo names of one robot's joints, actuators and reference frames, as robosuite uses them."""
    m = env.sim.model
    arm = robot.part_controllers["right"]
    grip = robot.part_controllers["right_gripper"]
    return {
        "arm_joints": [m.joint_id2name(i) for i in arm.joint_index],
        "gripper_joints": list(grip.joint_index),
        "arm_actuators": [m.actuator_id2name(i) for i in robot._ref_actuators_indexes_dict["right"]],
        "gripper_actuators": [m.actuator_id2name(i) for i in robot._ref_actuators_indexes_dict["right_gripper"]],
        "grip_site": arm.ref_name,  # OSC reference and eef_pos
        "base_site": f"{arm.naming_prefix}{arm.part_name}_center",  # OSC origin frame
        "eef_body": robot.robot_model.eef_name["right"],  # eef_quat is this body's quaternion
        "prefix": robot.robot_model.naming_prefix,
    }


def _build(task: str) -> tuple[mujoco.MjModel, str, dict]:
    env = make_robosuite_env(task)
    xml = env.model.get_xml()
    meta = {
        "versions": versions(),
        "init_qpos": [list(map(float, r.init_qpos)) for r in env.robots],
        "init_noise": [float(r.initialization_noise["magnitude"]) for r in env.robots],
        "gripper_init_qpos": [list(map(float, r.gripper["right"].init_qpos)) for r in env.robots],
        "robots": [_robot_names(env, r) for r in env.robots],
        "objects": {
            obj.name: {
                "joint": obj.joints[0] if obj.joints else None,
                "root_body": obj.root_body,
                "bottom_offset": [float(x) for x in obj.bottom_offset],
                "top_offset": [float(x) for x in obj.top_offset],
                "horizontal_radius": float(obj.horizontal_radius),
                "init_quat": [float(x) for x in getattr(obj, "init_quat", (1.0, 0.0, 0.0, 0.0))],
            }
            for obj in env.model.mujoco_objects
        },
        "table_offset": [float(x) for x in env.table_offset] if hasattr(env, "table_offset") else None,
    }
    env.close()
    spec = mujoco.MjSpec.from_string(xml)
    meta["patches"] = patch_spec(spec, task)
    return spec.compile(), xml, meta


def load_model(task: str, rebuild: bool = False) -> tuple[mujoco.MjModel, dict]:
    """The MJX-ready MjModel for `task` and its build record, from the cache or robosuite."""
    check_task(task)
    mjb, xml_path, meta_path = _cache_paths(task)
    if rebuild or not (mjb.exists() and meta_path.exists()):
        model, xml, meta = _build(task)
        atomic_write_text(xml_path, xml)
        atomic_write_text(meta_path, json.dumps(meta, indent=1))
        with atomic_path(mjb) as tmp:
            mujoco.mj_saveModel(model, str(tmp), None)
    return mujoco.MjModel.from_binary_path(str(mjb)), json.loads(meta_path.read_text())


def robosuite_xml(task: str) -> str:
    """robosuite's unpatched MJCF the cached model was built from."""
    load_model(task)
    return _cache_paths(task)[1].read_text()
