"""Transport (TwoArmTransport, two opposed Pandas): robot 0 takes the lid off the start bin,
picks the hammer out of it by the head's half and holds it out over the gap between the tables,
head towards itself; robot 1 meanwhile moves the trash cube from the target bin into the trash
bin, then takes the hammer from robot 0 by the other half of its handle and drops it into the
target bin. Each arm runs its own phase machine; the hand-over is synchronised through the two
phases. Misses are retried.

Success (robosuite): the hammer touches the target bin's floor and the trash the trash bin's
floor, at the same step.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from gsrl_jax.data.experts import base

# robot 0 (start-bin table): lid, then hammer to the hand-over
(L_HOVER, L_DESCEND, L_CLOSE, L_LIFT, L_MOVE, L_LOWER, L_RELEASE, L_UP,
 H_HOVER, H_DESCEND, H_CLOSE, H_LIFT, H_CARRY, H_WAIT, H_RELEASE, H_RETREAT, R0_DONE) = range(17)
# robot 1 (target-bin table): trash, then take the hammer and drop it into the target bin
(T_HOVER, T_DESCEND, T_CLOSE, T_LIFT, T_CARRY, T_LOWER, T_RELEASE, T_UP, W_WAIT,
 G_HOVER, G_DESCEND, G_CLOSE, G_HOLD, G_CARRY, G_LOWER, G_RELEASE, G_UP, R1_DONE) = range(18)

# two_arm_transport.py _load_model, "opposed": robot 0's base turned +pi/2 about z, robot 1's
# -pi/2, at y = -+(0.56 + 0.25) (the Panda's table offset 0.16 + table_length / 2, plus 0.25)
BASE_YAWS = (jnp.pi / 2, -jnp.pi / 2)
BASE_Y = (-0.81, 0.81)
# TransportGroup bins: bin_size (0.3, 0.3, 0.15) on tables at z 0.8 (placed 1 mm above), so the
# walls' tops are at 0.951; TABLE_Z is table_offsets[:, 2]
WALL_TOP = 0.951
TABLE_Z = 0.8
# HammerObject(handle_length=0.2, handle_radius=0.015): the handle spans +-0.1 along the
# payload body's z axis; the head sits at +0.116 along it. A hand (about 6 cm along its x axis)
# grips the handle 4-7 cm from the middle, so each robot holds one half.
HEAD_S = 0.116
# Fingers closer than these hold nothing: lid handle 0.02 wide, hammer handle 0.03, trash 0.04.
MISSED_GAP = {"lid": 0.008, "hammer": 0.016, "trash": 0.024}
# Parallel pads on the 3 cm handle read a gap of ~0.030. Robot 1 has taken the hammer only above
# this: at 0.024 it had caught the handle with its fingertips' edge (robosuite), robot 0 let go
# and the hammer fell; below it robot 1 opens and comes in again while robot 0 still holds on.
TAKEN_GAP = 0.026


def _u(key, lo, hi, shape=()):
    return jax.random.uniform(key, shape, minval=jnp.asarray(lo), maxval=jnp.asarray(hi))


class TransportExpert:
    task = "transport"
    num_arms = 2

    def init(self, key: jax.Array, obs: dict) -> base.ExpertState:
        k = jax.random.split(key, 20)
        # a long task: operators move briskly (the OSC settles at ~0.3 x action x 5 cm per step)
        style = [base.style_params(kk, speed=(0.7, 1.0)) for kk in (k[0], k[1])]
        params = {name: jnp.stack([style[0][name], style[1][name]]) for name in style[0]}
        params.update(
            hover=_u(k[2], 0.06, 0.11, (2,)),  # above the lid handle; over the bin walls
            close_steps=jax.random.randint(k[3], (2,), 8, 13),
            carry_z=_u(k[4], 1.02, 1.08, (2,)),  # hand height over the walls
            # lid: grip height on the handle, where it is set down on table 0's free half
            lid_dz=_u(k[5], 0.002, 0.006),
            lid_xy=_u(k[6], jnp.array([-0.24, -0.47]), jnp.array([-0.16, -0.43]), (2,)),
            # hammer: grip positions along the handle, robot 0 on the head's half about the
            # centre of mass (0.054 towards the head, the port's model of robosuite's hammer),
            # robot 1 on the other half
            grip_s=_u(k[7], jnp.array([0.045, 0.055]), jnp.array([0.06, 0.07]), (2,)),
            hammer_dz=_u(k[8], 0.002, 0.007, (2,)),
            # where the handle's middle is held out. The bases are 1.62 m apart: a hand pointing
            # down 0.75 m out straightens the elbow into its joint limit (a singularity the OSC
            # cannot leave), so robot 0 holds it nearer itself and robot 1 reaches over with its
            # hand tilted towards robot 0, which keeps its wrist back
            # (x, y, z) where robot 1 grips; robot 0's hand is the grip spacing nearer to itself
            handover=_u(k[9], jnp.array([-0.03, -0.02, 1.02]), jnp.array([0.03, 0.02, 1.08]), (3,)),
            tilt=_u(k[19], 0.4, 0.6),
            handover_yaw=_u(k[10], -0.15, 0.15),
            # trash: grip height, where it is dropped in the trash bin, release height
            trash_dz=_u(k[11], -0.004, 0.004),
            trash_xy=_u(k[12], -0.04, 0.04, (2,)),
            trash_release_z=_u(k[13], 0.87, 0.92),
            # hammer drop: offset from the target bin's centre, hand release height
            drop_xy=_u(k[14], jnp.array([-0.03, -0.015]), jnp.array([0.03, 0.015]), (2,)),
            drop_z=_u(k[15], 0.88, 0.92),
            wait_xyz=_u(k[16], jnp.array([-0.05, 0.16, 1.05]), jnp.array([0.05, 0.24, 1.12]), (3,)),
            home0=_u(k[17], jnp.array([-0.05, -0.4, 1.05]), jnp.array([0.05, -0.3, 1.15]), (3,)),
            grasp_hover=_u(k[18], 0.035, 0.06),  # robot 1 above the held-out handle
        )
        memory = {"integral": jnp.zeros((2, 3)), "turn": jnp.ones(())}
        return base.ExpertState(phase=jnp.zeros(2, jnp.int32), timer=jnp.zeros(2, jnp.int32),
                                params=params, memory=memory)

    def act(self, state: base.ExpertState, obs: dict, key: jax.Array):
        p, mem = state.params, state.memory
        arm = lambda i: {n: p[n][i] for n in _PER_ARM}
        ph, t = state.phase, state.timer
        scene = _read_scene(obs, p)
        eef, quat = scene.eef, scene.quat
        targets0, yaws0, grip0, err0, next0, way, hammer_held0 = _plan_robot0(scene, obs, p, ph, t, mem)
        targets1, yaws1, tilts1, grip1, err1, next1 = _plan_robot1(scene, obs, p, ph, t, hammer_held0)

        # --- actions
        k0, k1 = jax.random.split(key)
        actions, integrals = [], []
        for i, (targets, yaws, tilt, grip_cmd, err, k_i) in enumerate(
                ((targets0, yaws0, 0.0, grip0, err0, k0), (targets1, yaws1, tilts1[ph[1]], grip1, err1, k1))):
            a = base.pose_action(eef[i], quat[i], targets[ph[i]], yaws[ph[i]], grip_cmd, arm(i),
                                 mem["integral"][i], base.rot_z(BASE_YAWS[i]), jnp.asarray(tilt))
            free_motion = jnp.isin(ph[i], jnp.array(_FREE_MOTION[i]))
            actions.append(base.add_noise(k_i, a, p["noise"][i] * free_motion))
            integrals.append(base.integrate(mem["integral"][i], err, ([next0, next1][i] != ph[i])))
        memory = {"integral": jnp.stack(integrals), "turn": way}
        return jnp.concatenate(actions), base.advance(state, jnp.stack([next0, next1]), memory)


_PER_ARM = ("speed", "gain", "rot_gain", "rot_speed", "noise", "ki")
# phases where the hand travels freely: there the demos' hand jitter is added
_FREE_MOTION = ((L_HOVER, L_MOVE, H_HOVER, H_CARRY, H_RETREAT), (T_HOVER, T_CARRY, W_WAIT, G_CARRY))


def _gripper(phase: jax.Array, closed: tuple[int, ...]) -> jax.Array:
    return jnp.where(jnp.isin(phase, jnp.array(closed)), base.CLOSE, base.OPEN)


class _Scene(NamedTuple):
    """What both hands' plans read off one observation: the hands, the objects, the grips."""

    eef: Any
    quat: Any
    hand_yaw: Any
    gap: Any
    hammer: Any
    axis: Any
    axis_yaw: Any
    grip_s: Any
    grip: Any
    taken: Any
    lid: Any
    lid_yaw: Any
    trash: Any
    trash_yaw: Any
    target_bin: Any
    trash_bin: Any
    above_walls: Any


