"""Set Transformer (Lee et al. 2019) for point clouds (xyz+rgb) and Gaussians (14 features).

Induced set attention blocks (ISAB) attend from M learned inducing points to the N set elements
and back, so the cost is O(N * M) rather than O(N^2); pooling by multihead attention (PMA) with one
learned seed gives a permutation-invariant feature vector.

An optional (B, N) bool `mask` marks the elements that exist: masked-out elements are never
attended to (as keys of the inducing points or of the pooling seed), so a set padded to a static
N with empty slots encodes exactly as the set of its real elements; a set with none encodes as
if it were all padding (attention over nothing is uniform).

Optional keypoint pooling (`num_keypoints` > 0) is the set analogue of robomimic's SpatialSoftmax
(its image encoder's keypoints, num_kp=32): each keypoint is a softmax over the elements of a
learned score, and its output is the score-weighted mean of the elements' positions (the first
`position_features` input columns). A policy that must reach an object then gets that object's
coordinates as a feature as soon as one score picks its elements out, instead of having to learn
to decode them from pooled attention features. The keypoints enter the output layer beside the
pooled feature.

Where a keypoint's score comes from (`keypoint_scores`):
- "features": the attention blocks' output for each element, which mixes in every element's
  position, so a score can learn to prefer an element for where it lies.
- "content": a per-element MLP of the element's own non-position columns (colour, opacity,
  scale, rotation), so the score of an element depends on what it looks like and never on where
  it is. A keypoint that picks out the cube's red Gaussians at one placement then picks them out
  at every placement, as SpatialSoftmax's convolution scores a pixel by its neighbourhood alone,
  wherever it lies in the image.

`compute_dtype` "bfloat16" runs the embedding, the attention blocks and the pooling in bfloat16
with float32 parameters (an update over 100 x 12 sets of 2048 elements moves hundreds of GB,
so its speed is the bytes per activation); keypoint weights, positions and the output layer
stay in float32, so the coordinates a keypoint reports keep their precision.
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

KEYPOINT_SCORES = ("features", "content")

class MAB(nn.Module):
    """Multihead attention block: H = LN(Q + Att(Q, K)); out = LN(H + rFF(H))."""

    dim: int
    num_heads: int
    dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(self, queries: jax.Array, keys: jax.Array, key_mask: jax.Array | None = None) -> jax.Array:
        # (B, K) -> (B, 1 head, 1 query, K): flax's mask broadcast over heads and queries
        mask = None if key_mask is None else key_mask[..., None, None, :]
        attended = nn.MultiHeadDotProductAttention(num_heads=self.num_heads, qkv_features=self.dim,
                                                   dtype=self.dtype)(queries, keys, mask=mask)
        h = nn.LayerNorm(dtype=self.dtype)(queries + attended)
        ff = nn.Dense(self.dim, dtype=self.dtype)(nn.relu(nn.Dense(self.dim, dtype=self.dtype)(h)))
        return nn.LayerNorm(dtype=self.dtype)(h + ff)


class ISAB(nn.Module):
    """Induced set attention block: X -> MAB(X, MAB(I, X)) with M learned inducing points I."""

    dim: int
    num_heads: int
    num_inducing: int
    dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array, mask: jax.Array | None = None) -> jax.Array:
        inducing = self.param(
            "inducing", nn.initializers.xavier_uniform(), (self.num_inducing, self.dim)
        )
        inducing = jnp.broadcast_to(inducing, x.shape[:-2] + inducing.shape).astype(self.dtype)
        summary = MAB(self.dim, self.num_heads, self.dtype, name="to_inducing")(inducing, x, mask)
        return MAB(self.dim, self.num_heads, self.dtype, name="from_inducing")(x, summary)


class SetTransformer(nn.Module):
    """(B, N, F) float [+ (B, N) bool mask] -> (B, feature_dim), invariant to the order of the N
    elements and blind to the masked-out ones."""

    feature_dim: int = 64  # same width as robomimic's per-camera visual feature
    dim: int = 128
    num_heads: int = 4
    num_inducing: int = 32
    num_blocks: int = 2
    num_keypoints: int = 0
    position_features: int = 3  # leading input columns that are coordinates (xyz per frame)
    # Keypoint scores are scaled by this at init so that a few elements, not all of them, share
    # a keypoint from the first step (LayerNorm'd features give unit-variance logits).
    keypoint_temperature: float = 4.0
    keypoint_scores: str = "features"  # or "content" (see the module docstring)
    compute_dtype: str = "float32"  # or "bfloat16" (see the module docstring)

    @nn.compact
    def __call__(self, x: jax.Array, mask: jax.Array | None = None) -> jax.Array:
        if x.ndim != 3:
            raise ValueError(f"SetTransformer expects (B, N, F), got shape {x.shape}")
        if mask is not None and mask.shape != x.shape[:2]:
            raise ValueError(f"SetTransformer mask must have shape {x.shape[:2]}, got {mask.shape}")
        if self.keypoint_scores not in KEYPOINT_SCORES:
            raise ValueError(f"SetTransformer.keypoint_scores must be one of {KEYPOINT_SCORES}, "
                             f"got {self.keypoint_scores!r}")
        dtype = jnp.dtype(self.compute_dtype)
        x32 = x.astype(jnp.float32)
        h = nn.Dense(self.dim, dtype=dtype, name="embed")(x32)
        for i in range(self.num_blocks):
            h = ISAB(self.dim, self.num_heads, self.num_inducing, dtype, name=f"isab_{i}")(h, mask)
        seed = self.param("seed", nn.initializers.xavier_uniform(), (1, self.dim))
        seed = jnp.broadcast_to(seed, h.shape[:-2] + seed.shape).astype(dtype)
        pooled = MAB(self.dim, self.num_heads, dtype, name="pool")(
            seed, nn.relu(nn.Dense(self.dim, dtype=dtype)(h)), mask)
        features = [pooled[..., 0, :].astype(jnp.float32)]
        if self.num_keypoints:
            if self.keypoint_scores == "content":
                content = x32[..., self.position_features:]
                score_input = nn.LayerNorm(name="keypoint_content_norm")(
                    nn.relu(nn.Dense(self.dim, name="keypoint_content")(content)))
            else:
                score_input = h.astype(jnp.float32)
            features.append(self._keypoints(score_input, x32[..., : self.position_features], mask))
        return nn.Dense(self.feature_dim, name="out")(jnp.concatenate(features, axis=-1))

    def _keypoints(self, h: jax.Array, positions: jax.Array, mask: jax.Array | None) -> jax.Array:
        """(B, N, D) features, (B, N, P) positions -> (B, K * P) score-weighted mean positions."""
        log_temperature = self.param("keypoint_log_temperature", nn.initializers.constant(
            jnp.log(self.keypoint_temperature)), ())
        logits = nn.Dense(self.num_keypoints, name="keypoint_scores")(h) * jnp.exp(log_temperature)
        if mask is not None:
            # a large finite value, not -inf: a set with no elements gets uniform weights, not NaN
            logits = jnp.where(mask[..., None], logits, -1e9)
        weights = jax.nn.softmax(logits, axis=-2)  # over the N elements
        keypoints = jnp.einsum("bnk,bnp->bkp", weights, positions)
        return keypoints.reshape(keypoints.shape[0], -1)
