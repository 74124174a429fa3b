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


def quat_mul(a: jax.Array, b: jax.Array) -> jax.Array:
    """Hamilton product of (w, x, y, z) quaternions."""
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return jnp.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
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