def _read_scene(obs: dict, p: dict) -> _Scene:
    eef = [obs["robot0_eef_pos"], obs["robot1_eef_pos"]]
    quat = [obs["robot0_eef_quat"], obs["robot1_eef_quat"]]
    hand_yaw = [base.yaw_of(base.quat_xyzw_to_mat(q)) for q in quat]
    gap = [base.finger_gap(obs["robot0_gripper_qpos"]), base.finger_gap(obs["robot1_gripper_qpos"])]

    # the objects
    hammer = obs["payload_pos"]
    axis = base.quat_xyzw_to_mat(obs["payload_quat"])[:, 2]  # along the handle, towards the head
    axis_yaw = jnp.arctan2(axis[1], axis[0])
    # robot 0 takes the head's half, about the centre of mass; robot 1 the other half. Held
    # by the far end of the other half, the head's weight turned the hammer in robot 0's
    # fingers, up to hanging head down (robosuite), and robot 1 could not take it.
    grip_s = p["grip_s"]
    grip = [hammer + axis * grip_s[0], hammer - axis * grip_s[1]]
    # robot 1's fingers are closed around its half of the handle
    taken = (gap[1] > TAKEN_GAP) & (jnp.linalg.norm(eef[1] - grip[1]) < 0.03)
    lid = obs["lid_handle_pos"]
    lid_long = base.quat_xyzw_to_mat(obs["lid_handle_quat"])[:, 1]  # the handle's long axis
    lid_yaw = base.nearest_symmetric_yaw(jnp.arctan2(lid_long[1], lid_long[0]), hand_yaw[0], jnp.pi)
    trash = obs["trash_pos"]
    trash_yaw = base.nearest_symmetric_yaw(
        base.yaw_of(base.quat_xyzw_to_mat(obs["trash_quat"])), hand_yaw[1], jnp.pi / 2)
    target_bin, trash_bin = obs["target_bin_pos"], obs["trash_bin_pos"]

    # hovering over an object in a bin, the fingertips (1.3 cm below the grip site) clear
    # the walls, which the grippers collide with (in robosuite and in the port)
    above_walls = WALL_TOP + 0.03 + p["hover"][0] - 0.06

    return _Scene(eef, quat, hand_yaw, gap, hammer, axis, axis_yaw, grip_s, grip, taken, lid, lid_yaw, trash,
                  trash_yaw, target_bin, trash_bin, above_walls)


