"""robosuite TwoArmTransport (environments/manipulation/two_arm_transport.py, two Pandas opposed).

Success is contact-based as in robosuite (TransportGroup.payload_in_target_bin /
trash_in_trash_bin): any contact between the payload and the target bin's base, and between
the trash and the trash bin's base, read from the MJX contact list of the last substep.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from gsrl_jax.sim.tasks import common

# _get_placement_initializer: one UniformRandomSampler per object, no overlap checks.
SAMPLED = ("start_bin", "lid", "payload", "target_bin", "trash", "trash_bin")
TABLE_NUM = (0, 0, 0, 1, 1, 1)
X_CENTER_FRACTION = (0.25, 0.0, 0.0, -0.25, 0.0, 0.25)  # times table_full_size[0]
POS_TOL = 0.005
ROT_CENTER = (0.0, 0.0, np.pi / 2, 0.0, 0.0, 0.0)
ROT_TOL = (0.0, 0.0, np.pi / 6, 0.0, 0.3 * np.pi, 0.0)
ROT_AXIS = ("z", "z", "y", "z", "z", "z")
# HammerObject.init_quat: a fresh coin flip per placement between the two head directions
HAMMER_INIT_QUATS = np.array([[0.5, -0.5, 0.5, -0.5], [-0.5, -0.5, -0.5, -0.5]])
Z_OFFSET = 0.001


@dataclasses.dataclass(frozen=True)
class TwoArmTransport:
    objects: dict  # key -> object meta
    qpos_adr: dict  # key -> qpos address of its free joint
    tables: np.ndarray  # (2, 3) table offsets
    table_length: float
    bin_height: float
    wall_thickness: dict
    payload_body: int
    trash_body: int
    lid_handle_geom: int
    target_base_geom: int
    trash_base_geom: int
    payload_geoms: np.ndarray
    trash_geoms: np.ndarray

    needs_contacts = True

    def place(self, key: jax.Array, qpos: jax.Array) -> jax.Array:
        poses = {}
        for i, (name, key_i) in enumerate(zip(SAMPLED, jax.random.split(key, len(SAMPLED)))):
            k_xy, k_rot, k_flip = jax.random.split(key_i, 3)
            obj = self.objects[name]
            x = X_CENTER_FRACTION[i] * self.table_length
            sampler = {
                "x_range": (x - POS_TOL, x + POS_TOL),
                "y_range": (-POS_TOL, POS_TOL),
                "in_range": False,
                "reference": self.tables[TABLE_NUM[i]],
                "z_offset": Z_OFFSET,
                "rotation": None,
            }
            xy = common.uniform_xy(k_xy, sampler["x_range"], sampler["y_range"], 0.0, False)
            xy = xy + self.tables[TABLE_NUM[i], :2]
            z = Z_OFFSET + self.tables[TABLE_NUM[i], 2] - obj["bottom_offset"][2]
            angle = jax.random.uniform(
                k_rot, (), minval=ROT_CENTER[i] - ROT_TOL[i], maxval=ROT_CENTER[i] + ROT_TOL[i]
            )
            quat = common.z_rotation_quat(angle, ROT_AXIS[i])
            if name == "payload":
                init = jnp.asarray(HAMMER_INIT_QUATS, quat.dtype)[jax.random.bernoulli(k_flip).astype(jnp.int32)]
                quat = common.robosuite_quat_multiply(quat, init)
            poses[name] = [xy[0], xy[1], jnp.asarray(z, xy.dtype), quat]
        # _reset_internal: lid on the start bin, payload in it, trash in the target bin
        sx, sy = poses["start_bin"][0], poses["start_bin"][1]
        tx, ty = poses["target_bin"][0], poses["target_bin"][1]
        poses["lid"][:3] = [sx, sy, poses["lid"][2] + self.bin_height]
        poses["payload"][:3] = [sx, sy, poses["payload"][2] + self.wall_thickness["start_bin"]]
        poses["trash"][:3] = [tx, ty, poses["trash"][2] + self.wall_thickness["target_bin"]]
        for name, (x, y, z, quat) in poses.items():
            adr = self.qpos_adr[name]
            qpos = qpos.at[adr : adr + 7].set(jnp.concatenate([jnp.stack([x, y, z]), quat]).astype(qpos.dtype))
        return qpos

    def _in_bins(self, d) -> tuple[jax.Array, jax.Array]:
        """sim_utils.check_contact over the contacts MuJoCo would list (penetrating ones)."""
        contact = d._impl.contact
        touching = contact.dist < 0
        g1, g2 = contact.geom[:, 0], contact.geom[:, 1]

        def between(geoms, base):
            hit = (jnp.isin(g1, geoms) & (g2 == base)) | (jnp.isin(g2, geoms) & (g1 == base))
            return (touching & hit).any()

        return between(self.payload_geoms, self.target_base_geom), between(self.trash_geoms, self.trash_base_geom)

    def observations(self, d, eef_pos: list[jax.Array], eef_quat: list[jax.Array]) -> dict:
        payload_pos, trash_pos = d.xpos[self.payload_body], d.xpos[self.trash_body]
        handle_pos = d.geom_xpos[self.lid_handle_geom]
        payload_in, trash_in = self._in_bins(d)
        obs = {
            "payload_pos": payload_pos,
            "payload_quat": common.mat_to_quat_xyzw(d.xmat[self.payload_body].reshape(3, 3)),
            "trash_pos": trash_pos,
            "trash_quat": common.mat_to_quat_xyzw(d.xmat[self.trash_body].reshape(3, 3)),
            "lid_handle_pos": handle_pos,
            "lid_handle_quat": common.mat_to_quat_xyzw(d.geom_xmat[self.lid_handle_geom].reshape(3, 3)),
            "target_bin_pos": d.geom_xpos[self.target_base_geom],
            "trash_bin_pos": d.geom_xpos[self.trash_base_geom],
            "payload_in_target_bin": payload_in.astype(payload_pos.dtype)[None],
            "trash_in_trash_bin": trash_in.astype(payload_pos.dtype)[None],
            "gripper0_to_payload": payload_pos - eef_pos[0],
            "gripper0_to_lid_handle": handle_pos - eef_pos[0],
            "gripper1_to_payload": payload_pos - eef_pos[1],
            "gripper1_to_trash": trash_pos - eef_pos[1],
        }
        obs["object"] = jnp.concatenate(list(obs.values()))  # object-state, registration order
        return obs

    def success(self, d, eef_pos: list[jax.Array]) -> jax.Array:
        payload_in, trash_in = self._in_bins(d)
        return payload_in & trash_in

    def reward(self, d, eef_pos) -> jax.Array:
        # TwoArmTransport.reward (sparse): 1.0 on success, times reward_scale 1.0
        return jnp.where(self.success(d, eef_pos), 1.0, 0.0)


def make(m, meta: dict) -> TwoArmTransport:
    t = meta["transport"]
    gid = lambda names: [common.geom_id(m, n) for n in names]
    objects = t["objects"]
    return TwoArmTransport(
        objects=objects,
        qpos_adr={k: common.joint_qposadr(m, o["joint"]) for k, o in objects.items()},
        tables=np.array(t["table_offsets"]),
        table_length=float(t["table_full_size"][0]),
        bin_height=float(t["bin_size"][2]),
        wall_thickness=t["wall_thickness"],
        payload_body=common.body_id(m, objects["payload"]["root_body"]),
        trash_body=common.body_id(m, objects["trash"]["root_body"]),
        lid_handle_geom=common.geom_id(m, t["lid_handle_geoms"][0]),
        target_base_geom=common.geom_id(m, t["target_bin_base_geoms"][0]),
        trash_base_geom=common.geom_id(m, t["trash_bin_base_geoms"][0]),
        payload_geoms=np.array(gid(t["payload_geoms"])),
        trash_geoms=np.array(gid(t["trash_geoms"])),
    )
