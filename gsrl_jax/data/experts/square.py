"""Square (NutAssemblySquare): grasp the square nut by its handle, carry it over the square peg,
turn it square to the peg, lower it over the peg, release; retry on a miss."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from gsrl_jax.data.experts import base

# robosuite NutAssembly: peg1 (the square nut's peg) body at (0.23, 0.1, 0.85), a 0.016-half-
# width box reaching z = 0.95; the nut's handle centre lies 0.054 m along the nut's x axis
# (SquareNut_g4); success: nut within 0.03 of the peg in x and y and below table z + 0.05 = 0.87.
PEG_XY = jnp.array([0.23, 0.1])
PEG_TOP = 0.95
HANDLE_X = 0.054
MISSED_GAP = 0.012  # the handle is 0.032 wide


class SquareExpert:
    task = "square"
    num_arms = 1

    def init(self, key: jax.Array, obs: dict) -> base.ExpertState:
        k = jax.random.split(key, 8)
        u = lambda kk, lo, hi, shape=(): jax.random.uniform(kk, shape, minval=lo, maxval=hi)
        params = base.style_params(k[0])
        params.update(
            hover=u(k[1], 0.06, 0.12),
            handle_x=u(k[2], 0.05, 0.064),
            grasp_dz=u(k[3], -0.004, 0.004),
            close_steps=jax.random.randint(k[4], (), 8, 13),
            carry_z=u(k[5], 1.0, 1.05),
            place_offset=u(k[6], -0.002, 0.002, (2,)),
            release_z=u(k[7], 0.85, 0.865),  # nut centre height when let go
        )
        memory = {"integral": jnp.zeros(3)}
        return base.ExpertState(phase=jnp.int32(base.HOVER), timer=jnp.int32(0), params=params,
                                memory=memory)

    def act(self, state: base.ExpertState, obs: dict, key: jax.Array):
        p = state.params
        eef, quat = obs["robot0_eef_pos"], obs["robot0_eef_quat"]
        nut, nut_R = obs["SquareNut_pos"], base.quat_xyzw_to_mat(obs["SquareNut_quat"])
        hand_yaw = base.yaw_of(base.quat_xyzw_to_mat(quat))
        nut_yaw = base.yaw_of(nut_R)
        handle = nut + nut_R @ jnp.array([p["handle_x"], 0.0, 0.0])
        # picking: hand x along the nut's x (the handle's long axis), either way round
        grasp_yaw = base.nearest_symmetric_yaw(nut_yaw, hand_yaw, jnp.pi)
        # placing: turn the nut square to the peg, at the nearest heading whose handle does not
        # point away from the robot (+x): with the hand beyond the peg the arm is at full reach
        headings = jnp.array([jnp.pi / 2, jnp.pi, -jnp.pi / 2])
        square_yaw = headings[jnp.argmin(jnp.abs(base.wrap(headings - nut_yaw)))]
        place_yaw = hand_yaw + base.wrap(square_yaw - nut_yaw)
        hold = eef - nut
        goal_xy = PEG_XY + p["place_offset"] + hold[:2]
        grasp = handle + jnp.array([0.0, 0.0, p["grasp_dz"]])
        hover = grasp.at[2].set(handle[2] + p["hover"])
        above = jnp.concatenate([goal_xy, p["carry_z"][None]])
        # lower gently (1.5 cm per step at most) so the xy servo keeps the hole over the peg
        lowered = jnp.concatenate([goal_xy, jnp.maximum(p["release_z"] + hold[2], eef[2] - 0.015)[None]])
        targets = base.place_targets(eef, grasp, hover, above, lowered, p["carry_z"])
        yaws = jnp.stack([grasp_yaw, grasp_yaw, hand_yaw, hand_yaw, place_yaw, place_yaw,
                          hand_yaw, hand_yaw, hand_yaw])
        ph, t = state.phase, state.timer
        err = targets[ph] - eef
        n = jnp.linalg.norm(err)
        yaw_err = jnp.abs(base.wrap(yaws[ph] - hand_yaw))
        nut_xy_err = jnp.linalg.norm(PEG_XY + p["place_offset"] - nut[:2])
        missed = (base.finger_gap(obs["robot0_gripper_qpos"]) < MISSED_GAP) | (jnp.linalg.norm(hold) > 0.1)
        # stuck on the peg top: lowering stalled above it while off-centre -> lift and realign
        stuck = (ph == base.LOWER) & (t > 25) & (nut[2] > PEG_TOP - 0.01)
        nxt = base.place_next_phase(ph, t, err, p["close_steps"], missed, {
            base.HOVER: ((n < 0.012) & (yaw_err < 0.1)) | (t > 60),
            base.DESCEND: (n < 0.007) | (t > 40),
            base.LIFT: (err[2] < 0.015) | (t > 60),
            base.CARRY: (nut[2] > PEG_TOP + 0.01)
            & (((nut_xy_err < 0.005) & (yaw_err < 0.1)) | ((t > 150) & (nut_xy_err < 0.01))),
            base.LOWER: (nut[2] < p["release_z"] + 0.005) | (t > 60),
        }, first=((stuck, base.LIFT),))
        noise = p["noise"] * ((ph == base.HOVER) | (ph == base.LIFT))
        return base.servo_step(state, key, eef, quat, targets[ph], yaws[ph], base.PLACE_GRIPPERS[ph],
                               p, nxt, noise)
