"""An auxiliary loss that teaches a learner's observation encoder where the objects are.

Every robomimic dataset stores robosuite's low-dimensional object state beside the cameras
(`obs/object`: on Lift the cube's position and quaternion and its offset from the hand). A
policy that acts on Gaussians, points, voxels or images never sees it; here it is a training
target only. A linear head reads the object state back from the encoder's features z(s), and its
mean squared error on standardized targets is added to the loss that trains the encoder. The
policy still acts on its camera modality alone: rollouts give it no object state.

Why: on the cpu preset's 10 Lift demos, behaviour cloning and IRIS's planner taught the set
encoder little of where the cube is (a linear probe of the trained features was as far off as an
untrained encoder's), and the failed rollouts closed the gripper 2-9 cm from the cube.

A batch carries a target as an observation key under TARGET_PREFIX ("target/object"), so the
samplers and batch transforms move it as they move any observation. `common.ObsInfo` keeps
such keys out of the policy's observation spec.
"""

from __future__ import annotations

from typing import Mapping

import flax.linen as nn
import jax
import jax.numpy as jnp

from gsrl_jax.rl import moments as moments_lib

TARGET_PREFIX = "target/"
DATASET_KEY = "object"  # robosuite's / robomimic's low-dim object observation
OBJECT_TARGET = TARGET_PREFIX + DATASET_KEY


def is_target(key: str) -> bool:
    return key.startswith(TARGET_PREFIX)


def split(obs: Mapping[str, jax.Array]) -> tuple[dict, dict]:
    """(the policy's observation keys, the training targets) of one observation dict."""
    return ({k: v for k, v in obs.items() if not is_target(k)}, {k: v for k, v in obs.items() if is_target(k)})


class ObjectHead(nn.Module):
    """Features (..., F) -> standardized object state (..., D): linear, so that the encoder,
    not the head, has to hold the object's position in a form the policy's MLPs can read."""

    dim: int

    @nn.compact
    def __call__(self, features: jax.Array) -> jax.Array:
        return nn.Dense(self.dim)(features)


def loss(head: ObjectHead, params, features: jax.Array, target: jax.Array,
         target_moments: moments_lib.Moments) -> jax.Array:
    """Mean squared error between the head's prediction from `features` (..., F) and `target`
    (..., D), standardized by the targets' running moments, so that every object dimension
    (metres, quaternion entries) weighs alike."""
    goal = jax.lax.stop_gradient(moments_lib.standardize(target_moments, target.astype(jnp.float32)))
    return jnp.mean((head.apply({"params": params}, features) - goal) ** 2)
