"""Lift: hover over the cube, descend, close on two opposite faces, lift; retry on a miss."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from gsrl_jax.data.experts import base

HOVER, DESCEND, CLOSE, LIFT, RELEASE = range(5)
# robosuite Lift: table top z = 0.8 (table_offset); success at cube z > 0.8 + 0.04.
TABLE_Z = 0.8
MISSED_GAP = 0.012  # fingers closer than this hold nothing (the cube is >= 0.04 wide)


class LiftExpert:
    task = "lift"
    num_arms = 1

    def init(self, key: jax.Array, obs: dict) -> base.ExpertState:
        k = jax.random.split(key, 6)
        u = lambda kk, lo, hi, shape=(): jax.random.uniform(kk, shape, minval=lo, maxval=hi)
        params = base.style_params(k[0])
        params.update(
            hover=u(k[1], 0.05, 0.12),
            offset=u(k[2], -0.006, 0.006, (2,)),
            grasp_dz=u(k[3], -0.008, 0.004),
            close_steps=jax.random.randint(k[4], (), 8, 13),
            lift_z=u(k[5], 0.12, 0.22),
        )
        return base.ExpertState(phase=jnp.int32(HOVER), timer=jnp.int32(0), params=params,
                                 memory={"integral": jnp.zeros(3)})

    def act(self, state: base.ExpertState, obs: dict, key: jax.Array):
        p = state.params
        eef, quat = obs["robot0_eef_pos"], obs["robot0_eef_quat"]
        cube = obs["cube_pos"]
        R = base.quat_xyzw_to_mat(quat)
        yaw = base.nearest_symmetric_yaw(base.yaw_of(base.quat_xyzw_to_mat(obs["cube_quat"])),
                                         base.yaw_of(R), jnp.pi / 2)
        yaw_err = jnp.abs(base.wrap(yaw - base.yaw_of(R)))
        grasp = cube + jnp.concatenate([p["offset"], p["grasp_dz"][None]])
        hover = grasp.at[2].set(cube[2] + p["hover"])
        lifted = jnp.concatenate([eef[:2], jnp.array([TABLE_Z + p["lift_z"]])])
        up = eef.at[2].add(0.05)
        targets = jnp.stack([hover, base.descend_target(eef, grasp), grasp, lifted, up])
        grippers = jnp.array([base.OPEN, base.OPEN, base.CLOSE, base.CLOSE, base.OPEN])
        ph, t = state.phase, state.timer
        err = targets[ph] - eef
        missed = base.finger_gap(obs["robot0_gripper_qpos"]) < MISSED_GAP
        nxt = jnp.select(
            [
                (ph == HOVER) & (((jnp.linalg.norm(err[:2]) < 0.012) & (yaw_err < 0.12)) | (t > 60)),
                (ph == DESCEND) & ((jnp.linalg.norm(err) < 0.008) | (t > 40)),
                (ph == CLOSE) & (t >= p["close_steps"]),
                (ph == LIFT) & missed & (t > 3),
                (ph == RELEASE) & (t > 8),
            ],
            [DESCEND, CLOSE, LIFT, RELEASE, HOVER],
            ph,
        )
        return base.servo_step(state, key, eef, quat, targets[ph], yaw, grippers[ph], p, nxt,
                               p["noise"] * (ph != CLOSE))
