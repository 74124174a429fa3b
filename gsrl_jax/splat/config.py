"""Rasterizer settings. Defaults follow gsplat (nerfstudio-project/gsplat, `rasterization`)
and the Inria reference rasterizer (graphdeco-inria/diff-gaussian-rasterization)."""

from __future__ import annotations

import dataclasses

COMPOSITORS = ("cumsum", "scan", "custom_vjp", "chunked")
SELECTIONS = ("sort", "top_k")
KERNELS = ("auto", "xla", "pallas")


@dataclasses.dataclass(frozen=True)
class RasterConfig:
    # 16x16 pixel tiles: gsplat `tile_size=16`, Inria BLOCK_X = BLOCK_Y = 16.
    tile_size: int = 16
    # Per-tile capacity: the K nearest overlapping Gaussians are kept (static shapes);
    # tiles with more report as overflowed in `RenderOutput.num_overflow_tiles`. 1024 keeps
    # surface scenes of 8k-16k Gaussians at 128x128 mostly unclipped; the chunked compositor's
    # memory does not grow with it, its work grows with the slots actually filled.
    capacity: int = 1024
    # Near plane: gsplat `near_plane=0.01` (Inria culls at z <= 0.2).
    near: float = 0.01
    # Far plane: gsplat `far_plane=1e10`.
    far: float = 1e10
    # Low-pass dilation of the 2D covariance diagonal: gsplat `eps2d=0.3`, Inria `+ 0.3f`.
    eps2d: float = 0.3
    # Anti-aliased splats (Mip-Splatting's 2D filter; gsplat `rasterize_mode="antialiased"`):
    # each opacity is scaled by sqrt(det S / det(S + eps2d I)), S the projected covariance, so
    # the dilation widens a splat without adding energy (sum of alpha over the image). Off
    # keeps the Inria / gsplat "classic" rasterization.
    antialiased: bool = False
    # alpha = min(max_alpha, o * exp(-sigma)): Inria and gsplat clamp at 0.99.
    max_alpha: float = 0.99
    # Contributions with alpha < 1/255 are skipped (gsplat ALPHA_THRESHOLD, Inria `1.0f / 255.0f`).
    alpha_threshold: float = 1.0 / 255.0
    # Compositing stops before transmittance would fall below 1e-4 (Inria and gsplat `0.0001f`).
    min_transmittance: float = 1e-4
    # Screen extent cap in standard deviations: gsplat's opacity-aware radius
    # min(3.33, sqrt(2 ln(o / ALPHA_THRESHOLD))); Inria uses a flat 3 sigma.
    max_extent_sigmas: float = 3.33
    # Jacobian clamp: x/z, y/z limited to 1.3 tan(fov/2) (Inria `limx = 1.3f * tan_fovx`,
    # gsplat `persp_proj` with its 0.3 tan(fov/2) margin around the image).
    fov_clamp: float = 1.3
    # (1 - alpha) floored here wherever a backward pass divides by it (gsplat / Inria use 1e-6
    # style guards in their backward kernels).
    min_one_minus_alpha: float = 1e-6
    # Compositing implementation: "cumsum" (vectorised log-space cumulative sum, autodiff),
    # "scan" (front-to-back lax.scan over the K slots, autodiff), or "custom_vjp"
    # (analytic back-to-front backward that recomputes alphas instead of storing them), or
    # "chunked" (the custom_vjp math over chunks of `chunk` slots with an early exit; the
    # default: same numbers, memory O(pixels x chunk), work bounded by the scene not K).
    compositor: str = "chunked"
    chunk: int = 32
    # Per-tile selection of the K nearest: "sort" (one global depth argsort, then the first K
    # hits per tile) or "top_k" (`lax.top_k` per tile). Same result; speed differs by backend.
    selection: str = "sort"
    # Compositing kernel: "xla" (the `compositor` above, written in jax.numpy), "pallas"
    # (`pallas_composite.py`: one fused program per tile, forward and backward; `compositor`
    # and `chunk` do not apply), or "auto": the fastest correct kernel measured for the backend.
    # That is "xla" everywhere until the Pallas kernels have been compiled and timed beside it
    # on a GPU (benchmarks/splat_kernel_check.py, benchmarks/splat.py); the XLA path stays the
    # reference. Pallas has no native CPU lowering: "pallas" off the GPU needs `pallas_interpret`.
    kernel: str = "auto"
    # Run the Pallas kernels in interpret mode (any backend, float64 included; slow). Tests use
    # it to check the kernels on the CPU.
    pallas_interpret: bool = False
    # Triton warps per tile program (gsplat runs one thread per pixel of a 16x16 tile, 8 warps).
    pallas_num_warps: int = 4

    def __post_init__(self):
        if self.compositor not in COMPOSITORS:
            raise ValueError(f"compositor={self.compositor!r}; expected one of {COMPOSITORS}")
        if self.selection not in SELECTIONS:
            raise ValueError(f"selection={self.selection!r}; expected one of {SELECTIONS}")
        if self.kernel not in KERNELS:
            raise ValueError(f"kernel={self.kernel!r}; expected one of {KERNELS}")
        if self.pallas_num_warps < 1 or self.pallas_num_warps & (self.pallas_num_warps - 1):
            raise ValueError(f"pallas_num_warps={self.pallas_num_warps}; expected a power of 2")
        if self.tile_size < 1 or self.capacity < 1 or self.chunk < 1:
            raise ValueError(
                f"tile_size={self.tile_size}, capacity={self.capacity}, chunk={self.chunk}; "
                "all must be >= 1"
            )
        if not 0.0 < self.near < self.far:
            raise ValueError(f"near={self.near}, far={self.far}; expected 0 < near < far")
