"""The Pallas compositing kernels against the XLA path on this machine's GPU, on the benchmark's
scenes: max / median abs differences of rgb, depth, alpha and depth_raw, and of the gradients
of every Gaussian field and world_to_cam (with whether they are finite), plus compile times.

    python benchmarks/splat_kernel_check.py      # GPU (kernel="pallas" compiles through Triton)
    python benchmarks/splat_kernel_check.py --quick   # CPU smoke run, kernels interpreted

The CPU tests (tests/test_splat_pallas.py) check the same kernels in interpret mode; this is the
check that Triton's compiled code computes the same thing.
"""

from __future__ import annotations

import sys
import time

from splat import BACKGROUND, make_batch  # the sibling benchmark (its folder leads sys.path)

import jax
import jax.numpy as jnp

from gsrl_jax.splat import RasterConfig, render
from gsrl_jax.splat.composite import resolve_kernel
from gsrl_jax.types import Camera, Gaussians

FIELDS = ("means", "quats", "scales", "colors", "opacities")


def value_and_grad(batch, size, cfg):
    g = Gaussians(*(jnp.asarray(batch[k]) for k in FIELDS))
    cam = Camera(K=jnp.asarray(batch["K"]), world_to_cam=jnp.asarray(batch["world_to_cam"]),
                 height=size, width=size)
    bg = jnp.asarray(BACKGROUND)

    def loss(g, w2c):
        out = jax.vmap(lambda g, c: render(g, c, bg, cfg))(g, cam.replace(world_to_cam=w2c))
        return jnp.sum(out.rgb) + jnp.sum(out.depth) + jnp.sum(out.alpha), out

    t0 = time.perf_counter()
    fn = jax.jit(jax.value_and_grad(loss, argnums=(0, 1), has_aux=True))
    result = jax.block_until_ready(fn(g, cam.world_to_cam))
    print(f"  {cfg.kernel}: compile + first run {time.perf_counter() - t0:.1f} s", flush=True)
    return result


def main():
    quick = "--quick" in sys.argv[1:]
    print(jax.__version__, jax.devices(), "auto ->", resolve_kernel(RasterConfig()), flush=True)
    pallas = RasterConfig(kernel="pallas", pallas_interpret=jax.default_backend() != "gpu")
    for b, n, size in ((2, 256, 32),) if quick else ((4, 2048, 64), (8, 8192, 128)):
        print(f"B={b} N={n} {size}px", flush=True)
        batch = make_batch(b, n, size)
        (_, out), grads = value_and_grad(batch, size, pallas)
        (_, base), base_grads = value_and_grad(batch, size, RasterConfig(kernel="xla"))
        print("  overflow tiles", out.num_overflow_tiles.tolist(), base.num_overflow_tiles.tolist())
        for name in ("rgb", "depth", "alpha", "depth_raw"):
            d = jnp.abs(getattr(out, name) - getattr(base, name))
            print(f"  {name}: max {float(d.max()):.2e} median {float(jnp.median(d)):.2e}")
        names = list(FIELDS) + ["world_to_cam"]
        ours = jax.tree.leaves(grads[0]) + [grads[1]]
        theirs = jax.tree.leaves(base_grads[0]) + [base_grads[1]]
        for name, a, x in zip(names, ours, theirs):
            rel = float(jnp.linalg.norm(a - x) / jnp.maximum(jnp.linalg.norm(x), 1e-30))
            print(f"  grad {name}: finite {bool(jnp.all(jnp.isfinite(a)))}, max abs diff "
                  f"{float(jnp.max(jnp.abs(a - x))):.2e} of {float(jnp.max(jnp.abs(x))):.2e}, "
                  f"relative L2 {rel:.2e}", flush=True)


if __name__ == "__main__":
    main()
