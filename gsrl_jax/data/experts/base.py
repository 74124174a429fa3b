"""Shared pieces of the scripted experts: rotation math and the OSC_POSE pose-servo action.

An expert is closed-loop: every step it reads the observation (end-effector pose, gripper
opening, object poses in robosuite's keys) and emits a 7-D OSC_POSE action per arm:
3 position deltas and 3 axis-angle deltas, each in [-1, 1], scaled by robosuite's OSC
output_max (0.05 m, 0.5 rad; controllers/config/default/parts/osc_pose.json), and a gripper
command (-1 open, +1 close). Deltas are in the robot base frame (OSC input_ref_frame "base").

Everything is pure JAX on one observation (vmap for a batch), so the same expert drives the MJX
port (vmapped, inside jit) and robosuite itself (numpy observations, one at a time).
Quaternions in observations are robosuite's (x, y, z, w).
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

# robosuite OSC_POSE output_max (osc_pose.json): one unit of action moves this far per step.
MAX_DPOS = 0.05
MAX_DROT = 0.5
OPEN, CLOSE = -1.0, 1.0
# The Panda hand points down with its fingers closing along the hand's y axis; the hand frame
# is then R_z(yaw) @ diag(1, -1, -1) (robosuite Lift reset: eef_quat ~ (1, 0, 0, 0) xyzw).
DOWN = jnp.diag(jnp.array([1.0, -1.0, -1.0]))


@struct.dataclass
class ExpertState:
    phase: jax.Array  # int32, index into the task's phase list
    timer: jax.Array  # int32, steps spent in the current phase
    params: dict[str, jax.Array]  # per-episode style: speed, gains, offsets, noise
    memory: dict[str, jax.Array]  # task values latched during the episode


def quat_xyzw_to_mat(q: jax.Array) -> jax.Array:
    x, y, z, w = q[0], q[1], q[2], q[3]
    n = jnp.maximum(jnp.sqrt(x * x + y * y + z * z + w * w), 1e-9)
    x, y, z, w = x / n, y / n, z / n, w / n
    return jnp.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def rot_z(angle: jax.Array) -> jax.Array:
    c, s = jnp.cos(angle), jnp.sin(angle)
    return jnp.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rotation_log(R: jax.Array) -> jax.Array:
    """Axis-angle vector of a rotation matrix. The experts' errors stay well below pi (targets
    use the objects' symmetries), so the ill-conditioned neighbourhood of pi is not handled."""
    cos = jnp.clip((jnp.trace(R) - 1.0) / 2.0, -1.0, 1.0)
    angle = jnp.arccos(cos)
    axis = jnp.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    sin = jnp.sin(angle)
    scale = jnp.where(sin < 1e-6, 0.5, angle / (2.0 * jnp.maximum(sin, 1e-6)))
    return axis * scale


def yaw_of(R: jax.Array) -> jax.Array:
    """Heading of the frame's x axis in the world xy plane."""
    return jnp.arctan2(R[1, 0], R[0, 0])


def wrap(angle: jax.Array) -> jax.Array:
    return (angle + jnp.pi) % (2 * jnp.pi) - jnp.pi


def nearest_symmetric_yaw(target: jax.Array, current: jax.Array, period: float) -> jax.Array:
    """The yaw target + k * period closest to `current` (objects with rotational symmetry)."""
    k = jnp.round((current - target) / period)
    return target + k * period


def rotation_action(eef_quat: jax.Array, target_yaw: jax.Array, rot_gain, rot_speed,
                    tilt: jax.Array | None = None) -> jax.Array:
    """Axis-angle OSC delta (world frame, controller units) turning the hand to point down at
    `target_yaw`, `tilt` turning that target about the world x axis (radians); a proportional
    step scaled by `rot_gain`, capped at `rot_speed` of the controller's range."""
    R = quat_xyzw_to_mat(eef_quat)
    R_target = rot_z(target_yaw) @ DOWN
    if tilt is not None:
        c, s_ = jnp.cos(tilt), jnp.sin(tilt)
        R_target = jnp.array([[1.0, 0.0, 0.0], [0.0, c, -s_], [0.0, s_, c]]) @ R_target
    drot = rotation_log(R_target @ R.T) * rot_gain / MAX_DROT
    return jnp.clip(drot, -rot_speed, rot_speed)


def pose_action(eef_pos: jax.Array, eef_quat: jax.Array, target_pos: jax.Array,
                target_yaw: jax.Array, gripper: jax.Array, params: dict[str, jax.Array],
                integral: jax.Array | None = None, base_rot: jax.Array | None = None,
                tilt: jax.Array | None = None) -> jax.Array:
    """7-D OSC_POSE action servoing the hand to (target_pos, pointing down at target_yaw).

    A proportional step towards the target plus `integral` (the running sum of position errors,
    which removes the OSC's steady-state sag under a payload), capped at params["speed"] of the
    controller's range; `base_rot` (world <- base) rotates world deltas into the base frame;
    `tilt` turns the down-pointing target about the world x axis (radians).
    """
    err = target_pos - eef_pos
    if integral is not None:
        err = err + params["ki"] * integral
    dpos = err * params["gain"] / MAX_DPOS
    norm = jnp.linalg.norm(dpos)
    dpos = dpos * jnp.minimum(1.0, params["speed"] / jnp.maximum(norm, 1e-9))
    drot = rotation_action(eef_quat, target_yaw, params["rot_gain"], params["rot_speed"], tilt)
    if base_rot is not None:
        dpos, drot = base_rot.T @ dpos, base_rot.T @ drot
    return jnp.concatenate([jnp.clip(dpos, -1, 1), jnp.clip(drot, -1, 1), gripper[None]])


