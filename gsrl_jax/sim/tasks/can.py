"""robosuite PickPlaceCan (environments/manipulation/pick_place.py, single_object_mode=2, can)."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from gsrl_jax.sim.tasks import common

# PickPlace.__init__ defaults
BIN1_POS = np.array([0.1, -0.25, 0.8])
BIN2_POS = np.array([0.1, 0.28, 0.8])
BIN_SIZE = np.array([0.39, 0.49, 0.82])  # BinsArena table_full_size
OBJECT_NAMES = ("Milk", "Bread", "Cereal", "Can")  # PickPlace.obj_names; bin index = position
TARGET = 3  # object_to_id["can"]
# clear_objects parks unused objects here (MujocoEnv.clear_objects)
PARKED_QPOS = np.array([10.0, 10.0, 10.0, 1.0, 0.0, 0.0, 0.0])
# _get_placement_initializer: all four objects sampled in bin1, minus a 5 cm margin
SAMPLER = {
    "x_range": (-(BIN_SIZE[0] / 2 - 0.05), BIN_SIZE[0] / 2 - 0.05),
    "y_range": (-(BIN_SIZE[1] / 2 - 0.05), BIN_SIZE[1] / 2 - 0.05),
    "in_range": True,
    "reference": BIN1_POS,
    "z_offset": 0.0,
    "rotation": None,
}


def target_bin_bounds(bin_id: int) -> np.ndarray:
    """PickPlace.not_in_bin: (x_low, x_high, y_low, y_high) of the quarter of bin2 for bin_id."""
    x_low, y_low = BIN2_POS[0], BIN2_POS[1]
    if bin_id in (0, 2):
        x_low -= BIN_SIZE[0] / 2
    if bin_id < 2:
        y_low -= BIN_SIZE[1] / 2
    return np.array([x_low, x_low + BIN_SIZE[0] / 2, y_low, y_low + BIN_SIZE[1] / 2])


@dataclasses.dataclass(frozen=True)
class PickPlaceCan:
    objects: tuple  # meta of (Milk, Bread, Cereal, Can)
    qpos_adr: tuple
    can_body: int

    def place(self, key: jax.Array, qpos: jax.Array) -> jax.Array:
        pos, quat = common.sequential_placement(key, list(self.objects), SAMPLER)
        for i, adr in enumerate(self.qpos_adr):
            pose = jnp.concatenate([pos[i], quat[i]]) if i == TARGET else jnp.asarray(PARKED_QPOS)
            qpos = qpos.at[adr : adr + 7].set(pose.astype(qpos.dtype))
        return qpos

    def observations(self, d, eef_pos: list[jax.Array], eef_quat: list[jax.Array]) -> dict:
        pos, quat = d.xpos[self.can_body], d.xquat[self.can_body]
        rel_pos, rel_quat = common.pose_in_gripper(pos, quat, eef_pos[0], eef_quat[0])
        obs = {
            "Can_to_robot0_eef_pos": rel_pos,
            "Can_to_robot0_eef_quat": rel_quat,
            "Can_pos": pos,
            "Can_quat": common.wxyz_to_xyzw(quat),
        }
        obs["object"] = jnp.concatenate(list(obs.values()))  # object-state, registration order
        return obs

    def success(self, d, eef_pos: list[jax.Array]) -> jax.Array:
        pos = d.xpos[self.can_body]
        x_low, x_high, y_low, y_high = target_bin_bounds(TARGET)
        in_bin = (
            (x_low < pos[0]) & (pos[0] < x_high) & (y_low < pos[1]) & (pos[1] < y_high)
            & (BIN2_POS[2] < pos[2]) & (pos[2] < BIN2_POS[2] + 0.1)
        )
        # _check_success also requires the gripper to have let go: 1 - tanh(10 dist) < 0.6
        r_reach = 1.0 - jnp.tanh(10.0 * jnp.linalg.norm(eef_pos[0] - pos))
        return in_bin & (r_reach < 0.6)

    def reward(self, d, eef_pos) -> jax.Array:
        return jnp.where(self.success(d, eef_pos), 1.0, 0.0)  # one object in its bin, reward_scale 1


def make(m, meta: dict) -> PickPlaceCan:
    objects = tuple(meta["objects"][name] for name in OBJECT_NAMES)
    return PickPlaceCan(
        objects=objects,
        qpos_adr=tuple(common.joint_qposadr(m, o["joint"]) for o in objects),
        can_body=common.body_id(m, objects[TARGET]["root_body"]),
    )
