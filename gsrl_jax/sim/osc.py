"""robosuite's OSC_POSE arm controller and GRIP gripper controller, in JAX.

The equations follow robosuite 1.5.1 `OperationalSpaceController.run_controller`
(controllers/parts/arm/osc.py) and `control_utils.opspace_matrices / nullspace_torques`, with
the default Panda config (controllers/config/robots/default_panda.json): delta input in the
robot base frame, scaled from [-1, 1] to +-0.05 m and +-0.5 rad, kp 150, damping ratio 1,
decoupled position/orientation, goal update mode "achieved" (goal = current pose + delta, set
once per policy step), torques recomputed at every physics substep from that substep's
kinematics, plus qfrc_bias and nullspace posture torques toward the episode's initial joints.

Everything is a pure function of arrays; a robot's indices are static numpy (`RobotIndex`).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

# default_panda.json
OUTPUT_MAX = np.array([0.05, 0.05, 0.05, 0.5, 0.5, 0.5])
OUTPUT_MIN = -OUTPUT_MAX
INPUT_MAX, INPUT_MIN = 1.0, -1.0
KP = 150.0
DAMPING_RATIO = 1.0
# control_utils.nullspace_torques default gain
NULLSPACE_KP = 10.0
# PandaGripper.speed: the binary gripper command moves this much per policy step
GRIPPER_SPEED = 0.2
# PandaGripper.format_action: +1 closes finger1 toward -1 and finger2 toward +1
GRIPPER_DIRECTION = np.array([-1.0, 1.0])


@dataclasses.dataclass(frozen=True)
class RobotIndex:
    """Static MuJoCo indices of one Panda + gripper (from the build record's names)."""

    arm_qpos: np.ndarray  # (7,)
    arm_dof: np.ndarray  # (7,)
    arm_act: np.ndarray  # (7,)
    gripper_qpos: np.ndarray  # (2,)
    gripper_dof: np.ndarray  # (2,)
    gripper_act: np.ndarray  # (2,)
    grip_site: int
    grip_site_body: int
    base_site: int
    base_site_body: int
    eef_body: int
    arm_ctrlrange: np.ndarray  # (7, 2)
    gripper_ctrlrange: np.ndarray  # (2, 2)
    grip_dof_mask: np.ndarray  # (nv,) dofs that move the grip site's body
    base_dof_mask: np.ndarray  # (nv,) dofs that move the base site's body (none: fixed base)
    grip_root: int  # root body of the grip site's body (for subtree_com)
    base_root: int

    @classmethod
    def from_names(cls, m: mujoco.MjModel, names: dict) -> "RobotIndex":
        def jid(n):
            i = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, n)
            if i < 0:
                raise ValueError(f"joint {n!r} not in model")
            return i

        def aid(n):
            i = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_ACTUATOR, n)
            if i < 0:
                raise ValueError(f"actuator {n!r} not in model")
            return i

        arm_j = [jid(n) for n in names["arm_joints"]]
        grip_j = [jid(n) for n in names["gripper_joints"]]
        arm_a = np.array([aid(n) for n in names["arm_actuators"]])
        grip_a = np.array([aid(n) for n in names["gripper_actuators"]])
        site = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, names["grip_site"])
        base = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, names["base_site"])
        if site < 0 or base < 0:
            raise ValueError(f"sites {names['grip_site']!r} / {names['base_site']!r} not both in model")
        return cls(
            arm_qpos=m.jnt_qposadr[arm_j].copy(),
            arm_dof=m.jnt_dofadr[arm_j].copy(),
            arm_act=arm_a,
            gripper_qpos=m.jnt_qposadr[grip_j].copy(),
            gripper_dof=m.jnt_dofadr[grip_j].copy(),
            gripper_act=grip_a,
            grip_site=site,
            grip_site_body=int(m.site_bodyid[site]),
            base_site=base,
            base_site_body=int(m.site_bodyid[base]),
            eef_body=mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, names["eef_body"]),
            arm_ctrlrange=m.actuator_ctrlrange[arm_a].copy(),
            gripper_ctrlrange=m.actuator_ctrlrange[grip_a].copy(),
            grip_dof_mask=_ancestor_dofs(m, int(m.site_bodyid[site])),
            base_dof_mask=_ancestor_dofs(m, int(m.site_bodyid[base])),
            grip_root=int(m.body_rootid[m.site_bodyid[site]]),
            base_root=int(m.body_rootid[m.site_bodyid[base]]),
        )