def _plan_robot0(scene: _Scene, obs: dict, p: dict, ph, t, mem: dict):
    """Robot 0 (the lid, then the hammer's hand-over): per-phase targets and yaws, the gripper
    command, the position error, the next phase, the turn direction kept for the carry, and
    whether it holds the hammer."""
    (eef, quat, hand_yaw, gap, hammer, axis, axis_yaw, grip_s, grip, taken, lid, lid_yaw, trash,
     trash_yaw, target_bin, trash_bin, above_walls) = scene
    e0 = eef[0]
    z0 = p["carry_z"][0]
    lid_grasp = lid + jnp.array([0.0, 0.0, p["lid_dz"]])
    lid_hold = e0 - lid
    # let the lid go 2-3 cm above the table (its handle is 2.5 cm above its bottom)
    lid_place = jnp.concatenate([p["lid_xy"], jnp.array([TABLE_Z + 0.05])]) + lid_hold
    h0_grasp = grip[0] + jnp.array([0.0, 0.0, p["hammer_dz"][0]])
    h0_yaw = base.nearest_symmetric_yaw(axis_yaw, hand_yaw[0], jnp.pi)
    # at the hand-over the handle points along y with the head towards robot 0, so robot 1
    # reaches its half from above: robot 0 turns the hammer round (up to pi) on the way, at
    # most 1 rad of target ahead of the hand (rotation_log is ill-conditioned near pi)
    held_rel = base.wrap(hand_yaw[0] - axis_yaw)  # the hand's heading on the handle, ~0 or ~pi
    give_full = -jnp.pi / 2 + p["handover_yaw"] + held_rel
    # A turn near pi can go either way; the wrong way ran the last joint (+-2.90 rad; a world
    # yaw of +d turns it by about -d, robosuite) into its limit, and robot 0 stalled. The way
    # that leaves it more room is chosen before the carry and kept.
    turn = base.wrap(give_full - hand_yaw[0])
    other = turn - 2 * jnp.pi * jnp.sign(turn)
    q7 = obs["robot0_joint_pos"][6]
    way = jnp.where(ph[0] < H_CARRY,
                    jnp.sign(jnp.where(jnp.abs(q7 - turn) <= jnp.abs(q7 - other), turn, other)),
                    mem["turn"])
    turn = jnp.where((jnp.sign(turn) != way) & (jnp.abs(turn) > 0.5), other, turn)
    give_yaw = hand_yaw[0] + jnp.clip(turn, -1.0, 1.0)
    handover0 = p["handover"] - jnp.array([0.0, grip_s[0] + grip_s[1], 0.0])
    targets0 = jnp.stack([
        lid_grasp.at[2].add(p["hover"][0]),                                   # L_HOVER
        base.descend_target(e0, lid_grasp),                                   # L_DESCEND
        lid_grasp,                                                            # L_CLOSE
        jnp.concatenate([e0[:2], z0[None]]),                                  # L_LIFT
        jnp.concatenate([lid_place[:2], z0[None]]),                           # L_MOVE
        lid_place,                                                            # L_LOWER
        e0,                                                                   # L_RELEASE
        e0.at[2].set(z0),                                                     # L_UP
        h0_grasp.at[2].set(above_walls),                                      # H_HOVER
        base.descend_target(e0, h0_grasp),                                    # H_DESCEND
        h0_grasp,                                                             # H_CLOSE
        jnp.concatenate([e0[:2], z0[None]]),                                  # H_LIFT
        handover0,                                                            # H_CARRY
        handover0,                                                            # H_WAIT
        e0,                                                                   # H_RELEASE
        # straight up off the handle first: moving along it, the fingers can catch the head
        e0.at[2].set(handover0[2] + 0.1),                                     # H_RETREAT
        p["home0"],                                                           # R0_DONE
    ])
    yaws0 = jnp.stack([lid_yaw, lid_yaw, hand_yaw[0], hand_yaw[0], hand_yaw[0], hand_yaw[0],
                       hand_yaw[0], hand_yaw[0], h0_yaw, h0_yaw, hand_yaw[0], hand_yaw[0],
                       give_yaw, give_yaw, hand_yaw[0], hand_yaw[0], hand_yaw[0]])
    grip0 = _gripper(ph[0], (L_CLOSE, L_LIFT, L_MOVE, L_LOWER, H_CLOSE, H_LIFT, H_CARRY, H_WAIT))
    err0 = targets0[ph[0]] - e0
    yaw_err0 = jnp.abs(base.wrap(yaws0[ph[0]] - hand_yaw[0]))
    lid_missed = (gap[0] < MISSED_GAP["lid"]) | (jnp.linalg.norm(lid_hold) > 0.05)
    # once lifted, the hammer may slide or turn in the fingers (robot 1 bumps it on taking
    # it): only closed fingers or a hammer far off mean it is gone. A false alarm here opened
    # the hand over the gap and dropped the hammer on the floor (MJX).
    slip0 = jnp.where(ph[0] == H_LIFT, 0.05, 0.1)
    hammer_missed0 = (gap[0] < MISSED_GAP["hammer"]) | (jnp.linalg.norm(e0 - grip[0]) > slip0)
    lid_held = (ph[0] == L_LIFT) | (ph[0] == L_MOVE) | (ph[0] == L_LOWER)
    hammer_held0 = (ph[0] == H_LIFT) | (ph[0] == H_CARRY) | (ph[0] == H_WAIT)
    n0 = jnp.linalg.norm(err0)
    next0 = jnp.select(
        [
            lid_held & lid_missed & (t[0] > 3),
            hammer_held0 & hammer_missed0 & (t[0] > 3),
            (ph[0] == L_HOVER) & (((n0 < 0.02) & (yaw_err0 < 0.1)) | (t[0] > 80)),
            (ph[0] == L_DESCEND) & ((n0 < 0.008) | (t[0] > 30)),
            (ph[0] == L_CLOSE) & (t[0] >= p["close_steps"][0]),
            (ph[0] == L_LIFT) & ((err0[2] < 0.02) | (t[0] > 60)),
            (ph[0] == L_MOVE) & ((n0 < 0.03) | (t[0] > 100)),
            (ph[0] == L_LOWER) & ((err0[2] > -0.01) | (t[0] > 40)),
            (ph[0] == L_RELEASE) & (t[0] > 6),
            (ph[0] == L_UP) & ((err0[2] < 0.03) | (t[0] > 40)),
            (ph[0] == H_HOVER) & (((n0 < 0.02) & (yaw_err0 < 0.1)) | (t[0] > 80)),
            (ph[0] == H_DESCEND) & ((n0 < 0.007) | (t[0] > 30)),
            (ph[0] == H_CLOSE) & (t[0] >= p["close_steps"][0]),
            (ph[0] == H_LIFT) & ((err0[2] < 0.02) | (t[0] > 60)),
            (ph[0] == H_CARRY) & (((n0 < 0.015) & (yaw_err0 < 0.1)) | (t[0] > 120)),
            # let go once robot 1 has closed on its half
            (ph[0] == H_WAIT) & (ph[1] == G_HOLD) & (t[1] >= 6) & taken,
            (ph[0] == H_RELEASE) & (t[0] > 8),
            (ph[0] == H_RETREAT) & ((jnp.abs(err0[2]) < 0.02) | (t[0] > 30)),
        ],
        [L_HOVER, H_HOVER, L_DESCEND, L_CLOSE, L_LIFT, L_MOVE, L_LOWER, L_RELEASE, L_UP, H_HOVER,
         H_DESCEND, H_CLOSE, H_LIFT, H_CARRY, H_WAIT, H_RELEASE, H_RETREAT, R0_DONE],
        ph[0],
    )
    return targets0, yaws0, grip0, err0, next0, way, hammer_held0


