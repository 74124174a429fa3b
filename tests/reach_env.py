"""A point that a policy steers to the origin: the smallest env of the protocol the evaluator
uses (reset, step, horizon; a state with success and info), shared by the rollout tests."""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct


@struct.dataclass
class ReachState:
    pos: jax.Array
    success: jax.Array
    info: dict


class Reach:
    horizon = 12

    def reset(self, key):
        return ReachState(jax.random.uniform(key, (2,), minval=-1, maxval=1), jnp.zeros((), bool),
                          {"unstable": jnp.zeros((), bool)})

    def step(self, s, action):
        pos = s.pos + 0.2 * action[:2]
        return ReachState(pos, jnp.linalg.norm(pos) < 0.15, s.info)


def observe(s, key):
    """The position, with a little noise so that the per-step keys matter."""
    return {"pos": s.pos + 0.01 * jax.random.normal(key, (2,))}
