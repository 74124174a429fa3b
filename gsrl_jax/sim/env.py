"""Batched MJX environments for the robosuite tasks, Playground style.

    env = make_env("lift")
    state = jax.jit(env.reset)(key)            # vmap over keys for a batch
    state = jax.jit(env.step)(state, action)   # action in [-1, 1]^action_dim

One `step` is one robosuite control step (20 Hz): 25 physics substeps of 2 ms, each running
mj_step1 (kinematics, velocities), the OSC/gripper controllers on that state, then mj_step2
(actuation, constraint solve, Euler), in the order robosuite's `MujocoEnv.step` uses with
lite_physics=True. Observations, reward and success read the Data after the last substep,
as robosuite's observables do. The mjx Model is closed over, not passed, so jit embeds it.
"""

from __future__ import annotations

import contextlib
import dataclasses
import warnings
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct
from mujoco import mjx

from gsrl_jax.sim import build, osc
from gsrl_jax.sim.specs import TASK_SPECS
from gsrl_jax.sim.tasks import common, make_task

# robosuite: control_freq 20 Hz, macros.SIMULATION_TIMESTEP 2 ms
CONTROL_FREQ = 20
# A state whose joint speeds exceed this (rad/s or m/s) is treated as blown up.
MAX_QVEL = 1e3


@dataclasses.dataclass(frozen=True)
class EnvConfig:
    horizon: int | None = None  # None: robomimic's horizon for the task (400; Transport 700)
    init_noise: float | None = None  # None: robosuite's "default" joint noise (0.02 rad, gaussian)
    rebuild_model: bool = False  # rebuild the cached model from robosuite
    # None: the built model's (build.SOLVER_ITERATIONS / LS_ITERATIONS); robosuite uses 100 / 50
    solver_iterations: int | None = None
    ls_iterations: int | None = None
    # None: the built model's friction cone (robosuite's elliptic; Transport and Square pyramidal, see
    # build.PortPatch). "pyramidal" / "elliptic" override it, e.g. to time the cone's cost.
    cone: str | None = None
    # None: the palms collide as robosuite's full hulls. Metres: as hulls of fewer vertices
    # within that distance inside them (build.reduce_palm_hulls), a cheaper collision step.
    palm_hull_error: float | None = None
    # None: the objects collide as robosuite's full hulls. Metres: their collision meshes as hulls
    # within that distance inside (build.reduce_object_hulls; masses and inertias kept).
    object_hull_error: float | None = None

    @classmethod
    def fast(cls, **overrides) -> "EnvConfig":
        """The GPU speed levers together: the pyramidal friction cone, 4 line-search iterations
        and the palms' hulls within 2 mm. They change the physics by about what robosuite's own
        switch to the pyramidal cone does: replaying robosuite's Lift demos, the port with them
        and robosuite with that cone lose the same demo and end as far from the others' recorded
        objects (BENCHMARKS.md, issue 25). `overrides` replace any field, e.g.
        EnvConfig.fast(horizon=200)."""
        return cls(**{"cone": "pyramidal", "ls_iterations": 4, "palm_hull_error": 2e-3, **overrides})


@struct.dataclass
class State:
    data: mjx.Data
    obs: dict[str, jax.Array]
    reward: jax.Array
    done: jax.Array
    success: jax.Array
    info: dict[str, Any]


