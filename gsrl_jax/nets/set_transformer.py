"""Set Transformer (Lee et al. 2019) for point clouds (xyz+rgb) and Gaussians (14 features).

Induced set attention blocks (ISAB) attend from M learned inducing points to the N set elements
and back, so the cost is O(N * M) rather than O(N^2); pooling by multihead attention (PMA) with one
learned seed gives a permutation-invariant feature vector.
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp


class MAB(nn.Module):
    """Multihead attention block: H = LN(Q + Att(Q, K)); out = LN(H + rFF(H))."""

    dim: int
    num_heads: int

    @nn.compact
    def __call__(self, queries: jax.Array, keys: jax.Array) -> jax.Array:
        attended = nn.MultiHeadDotProductAttention(num_heads=self.num_heads, qkv_features=self.dim)(
            queries, keys
        )
        h = nn.LayerNorm()(queries + attended)
        ff = nn.Dense(self.dim)(nn.relu(nn.Dense(self.dim)(h)))
        return nn.LayerNorm()(h + ff)


class ISAB(nn.Module):
    """Induced set attention block: X -> MAB(X, MAB(I, X)) with M learned inducing points I."""

    dim: int
    num_heads: int
    num_inducing: int

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        inducing = self.param(
            "inducing", nn.initializers.xavier_uniform(), (self.num_inducing, self.dim)
        )
        inducing = jnp.broadcast_to(inducing, x.shape[:-2] + inducing.shape)
        summary = MAB(self.dim, self.num_heads, name="to_inducing")(inducing, x)
        return MAB(self.dim, self.num_heads, name="from_inducing")(x, summary)


class SetTransformer(nn.Module):
    """(B, N, F) float -> (B, feature_dim), invariant to the order of the N elements."""

    feature_dim: int = 64  # same width as robomimic's per-camera visual feature
    dim: int = 128
    num_heads: int = 4
    num_inducing: int = 32
    num_blocks: int = 2

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        if x.ndim != 3:
            raise ValueError(f"SetTransformer expects (B, N, F), got shape {x.shape}")
        h = nn.Dense(self.dim, name="embed")(x.astype(jnp.float32))
        for i in range(self.num_blocks):
            h = ISAB(self.dim, self.num_heads, self.num_inducing, name=f"isab_{i}")(h)
        seed = self.param("seed", nn.initializers.xavier_uniform(), (1, self.dim))
        seed = jnp.broadcast_to(seed, h.shape[:-2] + seed.shape)
        pooled = MAB(self.dim, self.num_heads, name="pool")(seed, nn.relu(nn.Dense(self.dim)(h)))
        return nn.Dense(self.feature_dim, name="out")(pooled[..., 0, :])
