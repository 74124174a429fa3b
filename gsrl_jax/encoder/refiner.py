"""Gaussian refinement: a KNN-graph autoencoder over the Gaussian centres (paper eq. 9).

E_theta is FoldingNet-style (Yang et al. 2018): a per-point MLP on the point's properties and
its local covariance, then two graph layers that max-pool edge features over the K = 16
nearest neighbours (3 layers in all), giving 128-d node features. D_theta is a 3-layer MLP back to (R, S, c, o).
The decoder predicts a residual on the raw (pre-activation) properties, zero at
initialisation, so refinement starts as the identity and L_recon (eq. 10) measures how far the
smoothing moved each Gaussian.
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

from gsrl_jax.encoder.knn import KNN_METHODS, knn_among_candidates, knn_argmin, knn_verified
from gsrl_jax.types import Gaussians

_COLOR_EPS = 1e-3  # colours are carried as logits; keep pure black/white finite


def smallest_k_indices(d2: jax.Array, k: int, block: int | None = None) -> jax.Array:
    """(R, k) column indices of the k smallest entries of each row of `d2`, in ascending order.

    Exact two-stage selection: top-k inside blocks of `block` columns, then top-k over the
    blocks' candidates. The global k smallest are always among the per-block k smallest, and a
    top-k over a few hundred columns is much cheaper than over thousands when top-k is done by
    sorting. Ties still go to the lower column: candidates stay in block, then rank, order.
    `block=None` is the plain single top-k.
    """
    rows, n = d2.shape
    if block is None or n <= 2 * max(block, k):  # None: one top-k per row
        return jax.lax.top_k(-d2, k)[1]
    block = max(block, k)
    num_blocks = -(-n // block)
    padded = jnp.pad(d2, ((0, 0), (0, num_blocks * block - n)), constant_values=jnp.inf)
    vals, idx = jax.lax.top_k(-padded.reshape(rows, num_blocks, block), k)
    idx = idx + (jnp.arange(num_blocks) * block)[None, :, None]
    best = jax.lax.top_k(vals.reshape(rows, num_blocks * k), k)[1]
    return jnp.take_along_axis(idx.reshape(rows, num_blocks * k), best, axis=1)


def knn_indices(points: jax.Array, k: int, chunk: int = 1024, block: int | None = None) -> jax.Array:
    """(N, k) indices of each point's k nearest other points (squared Euclidean distance).

    Queries are processed `chunk` at a time with `lax.map`, so peak memory is O(chunk * N)
    instead of O(N^2); each chunk selects with `smallest_k_indices`. A point is never its own
    neighbour; ties go to the lower index (top_k's order).
    """
    n = points.shape[0]
    if not 0 < k < n:
        raise ValueError(f"knn needs 0 < k < number of points, got k={k}, N={n}")
    chunk = min(chunk, n)
    num_chunks = -(-n // chunk)
    query_ids = jnp.minimum(jnp.arange(num_chunks * chunk), n - 1).reshape(num_chunks, chunk)

    def one_chunk(ids):
        diff = points[ids][:, None, :] - points[None, :, :]
        d2 = jnp.sum(diff * diff, axis=-1)  # exact differences: no |a|^2 - 2ab + |b|^2 cancellation
        d2 = jnp.where(ids[:, None] == jnp.arange(n)[None, :], jnp.inf, d2)
        return smallest_k_indices(d2, k, block)

    idx = jax.lax.map(one_chunk, query_ids)
    return idx.reshape(num_chunks * chunk, k)[:n]


def raw_properties(g: Gaussians) -> jax.Array:
    """(N, 11) unconstrained coordinates of (R, S, c, o): quat, log scale, colour and opacity logits."""
    c = jnp.clip(g.colors, _COLOR_EPS, 1 - _COLOR_EPS)
    o = jnp.clip(g.opacities, _COLOR_EPS, 1 - _COLOR_EPS)
    return jnp.concatenate(
        [g.quats, jnp.log(g.scales), jnp.log(c) - jnp.log1p(-c), jnp.log(o) - jnp.log1p(-o)], axis=-1
    )


def from_raw_properties(means: jax.Array, raw: jax.Array) -> Gaussians:
    quats = raw[:, 0:4]
    quats = quats * jax.lax.rsqrt(jnp.sum(quats * quats, axis=-1, keepdims=True) + 1e-12)
    return Gaussians(
        means=means,
        quats=quats,
        scales=jnp.exp(jnp.clip(raw[:, 4:7], -20.0, 5.0)),
        colors=jax.nn.sigmoid(raw[:, 7:10]),
        opacities=jax.nn.sigmoid(raw[:, 10:11]),
    )


class _EdgeLayer(nn.Module):
    """h_i' = MLP(max_j gelu(A h_i + B h_j + C (x_j - x_i))) over the KNN graph.

    The edge map is linear before its activation, so A h_i and B h_j are computed once per node
    and only gathered per edge (the DGCNN factorisation); the per-edge work is an add, a GELU
    and the max, which keeps 8k-16k-point graphs cheap.
    """

    features: int

    @nn.compact
    def __call__(self, h: jax.Array, rel: jax.Array, nbrs: jax.Array) -> jax.Array:
        # Explicit names keep the parameter tree of the four-Dense original (checkpoints load).
        a = nn.Dense(self.features, name="Dense_0")(h)
        b = nn.Dense(self.features, use_bias=False, name="Dense_1")(h)
        c = _XyzLinear(self.features, name="Dense_2")(rel)  # (N, K, C)
        e = nn.gelu(a[:, None, :] + b[nbrs] + c)
        return nn.gelu(nn.Dense(self.features, name="Dense_3")(jnp.max(e, axis=1)))


class _XyzLinear(nn.Module):
    """A bias-free Dense on 3-vectors, written as three multiply-adds: a dot with a contraction
    of 3 is a poor fit for XLA's matmul kernels, while the multiply-adds fuse into the edge
    layer's elementwise work. Same parameters and init as nn.Dense; the two edge layers ran 1.5x
    faster on the CPU (N=8192, K=16; BENCHMARKS.md)."""

    features: int

    @nn.compact
    def __call__(self, xyz: jax.Array) -> jax.Array:
        kernel = self.param("kernel", nn.initializers.lecun_normal(), (3, self.features))  # nn.Dense's init
        return xyz[..., 0:1] * kernel[0] + xyz[..., 1:2] * kernel[1] + xyz[..., 2:3] * kernel[2]


class GaussianRefiner(nn.Module):
    """(Gaussians with N centres) -> (refined Gaussians, L_recon). Batch with jax.vmap."""

    k: int = 16  # paper: K = 16
    chunk: int = 1024
    block: int | None = None  # smallest_k_indices' block (None: one top-k per query)
    node_features: int = 128  # paper: 128-d node features
    # GaussianEncoderConfig.knn_method. The window methods need `candidates` (the pixel layout); called
    # without them (init on every pixel, or "auto" where the Gaussians form no pixel grid) they
    # fall back to the exact "top_k".
    method: str = "auto"

    @nn.compact
    def __call__(self, g: Gaussians, candidates: jax.Array | None = None, certify=None) -> tuple[Gaussians, jax.Array]:
        """`candidates` (N, M) and `certify` (kth_d2 -> (N,) bool, knn.window_certificate) come from
        the pixel layout; without them the window methods fall back to "top_k"."""
        x = jax.lax.stop_gradient(g.means)  # the graph is built on fixed (frozen-depth) centres
        if self.method not in KNN_METHODS:
            raise ValueError(f"unknown knn method {self.method!r}")
        if candidates is not None and self.method in ("pixel_window_exact", "auto"):
            nbrs = knn_verified(x, candidates, self.k, self.chunk, certify=certify)
        elif candidates is not None and self.method == "pixel_window":
            nbrs = knn_among_candidates(x, candidates, self.k, self.chunk)
        elif self.method == "argmin":
            nbrs = knn_argmin(x, self.k, self.chunk)
        else:
            nbrs = knn_indices(x, self.k, self.chunk, self.block)
        offsets = x[nbrs] - x[:, None, :]  # (N, K, 3)
        # Local length unit: mean neighbour distance, so the graph is scale-free.
        unit = jnp.mean(jnp.sqrt(jnp.sum(offsets * offsets, -1) + 1e-12), axis=1) + 1e-9
        rel = offsets / unit[:, None, None]
        cov = jnp.einsum("nki,nkj->nij", rel, rel) / self.k  # FoldingNet's local covariance
        raw = raw_properties(g)
        # Scale enters relative to the neighbour spacing (scale-free); the rest as is.
        inp = raw.at[:, 4:7].add(-jnp.log(unit)[:, None])
        h = jnp.concatenate([inp, cov.reshape(-1, 9)], axis=-1)
        h = nn.gelu(nn.Dense(64)(h))
        h = _EdgeLayer(64)(h, rel, nbrs)
        h = _EdgeLayer(self.node_features)(h, rel, nbrs)
        # Decoder D_theta: three layers back to the 11 raw properties (as a residual).
        y = nn.gelu(nn.Dense(128)(h))
        y = nn.gelu(nn.Dense(64)(y))
        delta = nn.Dense(raw.shape[-1], kernel_init=nn.initializers.zeros)(y)
        refined_raw = raw + delta
        refined = from_raw_properties(g.means, refined_raw)
        # L_recon = ||D(E(G)) - G||^2 on the activated properties, target held fixed.
        recon = jnp.mean(
            jnp.sum((refined.features()[:, 3:] - jax.lax.stop_gradient(g.features()[:, 3:])) ** 2, -1)
        )
        return refined, recon
