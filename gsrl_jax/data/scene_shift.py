"""Random scene translation of training batches: the set modalities' analogue of robomimic's
CropRandomizer.

An image policy trained on few demos sees each object placement only a few times. robomimic's
random crops move the whole image by a few pixels, so the policy cannot memorise where objects
sit in the frame. For point and Gaussian sets the same idea is a rigid translation of the world:
every set position and every hand position (`robot*_eef_pos`) moves by one horizontal offset, and
the same offset holds for a whole sample (obs and next_obs, every step of a sequence). The scene
relative to the hand does not change, and neither does the action, which robosuite's OSC
controller gives as a motion, not as a place. What changes is where the scene sits in the world,
which is exactly what a policy should not learn from a handful of placements.

Why: in the cpu preset's Lift runs a head trained to read the cube's position from the policy's
features placed it 1.8 cm off on the demos' own states and 3.4-4.8 cm off over the first ten steps
of the evaluation rollouts, whose initial states come from the same distribution (BENCHMARKS,
"Where the policy's picture of the cube fails").
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from gsrl_jax.types import Batch

SET_KEYS = ("points", "gaussians")  # (..., N, F) sets whose first three columns are world positions
HAND_SUFFIX = "_eef_pos"


def shift_obs(obs: dict, offset: jax.Array) -> dict:
    """obs (leaves (B, ...) or (B, T, ...)) translated by offset (B, 3). A Gaussian of zero
    opacity is an empty slot and stays all zeros."""
    out = dict(obs)
    for key, value in obs.items():
        if key in SET_KEYS:
            lead = value.ndim - 2  # batch dims before (N, F)
            d = offset.reshape(offset.shape[:1] + (1,) * (lead - 1) + (1, 3))
            moved = value[..., :3] + d
            if key == "gaussians":
                moved = jnp.where(value[..., -1:] > 0, moved, value[..., :3])
            out[key] = jnp.concatenate([moved, value[..., 3:]], axis=-1)
        elif key.endswith(HAND_SUFFIX):
            d = offset.reshape(offset.shape[:1] + (1,) * (value.ndim - 2) + (3,))
            out[key] = value + d
    return out


def shift_batch(batch: Batch, key: jax.Array, max_shift: float) -> Batch:
    """One horizontal offset per sample, uniform in [-max_shift, max_shift]^2 (metres), applied
    to obs and next_obs alike."""
    size = batch.actions.shape[0]
    xy = jax.random.uniform(key, (size, 2), minval=-max_shift, maxval=max_shift)
    offset = jnp.concatenate([xy, jnp.zeros((size, 1))], axis=-1)
    return batch.replace(obs=shift_obs(batch.obs, offset), next_obs=shift_obs(batch.next_obs, offset))
