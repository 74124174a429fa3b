"""RGB fidelity of gsrl_jax.sim.render against MuJoCo's OpenGL renderer as robosuite configures it.

    python benchmarks/render_rgb_fidelity.py                                  # 4 tasks, 20 states, 32/84/128 px
    python benchmarks/render_rgb_fidelity.py --tasks lift --sizes 32 --states 3 --out /tmp/f.json
    python benchmarks/render_rgb_fidelity.py --shadings flat,mujoco --speed   # + CPU cost per frame
    python benchmarks/render_rgb_fidelity.py --tasks can --sizes 84 --states 4 --append  # add rows to --out

For each task, `--states` random states (robot joints moved about robosuite's reset pose, the
fingers anywhere in their range, free objects slid and turned on their support) are rendered by
robosuite (`env.sim.render`, its MjRenderContextOffscreen: 4x MSAA, the model's lights and the
headlight, MUJOCO_GL=egl or osmesa) for each of the task's cameras at each size, and then by the
port from the same MjModel / MjData poses, once per `--shadings` entry: "flat" (the default
RenderConfig, the "before"), "mujoco" (4 colour samples), "NAME:K" (RenderConfig(shading=NAME,
samples=K)) or "NAME:K:triangles" (and meshes="triangles": the visual meshes' own triangles).
Rows are (task, camera, size, shading) with the mean absolute difference over pixels, channels
and states (in 0-255 units) and the PSNR of the pooled mean squared error (dB, peak 255); the
worst single frame's PSNR is given too. All robosuite frames are rendered before any JAX work:
in one process an EGL context read back after heavy jitted CPU work was seen returning garbage.

`--speed` times the cpu preset's evaluation render (24 envs x 2 cameras at 32 px, Lift) per
shading on this machine and adds ms per camera-frame to the output.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time

os.environ.setdefault("MUJOCO_GL", "egl")

import gsrl_jax  # noqa: E402,F401  (sets XLA flags before jax starts)
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from harness import write_results  # noqa: E402
from gsrl_jax.sim.build import make_robosuite_env  # noqa: E402
from gsrl_jax.sim.specs import TASK_SPECS  # noqa: E402
from gsrl_jax.sim.random_states import random_states  # noqa: E402
from gsrl_jax.sim.render import (RenderConfig, build_render_scene, config_from_spec,  # noqa: E402
                                 poses_from_mjdata, renderer_id, render_cameras, scene_mesh_config, with_mesh_triangles)

DEFAULT_OUT = os.path.join(os.path.dirname(__file__), "results", "render_rgb_fidelity_20261224.json")


def robosuite_frames(env, states, cameras, sizes) -> dict:
    """{(camera, size): uint8 (N, S, S, 3)} from robosuite's renderer, rows top-first."""
    m, d = env.sim.model._model, env.sim.data._data
    frames = {(c, s): [] for c in cameras for s in sizes}
    for q in states:
        d.qpos[:] = q
        d.qvel[:] = 0
        mujoco.mj_forward(m, d)
        for c in cameras:
            for s in sizes:
                rgb = env.sim.render(camera_name=c, width=s, height=s)
                frames[(c, s)].append(rgb[::-1].copy())  # robosuite's raw rows are bottom-first
    out = {k: np.stack(v) for k, v in frames.items()}
    for k, v in out.items():
        if v.std() < 1.0:
            raise RuntimeError(f"robosuite frame {k} is blank (std {v.std():.2f}): broken GL context?")
    return out


def port_frames(scene, poses_list, cameras, size, config, chunk=5) -> np.ndarray:
    """uint8 (N, C, S, S, 3) from the port, `chunk` states per jitted vmap call."""
    fn = jax.jit(jax.vmap(lambda p: render_cameras(scene, p, cameras, size, size, config)[0]))
    out = []
    for i in range(0, len(poses_list), chunk):
        part = poses_list[i : i + chunk]
        part = part + [part[-1]] * (chunk - len(part))  # one compiled shape
        batch = jax.tree.map(lambda *a: jnp.stack(a), *part)
        out.append(np.asarray(fn(batch))[: len(poses_list) - i])
    return np.concatenate(out)


def metrics(ours: np.ndarray, ref: np.ndarray) -> dict:
    diff = ours.astype(np.float64) - ref.astype(np.float64)
    mse = float(np.mean(diff**2))
    per_frame = np.mean(diff.reshape(len(diff), -1) ** 2, axis=1)
    psnr = lambda e: float(10 * np.log10(255.0**2 / max(e, 1e-12)))  # noqa: E731
    return {"rgb_mean_abs": float(np.mean(np.abs(diff))), "psnr": psnr(mse),
            "psnr_worst_frame": psnr(float(per_frame.max())),
            "mean_rgb_port": float(ours.mean()), "mean_rgb_robosuite": float(ref.mean())}


def shading_config(name: str) -> RenderConfig:
    """"flat", "mujoco" (4 samples), "NAME:K" for RenderConfig(shading=NAME, samples=K), and
    "NAME:K:MESHES" (or "NAME::MESHES") for meshes=MESHES too (render.config_from_spec)."""
    return config_from_spec(name)


def scenes_for(m, shadings) -> dict:
    """{mesh_error: scene} for the looks `shadings` name: MuJoCo's lighting tables are built
    once, and the meshes' triangles once per decimation."""
    configs = [shading_config(name) for name in shadings]
    triangles = [c for c in configs if c.meshes == "triangles"]
    # A triangle scene carries the meshes the proxies leave out (its mesh_only group); it renders
    # the proxy looks unchanged.
    base = build_render_scene(m, shading="mujoco", meshes=bool(triangles))
    out = {}
    for cfg in triangles:
        if cfg.mesh_error not in out:
            out[cfg.mesh_error] = with_mesh_triangles(base, m, scene_mesh_config(cfg))
    return out or {0.0: base}