def _ancestor_dofs(m: mujoco.MjModel, body: int) -> np.ndarray:
    """Mask of the dofs on the kinematic chain from the world to `body` (static)."""
    chain = set()
    while body > 0:
        chain.add(body)
        body = int(m.body_parentid[body])
    return np.array([int(m.dof_bodyid[i]) in chain for i in range(m.nv)])


def scale_action(delta: jax.Array) -> jax.Array:
    """Controller.scale_action: clip to [-1, 1], map linearly onto [OUTPUT_MIN, OUTPUT_MAX]."""
    scale = np.abs(OUTPUT_MAX - OUTPUT_MIN) / abs(INPUT_MAX - INPUT_MIN)
    out_mid = (OUTPUT_MAX + OUTPUT_MIN) / 2.0
    in_mid = (INPUT_MAX + INPUT_MIN) / 2.0
    return (jnp.clip(delta, INPUT_MIN, INPUT_MAX) - in_mid) * scale + out_mid


def axisangle_to_mat(vec: jax.Array) -> jax.Array:
    """transform_utils.quat2mat(axisangle2quat(vec)); identity for a zero rotation."""
    vec = jnp.asarray(vec)
    angle = jnp.linalg.norm(vec)
    safe = jnp.where(angle > 0, angle, 1.0)
    axis = vec / safe
    x, y, z = axis[0], axis[1], axis[2]
    c, s = jnp.cos(angle), jnp.sin(angle)
    C = 1.0 - c
    rot = jnp.array(
        [
            [c + x * x * C, x * y * C - z * s, x * z * C + y * s],
            [y * x * C + z * s, c + y * y * C, y * z * C - x * s],
            [z * x * C - y * s, z * y * C + x * s, c + z * z * C],
        ]
    )
    # axisangle2quat returns the identity quaternion when math.isclose(angle, 0), i.e. angle == 0
    return jnp.where(angle == 0.0, jnp.eye(3, dtype=vec.dtype), rot)


def orientation_error(desired: jax.Array, current: jax.Array) -> jax.Array:
    """control_utils.orientation_error: half the sum of column cross products."""
    return 0.5 * (
        jnp.cross(current[:, 0], desired[:, 0])
        + jnp.cross(current[:, 1], desired[:, 1])
        + jnp.cross(current[:, 2], desired[:, 2])
    )


def site_pose(d: mjx.Data, site: int) -> tuple[jax.Array, jax.Array]:
    return d.site_xpos[site], d.site_xmat[site].reshape(3, 3)


def site_jac(d: mjx.Data, site: int, dof_mask: np.ndarray, root: int) -> tuple[jax.Array, jax.Array]:
    """mj_jacSite: (3, nv) positional and rotational Jacobians.

    mjx.jac with the body's dof mask precomputed (the chain is static), so no tree scan runs
    at every substep; a body no dof moves (a fixed base) gets exact zeros for free.
    """
    nv = dof_mask.shape[0]
    if not dof_mask.any():
        zero = jnp.zeros((3, nv), d.qpos.dtype)
        return zero, zero
    cdof = d.cdof  # (nv, 6): angular, linear
    offset = d.site_xpos[site] - d.subtree_com[root]
    mask = jnp.asarray(dof_mask, d.qpos.dtype)[:, None]
    jacp = (cdof[:, 3:] + jnp.cross(cdof[:, :3], offset)) * mask
    jacr = cdof[:, :3] * mask
    return jacp.T, jacr.T


