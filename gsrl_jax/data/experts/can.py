"""Can (PickPlaceCan): grasp the upright can from above, carry it over the bin walls, set it
down in the can's quadrant of the target bin, release, back off; retry on a miss."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from gsrl_jax.data.experts import base

# robosuite PickPlace: bin2_pos (0.1, 0.28, 0.8), bin table (0.39, 0.49); the can (object 3)
# goes to target_bin_placements[3] = bin2 + (size_x / 4, size_y / 4) = (0.1975, 0.4025), and
# counts as in the bin for z in (0.8, 0.9) (pick_place.py not_in_bin / _load_model).
TARGET_XY = jnp.array([0.1975, 0.4025])
# Where the expert sets the can down: inside that quadrant (x in (0.1, 0.295), y in (0.28, 0.525))
# but on its side nearer the robot base (-0.56, 0, 0.91): the far corner is at the Panda's reach.
PLACE_LOW, PLACE_HIGH = (0.12, 0.31), (0.17, 0.37)
BIN_Z = 0.8
MISSED_GAP = 0.02  # the can is 0.05 wide


class CanExpert:
    task = "can"
    num_arms = 1

    def init(self, key: jax.Array, obs: dict) -> base.ExpertState:
        k = jax.random.split(key, 8)
        u = lambda kk, lo, hi, shape=(): jax.random.uniform(kk, shape, minval=lo, maxval=hi)
        params = base.style_params(k[0])
        params.update(
            hover=u(k[1], 0.07, 0.13),
            offset=u(k[2], -0.005, 0.005, (2,)),
            grasp_dz=u(k[3], 0.0, 0.015),
            close_steps=jax.random.randint(k[4], (), 8, 13),
            carry_z=u(k[5], 0.98, 1.05),
            place_xy=jax.random.uniform(k[6], (2,), minval=jnp.array(PLACE_LOW),
                                        maxval=jnp.array(PLACE_HIGH)),
            release_z=u(k[7], 0.87, 0.9),  # can centre height when let go
        )
        return base.ExpertState(phase=jnp.int32(base.HOVER), timer=jnp.int32(0), params=params,
                                 memory={"integral": jnp.zeros(3)})

    def act(self, state: base.ExpertState, obs: dict, key: jax.Array):
        p = state.params
        eef, quat = obs["robot0_eef_pos"], obs["robot0_eef_quat"]
        can = obs["Can_pos"]
        yaw = base.yaw_of(base.quat_xyzw_to_mat(quat))  # a cylinder: any heading grips
        hold = eef - can  # hand relative to the can while carrying
        grasp = can + jnp.concatenate([p["offset"], p["grasp_dz"][None]])
        hover = grasp.at[2].set(can[2] + p["hover"])
        above = jnp.concatenate([p["place_xy"] + hold[:2], p["carry_z"][None]])
        lowered = jnp.concatenate([p["place_xy"] + hold[:2], (p["release_z"] + hold[2])[None]])
        targets = base.place_targets(eef, grasp, hover, above, lowered, p["carry_z"])
        ph, t = state.phase, state.timer
        err = targets[ph] - eef
        n = jnp.linalg.norm(err)
        missed = (base.finger_gap(obs["robot0_gripper_qpos"]) < MISSED_GAP) | (jnp.linalg.norm(hold) > 0.06)
        nxt = base.place_next_phase(ph, t, err, p["close_steps"], missed, {
            base.HOVER: (n < 0.015) | (t > 60),
            base.DESCEND: (n < 0.008) | (t > 40),
            base.LIFT: (err[2] < 0.02) | (t > 60),
            base.CARRY: (n < 0.015) | (t > 120),
            base.LOWER: (n < 0.015) | (t > 30),
        })
        noise = p["noise"] * ((ph == base.HOVER) | (ph == base.CARRY))
        return base.servo_step(state, key, eef, quat, targets[ph], yaw, base.PLACE_GRIPPERS[ph], p,
                               nxt, noise)
