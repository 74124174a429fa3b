"""robosuite NutAssemblySquare (environments/manipulation/nut_assembly.py, single_object_mode=2)."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from gsrl_jax.sim.tasks import common

TABLE_OFFSET = np.array([0.0, 0.0, 0.82])  # NutAssembly: table_offset (0, 0, 0.82)
# _load_model: SquareNutSampler (x in [-0.115, -0.11], y in [0.11, 0.225], rotation uniform about
# z, z_offset 0.02, relative to table_offset). It runs first, so nothing can reject its draw.
SAMPLER = {
    "x_range": (-0.115, -0.11),
    "y_range": (0.11, 0.225),
    "in_range": False,
    "reference": TABLE_OFFSET,
    "z_offset": 0.02,
    "rotation": None,
}
PARKED_QPOS = np.array([10.0, 10.0, 10.0, 1.0, 0.0, 0.0, 0.0])  # clear_objects for the round nut
# on_peg: within 3 cm of the peg in x and y, below table + 5 cm
PEG_XY_TOLERANCE = 0.03
PEG_HEIGHT = 0.05


@dataclasses.dataclass(frozen=True)
class NutAssemblySquare:
    nut: dict
    nut_qpos: int
    nut_body: int
    round_qpos: int
    peg_body: int
    table_offset: np.ndarray

    def place(self, key: jax.Array, qpos: jax.Array) -> jax.Array:
        sampler = dict(SAMPLER, reference=self.table_offset)
        pos, quat = common.sequential_placement(key, [self.nut], sampler, tries=1)
        qpos = qpos.at[self.nut_qpos : self.nut_qpos + 7].set(jnp.concatenate([pos[0], quat[0]]).astype(qpos.dtype))
        return qpos.at[self.round_qpos : self.round_qpos + 7].set(jnp.asarray(PARKED_QPOS, qpos.dtype))

    def observations(self, d, eef_pos: list[jax.Array], eef_quat: list[jax.Array]) -> dict:
        pos, quat = d.xpos[self.nut_body], d.xquat[self.nut_body]
        rel_pos, rel_quat = common.pose_in_gripper(pos, quat, eef_pos[0], eef_quat[0])
        obs = {
            "SquareNut_to_robot0_eef_pos": rel_pos,
            "SquareNut_to_robot0_eef_quat": rel_quat,
            "SquareNut_pos": pos,
            "SquareNut_quat": common.wxyz_to_xyzw(quat),
        }
        obs["object"] = jnp.concatenate(list(obs.values()))
        return obs

    def success(self, d, eef_pos: list[jax.Array]) -> jax.Array:
        pos, peg = d.xpos[self.nut_body], d.xpos[self.peg_body]
        on_peg = (
            (jnp.abs(pos[0] - peg[0]) < PEG_XY_TOLERANCE)
            & (jnp.abs(pos[1] - peg[1]) < PEG_XY_TOLERANCE)
            & (pos[2] < self.table_offset[2] + PEG_HEIGHT)
        )
        r_reach = 1.0 - jnp.tanh(10.0 * jnp.linalg.norm(eef_pos[0] - pos))
        return on_peg & (r_reach < 0.6)

    def reward(self, d, eef_pos) -> jax.Array:
        return jnp.where(self.success(d, eef_pos), 1.0, 0.0)


def make(m, meta: dict) -> NutAssemblySquare:
    nut, round_nut = meta["objects"]["SquareNut"], meta["objects"]["RoundNut"]
    return NutAssemblySquare(
        nut=nut,
        nut_qpos=common.joint_qposadr(m, nut["joint"]),
        nut_body=common.body_id(m, nut["root_body"]),
        round_qpos=common.joint_qposadr(m, round_nut["joint"]),
        peg_body=common.body_id(m, "peg1"),
        table_offset=np.array(meta["table_offset"]),
    )
