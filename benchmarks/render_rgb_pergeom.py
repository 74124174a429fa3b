"""Where the port's RGB differs from robosuite's, geom by geom (issue 31).

    python benchmarks/render_rgb_pergeom.py --task lift --size 84 --states 4 --meshes proxies
    python benchmarks/render_rgb_pergeom.py --task lift --size 84 --states 4 --meshes triangles

robosuite's frames (`env.sim.render`, MuJoCo's OpenGL renderer as robosuite configures it) and
MuJoCo's segmentation of the same states (`mujoco.Renderer` on robosuite's model with robosuite's
`geomgroup[0] = 0`; each pixel's geom id) are rendered first, then the port's frames with
RenderConfig(shading="mujoco", meshes=--meshes). Per camera and geom: its share of the frame's
mean absolute difference (/255; the contributions sum to the frame's value), its share of the
mean squared error, its pixel share, the mean absolute difference inside its pixels, and the
port's mean brightness minus robosuite's there (bias). States as in render_rgb_fidelity.py
(env seed --seed, states seed --seed + 1), so the frame totals match its rows.
"""

from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("MUJOCO_GL", "egl")

import gsrl_jax  # noqa: E402,F401  (sets XLA flags before jax starts)
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from harness import write_results  # noqa: E402
from gsrl_jax.sim.build import make_robosuite_env  # noqa: E402
from gsrl_jax.sim.random_states import random_states  # noqa: E402
from gsrl_jax.sim.render import RENDERER, RenderConfig, build_render_scene, poses_from_mjdata, render_cameras  # noqa: E402
from gsrl_jax.sim.specs import TASK_SPECS  # noqa: E402


def per_geom(m, ours: np.ndarray, ref: np.ndarray, seg: np.ndarray, top: int) -> dict:
    """Frame totals and the `top` largest per-geom contributions; arrays (N, S, S[, 3])."""
    diff = ours.astype(np.float64) - ref.astype(np.float64)
    absd, sq = np.abs(diff).mean(-1), (diff**2).mean(-1)
    bright = ours.astype(np.float64).mean(-1) - ref.astype(np.float64).mean(-1)
    rows = []
    for g in np.unique(seg):
        mask = seg == g
        name = (mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, int(g)) or str(int(g))) if g >= 0 else "background"
        rows.append({"geom": name, "contribution": float(absd[mask].sum() / absd.size),
                     "sq_contribution": float(sq[mask].sum() / sq.size), "pixel_share": float(mask.mean()),
                     "mean_abs_inside": float(absd[mask].mean()), "bias": float(bright[mask].mean())})
    rows.sort(key=lambda r: -r["contribution"])
    return {"rgb_mean_abs": float(absd.mean()), "psnr": float(10 * np.log10(255.0**2 / max(sq.mean(), 1e-12))),
            "geoms": rows[:top]}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--task", default="lift")
    ap.add_argument("--size", type=int, default=84)
    ap.add_argument("--states", type=int, default=4)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--meshes", default="proxies", help="RenderConfig.meshes: proxies or triangles")
    ap.add_argument("--top", type=int, default=14)
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    cfg = RenderConfig(shading="mujoco", meshes=args.meshes)
    env = make_robosuite_env(args.task, seed=args.seed, has_offscreen_renderer=True)
    env.reset()
    m, d = env.sim.model._model, env.sim.data._data
    cams = TASK_SPECS[args.task].camera_names
    opt = mujoco.MjvOption()
    opt.geomgroup[0] = 0  # robosuite's visual groups (robosuite/environments/base.py)
    seg_renderer = mujoco.Renderer(m, args.size, args.size)
    seg_renderer.enable_segmentation_rendering()
    refs, segs, poses = {c: [] for c in cams}, {c: [] for c in cams}, []
    for q in random_states(m, d, args.states, seed=args.seed + 1):
        d.qpos[:] = q
        d.qvel[:] = 0
        mujoco.mj_forward(m, d)
        for c in cams:
            refs[c].append(env.sim.render(camera_name=c, width=args.size, height=args.size)[::-1].copy())
            seg_renderer.update_scene(d, camera=c, scene_option=opt)
            segs[c].append(seg_renderer.render()[..., 0].copy())  # (geom id, object type); rows top-first
        poses.append(poses_from_mjdata(d))
    scene = build_render_scene(m, shading="mujoco", meshes=args.meshes == "triangles")
    batch = jax.tree.map(lambda *a: jnp.stack(a), *poses)
    t0 = time.perf_counter()
    ours = np.asarray(jax.jit(jax.vmap(lambda p: render_cameras(scene, p, cams, args.size, args.size, cfg)[0]))(batch))
    print(f"port frames in {time.perf_counter() - t0:.1f} s", flush=True)
    rows = []
    for i, c in enumerate(cams):
        res = per_geom(m, ours[:, i], np.stack(refs[c]), np.stack(segs[c]), args.top)
        rows.append({"task": args.task, "camera": c, "size": args.size, "meshes": args.meshes,
                     "states": args.states, **res})
        print(f"== {args.task} {c} {args.size}px meshes={args.meshes}: {res['rgb_mean_abs']:.2f}/255, {res['psnr']:.2f} dB")
        for r in res["geoms"]:
            print(f"  {r['geom']:34s} contribution {r['contribution']:5.2f}  inside {r['mean_abs_inside']:6.2f}  "
                  f"share {100 * r['pixel_share']:5.1f}%  bias {r['bias']:+6.1f}")
    if args.out:
        meta = {"command": " ".join(["render_rgb_pergeom.py"] + (argv or [])), "renderer": RENDERER,
                "mujoco": mujoco.__version__, "jax": jax.__version__,
                "date_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
        write_results(args.out, {"runs": [meta], "rows": rows}, indent=1)


if __name__ == "__main__":
    main()
