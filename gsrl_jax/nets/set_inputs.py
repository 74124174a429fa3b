"""What a set encoder sees of each point or Gaussian: positions in the hand's frame, in decimetres.

A manipulation policy needs where things are relative to its gripper. World coordinates give
that only as the difference of two inputs that each vary by a few centimetres around large
offsets (the table is at z = 0.8 m), and with Adam's fixed step size a first layer needs many
updates to grow weights large enough to resolve centimetres. So each element's position is
also given relative to every arm's end effector, all positions are divided by
`POSITION_SCALE`, and Gaussian scales (millimetres to metres) enter as their logarithm.
Rotation, colour and opacity are already O(1) and pass through.

`world=False` leaves the world coordinates out, so that the set encoder sees the scene only from
the hands (see ObsEncoderConfig.set_frame).
"""

from __future__ import annotations

from typing import Mapping, Sequence

import jax
import jax.numpy as jnp

POSITION_SCALE = 0.1  # metres: the reach of one subgoal (a hand moves ~6 cm in 10 control steps)
GAUSSIAN_SCALE_SLICE = slice(7, 10)  # Gaussians.features(): means 3, quats 4, scales 3, colours 3, opacity 1


def num_position_columns(proprio_keys: Sequence[str], world: bool = True) -> int:
    """How many leading columns of `set_inputs`' output are coordinates: xyz in the world (unless
    `world` is False) and in each hand's frame."""
    return 3 * (int(world) + sum(key.endswith("eef_pos") for key in proprio_keys))


def set_inputs(x: jax.Array, obs: Mapping[str, jax.Array], proprio_keys: Sequence[str],
               world: bool = True) -> jax.Array:
    """(B, N, F) elements, B the observations' flattened batch dims -> (B, N, F - 3 + 3 * (world +
    arms))."""
    xyz = x[..., :3]
    parts = [xyz / POSITION_SCALE] if world else []
    for key in proprio_keys:
        if key.endswith("eef_pos"):
            eef = obs[key].astype(x.dtype).reshape((-1, 1, 3))
            parts.append((xyz - eef) / POSITION_SCALE)
    rest = x[..., 3:]
    if x.shape[-1] == 14:  # Gaussians: log scales (floored at 0.1 mm, which no splat goes below)
        scales = jnp.log(jnp.maximum(x[..., GAUSSIAN_SCALE_SLICE], 1e-4))
        rest = jnp.concatenate([x[..., 3:7], scales, x[..., 10:]], axis=-1)
    return jnp.concatenate(parts + [rest], axis=-1)
