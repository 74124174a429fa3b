"""Camera-frames/s of gsrl_jax.sim.render for B envs x C cameras, beside robosuite's own renderer.

    python benchmarks/render.py --quick --out /tmp/render.json            # tiny CPU run
    python benchmarks/render.py --out render.json                         # GPU: 84/128 px, B 64/256/1024
    python benchmarks/render.py --cull tiles,view --sizes 84 --batches 4  # new cull beside the old one

The default is RenderConfig()'s "tiles" cull; `--cull view` adds the reference path (every ray
against every polytope, `--planes-per-step` per scan step). Each run prints its settings and
the cull's work for the batch (visible (camera, tile, polytope) pairs and loop steps per group).

The scene and the batched poses come from robosuite (mj_forward on perturbed arm poses). Where
robosuite is not installed, pass `--scene-file` written earlier by `--save-scene` on a machine
that has it. robosuite's CPU rendering (MUJOCO_GL=egl, else osmesa) is timed first, before any
JAX work: in one process an EGL context read back after heavy jitted CPU work returned garbage.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import pickle
import platform
import time

os.environ.setdefault("MUJOCO_GL", "egl")

import gsrl_jax  # noqa: E402,F401  (sets XLA flags before jax starts)
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from gsrl_jax.io_utils import atomic_path  # noqa: E402
from harness import write_results  # noqa: E402

from gsrl_jax.sim.render import (Poses, RenderConfig, camera_id, camera_from_pose, config_from_spec,  # noqa: E402
                                 cull_stats, render_cameras)

TASK_ROBOTS = {"Lift": "Panda", "PickPlaceCan": "Panda", "NutAssemblySquare": "Panda", "TwoArmTransport": ["Panda", "Panda"]}


def _robosuite_case(task, cameras, batch, seed=0, shading="flat", meshes=False):
    import mujoco
    import robosuite
    from robosuite.controllers import load_composite_controller_config

    from gsrl_jax.sim.render import build_render_scene

    kwargs = dict(env_configuration="opposed") if task == "TwoArmTransport" else {}
    env = robosuite.make(
        task,
        robots=TASK_ROBOTS[task],
        controller_configs=load_composite_controller_config(controller="BASIC", robot="Panda"),
        has_renderer=False,
        has_offscreen_renderer=True,
        use_camera_obs=False,
        **kwargs,
    )
    env.reset()
    m, d = env.sim.model._model, env.sim.data._data
    rng = np.random.default_rng(seed)
    hinges = [
        j
        for j in range(m.njnt)
        if (mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_JOINT, j) or "").startswith("robot")
        and m.jnt_type[j] == mujoco.mjtJoint.mjJNT_HINGE
    ]
    q0 = d.qpos.copy()
    poses = []
    for _ in range(batch):
        d.qpos[:] = q0
        for j in hinges:
            d.qpos[m.jnt_qposadr[j]] += rng.uniform(-0.25, 0.25)
        mujoco.mj_forward(m, d)
        poses.append((d.geom_xpos.copy(), d.geom_xmat.copy(), d.cam_xpos.copy(), d.cam_xmat.copy()))
    d.qpos[:] = q0
    mujoco.mj_forward(m, d)
    stacked = [np.stack(a).astype(np.float32) for a in zip(*poses)]
    poses = dict(geom_xpos=stacked[0], geom_xmat=stacked[1].reshape(batch, -1, 3, 3),
                 cam_xpos=stacked[2], cam_xmat=stacked[3].reshape(batch, -1, 3, 3))
    return env, m, build_render_scene(m, shading=shading, meshes=meshes), poses


def _time_robosuite(env, cameras, sizes, frames):
    out = {}
    for size in sizes:
        for cam in cameras:  # warm up buffers at this size
            env.sim.render(camera_name=cam, width=size, height=size, depth=True)
        t0 = time.perf_counter()
        for _ in range(frames):
            for cam in cameras:
                env.sim.render(camera_name=cam, width=size, height=size, depth=True)
        dt = time.perf_counter() - t0
        out[str(size)] = {"frames_per_s": frames * len(cameras) / dt, "ms_per_frame": 1e3 * dt / (frames * len(cameras))}
    return out


def _bench(scene, poses_np, cameras, batch, size, config, iters):
    poses = Poses(**{k: jnp.asarray(v[:batch]) for k, v in poses_np.items()})
    fn = jax.jit(jax.vmap(lambda p: render_cameras(scene, p, cameras, size, size, config)))
    t0 = time.perf_counter()
    compiled = fn.lower(poses).compile()
    compile_s = time.perf_counter() - t0
    mem = compiled.memory_analysis()
    temp = getattr(mem, "temp_size_in_bytes", None) if mem is not None else None
    jax.block_until_ready(compiled(poses))
    t0 = time.perf_counter()
    for _ in range(iters):
        out = compiled(poses)
    jax.block_until_ready(out)
    dt = (time.perf_counter() - t0) / iters
    stats = jax.devices()[0].memory_stats() or {}
    return {
        "batch": batch,
        "cameras": len(cameras),
        "size": size,
        **_settings(config),
        **({"cull_work": _cull_work(scene, poses, cameras, size, config)} if config.cull == "tiles" else {}),
        "ms_per_call": 1e3 * dt,
        "camera_frames_per_s": batch * len(cameras) / dt,
        "compile_s": compile_s,
        "temp_bytes": temp,
        "peak_bytes_in_use_so_far": stats.get("peak_bytes_in_use"),
    }


def _settings(config):
    keys = ("cull", "tile_size", "step_tests") if config.cull == "tiles" else ("cull", "planes_per_step", "pixel_chunk")
    keys += ("shading", "num_samples", "meshes", "mesh_error")
    return {("tile" if k == "tile_size" else k): getattr(config, k) for k in keys}


def _cull_work(scene, poses, cameras, size, config):
    """Per polytope group: planes, polytopes, pairs per step, mean / max visible pairs, max steps."""

    def one(p):
        cams = [camera_from_pose(p.cam_xpos[i], p.cam_xmat[i], scene.cam_fovy[i], size, size)
                for i in (camera_id(scene, c) for c in cameras)]
        return cull_stats(scene, p, jax.tree.map(lambda *a: jnp.stack(a), *cams), config)

    st = jax.jit(jax.vmap(one))(poses)
    return [
        {**{k: int(np.max(st[k][g])) for k in ("planes", "polytopes", "pairs_per_step", "all_pairs")},
         "pairs_mean": float(np.mean(st["pairs"][g])), "pairs_max": int(np.max(st["pairs"][g])),
         "steps_max": int(np.max(st["steps"][g]))}
        for g in range(len(st["planes"]))
    ]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="tiny CPU run: 24 px, B 2, 1 iteration")
    ap.add_argument("--out", default=None, help="write results JSON here")
    ap.add_argument("--task", default="Lift", choices=sorted(TASK_ROBOTS))
    ap.add_argument("--cameras", default="agentview,robot0_eye_in_hand")
    ap.add_argument("--sizes", default="84,128")
    ap.add_argument("--batches", default="64,256,1024")
    ap.add_argument("--cull", default="tiles", help="comma list of RenderConfig.cull: tiles (default), view")
    ap.add_argument("--tile", default="", help="comma list of RenderConfig.tile values (tiles cull); empty: the config's own")
    ap.add_argument("--step-tests", type=int, default=RenderConfig.step_tests, help="RenderConfig.step_tests (tiles)")
    ap.add_argument("--planes-per-step", default="192", help="comma list of RenderConfig.planes_per_step (view cull)")
    ap.add_argument("--pixel-chunk", type=int, default=None, help="RenderConfig.pixel_chunk (view cull)")
    ap.add_argument("--shadings", default="flat", help="comma list of flat, mujoco (MuJoCo's lighting with "
                    "4x supersampling, what robosuite draws), NAME:K (K colour samples) or NAME:K:triangles "
                    "(the visual meshes' own triangles): render.config_from_spec")
    ap.add_argument("--iters", type=int, default=10)
    ap.add_argument("--robosuite-frames", type=int, default=20)
    ap.add_argument("--scene-file", default=None, help="pickled (scene, poses) from --save-scene")
    ap.add_argument("--save-scene", default=None, help="write (scene, poses) for --scene-file and exit")
    args = ap.parse_args(argv)
    cameras = tuple(args.cameras.split(","))
    sizes = [int(s) for s in args.sizes.split(",")]
    batches = [int(b) for b in args.batches.split(",")]
    chunks = [int(c) for c in args.planes_per_step.split(",")]
    culls = args.cull.split(",")
    iters = args.iters
    if args.quick:
        sizes, batches, chunks, iters, args.robosuite_frames = [24], [2], chunks[:1], 1, 2
    try:
        looks = [config_from_spec(name) for name in args.shadings.split(",")]
    except ValueError as e:
        ap.error(f"--shadings {args.shadings!r}: {e}")
    configs = []
    for look in looks:
        for cull in culls:
            if cull == "tiles":
                for tile in ([int(t) for t in args.tile.split(",")] if args.tile else [look.tile]):
                    configs.append(dataclasses.replace(look, cull="tiles", tile=tile, step_tests=args.step_tests))
            elif cull == "view":
                if look.meshes == "triangles":
                    ap.error("--shadings with triangles casts through the tiles cull only")
                configs += [dataclasses.replace(look, cull="view", planes_per_step=c, pixel_chunk=args.pixel_chunk)
                            for c in chunks]
            else:
                ap.error(f"--cull takes tiles and/or view, got {cull!r}")
    print("settings:", json.dumps([_settings(c) for c in configs]), flush=True)

    result = {
        "task": args.task,
        "cameras": list(cameras),
        "device": str(jax.devices()[0]),
        "device_kind": jax.devices()[0].device_kind,
        "jax": jax.__version__,
        "host": platform.node(),
    }
    if args.scene_file:
        with open(args.scene_file, "rb") as f:
            scene, poses = pickle.load(f)
        result["robosuite"] = {"skipped": "scene loaded from file"}
    else:
        # a "mujoco" scene carries the lighting tables as well; "flat" configs ignore them
        env, _, scene, poses = _robosuite_case(args.task, cameras, max(batches),
                                               shading="mujoco" if any(c.shading == "mujoco" for c in looks) else "flat",
                                               meshes=any(c.meshes == "triangles" for c in looks))
        if args.save_scene:
            with atomic_path(args.save_scene) as tmp, open(tmp, "wb") as f:
                pickle.dump((jax.tree.map(np.asarray, scene), poses), f)
            print(f"wrote {args.save_scene}")
            return
        try:
            result["robosuite"] = _time_robosuite(env, cameras, sizes, args.robosuite_frames)
            result["robosuite"]["renderer"] = os.environ.get("MUJOCO_GL")
        except Exception as e:  # no GL on this machine: report, keep benchmarking ours
            result["robosuite"] = {"error": repr(e)}
    result["scene"] = {"polytopes": scene.num_polytopes, "planes": scene.num_planes,
                       "groups": [list(map(int, g.planes.shape)) for g in scene.groups]}
    # One triangle scene per decimation the looks name (the proxies' part is shared).
    scenes = {}
    if not args.scene_file:
        from gsrl_jax.sim.render import scene_mesh_config, with_mesh_triangles

        for look in looks:
            if look.meshes == "triangles" and look.mesh_error and look.mesh_error not in scenes:
                t0 = time.perf_counter()
                scenes[look.mesh_error] = with_mesh_triangles(scene, env.sim.model._model, scene_mesh_config(look))
                result["scene"][f"triangles_{look.mesh_error}"] = {
                    "triangles": scenes[look.mesh_error].meshes.num_triangles, "build_s": time.perf_counter() - t0}
        if scene.meshes is not None:
            result["scene"]["triangles_0.0"] = {"triangles": scene.meshes.num_triangles}
    runs = []
    result["settings"] = [_settings(c) for c in configs]
    for size in sizes:
        for batch in batches:
            for cfg in configs:
                try:
                    r = _bench(scenes.get(cfg.mesh_error, scene), poses, cameras, batch, size, cfg, iters)
                except Exception as e:  # e.g. out of memory: record and go on
                    r = {"batch": batch, "size": size, **_settings(cfg), "error": repr(e)[:500]}
                print(json.dumps(r), flush=True)
                runs.append(r)
    result["runs"] = runs
    print(json.dumps({k: v for k, v in result.items() if k != "runs"}, indent=1))
    write_results(args.out, result, indent=1)


if __name__ == "__main__":
    main()
