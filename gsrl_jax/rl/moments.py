"""Running per-feature mean and variance, for standardizing features that a network still learns.

A learner's feature vector mixes proprioception in metres (the hand moves a few centimetres
per subgoal), unit quaternions and learned features. Networks that see it raw, next to
unit-variance noise (a cVAE's latent) or other features, learn the centimetre-scale parts slowly;
standardized, every feature varies on the same scale. The statistics follow a moving encoder:
the first updates average the batches seen so far, later ones decay at `momentum`.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct


@struct.dataclass
class Moments:
    mean: jax.Array  # (F,)
    var: jax.Array  # (F,)
    count: jax.Array  # int32: batches seen


def init(dim: int) -> Moments:
    return Moments(mean=jnp.zeros((dim,)), var=jnp.ones((dim,)), count=jnp.zeros((), jnp.int32))


def update(moments: Moments, x: jax.Array, momentum: float = 0.01) -> Moments:
    """Fold the batch x (..., F) into the statistics: weight 1/(n+1) for the n-th batch until that
    falls below `momentum`, then `momentum` (an exponential moving average)."""
    x = jax.lax.stop_gradient(x).reshape(-1, x.shape[-1])
    w = jnp.maximum(1.0 / (moments.count + 1.0), momentum)
    batch_mean, batch_var = jnp.mean(x, 0), jnp.var(x, 0)
    shift = batch_mean - moments.mean
    # Chan et al.'s pairwise combination of two (mean, variance) summaries, weighted (1 - w) : w.
    var = (1.0 - w) * moments.var + w * batch_var + w * (1.0 - w) * shift**2
    return Moments(mean=moments.mean + w * shift, var=var, count=moments.count + 1)


EPS = 1e-3  # added to the std: near-constant features (a resting joint) do not blow up


def standardize(moments: Moments, x: jax.Array, eps: float = EPS) -> jax.Array:
    """(x - mean) / (std + eps)."""
    return (x - moments.mean) / (jnp.sqrt(moments.var) + eps)


def unstandardize(moments: Moments, z: jax.Array, eps: float = EPS) -> jax.Array:
    """The inverse of `standardize`: back to the features' own units."""
    return z * (jnp.sqrt(moments.var) + eps) + moments.mean
