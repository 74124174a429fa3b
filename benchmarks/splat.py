"""Benchmark gsrl_jax.splat (every compositor) against gsplat on the same scenes and cameras.

For each (B scenes, N Gaussians, HxW) it times the forward and forward+backward passes
(median over --repeats after --warmup runs), records memory (XLA's compiled estimate and the
device's peak), the time ratio ours/gsplat and the max abs image difference against gsplat.

    python benchmarks/splat.py --quick --out /tmp/splat_quick.json          # CPU smoke test
    python benchmarks/splat.py --out results/bench_splat.json               # GPU, full grid
    python benchmarks/splat.py --quick --no-gsplat --variants "" \
        "kernel=pallas,pallas_interpret=true"                 # CPU smoke test of the kernels

Variants are RasterConfig fields: `kernel=pallas` / `kernel=xla` pick the compositing kernel
(the default "auto" is xla until the kernels are timed on a GPU), `pallas_num_warps=8` the Triton
warps per tile.

gsplat (PyPI `gsplat`, CUDA via torch; it JIT-compiles its kernels on first use) is imported
lazily; without it (or without CUDA) the gsplat columns are skipped with a message.
Results are rewritten after every configuration, so a timed-out run keeps what it finished.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import statistics
import time

REPO = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..")
# Leave GPU memory to torch/gsplat too, and make peak_bytes_in_use mean what we allocate.
os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")
# gsplat JIT-builds its CUDA extension into torch's extension dir: keep it in the repo's
# ignored cache/ so a second call on the same (warm) machine reuses the build.
os.environ.setdefault("TORCH_EXTENSIONS_DIR", os.path.join(REPO, "cache", "torch_extensions"))

import gsrl_jax  # noqa: E402,F401  (sets XLA flags before jax starts a backend)
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from gsrl_jax.camera import intrinsics_from_fovy, look_at  # noqa: E402
from gsrl_jax.splat import RasterConfig, render  # noqa: E402
from gsrl_jax.splat.composite import resolve_kernel  # noqa: E402
from gsrl_jax.splat.project import project_gaussians  # noqa: E402
from gsrl_jax.splat.tiles import bin_gaussians, tile_grid  # noqa: E402
from gsrl_jax.types import Camera, Gaussians  # noqa: E402
from harness import write_results  # noqa: E402

BACKGROUND = np.array([0.1, 0.2, 0.3], np.float32)


# ------------------------------------------------------------------ scenes


def _surface_frames(normals: np.ndarray) -> np.ndarray:
    """Quaternions (w, x, y, z) rotating +z onto each unit normal."""
    z = np.array([0.0, 0.0, 1.0])
    axis = np.cross(z, normals)
    s = np.linalg.norm(axis, axis=-1, keepdims=True)
    c = normals @ z
    half = np.arctan2(s[:, 0], c) / 2
    axis = np.where(s > 1e-9, axis / np.maximum(s, 1e-9), np.array([1.0, 0.0, 0.0]))
    return np.concatenate([np.cos(half)[:, None], np.sin(half)[:, None] * axis], axis=-1)


def make_batch(b: int, n: int, size: int, seed: int = 0, scene: str = "surfaces"):
    """B scenes of N Gaussians, each seen by its own camera on a 3.5 m sphere (60 deg fovy).

    "surfaces" (default, like an image encoder's output): flat Gaussians on a 0.8 m sphere
    (half of them, front and occluded back) and on a 4x4 m ground plane, spaced so that they
    tile the surfaces, opacity 0.5-1. "cloud": a volume of small Gaussians filling a 2 m cube
    (hundreds to thousands per tile; stresses the capacity).
    """
    rng = np.random.default_rng(seed)
    means, normals, spacing = [], [], []
    for _ in range(b):
        if scene == "cloud":
            means.append(rng.uniform(-1.0, 1.0, size=(n, 3)))
            normals.append(rng.normal(size=(n, 3)))
            spacing.append(np.full(n, 3.5 / (0.87 * size) * 2.0))
            continue
        n_sphere = n // 2
        d = rng.normal(size=(n_sphere, 3))
        d /= np.linalg.norm(d, axis=-1, keepdims=True)
        plane = np.concatenate(
            [rng.uniform(-2.0, 2.0, size=(n - n_sphere, 2)), np.full((n - n_sphere, 1), -0.8)], -1
        )
        means.append(np.concatenate([0.8 * d, plane]))
        normals.append(np.concatenate([d, np.tile([0.0, 0.0, 1.0], (n - n_sphere, 1))]))
        spacing.append(np.concatenate([
            np.full(n_sphere, np.sqrt(4 * np.pi * 0.64 / n_sphere)),
            np.full(n - n_sphere, np.sqrt(16.0 / (n - n_sphere))),
        ]))
    means, spacing = np.stack(means), np.stack(spacing)
    normals = np.stack(normals)
    normals /= np.linalg.norm(normals, axis=-1, keepdims=True)
    quats = np.stack([_surface_frames(nrm) for nrm in normals])
    jitter = np.exp(rng.normal(size=(b, n, 3)) * 0.2)
    flat = np.array([0.7, 0.7, 0.05]) if scene == "surfaces" else np.ones(3)
    scales = spacing[..., None] * flat * jitter
    colors = rng.uniform(size=(b, n, 3))
    lo = 0.5 if scene == "surfaces" else 0.1
    opacities = rng.uniform(lo, 1.0, size=(b, n, 1))
    k = np.asarray(intrinsics_from_fovy(60.0, size, size), np.float64)
    w2c = []
    for _ in range(b):
        d = rng.normal(size=3)
        d[2] = abs(d[2]) + 0.3
        d /= np.linalg.norm(d)
        w2c.append(np.asarray(look_at(jnp.asarray(3.5 * d), jnp.zeros(3)), np.float64))
    f32 = lambda x: np.asarray(x, np.float32)  # noqa: E731
    return dict(
        means=f32(means), quats=f32(quats), scales=f32(scales), colors=f32(colors),
        opacities=f32(opacities), K=f32(np.broadcast_to(k, (b, 3, 3))), world_to_cam=f32(w2c),
    )


# ------------------------------------------------------------------ timing helpers


def _median_ms(fn, warmup: int, repeats: int) -> float:
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append((time.perf_counter() - t0) * 1e3)
    return statistics.median(times)


def _jax_peak_bytes() -> int | None:
    try:
        stats = jax.devices()[0].memory_stats() or {}
    except Exception:  # CPU backends may not implement it
        return None
    return stats.get("peak_bytes_in_use")


def _compiled_bytes(compiled) -> int | None:
    try:
        m = compiled.memory_analysis()
        return int(m.temp_size_in_bytes + m.argument_size_in_bytes + m.output_size_in_bytes)
    except Exception:
        return None


# ------------------------------------------------------------------ ours


def bench_ours(batch, size: int, cfg: RasterConfig, warmup: int, repeats: int):
    g = Gaussians(*(jnp.asarray(batch[k]) for k in ("means", "quats", "scales", "colors",
                                                    "opacities")))
    cam = Camera(K=jnp.asarray(batch["K"]), world_to_cam=jnp.asarray(batch["world_to_cam"]),
                 height=size, width=size)
    bg = jnp.asarray(BACKGROUND)
    batched = jax.vmap(lambda g, c: render(g, c, bg, cfg))

    def loss(g, w2c):
        out = batched(g, dataclasses.replace(cam, world_to_cam=w2c))
        return jnp.sum(out.rgb) + jnp.sum(out.depth) + jnp.sum(out.alpha), out

    def bins_only(g, c):  # stages 1-2 (projection + tile binning), to split the forward time
        proj = project_gaussians(g, c, cfg)
        return bin_gaussians(proj, size, size, cfg.tile_size, cfg.capacity, cfg.selection)

    stage12 = jax.jit(jax.vmap(bins_only)).lower(g, cam).compile()
    fwd = jax.jit(batched).lower(g, cam).compile()
    fwd_bwd = jax.jit(jax.value_and_grad(loss, argnums=(0, 1), has_aux=True))
    fwd_bwd = fwd_bwd.lower(g, cam.world_to_cam).compile()
    out = jax.block_until_ready(fwd(g, cam))
    res = {
        "kernel": resolve_kernel(cfg),
        "fwd_ms": _median_ms(lambda: jax.block_until_ready(fwd(g, cam)), warmup, repeats),
        "fwd_bwd_ms": _median_ms(
            lambda: jax.block_until_ready(fwd_bwd(g, cam.world_to_cam)), warmup, repeats
        ),
        "project_and_bin_ms": _median_ms(
            lambda: jax.block_until_ready(stage12(g, cam)), warmup, repeats
        ),
        "fwd_compiled_bytes": _compiled_bytes(fwd),
        "fwd_bwd_compiled_bytes": _compiled_bytes(fwd_bwd),
        "device_peak_bytes_so_far": _jax_peak_bytes(),
        "num_overflow_tiles_mean": float(jnp.mean(out.num_overflow_tiles)),
        "num_tiles": int(np.prod(tile_grid(size, size, cfg.tile_size))),
    }
    return res, np.asarray(out.rgb), np.asarray(out.alpha)


def render_batch(batch, size: int, cfg: RasterConfig) -> np.ndarray:
    g = Gaussians(*(jnp.asarray(batch[k]) for k in ("means", "quats", "scales", "colors",
                                                    "opacities")))
    cam = Camera(K=jnp.asarray(batch["K"]), world_to_cam=jnp.asarray(batch["world_to_cam"]),
                 height=size, width=size)
    out = jax.jit(jax.vmap(lambda g, c: render(g, c, jnp.asarray(BACKGROUND), cfg)))(g, cam)
    return np.asarray(out.rgb)


# ------------------------------------------------------------------ gsplat


def load_gsplat():
    try:
        import torch  # noqa: F401
    except ImportError as e:
        return None, f"torch not importable ({e})"
    import torch

    if not torch.cuda.is_available():
        return None, "torch has no CUDA device"
    # Build gsplat's kernels for this card only (a full arch list takes several times longer).
    os.environ.setdefault("TORCH_CUDA_ARCH_LIST", "%d.%d" % torch.cuda.get_device_capability())
    try:
        import gsplat
    except ImportError as e:
        return None, f"gsplat not importable ({e}); pip install gsplat"
    return gsplat, f"gsplat {getattr(gsplat, '__version__', '?')}, torch {torch.__version__}"


def bench_gsplat(gsplat, batch, size: int, cfg: RasterConfig, warmup: int, repeats: int):
    import torch

    dev = torch.device("cuda")
    t = {k: torch.tensor(v, device=dev) for k, v in batch.items()}
    b = t["means"].shape[0]
    bg = torch.tensor(BACKGROUND, device=dev)
    kwargs = dict(
        width=size, height=size, near_plane=cfg.near, far_plane=cfg.far, eps2d=cfg.eps2d,
        tile_size=cfg.tile_size, render_mode="RGB+ED", rasterize_mode="classic", packed=False,
    )

    def raster_batched(means, quats, scales, opac, colors, w2c):
        # gsplat >= 1.5: leading batch dims on the Gaussians, cameras (..., C, 4, 4).
        img, alpha, _ = gsplat.rasterization(
            means, quats, scales, opac[..., 0], colors, w2c[:, None], t["K"][:, None], **kwargs
        )
        return img[:, 0], alpha[:, 0]

    def raster_loop(means, quats, scales, opac, colors, w2c):
        outs = [
            gsplat.rasterization(
                means[i], quats[i], scales[i], opac[i, :, 0], colors[i], w2c[i : i + 1],
                t["K"][i : i + 1], **kwargs,
            )
            for i in range(b)
        ]
        return torch.cat([o[0] for o in outs]), torch.cat([o[1] for o in outs])

    args = [t[k] for k in ("means", "quats", "scales", "opacities", "colors", "world_to_cam")]
    mode = "batched"
    try:
        raster_batched(*args)
        raster = raster_batched
    except Exception as e:  # older gsplat: one scene per call
        mode = f"loop ({type(e).__name__})"
        raster = raster_loop

    def fwd():
        with torch.no_grad():
            raster(*args)
        torch.cuda.synchronize()

    leaves = [a.clone().requires_grad_(True) for a in args]

    def fwd_bwd():
        img, alpha = raster(*leaves)
        (img[..., :3].sum() + img[..., 3].sum() + alpha.sum()).backward()
        torch.cuda.synchronize()

    torch.cuda.synchronize()
    torch.cuda.reset_peak_memory_stats()
    fwd_ms = _median_ms(fwd, warmup, repeats)
    fwd_peak = torch.cuda.max_memory_allocated()
    torch.cuda.reset_peak_memory_stats()
    fwd_bwd_ms = _median_ms(fwd_bwd, warmup, repeats)
    bwd_peak = torch.cuda.max_memory_allocated()
    with torch.no_grad():
        img, alpha = raster(*args)
        rgb = img[..., :3] + (1.0 - alpha) * bg  # same background compositing as ours
    res = {"mode": mode, "fwd_ms": fwd_ms, "fwd_bwd_ms": fwd_bwd_ms,
           "fwd_peak_bytes": int(fwd_peak), "fwd_bwd_peak_bytes": int(bwd_peak)}
    return res, rgb.cpu().numpy(), alpha[..., 0].cpu().numpy()


# ------------------------------------------------------------------ driver

# The default first (it alone runs off the headline configuration; kernel "auto" is the Pallas
# kernels on the GPU, the XLA chunked compositor elsewhere), then the XLA default, the Pallas
# kernels with one warp per 32 pixels (gsplat's thread per pixel), and what the XLA path trades:
# chunk size, a smaller capacity (faster, but tiles overflow in these scenes), and the other
# compositors (at capacity 256: their memory grows with capacity).
HEADLINE_VARIANTS = (
    "",
    "kernel=pallas",
    "kernel=pallas,pallas_num_warps=8",
    "kernel=xla,chunk=64",
    "kernel=xla,capacity=256",
    "kernel=xla,compositor=custom_vjp,capacity=256",
    "kernel=xla,compositor=cumsum,capacity=256",
    "kernel=xla,compositor=scan,capacity=256",
)


def parse_variant(spec: str) -> RasterConfig:
    kwargs = {}
    for item in filter(None, spec.split(",")):
        key, _, value = item.partition("=")
        field = RasterConfig.__dataclass_fields__.get(key)
        if field is None:
            raise SystemExit(f"unknown RasterConfig field {key!r} in variant {spec!r}")
        default = getattr(RasterConfig(), key)
        if isinstance(default, bool):  # bool("False") is True
            if value.lower() not in ("true", "false", "1", "0"):
                raise SystemExit(f"variant {spec!r}: {key} must be true or false, got {value!r}")
            kwargs[key] = value.lower() in ("true", "1")
        else:
            kwargs[key] = type(default)(value)
    return RasterConfig(**kwargs)



def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="tiny sizes (CPU smoke test)")
    p.add_argument("--out", default=None, help="write results JSON here")
    p.add_argument("--batch", type=int, nargs="*", default=None)
    p.add_argument("--num", type=int, nargs="*", default=None, help="Gaussians per scene")
    p.add_argument("--size", type=int, nargs="*", default=None, help="square image sizes")
    p.add_argument("--variants", nargs="*", default=list(HEADLINE_VARIANTS),
                   help="RasterConfig variants as 'field=value,field=value' ('' = defaults); "
                        "all run at the headline configuration, only the first elsewhere")
    p.add_argument("--headline", default="64,8192,128",
                   help="B,N,size where every variant runs (empty string: everywhere)")
    p.add_argument("--warmup", type=int, default=None)
    p.add_argument("--repeats", type=int, default=None)
    p.add_argument("--scene", choices=["surfaces", "cloud"], default="surfaces")
    p.add_argument("--no-gsplat", action="store_true")
    p.add_argument("--gsplat-build-only", action="store_true",
                   help="only import gsplat (JIT-building its CUDA code) and render once")
    p.add_argument("--time-budget-s", type=float, default=540.0,
                   help="stop starting new configurations after this many seconds")
    a = p.parse_args(argv)

    if a.quick:
        batches, nums, sizes = a.batch or [1, 2], a.num or [128], a.size or [32]
        warmup, repeats = a.warmup or 1, a.repeats or 3
        all_at = (2, 128, 32)
        a.variants = [v for v in a.variants if "scan" not in v]  # slow to compile on CPU
    else:
        batches, nums, sizes = a.batch or [1, 16, 64], a.num or [2048, 8192, 16384], a.size or [
            84, 128]
        warmup, repeats = a.warmup or 3, a.repeats or 20
        all_at = tuple(int(x) for x in a.headline.split(",")) if a.headline else None
    variants = {v or "default": parse_variant(v) for v in a.variants}

    gsplat, gsplat_msg = (None, "disabled by --no-gsplat") if a.no_gsplat else load_gsplat()
    if gsplat is None:
        print(f"[splat bench] gsplat skipped: {gsplat_msg}", flush=True)
    if a.gsplat_build_only:
        if gsplat is not None:
            t0 = time.perf_counter()
            bench_gsplat(gsplat, make_batch(1, 64, 32), 32, RasterConfig(), 0, 1)
            print(f"[splat bench] {gsplat_msg} ready in {time.perf_counter() - t0:.1f} s")
        return None
    dev = jax.devices()[0]
    report = {
        "device": f"{dev.platform}: {getattr(dev, 'device_kind', '?')}",
        "jax": jax.__version__,
        "python": platform.python_version(),
        "gsplat": gsplat_msg,
        "scene": a.scene,
        "warmup": warmup,
        "repeats": repeats,
        "variants": {k: dataclasses.asdict(v) for k, v in variants.items()},
        "results": [],
    }
    t_start = time.perf_counter()

    def save():
        if a.out:
            os.makedirs(os.path.dirname(os.path.abspath(a.out)), exist_ok=True)
            write_results(a.out, report, indent=1)

    grid = [(b, n, size) for size in sizes for n in nums for b in batches]
    if all_at in grid:  # the headline configuration first, in case the time budget runs out
        grid.remove(all_at)
        grid.insert(0, all_at)
    for b, n, size in grid:
        if time.perf_counter() - t_start > a.time_budget_s:
            print(f"[splat bench] time budget reached; skipping B={b} N={n} {size}px")
            report.setdefault("skipped", []).append([b, n, size])
            continue
        batch = make_batch(b, n, size, scene=a.scene)
        names = list(variants) if (all_at is None or (b, n, size) == all_at) else (
            list(variants)[:1])
        row = {"B": b, "N": n, "H": size, "W": size, "ours": {}}
        ref = None
        for comp in names:
            cfg = variants[comp]
            try:
                res, rgb, alpha = bench_ours(batch, size, cfg, warmup, repeats)
            except Exception as e:  # e.g. out of memory: record and go on
                res, rgb = {"error": f"{type(e).__name__}: {str(e)[:300]}"}, None
            if rgb is not None and ref is None:
                ref = (rgb, alpha)
            row["ours"][comp] = res
            print(f"[splat bench] B={b} N={n} {size}px ours/{comp}: {res}", flush=True)
        if gsplat is not None:
            try:
                first = variants[names[0]]
                gres, grgb, galpha = bench_gsplat(gsplat, batch, size, first, warmup, repeats)
                if ref is not None:
                    gres["max_abs_rgb_diff"] = float(np.max(np.abs(ref[0] - grgb)))
                    gres["mean_abs_rgb_diff"] = float(np.mean(np.abs(ref[0] - grgb)))
                    gres["max_abs_alpha_diff"] = float(np.max(np.abs(ref[1] - galpha)))
                # gsplat clamps alpha at 0.999 (Inria: 0.99); compare that way too.
                rgb999 = render_batch(batch, size, dataclasses.replace(first, max_alpha=0.999))
                gres["max_abs_rgb_diff_alpha_clamp_0.999"] = float(
                    np.max(np.abs(rgb999 - grgb)))
                for comp, res in row["ours"].items():
                    if "fwd_ms" in res:
                        res["ratio_fwd"] = res["fwd_ms"] / gres["fwd_ms"]
                        res["ratio_fwd_bwd"] = res["fwd_bwd_ms"] / gres["fwd_bwd_ms"]
            except Exception as e:
                gres = {"error": f"{type(e).__name__}: {str(e)[:300]}"}
            row["gsplat"] = gres
            print(f"[splat bench] B={b} N={n} {size}px gsplat: {gres}", flush=True)
        report["results"].append(row)
        save()
    report["total_s"] = time.perf_counter() - t_start
    save()
    print(json.dumps(report["results"][-1], indent=1))
    return report


if __name__ == "__main__":
    main()