def osc_goal(d: mjx.Data, idx: RobotIndex, arm_action: jax.Array) -> tuple[jax.Array, jax.Array]:
    """set_goal with input_ref_frame "base" and goal_update_mode "achieved", in world frame.

    robosuite keeps the goal in the base frame and maps it back to world at every substep;
    the Panda base is fixed, so the world goal is constant over the control step.
    """
    delta = scale_action(arm_action)
    base_pos, base_rot = site_pose(d, idx.base_site)
    ref_pos, ref_rot = site_pose(d, idx.grip_site)
    goal_pos_base = base_rot.T @ (ref_pos - base_pos) + delta[:3]
    goal_rot_base = axisangle_to_mat(delta[3:]) @ (base_rot.T @ ref_rot)
    return base_pos + base_rot @ goal_pos_base, base_rot @ goal_rot_base


def osc_torques(
    m: mjx.Model,
    d: mjx.Data,
    idx: RobotIndex,
    goal_pos: jax.Array,
    goal_rot: jax.Array,
    initial_joint: jax.Array,
) -> jax.Array:
    """run_controller: arm torques (before actuator clipping) from the current kinematics.

    `d` must hold positions and velocities computed for its qpos/qvel (mj_step1), as robosuite
    calls the controller between step1 and step2.
    """
    dof = idx.arm_dof
    kp = jnp.full(6, KP)
    kd = 2.0 * jnp.sqrt(kp) * DAMPING_RATIO
    ref_pos, ref_rot = site_pose(d, idx.grip_site)
    jacp, jacr = site_jac(d, idx.grip_site, idx.grip_dof_mask, idx.grip_root)
    base_jacp, base_jacr = site_jac(d, idx.base_site, idx.base_dof_mask, idx.base_root)
    # get_site_xvelp / xvelr: full Jacobian times qvel
    ee_vel, ee_ang = jacp @ d.qvel, jacr @ d.qvel
    base_vel, base_ang = base_jacp @ d.qvel, base_jacr @ d.qvel

    force = kp[:3] * (goal_pos - ref_pos) + kd[:3] * (-(ee_vel - base_vel))
    torque = kp[3:] * orientation_error(goal_rot, ref_rot) + kd[3:] * (-(ee_ang - base_ang))

    mass = mjx.full_m(m, d)[dof[:, None], dof[None, :]]
    j_pos, j_ori = jacp[:, dof], jacr[:, dof]
    j_full = jnp.concatenate([j_pos, j_ori], axis=0)
    mass_inv = jnp.linalg.inv(mass)
    # opspace_matrices uses pinv; these task-space matrices are full rank away from
    # singularities, where pinv equals inv.
    lambda_full = jnp.linalg.inv(j_full @ mass_inv @ j_full.T)
    lambda_pos = jnp.linalg.inv(j_pos @ mass_inv @ j_pos.T)
    lambda_ori = jnp.linalg.inv(j_ori @ mass_inv @ j_ori.T)
    jbar = mass_inv @ j_full.T @ lambda_full
    nullspace = jnp.eye(dof.size, dtype=mass.dtype) - jbar @ j_full

    wrench = jnp.concatenate([lambda_pos @ force, lambda_ori @ torque])
    tau = j_full.T @ wrench + d.qfrc_bias[dof]
    q, qd = d.qpos[idx.arm_qpos], d.qvel[dof]
    pose_torques = mass @ (NULLSPACE_KP * (initial_joint - q) - 2.0 * np.sqrt(NULLSPACE_KP) * qd)
    return tau + nullspace.T @ pose_torques


def gripper_command(current: jax.Array, gripper_action: jax.Array) -> jax.Array:
    """PandaGripper.format_action: integrate sign(action) by GRIPPER_SPEED per policy step."""
    return jnp.clip(current + GRIPPER_DIRECTION * GRIPPER_SPEED * jnp.sign(gripper_action), -1.0, 1.0)


def gripper_ctrl(idx: RobotIndex, command: jax.Array) -> jax.Array:
    """SimpleGripController.run_controller with action scaling: map [-1, 1] onto ctrlrange."""
    low, high = idx.gripper_ctrlrange[:, 0], idx.gripper_ctrlrange[:, 1]
    return 0.5 * (high + low) + 0.5 * (high - low) * command


def clip_ctrl(ctrl: jax.Array, ctrlrange: np.ndarray) -> jax.Array:
    """FixedBaseRobot.control clips every part's output to its actuators' ctrlrange."""
    return jnp.clip(ctrl, ctrlrange[:, 0], ctrlrange[:, 1])
