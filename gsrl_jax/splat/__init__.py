"""Differentiable 3D Gaussian splatting rasterizer in pure JAX (tiles + fixed capacity).

    from gsrl_jax.splat import render, RasterConfig, RenderOutput
    out = render(gaussians, camera, background)          # one scene, one camera
    batch = jax.vmap(render, in_axes=(0, 0, None))(...)  # scenes x cameras, any nesting

Pipeline (gsplat's split; each stage is its own module):
  project.py    3D -> screen: EWA covariance, clamped Jacobian, +0.3 dilation (energy-preserving
                with `antialiased=True`), culling flags.
  tiles.py      each 16x16 tile keeps its `capacity` nearest overlapping Gaussians (static
                shapes); tiles with more report in `RenderOutput.num_overflow_tiles`.
  composite.py  front-to-back alpha compositing with the Inria/gsplat thresholds.
  pallas_composite.py  the same compositing as fused per-tile Pallas kernels (forward and
                back-to-front backward); `RasterConfig.kernel` "auto" uses them on the GPU.

Outputs (`RenderOutput`): rgb (H, W, 3) over the background; depth (H, W) the expected depth
along the optical axis normalised by alpha (gsplat "ED"; 0 where nothing is drawn);
depth_raw (H, W) the accumulated sum_k w_k z_k (gsplat "D"); alpha (H, W); and
num_overflow_tiles (). Everything is differentiable w.r.t. every Gaussian field,
`camera.world_to_cam` and the background; non-finite inputs give finite outputs and gradients.

Memory is bounded by tiles x pixels x `chunk` in the default "chunked" compositor, never
N x pixels. If a scene overflows the capacity (pixel-aligned Gaussians of an encoder often do
at 16x16 tiles), either raise `capacity` (the chunked loop stops early only once every pixel
of the batch is saturated, so expect work to grow with the filled slots) or use
`tile_size=8`: fewer candidates per tile for the same pixels x capacity work (binning costs
tiles x N).
"""

from gsrl_jax.splat.config import RasterConfig
from gsrl_jax.splat.render import RenderOutput, render

__all__ = ["RasterConfig", "RenderOutput", "render"]