def scene_of(scenes: dict, cfg: RenderConfig):
    return scenes[cfg.mesh_error] if cfg.meshes == "triangles" else next(iter(scenes.values()))


def speed(shadings, envs=24, size=32, reps=3) -> list[dict]:
    """ms per camera-frame of the cpu preset's evaluation render (Lift, 2 cameras) per shading."""
    from gsrl_jax.sim.build import load_model

    m, _ = load_model("lift")
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    scenes = scenes_for(m, shadings)
    states = random_states(m, d, envs, seed=1)
    poses = []
    for q in states:
        d.qpos[:] = q
        mujoco.mj_forward(m, d)
        poses.append(poses_from_mjdata(d))
    batch = jax.tree.map(lambda *a: jnp.stack(a), *poses)
    cams = TASK_SPECS["lift"].camera_names
    rows = []
    for name in shadings:
        cfg = shading_config(name)
        scene = scene_of(scenes, cfg)
        fn = jax.jit(jax.vmap(lambda p: render_cameras(scene, p, cams, size, size, cfg)))
        t0 = time.perf_counter()
        jax.block_until_ready(fn(batch))
        compile_s = time.perf_counter() - t0
        times = []
        for _ in range(reps):
            t0 = time.perf_counter()
            jax.block_until_ready(fn(batch))
            times.append(time.perf_counter() - t0)
        best = min(times)
        rows.append({"shading": name, "envs": envs, "cameras": len(cams), "size": size,
                     "ms_per_frame": 1e3 * best / (envs * len(cams)), "batch_s": best,
                     "first_call_s": compile_s})
        print(f"speed {name}: {rows[-1]['ms_per_frame']:.2f} ms/frame (batch {best:.2f} s, first call {compile_s:.1f} s)",
              flush=True)
    return rows


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--tasks", default=",".join(TASK_SPECS))
    ap.add_argument("--sizes", default="32,84,128")
    ap.add_argument("--states", type=int, default=20)
    ap.add_argument("--shadings", default="flat", help="comma list: flat, mujoco, NAME:K (K colour samples a pixel)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--speed", action="store_true", help="also time the cpu preset's render per shading")
    ap.add_argument("--out", default=DEFAULT_OUT)
    ap.add_argument("--append", action="store_true", help="keep the rows (and runs) already in --out")
    args = ap.parse_args(argv)
    tasks = args.tasks.split(",")
    sizes = [int(s) for s in args.sizes.split(",")]
    shadings = args.shadings.split(",")

    # Every robosuite frame first (see the module docstring).
    cases = {}
    for task in tasks:
        t0 = time.perf_counter()
        env = make_robosuite_env(task, seed=args.seed, has_offscreen_renderer=True)
        env.reset()
        m, d = env.sim.model._model, env.sim.data._data
        cams = TASK_SPECS[task].camera_names
        states = random_states(m, d, args.states, seed=args.seed + 1)
        refs = robosuite_frames(env, states, cams, sizes)
        poses = []
        for q in states:
            d.qpos[:] = q
            mujoco.mj_forward(m, d)
            poses.append(poses_from_mjdata(d))
        cases[task] = (m, cams, poses, refs)
        print(f"{task}: robosuite frames in {time.perf_counter() - t0:.1f} s", flush=True)

    rows = []
    for task, (m, cams, poses, refs) in cases.items():
        scenes = scenes_for(m, shadings)
        for name in shadings:
            cfg = shading_config(name)
            scene = scene_of(scenes, cfg)
            for s in sizes:
                t0 = time.perf_counter()
                ours = port_frames(scene, poses, cams, s, cfg)
                for c, cam in enumerate(cams):
                    row = {"task": task, "camera": cam, "size": s, "shading": name, "states": len(poses),
                           **metrics(ours[:, c], refs[(cam, s)])}
                    rows.append(row)
                    print(f"{task:9s} {cam:18s} {s:3d}px {name:7s} mean abs {row['rgb_mean_abs']:6.2f}  "
                          f"PSNR {row['psnr']:5.2f} dB (worst {row['psnr_worst_frame']:5.2f})  "
                          f"mean {row['mean_rgb_port']:.1f} vs {row['mean_rgb_robosuite']:.1f}", flush=True)
                print(f"  ({time.perf_counter() - t0:.1f} s)", flush=True)
    meta = {"command": " ".join([os.path.basename(__file__)] + (argv if argv is not None else sys.argv[1:])),
            "date_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
            "states": args.states, "seed": args.seed,
            "renderer": {name: renderer_id(shading_config(name))[1] for name in shadings},
            "mujoco": mujoco.__version__, "jax": jax.__version__, "backend": jax.default_backend(),
            "machine": platform.processor() or platform.machine(), "MUJOCO_GL": os.environ.get("MUJOCO_GL"),
            "reference": "robosuite env.sim.render (MjRenderContextOffscreen, model vis settings: 4x MSAA)",
            "tasks": tasks, "sizes": sizes, "shadings": shadings}
    out = {"runs": [meta], "rows": rows}
    if args.speed:
        out["speed"] = speed(shadings)
    if args.append and os.path.exists(args.out):
        with open(args.out) as f:
            old = json.load(f)
        out["runs"] = old.get("runs", []) + out["runs"]
        out["rows"] = old.get("rows", []) + rows
        if "speed" in old:
            out["speed"] = old["speed"] + out.get("speed", [])
    write_results(args.out, out, indent=1)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