class Env:
    """One robosuite task in MJX; all methods are pure and work under jit/vmap/scan."""

    def __init__(self, task: str, config: EnvConfig | None = None):
        build.check_task(task)
        self.config = config or EnvConfig()
        spec = TASK_SPECS[task]
        self.task = task
        self.horizon = self.config.horizon or spec.horizon
        self.camera_names = spec.camera_names
        self.env_name = spec.env_name
        self.mj_model, self.meta = build.load_model(task, rebuild=self.config.rebuild_model,
                                                    palm_hull_error=self.config.palm_hull_error,
                                                    object_hull_error=self.config.object_hull_error)
        if self.config.solver_iterations is not None:
            self.mj_model.opt.iterations = self.config.solver_iterations
        if self.config.ls_iterations is not None:
            self.mj_model.opt.ls_iterations = self.config.ls_iterations
        if self.config.cone is not None:
            self.mj_model.opt.cone = build.friction_cone(self.config.cone, "EnvConfig.cone (or None)")
        self.mjx_model = mjx.put_model(self.mj_model)
        self.robots = [osc.RobotIndex.from_names(self.mj_model, r) for r in self.meta["robots"]]
        self.prefixes = [r["prefix"] for r in self.meta["robots"]]
        self.task_logic = make_task(task, self.mj_model, self.meta)
        self.action_dim = 7 * len(self.robots)  # per robot: 6 OSC_POSE deltas + 1 gripper
        self.n_substeps = int(round(1.0 / CONTROL_FREQ / self.mj_model.opt.timestep))
        noise = self.config.init_noise
        self.init_noise = self.meta["init_noise"] if noise is None else [noise] * len(self.robots)
        self._data0 = mjx.make_data(self.mj_model)

    @property
    def env_kwargs(self) -> dict:
        """robomimic's env_kwargs for this task (for a dataset's env_args JSON)."""
        return build.robosuite_env_kwargs(self.task, controller_configs=self.meta["controller_configs"])

    # ---------------------------------------------------------------- state <-> data
    def _initial_info(self, d: mjx.Data, step) -> dict:
        return {
            "step": jnp.asarray(step, jnp.int32),
            "unstable": jnp.zeros((), bool),
            # PandaGripper.current_action, reset to zeros with the robot
            "gripper_command": jnp.zeros((len(self.robots), 2), d.qpos.dtype),
            # nullspace posture target: the arm joints at reset (Controller.initial_joint)
            "initial_joint": jnp.stack([d.qpos[r.arm_qpos] for r in self.robots]),
        }

    def _eef(self, d: mjx.Data) -> tuple[list[jax.Array], list[jax.Array]]:
        """Each robot's grip-site position and eef-body quaternion (robosuite's eef frame)."""
        return [d.site_xpos[r.grip_site] for r in self.robots], [d.xquat[r.eef_body] for r in self.robots]

    def _state(self, d: mjx.Data, info: dict) -> State:
        eef_pos, _ = self._eef(d)
        return State(
            data=d,
            obs=self.observations(d),
            reward=self.task_logic.reward(d, eef_pos).astype(d.qpos.dtype),
            done=(info["step"] >= self.horizon) | info["unstable"],
            success=self.task_logic.success(d, eef_pos),
            info=info,
        )

    def _from_qpos_qvel(self, qpos, qvel, time, step=0, contacts=True) -> State:
        d = self._data0.replace(qpos=qpos, qvel=qvel, time=time)
        # robosuite calls sim.forward() after setting a state; observations and success only
        # need the kinematics (Transport's success also the contacts), and step() recomputes
        # everything else at its first substep.
        d = mjx.kinematics(self.mjx_model, d)
        # Camera poses (cam_xpos/cam_xmat) come from mj_camlight, part of robosuite's forward;
        # the renderer and camera_params read them.
        d = mjx.camlight(self.mjx_model, mjx.com_pos(self.mjx_model, d))
        if contacts and getattr(self.task_logic, "needs_contacts", False):
            with quiet_convex_collision():
                d = mjx.collision(self.mjx_model, d)
        return self._state(d, self._initial_info(d, step))

    def state_from_flat(self, flat_state: jax.Array) -> State:
        """A State from robosuite's sim.get_state().flatten(): [time, qpos, qvel].

        The controller's posture target becomes this state's arm joints and the gripper
        command starts at zero, as after robosuite's reset.
        """
        flat_state = jnp.asarray(flat_state)
        nq, nv = self.mj_model.nq, self.mj_model.nv
        if flat_state.shape[-1] != 1 + nq + nv:
            raise ValueError(
                f"{self.task}: flat state has {flat_state.shape[-1]} entries, expected 1 + nq + nv = {1 + nq + nv}"
            )
        dtype = self._data0.qpos.dtype
        return self._from_qpos_qvel(
            flat_state[1 : 1 + nq].astype(dtype), flat_state[1 + nq :].astype(dtype), flat_state[0].astype(dtype)
        )

    def flat_state(self, state: State) -> jax.Array:
        d = state.data
        return jnp.concatenate([d.time[None], d.qpos, d.qvel])

    # ---------------------------------------------------------------- reset / step
    def reset(self, key: jax.Array) -> State:
        """robosuite's reset: arm at init_qpos + gaussian noise, gripper open, objects placed."""
        qpos = jnp.asarray(self.mj_model.qpos0, self._data0.qpos.dtype)
        keys = jax.random.split(key, len(self.robots) + 1)
        for i, (r, noise, k) in enumerate(zip(self.robots, self.init_noise, keys[:-1])):
            init = jnp.asarray(self.meta["init_qpos"][i], qpos.dtype)
            qpos = qpos.at[r.arm_qpos].set(init + noise * jax.random.normal(k, (r.arm_qpos.size,), qpos.dtype))
            qpos = qpos.at[r.gripper_qpos].set(jnp.asarray(self.meta["gripper_init_qpos"][i], qpos.dtype))
        qpos = self.task_logic.place(keys[-1], qpos)
        # no contacts at reset: no placement puts an object on its goal (Transport: payload in
        # the start bin, trash in the target bin), so contact-based success is False there
        zero = jnp.zeros((), qpos.dtype)
        return self._from_qpos_qvel(qpos, jnp.zeros_like(self._data0.qvel), zero, contacts=False)

    def step(self, state: State, action: jax.Array) -> State:
        if action.shape != (self.action_dim,):
            raise ValueError(f"{self.task}: action shape {action.shape}, expected ({self.action_dim},)")
        info = state.info
        action = action.astype(state.data.qpos.dtype)
        arm_actions = [action[7 * i : 7 * i + 6] for i in range(len(self.robots))]
        gripper_command = jnp.stack(
            [osc.gripper_command(info["gripper_command"][i], action[7 * i + 6]) for i in range(len(self.robots))]
        )
        d = physics_control_step(
            self.mjx_model, self.robots, state.data, arm_actions, gripper_command, info["initial_joint"], self.n_substeps
        )
        unstable = info["unstable"] | ~_is_sane(d)
        info = {**info, "step": info["step"] + 1, "unstable": unstable, "gripper_command": gripper_command}
        return self._state(d, info)

    # ---------------------------------------------------------------- observations
    def observations(self, d: mjx.Data) -> dict[str, jax.Array]:
        obs = {}
        eef_pos, eef_quat = self._eef(d)
        for r, pf, pos, quat in zip(self.robots, self.prefixes, eef_pos, eef_quat):
            q, qd = d.qpos[r.arm_qpos], d.qvel[r.arm_dof]
            obs[f"{pf}joint_pos"] = q
            obs[f"{pf}joint_pos_cos"] = jnp.cos(q)
            obs[f"{pf}joint_pos_sin"] = jnp.sin(q)
            obs[f"{pf}joint_vel"] = qd
            obs[f"{pf}eef_pos"] = pos
            obs[f"{pf}eef_quat"] = common.wxyz_to_xyzw(quat)
            obs[f"{pf}gripper_qpos"] = d.qpos[r.gripper_qpos]
            obs[f"{pf}gripper_qvel"] = d.qvel[r.gripper_dof]
        obs.update(self.task_logic.observations(d, eef_pos, eef_quat))
        return obs