def _plan_robot1(scene: _Scene, obs: dict, p: dict, ph, t, hammer_held0):
    """Robot 1 (the trash, then taking the hammer to the target bin): per-phase targets, yaws and
    tilts, the gripper command, the position error and the next phase."""
    (eef, quat, hand_yaw, gap, hammer, axis, axis_yaw, grip_s, grip, taken, lid, lid_yaw, trash,
     trash_yaw, target_bin, trash_bin, above_walls) = scene
    e1 = eef[1]
    z1 = p["carry_z"][1]
    trash_grasp = trash + jnp.array([0.0, 0.0, p["trash_dz"]])
    trash_hold = e1 - trash
    trash_goal = jnp.concatenate([trash_bin[:2] + p["trash_xy"], p["trash_release_z"][None]]) + trash_hold
    h1_grasp = grip[1] + jnp.array([0.0, 0.0, p["hammer_dz"][1]])
    h1_yaw = base.nearest_symmetric_yaw(axis_yaw, hand_yaw[1], jnp.pi)
    hammer_hold = e1 - hammer
    # robot 1 takes the held-out hammer with its hand tilted about x towards robot 0, coming
    # in along its fingers; the tilt grows as the hand reaches out, and goes back to pointing
    # down on the way home (tilted near the base, the wrist runs into its joint limit)
    reach_tilt = lambda pos: -p["tilt"] * jnp.clip((BASE_Y[1] - pos[1] - 0.5) / 0.25, 0.0, 1.0)
    tilt1 = reach_tilt(e1)
    grasp_tilt = reach_tilt(h1_grasp)
    approach = jnp.array([0.0, -jnp.sin(grasp_tilt), jnp.cos(grasp_tilt)])
    R1 = base.quat_xyzw_to_mat(quat[1])
    tilt_err1 = jnp.abs(jnp.arctan2(R1[1, 2], -R1[2, 2]) - tilt1)
    # the hammer's extent along its axis runs from -0.1 to about +0.13: centre that span
    drop_root = jnp.concatenate([target_bin[:2] + p["drop_xy"] - axis[:2] * 0.016, p["drop_z"][None]])
    drop = drop_root + jnp.concatenate([hammer_hold[:2], jnp.zeros(1)])
    targets1 = jnp.stack([
        trash_grasp.at[2].set(above_walls),                                   # T_HOVER
        base.descend_target(e1, trash_grasp),                                 # T_DESCEND
        trash_grasp,                                                          # T_CLOSE
        jnp.concatenate([e1[:2], z1[None]]),                                  # T_LIFT
        jnp.concatenate([trash_goal[:2], z1[None]]),                          # T_CARRY
        trash_goal,                                                           # T_LOWER
        e1,                                                                   # T_RELEASE
        e1.at[2].set(z1),                                                     # T_UP
        p["wait_xyz"],                                                        # W_WAIT
        h1_grasp + approach * p["grasp_hover"],                               # G_HOVER
        h1_grasp,                                                             # G_DESCEND
        h1_grasp,                                                             # G_CLOSE
        e1,                                                                   # G_HOLD
        jnp.concatenate([drop[:2], z1[None]]),                                # G_CARRY
        drop,                                                                 # G_LOWER
        e1,                                                                   # G_RELEASE
        e1.at[2].set(z1),                                                     # G_UP
        e1,                                                                   # R1_DONE
    ])
    yaws1 = jnp.stack([trash_yaw, trash_yaw, hand_yaw[1], hand_yaw[1], hand_yaw[1], hand_yaw[1],
                       hand_yaw[1], hand_yaw[1], hand_yaw[1], h1_yaw, h1_yaw, hand_yaw[1],
                       hand_yaw[1], hand_yaw[1], hand_yaw[1], hand_yaw[1], hand_yaw[1], hand_yaw[1]])
    tilts1 = jnp.where(jnp.isin(jnp.arange(R1_DONE + 1), jnp.array([G_HOVER, G_DESCEND, G_CLOSE, G_HOLD, G_CARRY, G_LOWER, G_RELEASE])),
                       tilt1, 0.0)
    grip1 = _gripper(ph[1], (T_CLOSE, T_LIFT, T_CARRY, T_LOWER, G_CLOSE, G_HOLD, G_CARRY, G_LOWER))
    err1 = targets1[ph[1]] - e1
    yaw_err1 = jnp.abs(base.wrap(yaws1[ph[1]] - hand_yaw[1]))
    n1 = jnp.linalg.norm(err1)
    trash_missed = (gap[1] < MISSED_GAP["trash"]) | (jnp.linalg.norm(trash_hold) > 0.05)
    # carrying, the head (the heavy end) may turn the hammer about the grip; as for robot 0
    slip1 = jnp.where(ph[1] == G_HOLD, 0.06, 0.1)
    hammer_missed1 = (gap[1] < jnp.where(ph[1] == G_HOLD, TAKEN_GAP, MISSED_GAP["hammer"])) | (
        jnp.linalg.norm(e1 - grip[1]) > slip1)
    trash_held = (ph[1] == T_LIFT) | (ph[1] == T_CARRY) | (ph[1] == T_LOWER)
    hammer_held1 = (ph[1] == G_HOLD) | (ph[1] == G_CARRY) | (ph[1] == G_LOWER)
    # robot 0 holds the hammer out, still: robot 1 may come for it
    offered = (ph[0] == H_WAIT) & (t[0] > 3)
    # the hammer lies somewhere robot 0 no longer holds it: robot 1 picks it up on its own
    loose = (ph[0] >= H_RETREAT)
    next1 = jnp.select(
        [
            trash_held & trash_missed & (t[1] > 3),
            hammer_held1 & hammer_missed1 & (t[1] > 3),
            (ph[1] == T_HOVER) & (((n1 < 0.02) & (yaw_err1 < 0.1)) | (t[1] > 80)),
            (ph[1] == T_DESCEND) & ((n1 < 0.008) | (t[1] > 30)),
            (ph[1] == T_CLOSE) & (t[1] >= p["close_steps"][1]),
            (ph[1] == T_LIFT) & ((err1[2] < 0.02) | (t[1] > 60)),
            (ph[1] == T_CARRY) & ((n1 < 0.02) | (t[1] > 100)),
            (ph[1] == T_LOWER) & ((err1[2] > -0.01) | (t[1] > 40)),
            (ph[1] == T_RELEASE) & (t[1] > 6),
            (ph[1] == T_UP) & ((err1[2] < 0.03) | (t[1] > 40)),
            (ph[1] == W_WAIT) & (offered | loose),
            (ph[1] == G_HOVER) & (((n1 < 0.02) & (yaw_err1 < 0.1) & (tilt_err1 < 0.1)) | (t[1] > 80)),
            (ph[1] == G_DESCEND) & (n1 < 0.008),
            (ph[1] == G_DESCEND) & (t[1] > 30),  # stalled: back up and come in again
            (ph[1] == G_CLOSE) & (t[1] >= p["close_steps"][1]),
            # carry once robot 0 has let go and lifted its hand off the handle
            (ph[1] == G_HOLD) & ((ph[0] == R0_DONE) | (~hammer_held0 & (ph[0] != H_RELEASE)
                                                        & (ph[0] != H_RETREAT) & (t[1] > 20))),
            (ph[1] == G_CARRY) & ((n1 < 0.02) | (t[1] > 100)),
            (ph[1] == G_LOWER) & ((err1[2] > -0.01) | (t[1] > 40)),
            (ph[1] == G_RELEASE) & (t[1] > 8),
        ],
        [T_HOVER, G_HOVER, T_DESCEND, T_CLOSE, T_LIFT, T_CARRY, T_LOWER, T_RELEASE, T_UP, W_WAIT,
         G_HOVER, G_DESCEND, G_CLOSE, G_HOVER, G_HOLD, G_CARRY, G_LOWER, G_RELEASE, G_UP],
        ph[1],
    )
    # after a drop, wait for the hammer to settle, then check (success ends the episode)
    next1 = jnp.where((ph[1] == G_UP) & (t[1] > 30) & (jnp.ravel(obs["payload_in_target_bin"])[0] < 0.5),
                      G_HOVER, next1)
    return targets1, yaws1, tilts1, grip1, err1, next1
