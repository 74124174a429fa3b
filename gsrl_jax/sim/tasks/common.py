"""Pieces shared by the task modules: names to ids, robosuite's uniform placement sampler."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np


def body_id(m: mujoco.MjModel, name: str) -> int:
    i = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, name)
    if i < 0:
        raise ValueError(f"body {name!r} not in model")
    return i


def geom_id(m: mujoco.MjModel, name: str) -> int:
    i = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, name)
    if i < 0:
        raise ValueError(f"geom {name!r} not in model")
    return i


def joint_qposadr(m: mujoco.MjModel, name: str) -> int:
    i = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, name)
    if i < 0:
        raise ValueError(f"joint {name!r} not in model")
    return int(m.jnt_qposadr[i])


def z_rotation_quat(angle: jax.Array, axis: str = "z") -> jax.Array:
    """UniformRandomSampler._sample_quat for a given angle, (w, x, y, z)."""
    c, s = jnp.cos(angle / 2), jnp.sin(angle / 2)
    zero = jnp.zeros_like(c)
    return {
        "x": jnp.stack([c, s, zero, zero]),
        "y": jnp.stack([c, zero, s, zero]),
        "z": jnp.stack([c, zero, zero, s]),
    }[axis]


def robosuite_quat_multiply(first: jax.Array, second: jax.Array) -> jax.Array:
    """transform_utils.quat_multiply(first, second) exactly as UniformRandomSampler calls it.

    That function reads its inputs as (x, y, z, w) while the sampler passes (w, x, y, z) arrays
    and uses the result as (w, x, y, z); we reproduce the same arithmetic on the raw arrays.
    (Its parameters are named quaternion1, quaternion0: the first argument is "1".)
    """
    x1, y1, z1, w1 = first
    x0, y0, z0, w0 = second
    return jnp.stack(
        [
            x1 * w0 + y1 * z0 - z1 * y0 + w1 * x0,
            -x1 * z0 + y1 * w0 + z1 * x0 + w1 * y0,
            x1 * y0 - y1 * x0 + z1 * w0 + w1 * z0,
            -x1 * x0 - y1 * y0 - z1 * z0 + w1 * w0,
        ]
    )


def wxyz_to_xyzw(q: jax.Array) -> jax.Array:
    """transform_utils.convert_quat(q, to="xyzw")."""
    return jnp.concatenate([q[1:], q[:1]])


def uniform_xy(key: jax.Array, x_range, y_range, radius: float, in_range: bool) -> jax.Array:
    """UniformRandomSampler._sample_x/_sample_y (one draw)."""
    lo = np.array([x_range[0], y_range[0]], dtype=float)
    hi = np.array([x_range[1], y_range[1]], dtype=float)
    if in_range:  # ensure_object_boundary_in_range
        lo, hi = lo + radius, hi - radius
    return jax.random.uniform(key, (2,), minval=lo, maxval=hi)


def mat_to_quat_xyzw(mat: jax.Array) -> jax.Array:
    """transform_utils.mat2quat: the (x, y, z, w) quaternion of a rotation, with w >= 0."""
    m = mat
    trace = m[0, 0] + m[1, 1] + m[2, 2]
    # Shepperd's method: take the largest of 4w^2, 4x^2, 4y^2, 4z^2 for stability
    cands = jnp.stack(
        [
            jnp.array([1 + trace, m[2, 1] - m[1, 2], m[0, 2] - m[2, 0], m[1, 0] - m[0, 1]]),
            jnp.array([m[2, 1] - m[1, 2], 1 + m[0, 0] - m[1, 1] - m[2, 2], m[0, 1] + m[1, 0], m[0, 2] + m[2, 0]]),
            jnp.array([m[0, 2] - m[2, 0], m[0, 1] + m[1, 0], 1 - m[0, 0] + m[1, 1] - m[2, 2], m[1, 2] + m[2, 1]]),
            jnp.array([m[1, 0] - m[0, 1], m[0, 2] + m[2, 0], m[1, 2] + m[2, 1], 1 - m[0, 0] - m[1, 1] + m[2, 2]]),
        ]
    )
    diag = jnp.array([1 + trace, 1 + m[0, 0] - m[1, 1] - m[2, 2], 1 - m[0, 0] + m[1, 1] - m[2, 2], 1 - m[0, 0] - m[1, 1] + m[2, 2]])
    q = cands[jnp.argmax(diag)]  # (w, x, y, z), scaled
    q = q / jnp.linalg.norm(q)
    q = jnp.where(q[0] < 0, -q, q)
    return jnp.concatenate([q[1:], q[:1]])


def quat_to_mat(q_wxyz: jax.Array) -> jax.Array:
    w, x, y, z = q_wxyz / jnp.linalg.norm(q_wxyz)
    return jnp.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def pose_in_gripper(obj_pos, obj_quat_wxyz, eef_pos, eef_quat_wxyz):
    """ManipulationEnv._get_rel_obj_eef_sensor: object pose in the gripper frame (pos, xyzw quat).

    The gripper frame is robosuite's: position of the grip site, orientation of the eef body.
    """
    eef_rot = quat_to_mat(eef_quat_wxyz)
    rel_pos = eef_rot.T @ (obj_pos - eef_pos)
    rel_rot = eef_rot.T @ quat_to_mat(obj_quat_wxyz)
    return rel_pos, mat_to_quat_xyzw(rel_rot)


def sequential_placement(key, objects: list[dict], sampler: dict, tries: int = 64):
    """UniformRandomSampler.sample over several objects with ensure_valid_placement.

    robosuite retries each object until it does not overlap the ones placed before it; here each
    object draws `tries` candidates and keeps the first valid one (static shapes). `objects` hold
    horizontal_radius, bottom_offset and top_offset; returns (n, 3) positions and (n, 4) quats.
    """
    placed_pos, placed_top = [], []
    positions, quats = [], []
    for obj in objects:
        key, k_xy, k_rot = jax.random.split(key, 3)
        radius = obj["horizontal_radius"]
        xy = jax.vmap(
            lambda k: uniform_xy(k, sampler["x_range"], sampler["y_range"], radius, sampler["in_range"])
        )(jax.random.split(k_xy, tries)) + jnp.asarray(sampler["reference"][:2])
        z = sampler["z_offset"] + sampler["reference"][2] - obj["bottom_offset"][2]
        valid = jnp.ones(tries, bool)
        for (px, py, pz), (other_radius, other_top) in zip(placed_pos, placed_top):
            close = jnp.hypot(xy[:, 0] - px, xy[:, 1] - py) <= other_radius + radius
            below = z - pz <= other_top - obj["bottom_offset"][2]
            valid &= ~(close & below)
        pick = jnp.argmax(valid)  # first valid candidate
        x, y = xy[pick, 0], xy[pick, 1]
        if sampler["rotation"] is None:
            angle = jax.random.uniform(k_rot, (), minval=0.0, maxval=2 * np.pi)
        else:
            angle = jnp.asarray(float(sampler["rotation"]))
        quat = z_rotation_quat(angle, sampler.get("rotation_axis", "z"))
        if obj["init_quat"] is not None:
            quat = robosuite_quat_multiply(quat, jnp.asarray(obj["init_quat"], quat.dtype))
        placed_pos.append((x, y, z))
        placed_top.append((radius, obj["top_offset"][2]))
        positions.append(jnp.stack([x, y, jnp.asarray(z, x.dtype)]))
        quats.append(quat)
    return jnp.stack(positions), jnp.stack(quats)