def _is_sane(d: mjx.Data) -> jax.Array:
    finite = jnp.isfinite(d.qpos).all() & jnp.isfinite(d.qvel).all()
    return finite & (jnp.abs(d.qvel).max() < MAX_QVEL)


@contextlib.contextmanager
def quiet_convex_collision():
    """Trace MJX collision code without its one harmless numpy warning.

    mujoco-mjx 3.9.0 collision_convex.py writes `jp.finfo(float).max` (float64) into a float32
    array, so numpy warns "overflow encountered in cast" once per trace. The value becomes inf
    where it was inf already. Only that warning is silenced, and only inside this block.
    """
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", "overflow encountered in cast", RuntimeWarning)
        yield


def step1(m: mjx.Model, d: mjx.Data) -> mjx.Data:
    """mj_step1 without sensors: positions (incl. collision), then velocities."""
    with quiet_convex_collision():
        d = mjx.fwd_position(m, d)
    return mjx.fwd_velocity(m, d)


def step2(m: mjx.Model, d: mjx.Data) -> mjx.Data:
    """mj_step2 for the Euler integrator: actuation, acceleration, constraint solve, integrate."""
    d = mjx.fwd_actuation(m, d)
    d = mjx.fwd_acceleration(m, d)
    if d._impl.efc_J.size == 0:
        d = d.replace(qacc=d.qacc_smooth)
    else:
        d = mjx.solve(m, d)
    return mjx.euler(m, d)


def controls(m, robots, d, goals, gripper_command, initial_joint) -> jax.Array:
    ctrl = d.ctrl
    for i, r in enumerate(robots):
        tau = osc.osc_torques(m, d, r, goals[i][0], goals[i][1], initial_joint[i])
        ctrl = ctrl.at[r.arm_act].set(osc.clip_ctrl(tau, r.arm_ctrlrange))
        grip = osc.clip_ctrl(osc.gripper_ctrl(r, gripper_command[i]), r.gripper_ctrlrange)
        ctrl = ctrl.at[r.gripper_act].set(grip)
    return ctrl


def physics_control_step(m, robots, d, arm_actions, gripper_command, initial_joint, n_substeps):
    """One control step: the OSC goal is set on the first substep's kinematics, torques every substep.

    The whole control step is a single scan body (one trace of the physics, half the compile
    time of unrolling). The goal is computed under a `lax.cond` on the substep index, which is
    the same for every env, so it stays a branch under vmap and runs at the first substep only.
    """
    dtype = d.qpos.dtype
    goals0 = [(jnp.zeros(3, dtype), jnp.eye(3, dtype=dtype)) for _ in robots]

    def substep(carry, i):
        d, goals = carry
        d = step1(m, d)
        goals = jax.lax.cond(i == 0, lambda: [osc.osc_goal(d, r, a) for r, a in zip(robots, arm_actions)],
                             lambda: goals)
        d = step2(m, d.replace(ctrl=controls(m, robots, d, goals, gripper_command, initial_joint)))
        return (d, goals), None

    (d, _), _ = jax.lax.scan(substep, (d, goals0), jnp.arange(n_substeps))
    return d


def make_env(task: str, config: EnvConfig | None = None) -> Env:
    """The MJX environment for `task` (one of gsrl_jax.sim.specs.TASKS)."""
    return Env(task, config)
