"""The generalizable Gaussian encoder G (paper Sec. IV-A) and its public function `encode`.

    encode(params, images, cameras) -> Gaussians

is a pure function of arrays: `params` is an `EncoderParams` pytree whose configuration is
static metadata, so it can be closed over or passed through a user's own `jit`/`vmap`/`grad`.
One call encodes one observation of V >= 1 views; batch it with `jax.vmap`.

Pipeline per observation: Ex on every view -> depth (stereo against the nearest other global
view when there is one, else the mono net; hand views always use the hand mono net) -> per-pixel
Gaussians from the regressor -> a fixed, stratified choice of `num_gaussians` of them ->
KNN-graph refinement.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from gsrl_jax.encoder.backbone import FeatureExtractor
from gsrl_jax.encoder.depth import MonoDepthNet, StereoDepthNet, depth_from_logit
from gsrl_jax.encoder.knn import KNN_METHODS, pixel_window_candidates, window_certificate
from gsrl_jax.encoder.refiner import GaussianRefiner
from gsrl_jax.encoder.regressor import GaussianRegressor, pixel_gaussians
from gsrl_jax.types import Camera, Gaussians

DEPTH_MODULES = ("extractor", "stereo", "mono", "hand_mono")  # stage 1 trains these
GAUSSIAN_MODULES = ("regressor", "refiner")  # stage 2 trains these, depth frozen


@dataclasses.dataclass(frozen=True)
class GaussianEncoderConfig:
    """Architecture switches and sizes. Depth range comes from the training data."""

    height: int = 128  # the observation size
    width: int = 128
    depth_min: float = 0.05  # metres; set from the dataset (eq. 6's unit)
    depth_max: float = 5.0  # metres; D_max = ln(depth_max / depth_min), eq. 6
    num_depth_candidates: int = 32  # plane-sweep planes (MVSNet-style; our choice)
    feature_dim: int = 64
    feat_inp: bool = True  # False: the "w/o feat_inp" ablation (Table IV)
    refine: bool = True  # False: the "w/o refine" ablation (Table IV)
    knn_k: int = 16  # paper: K = 16
    knn_chunk: int = 1024  # queries per chunk: bounds KNN memory to chunk * N distances
    # None: one top-k over all N per query. A block size selects the k nearest inside blocks
    # first, then among their candidates (exact, refiner.smallest_k_indices): 2x slower on the
    # CPU; on the GPU, where top-k over 8192 columns dominates `encode`, it has not been timed.
    knn_block: int | None = None
    # How the refiner finds the K neighbours (refiner.py, knn.py):
    #   "top_k": lax.top_k over chunked N x N distances (the reference);
    #   "argmin": K fused arg-min passes, top_k's result (ties to the lower index), no sort;
    #   "pixel_window": approximate; exact K nearest among the Gaussians in a pixel window
    #     around each one in its own view and around its projection in every other view;
    #   "pixel_window_exact": pixel_window's answer, proven right by geometry for most rows
    #     (knn.window_certificate), checked by a counting pass over all N for the rest, and
    #     redone by arg-min passes where wrong: top_k's result.
    #   "auto" (default): "pixel_window_exact" where the kept Gaussians form a pixel grid
    #     (V*H*W / num_gaussians divides W; model.gaussian_grid) that holds the window
    #     (window_fits), else "top_k". Both exact; on an H200 at 2 x 128 x 128 -> 8192 the
    #     window KNN took 0.36 ms per cloud against top_k's 5.3 (BENCHMARKS, "Encoder KNN
    #     methods and the refiner on the GPU").
    # The exact methods match top_k up to float32 rounding of near-equal distances (XLA sums
    # x, y, z differently in each program; knn._squared_distances), which can swap their order.
    knn_method: str = "auto"
    # The pixel windows' half size in Gaussian-grid (rows, cols); a grid column spans
    # V*H*W / num_gaussians pixels (4 at the RL setting), so (6, 2) is ~13 x 20 pixels, 130
    # candidates for 2 views. Recall of the exact 16 on synthetic 128x128 scenes (benchmarks/
    # encoder.py knn_recall): 0.9997 on true depth, 0.994 with 3% per-pixel depth noise
    # ((4, 2): 0.998 / 0.94), so pixel_window_exact redoes 0.3% / 5% of the rows.
    knn_window: tuple[int, int] = (6, 2)
    num_gaussians: int | None = 8192  # paper's RL setting (Table II); None keeps every pixel

    def __post_init__(self):
        if self.height % 16 or self.width % 16:
            raise ValueError(f"image size must be divisible by 16, got {self.height}x{self.width}")
        if not 0 < self.depth_min < self.depth_max:
            raise ValueError(f"need 0 < depth_min < depth_max, got {self.depth_min}, {self.depth_max}")
        if self.num_gaussians is not None and self.num_gaussians <= self.knn_k:
            raise ValueError(f"num_gaussians={self.num_gaussians} must exceed knn_k={self.knn_k}")
        if self.knn_method not in KNN_METHODS:
            raise ValueError(f"knn_method must be one of {KNN_METHODS}, got {self.knn_method!r}")
        object.__setattr__(self, "knn_window", tuple(self.knn_window))  # config.json gives a list
        half_r, half_c = self.knn_window
        if half_r < 0 or half_c < 0 or (2 * half_r + 1) * (2 * half_c + 1) - 1 < self.knn_k:
            raise ValueError(f"knn_window={self.knn_window} must hold at least knn_k={self.knn_k} "
                             "Gaussians besides the centre")


@struct.dataclass
class EncoderParams:
    """Network variables plus their (static) configuration."""

    variables: dict
    config: GaussianEncoderConfig = struct.field(pytree_node=False)


class GaussianEncoderNet(nn.Module):
    config: GaussianEncoderConfig

    def setup(self):
        c = self.config
        self.extractor = FeatureExtractor(c.feature_dim)
        self.stereo = StereoDepthNet(c.depth_min, c.depth_max, c.num_depth_candidates)
        self.mono = MonoDepthNet(c.depth_min, c.depth_max)
        self.hand_mono = MonoDepthNet(c.depth_min, c.depth_max)  # paper: a separate hand-camera net
        self.regressor = GaussianRegressor(c.depth_min, c.depth_max, c.feat_inp)
        self.refiner = GaussianRefiner(c.knn_k, c.knn_chunk, c.knn_block, method=c.knn_method)

    def features(self, images):
        return self.extractor(images)

    def depth_logits(self, feats, images, cameras: Camera, is_hand: tuple[bool, ...], mono_only: bool = False):
        """(V, H, W) depth logits for every view (eq. 6 before the activation).

        `mono_only` sends every global view through the mono net even when a stereo partner
        exists: stage 2 uses it so the regressor also learns from mono depths, which is what a
        policy's single global camera gets.
        """
        glob = [i for i, h in enumerate(is_hand) if not h]
        hand = [i for i, h in enumerate(is_hand) if h]
        out = [None] * len(is_hand)
        if mono_only and glob:
            g = np.asarray(glob)
            logits = self.mono(feats[g], images[g])
            for k, i in enumerate(glob):
                out[i] = logits[k]
        elif len(glob) >= 2:
            g = np.asarray(glob)
            cams = jax.tree.map(lambda a: a[g], cameras)
            partner = nearest_other_view(cams)  # swapping s1/s2 gives both depth maps
            pcams = jax.tree.map(lambda a: a[partner], cams)
            logits = self.stereo(feats[g], feats[g][partner], cams, pcams, images[g])
            for k, i in enumerate(glob):
                out[i] = logits[k]
        elif glob:
            i = glob[0]
            out[i] = self.mono(feats[i : i + 1], images[i : i + 1])[0]
        if hand:
            hd = np.asarray(hand)
            logits = self.hand_mono(feats[hd], images[hd])
            for k, i in enumerate(hand):
                out[i] = logits[k]
        return jnp.stack(out)

    def gaussians(self, depth, feats, images, cameras: Camera):
        """Per-view raw heads -> the selected, refined Gaussians and L_recon."""
        c = self.config
        v, h, w = depth.shape
        raw = self.regressor(depth, feats, images)
        total = v * h * w
        n = total if c.num_gaussians is None else c.num_gaussians
        spacing = float(np.sqrt(total / n))
        per_view = jax.vmap(functools.partial(pixel_gaussians, spacing=spacing))(
            raw, depth, images, cameras
        )
        flat = jax.tree.map(lambda a: a.reshape(total, a.shape[-1]), per_view)
        if n < total:
            flat = jax.tree.map(lambda a: a[stratified_indices(total, n)], flat)
        if not c.refine:
            return flat, jnp.zeros((), flat.means.dtype)
        candidates = certify = None
        if c.knn_method in ("pixel_window", "pixel_window_exact") or (
                c.knn_method == "auto" and window_fits(v, h, w, n, c.knn_window)):
            grid, col_stride = gaussian_grid(v, h, w, n)
            means = jax.lax.stop_gradient(flat.means)
            candidates = pixel_window_candidates(means, cameras, grid, col_stride, c.knn_window)
            # Rows whose windows provably hold their k nearest skip the exact method's check.
            certify = functools.partial(window_certificate, means, cameras, grid, col_stride, c.knn_window)
        return self.refiner(flat, candidates, certify)

    def __call__(self, images, cameras: Camera, is_hand: tuple[bool, ...], depths=None, mono_only: bool = False):
        feats = self.features(images)
        pred = depth_from_logit(
            self.depth_logits(feats, images, cameras, is_hand, mono_only), self.config.depth_min,
            self.config.depth_max,
        )
        depth = pred if depths is None else depths
        g, recon = self.gaussians(jax.lax.stop_gradient(depth) if depths is not None else depth,
                                  feats, images, cameras)
        return g, {"depth": pred, "recon": recon}

    def init_all(self, images, cameras):
        """Touch every submodule so `init` creates all parameters (stereo, both monos, refiner)."""
        feats = self.features(images)
        v = images.shape[0]
        self.depth_logits(feats, images, cameras, (False,) * v)
        self.depth_logits(feats[:1], images[:1], jax.tree.map(lambda a: a[:1], cameras), (False,))
        self.depth_logits(feats[:1], images[:1], jax.tree.map(lambda a: a[:1], cameras), (True,))
        depth = jnp.full(images.shape[:-1], 0.5 * (self.config.depth_min + self.config.depth_max))
        raw = self.regressor(depth, feats, images)
        g = jax.vmap(pixel_gaussians)(raw, depth, images, cameras)
        g = jax.tree.map(lambda a: a.reshape(-1, a.shape[-1]), g)
        self.refiner(g)


def nearest_other_view(cameras: Camera) -> jax.Array:
    """(V,) index of each camera's nearest other camera: centre distance plus viewing-angle term.

    The angle term (1 - cos of the optical axes, in metres via the mean centre distance) breaks
    ties between equidistant cameras in favour of similar viewing directions.
    """
    pos = cameras.position
    axis = cameras.world_to_cam[:, 2, :3]  # optical axis (camera z) in world coordinates
    dist = jnp.linalg.norm(pos[:, None] - pos[None], axis=-1)
    angle = 1.0 - axis @ axis.T
    cost = dist + jnp.mean(dist) * angle
    cost = jnp.where(jnp.eye(pos.shape[0], dtype=bool), jnp.inf, cost)
    return jnp.argmin(cost, axis=1)


def grid_divides(views: int, height: int, width: int, n: int) -> bool:
    """Whether the n kept Gaussians form gaussian_grid's (V, H, W / s) pixel grid."""
    total = views * height * width
    return total % n == 0 and width % (total // n) == 0


def window_fits(views: int, height: int, width: int, n: int, half_window: tuple[int, int]) -> bool:
    """Whether "auto" can take the pixel-window KNN: the kept Gaussians form a grid (grid_divides)
    with room for a (2 * rows + 1, 2 * cols + 1) window; small images (16 px) have none."""
    if not grid_divides(views, height, width, n):
        return False
    (_, rows, cols), _ = gaussian_grid(views, height, width, n)
    return rows >= 2 * half_window[0] + 1 and cols >= 2 * half_window[1] + 1


def gaussian_grid(views: int, height: int, width: int, n: int) -> tuple[tuple[int, int, int], int]:
    """((views, rows, cols), pixels per grid column) of the n Gaussians `gaussians` keeps.

    With n = V*H*W / s and s dividing W, stratified_indices keeps one Gaussian per run of s
    pixels of an image row, so the kept ones, in order, form a (V, H, W / s) grid.
    """
    total = views * height * width
    stride = total // n
    if not grid_divides(views, height, width, n):
        raise ValueError(f"knn_method='pixel_window' needs every image row to keep the same number of "
                         f"Gaussians: V*H*W / num_gaussians = {total}/{n} must be an integer dividing W={width}")
    return (views, height, width // stride), stride


@functools.lru_cache(maxsize=64)
def stratified_indices(total: int, n: int) -> np.ndarray:
    """n of range(total): one random index in each of n equal strata (fixed seed).

    Strata are contiguous runs of the row-major pixel order, so the kept Gaussians are spread
    evenly over every view and every row (jittered sampling), yet the choice is a constant.
    """
    edges = np.floor(np.arange(n + 1) * (total / n)).astype(np.int64)
    rng = np.random.default_rng(0)
    return edges[:-1] + (rng.random(n) * (edges[1:] - edges[:-1])).astype(np.int64)


def _as_float_images(images: jax.Array) -> jax.Array:
    if images.dtype == jnp.uint8:
        return images.astype(jnp.float32) / 255.0
    return images


def _check(images, cameras: Camera, config: GaussianEncoderConfig, is_hand):
    if images.ndim != 4 or images.shape[-1] != 3:
        raise ValueError(f"images must be (V, H, W, 3), got shape {images.shape}")
    v, h, w, _ = images.shape
    if (h, w) != (cameras.height, cameras.width):
        raise ValueError(f"images are {h}x{w} but cameras are {cameras.height}x{cameras.width}")
    if h % 16 or w % 16:
        raise ValueError(f"image size must be divisible by 16, got {h}x{w}")
    if cameras.K.shape != (v, 3, 3):
        raise ValueError(f"cameras must carry one K per view, shape ({v}, 3, 3); got {cameras.K.shape}")
    is_hand = (False,) * v if is_hand is None else tuple(bool(b) for b in is_hand)
    if len(is_hand) != v:
        raise ValueError(f"is_hand has {len(is_hand)} entries for {v} views")
    total = v * h * w
    if config.num_gaussians is not None and config.num_gaussians > total:
        raise ValueError(f"num_gaussians={config.num_gaussians} exceeds the {total} pixels given")
    return is_hand


def encode_with_aux(
    params: EncoderParams, images: jax.Array, cameras: Camera,
    is_hand: Sequence[bool] | None = None, depths: jax.Array | None = None,
) -> tuple[Gaussians, dict]:
    """`encode` plus {"depth": (V, H, W) predicted depth, "recon": L_recon}."""
    is_hand = _check(images, cameras, params.config, is_hand)
    net = GaussianEncoderNet(params.config)
    return net.apply(params.variables, _as_float_images(images), cameras, is_hand, depths)


def encode(
    params: EncoderParams, images: jax.Array, cameras: Camera,
    is_hand: Sequence[bool] | None = None, depths: jax.Array | None = None,
) -> Gaussians:
    """One observation -> its Gaussians (num_gaussians of them, or V*H*W if None).

    images: (V, H, W, 3), uint8 or float in [0, 1]. cameras: a `Camera` with leading axis V.
    is_hand: static per-view flags (hand cameras use the hand depth net); default all global.
    depths: optional (V, H, W) real depth replacing the prediction (Table IV "real depth").
    """
    return encode_with_aux(params, images, cameras, is_hand, depths)[0]


def _dummy_inputs(config: GaussianEncoderConfig):
    from gsrl_jax.camera import intrinsics_from_fovy, look_at

    h, w = config.height, config.width
    k = intrinsics_from_fovy(45.0, h, w)
    cams = Camera(
        K=jnp.stack([k, k]),
        world_to_cam=jnp.stack([look_at(jnp.array([1.0, 0.0, 1.0]), jnp.zeros(3)),
                                look_at(jnp.array([1.0, 0.3, 1.0]), jnp.zeros(3))]),
        height=h, width=w,
    )
    return jnp.zeros((2, h, w, 3)), cams


def variables_shape(config: GaussianEncoderConfig):
    """The parameter tree's shapes and dtypes (no compute): a restore template."""
    images, cams = _dummy_inputs(config)
    net = GaussianEncoderNet(config)
    return jax.eval_shape(
        lambda: net.init(jax.random.key(0, impl="rbg"), images, cams, method=GaussianEncoderNet.init_all)
    )


def init_params(key: jax.Array, config: GaussianEncoderConfig = GaussianEncoderConfig()) -> EncoderParams:
    """Fresh parameters for every submodule, shapes from `config.height` x `config.width`."""
    images, cams = _dummy_inputs(config)
    # Threefry-keyed init compiles ~10x slower on the CPU than XLA's RngBitGenerator ("rbg"),
    # so the user's key only seeds an rbg key for the initialisers.
    seed = int(jax.random.randint(key, (), 0, 2**31 - 1))
    init = jax.jit(functools.partial(GaussianEncoderNet(config).init, method=GaussianEncoderNet.init_all))
    variables = init(jax.random.key(seed, impl="rbg"), images, cams)
    return EncoderParams(variables=variables, config=config)


def subsample(gaussians: Gaussians, n: int, key: jax.Array) -> Gaussians:
    """Exactly n Gaussians drawn uniformly (without replacement while n <= N, then repeating).

    Works on (..., N, d) fields; the same indices are used along every leading axis, so vmap it
    with split keys for independent draws per observation.
    """
    total = gaussians.num
    if n <= 0:
        raise ValueError(f"n must be positive, got {n}")
    k1, k2 = jax.random.split(key)
    idx = jax.random.permutation(k1, total)[: min(n, total)]
    if n > total:
        idx = jnp.concatenate([idx, jax.random.randint(k2, (n - total,), 0, total)])
    return jax.tree.map(lambda a: jnp.take(a, idx, axis=-2), gaussians)


class GaussianEncoder:
    """Convenience holder: `GaussianEncoder(config).init(key)`, `.encode(params, images, cameras)`."""

    def __init__(self, config: GaussianEncoderConfig = GaussianEncoderConfig()):
        self.config = config

    def init(self, key: jax.Array) -> EncoderParams:
        return init_params(key, self.config)

    encode = staticmethod(encode)
    subsample = staticmethod(subsample)
