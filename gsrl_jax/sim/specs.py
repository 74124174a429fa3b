"""The task registry: what each robomimic task is, in one place.

Everything that lists tasks, cameras, eye-in-hand flags, workspaces, proprio keys or horizons
reads them from `TASK_SPECS` (the sim, the experts, data generation, the CLI, the paper's
tables). How the port patches robosuite's model of a task lives in `build.PORT_PATCHES`.
This module imports nothing heavy, so a CLI can list the tasks before jax or MuJoCo load.
"""

from __future__ import annotations

from dataclasses import dataclass

EYE_IN_HAND = "eye_in_hand"  # robosuite names every wrist camera "<robot>_eye_in_hand"
PROPRIO_FIELDS = ("eef_pos", "eef_quat", "gripper_qpos")  # robomimic's low-dim proprio, per arm


@dataclass(frozen=True)
class WorkspaceBox:
    """Axis-aligned world-frame crop (metres). Defaults cover each robosuite task's table(s)."""

    low: tuple[float, float, float]
    high: tuple[float, float, float]


def is_eye_in_hand(camera_name: str) -> bool:
    """Does the camera ride on a hand (it moves with the arm; the encoder's hand depth net)?"""
    return EYE_IN_HAND in camera_name


@dataclass(frozen=True)
class TaskSpec:
    """One robomimic task as robosuite makes it and as the paper evaluates it."""

    name: str
    env_name: str  # robosuite environment class (robomimic's env_name)
    num_robots: int
    camera_names: tuple[str, ...]  # robomimic's cameras for the task's image datasets
    horizon: int  # robomimic's evaluation horizon
    workspace: WorkspaceBox  # the point-cloud / voxel / Gaussian crop

    @property
    def eye_in_hand(self) -> tuple[bool, ...]:
        """Per camera of `camera_names`: is it an eye-in-hand view?"""
        return tuple(is_eye_in_hand(c) for c in self.camera_names)

    @property
    def arms(self) -> tuple[str, ...]:
        """robosuite's observation prefix of each robot."""
        return tuple(f"robot{i}" for i in range(self.num_robots))

    @property
    def proprio_keys(self) -> tuple[str, ...]:
        return tuple(f"{arm}_{field}" for arm in self.arms for field in PROPRIO_FIELDS)

    @property
    def action_dim(self) -> int:
        """OSC_POSE (6) + gripper (1) per robot."""
        return 7 * self.num_robots


# Horizons and cameras: robomimic's image datasets (ARISE-Initiative/robomimic, dataset env_args).
# Workspaces, from robosuite 1.5.1's tables: Lift table 0.8 x 0.8 top at z = 0.8 (lift.py
# table_offset); PickPlace bins at (0.1, -0.25, 0.8) / (0.1, 0.28, 0.8), bin table 0.39 x 0.49
# (pick_place.py); NutAssembly table top at z = 0.82 (nut_assembly.py); Transport tables
# 0.8 x 1.2 boundary at y = +-0.45, z = 0.8 (two_arm_transport.py). Each box keeps 1 cm of table
# surface (the paper's points come from raw GT depth; no foreground mask) and ~0.5 m above it
# for the arm.
_ONE_ARM_CAMERAS = ("agentview", "robot0_eye_in_hand")
TASK_SPECS: dict[str, TaskSpec] = {
    "lift": TaskSpec(
        name="lift", env_name="Lift", num_robots=1, camera_names=_ONE_ARM_CAMERAS, horizon=400,
        workspace=WorkspaceBox((-0.4, -0.4, 0.79), (0.4, 0.4, 1.3)),
    ),
    "can": TaskSpec(
        name="can", env_name="PickPlaceCan", num_robots=1, camera_names=_ONE_ARM_CAMERAS, horizon=400,
        workspace=WorkspaceBox((-0.15, -0.55, 0.79), (0.35, 0.55, 1.3)),
    ),
    "square": TaskSpec(
        name="square", env_name="NutAssemblySquare", num_robots=1, camera_names=_ONE_ARM_CAMERAS,
        horizon=400, workspace=WorkspaceBox((-0.4, -0.4, 0.81), (0.4, 0.4, 1.3)),
    ),
    "transport": TaskSpec(
        name="transport", env_name="TwoArmTransport", num_robots=2,
        camera_names=("shouldercamera0", "shouldercamera1", "robot0_eye_in_hand", "robot1_eye_in_hand"),
        horizon=700, workspace=WorkspaceBox((-0.4, -0.75, 0.79), (0.4, 0.75, 1.3)),
    ),
}
# The paper's task order (Table I rows).
TASKS: tuple[str, ...] = tuple(TASK_SPECS)


def task_spec(task: str) -> TaskSpec:
    """The task's spec; a ValueError naming the known tasks for any other name."""
    if task not in TASK_SPECS:
        raise ValueError(f"unknown task {task!r}; expected one of {TASKS}")
    return TASK_SPECS[task]