def style_params(key: jax.Array, speed=(0.5, 1.0), gain=(0.8, 1.2), rot_gain=(0.6, 1.0),
                 noise=(0.0, 0.08), ki=(0.15, 0.3)) -> dict[str, jax.Array]:
    """Per-episode variation, the way human operators differ in pace and steadiness."""
    k = jax.random.split(key, 5)
    u = lambda kk, lo_hi: jax.random.uniform(kk, (), minval=lo_hi[0], maxval=lo_hi[1])
    return {"speed": u(k[0], speed), "gain": u(k[1], gain), "rot_gain": u(k[2], rot_gain),
            "rot_speed": jnp.asarray(0.6), "noise": u(k[3], noise), "ki": u(k[4], ki)}


def integrate(integral: jax.Array, err: jax.Array, phase_changed: jax.Array,
              limit: float = 0.1) -> jax.Array:
    """Running error sum for `pose_action`, reset when the phase (and so the target) changes."""
    return jnp.where(phase_changed, 0.0, jnp.clip(integral + err, -limit, limit))


def add_noise(key: jax.Array, action: jax.Array, scale: jax.Array) -> jax.Array:
    """Gaussian jitter on the arm deltas only (gripper commands stay crisp)."""
    jitter = scale * jax.random.normal(key, action.shape)
    jitter = jitter.at[6::7].set(0.0)
    return jnp.clip(action + jitter, -1.0, 1.0)


def advance(state: ExpertState, next_phase: jax.Array, memory: dict[str, Any] | None = None
            ) -> ExpertState:
    changed = next_phase != state.phase
    return state.replace(phase=next_phase.astype(jnp.int32),
                         timer=jnp.where(changed, 0, state.timer + 1).astype(jnp.int32),
                         memory=state.memory if memory is None else memory)


def finger_gap(gripper_qpos: jax.Array) -> jax.Array:
    """Opening between the Panda fingers (robosuite qpos: +q left, -q right)."""
    return gripper_qpos[0] - gripper_qpos[1]


def descend_target(eef: jax.Array, grasp: jax.Array, xy_tol: float = 0.008) -> jax.Array:
    """Go down to `grasp` only while above it: with the hand off to the side, hold the height
    (fingers at the object's level cannot slide sideways past it)."""
    off = jnp.linalg.norm(grasp[:2] - eef[:2]) > xy_tol
    return grasp.at[2].set(jnp.where(off, jnp.maximum(eef[2], grasp[2]), grasp[2]))


def servo_step(state: ExpertState, key: jax.Array, eef: jax.Array, eef_quat: jax.Array,
               target: jax.Array, yaw: jax.Array, gripper: jax.Array, params: dict[str, jax.Array],
               next_phase: jax.Array, noise_scale: jax.Array) -> tuple[jax.Array, ExpertState]:
    """One single-arm step: servo to this phase's target (integral reset on a phase change),
    jitter the arm, and move on to `next_phase`."""
    err = target - eef
    action = pose_action(eef, eef_quat, target, yaw, gripper, params, state.memory["integral"])
    action = add_noise(key, action, noise_scale)
    memory = {**state.memory, "integral": integrate(state.memory["integral"], err, next_phase != state.phase)}
    return action, advance(state, next_phase, memory)


# Pick-and-place (Can, Square): reach over the object, go down, close, lift, carry over the goal,
# lower, open, back off; a miss while holding aborts (up, then from the top).
HOVER, DESCEND, CLOSE, LIFT, CARRY, LOWER, RELEASE, RETREAT, ABORT = range(9)
PLACE_GRIPPERS = jnp.array([OPEN, OPEN, CLOSE, CLOSE, CLOSE, CLOSE, OPEN, OPEN, OPEN])


def place_targets(eef: jax.Array, grasp: jax.Array, hover: jax.Array, above: jax.Array,
                  lowered: jax.Array, carry_z: jax.Array) -> jax.Array:
    """The hand's target in each pick-and-place phase, (9, 3) in phase order."""
    up = eef.at[2].set(carry_z)
    return jnp.stack([hover, descend_target(eef, grasp), grasp, up, above, lowered, eef,
                      eef.at[2].add(0.05), up])


def place_next_phase(phase: jax.Array, timer: jax.Array, err: jax.Array, close_steps: jax.Array,
                     missed: jax.Array, done: dict[int, jax.Array],
                     first: tuple[tuple[jax.Array, int], ...] = ()) -> jax.Array:
    """Next pick-and-place phase. `done[p]` ends HOVER, DESCEND, LIFT, CARRY and LOWER (the task's
    own tests); CLOSE, RELEASE and ABORT end alike in every task; a miss while holding aborts, and
    the task's `first` (condition, phase) pairs come right after that."""
    holding = (phase == LIFT) | (phase == CARRY) | (phase == LOWER)
    conditions = [holding & missed & (timer > 3)] + [c for c, _ in first]
    phases = [ABORT] + [p for _, p in first]
    for p in (HOVER, DESCEND, LIFT, CARRY, LOWER):
        conditions.append((phase == p) & done[p])
        phases.append(p + 1)
    conditions += [(phase == CLOSE) & (timer >= close_steps), (phase == RELEASE) & (timer > 6),
                   (phase == ABORT) & ((err[2] < 0.02) | (timer > 40))]
    phases += [LIFT, RETREAT, HOVER]
    return jnp.select(conditions, phases, phase)
