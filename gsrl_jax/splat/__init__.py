"""Differentiable 3D Gaussian splatting rasterizer in pure JAX (tiles + fixed capacity)."""

from gsrl_jax.splat.config import RasterConfig
from gsrl_jax.splat.render import RenderOutput, render

__all__ = ["RasterConfig", "RenderOutput", "render"]
