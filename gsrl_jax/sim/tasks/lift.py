"""robosuite Lift (environments/manipulation/lift.py): lift the cube 4 cm above the table."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from gsrl_jax.sim.tasks import common

# Lift._load_model: UniformRandomSampler(x_range=[-0.03, 0.03], y_range=[-0.03, 0.03],
# rotation=None (uniform in [0, 2pi) about z), ensure_object_boundary_in_range=False,
# reference_pos=table_offset, z_offset=0.01)
X_RANGE = (-0.03, 0.03)
Y_RANGE = (-0.03, 0.03)
Z_OFFSET = 0.01
# Lift._check_success: cube height above table height + 0.04
LIFT_HEIGHT = 0.04


@dataclasses.dataclass(frozen=True)
class Lift:
    cube_body: int
    cube_qpos: int
    cube_bottom: float
    table_offset: np.ndarray

    def place(self, key: jax.Array, qpos: jax.Array) -> jax.Array:
        k_xy, k_rot = jax.random.split(key)
        xy = common.uniform_xy(k_xy, X_RANGE, Y_RANGE, 0.0, in_range=False) + self.table_offset[:2]
        z = self.table_offset[2] + Z_OFFSET - self.cube_bottom
        angle = jax.random.uniform(k_rot, (), minval=0.0, maxval=2 * np.pi)
        quat = common.z_rotation_quat(angle)  # BoxObject has no init_quat
        pose = jnp.concatenate([xy, jnp.array([z]), quat]).astype(qpos.dtype)
        return qpos.at[self.cube_qpos : self.cube_qpos + 7].set(pose)

    def observations(self, d, eef_pos: list[jax.Array], eef_quat: list[jax.Array]) -> dict:
        cube_pos = d.xpos[self.cube_body]
        cube_quat = common.wxyz_to_xyzw(d.xquat[self.cube_body])
        rel = cube_pos - eef_pos[0]
        return {
            "cube_pos": cube_pos,
            "cube_quat": cube_quat,
            "gripper_to_cube_pos": rel,
            # robosuite's object-state: object-modality observables in registration order
            "object": jnp.concatenate([cube_pos, cube_quat, rel]),
        }

    def success(self, d, eef_pos: list[jax.Array]) -> jax.Array:
        return d.xpos[self.cube_body, 2] > self.table_offset[2] + LIFT_HEIGHT

    def reward(self, d, eef_pos: list[jax.Array]) -> jax.Array:
        # sparse reward 2.25 on success, scaled by reward_scale (1.0) / 2.25
        return jnp.where(self.success(d, eef_pos), 1.0, 0.0)


def make(m, meta: dict) -> Lift:
    cube = meta["objects"]["cube"]
    return Lift(
        cube_body=common.body_id(m, cube["root_body"]),
        cube_qpos=common.joint_qposadr(m, cube["joint"]),
        cube_bottom=float(cube["bottom_offset"][2]),
        table_offset=np.array(meta["table_offset"]),
    )
