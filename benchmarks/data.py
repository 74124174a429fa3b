"""Data benchmarks: expert success in the MJX port, demo generation throughput, dataset sizes,
batch sampling and modality-transform throughput.

    python benchmarks/data.py --quick --out /tmp/data_quick.json            # CPU smoke run
    python benchmarks/data.py --tasks lift --num-demos 64 --batch-size 64 --out data_gpu.json

Every number comes from this run on this machine; the JSON names the device.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import tempfile
import time
from pathlib import Path


import gsrl_jax  # noqa: E402,F401  (XLA flags first)
import jax  # noqa: E402
import numpy as np  # noqa: E402

from gsrl_jax.data.generate import GenerateConfig, expert_success_rate, generate  # noqa: E402
from gsrl_jax.data.modalities import WORKSPACES, ModalityConfig, make_transform, required_obs_keys  # noqa: E402
from gsrl_jax.data.sampler import OfflineSampler, SamplerConfig  # noqa: E402


def time_sampler(path, keys, seq_length, batch_size, budget, repeats):
    sampler = OfflineSampler(path, keys, SamplerConfig(batch_size=batch_size, seq_length=seq_length,
                                                       filter_key=None, memory_budget_bytes=budget))
    sampler.sample()
    t0 = time.perf_counter()
    for _ in range(repeats):
        sampler.sample()
    dt = (time.perf_counter() - t0) / repeats
    return {"seq_length": seq_length, "batch_size": batch_size, "in_memory": bool(sampler.in_memory),
            "resident_bytes": sampler.resident_bytes, "batches_per_s": 1.0 / dt,
            "ms_per_batch": 1e3 * dt}


def time_transforms(path, task, cams, batch_size, num_points, voxel_res, repeats):
    out = {}
    for modality in ("image", "points", "voxels"):
        cfg = ModalityConfig(modality=modality, camera_names=cams, num_points=num_points,
                             voxel_resolution=voxel_res, workspace=WORKSPACES[task])
        sampler = OfflineSampler(path, required_obs_keys(cfg),
                                 SamplerConfig(batch_size=batch_size, filter_key=None))
        obs = jax.device_put(sampler.sample().obs)
        fn = jax.jit(jax.vmap(make_transform(cfg)))
        keys = jax.random.split(jax.random.PRNGKey(0), batch_size)
        t0 = time.perf_counter()
        jax.block_until_ready(fn(obs, keys))
        compile_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        for _ in range(repeats):
            jax.block_until_ready(fn(obs, keys))
        dt = (time.perf_counter() - t0) / repeats
        out[modality] = {"batch_size": batch_size, "ms_per_batch": 1e3 * dt,
                         "obs_per_s": batch_size / dt, "compile_s": compile_s}
    return out


def _json(obj) -> str:
    return json.dumps(obj, indent=2, default=lambda o: o.item() if hasattr(o, "item") else str(o))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--quick", action="store_true", help="tiny sizes for a CPU smoke run")
    p.add_argument("--tasks", nargs="*", default=["lift"])
    p.add_argument("--num-demos", type=int, default=64)
    p.add_argument("--batch-size", type=int, default=64, help="envs per generation batch")
    p.add_argument("--image-size", type=int, default=84)
    p.add_argument("--expert-episodes", type=int, default=64)
    p.add_argument("--robosuite-episodes", type=int, default=0,
                   help="also run the experts closed loop in robosuite (CPU)")
    p.add_argument("--workdir", default=None)
    p.add_argument("--out", required=True)
    args = p.parse_args(argv)
    if args.quick:
        args.num_demos, args.batch_size, args.image_size, args.expert_episodes = 2, 2, 16, 2
    workdir = Path(args.workdir or tempfile.mkdtemp(prefix="gsrl_data_bench_"))
    results = {"device": str(jax.devices()[0]), "platform": platform.platform(),
               "jax": jax.__version__, "quick": args.quick, "tasks": {}}
    for task in args.tasks:
        res: dict = {}
        path = workdir / f"{task}_{args.image_size}.hdf5"
        from gsrl_jax.data.experts import make_expert
        from gsrl_jax.data.generate import Rollout
        from gsrl_jax.sim.env import make_env

        env = make_env(task)
        gen_config = GenerateConfig(task=task, num_demos=args.num_demos,
                                    batch_size=args.batch_size, image_size=args.image_size,
                                    render_chunk=min(64, args.batch_size * 8))
        rollout = Rollout(env, make_expert(task), env.horizon, stop_after=gen_config.hold_steps[1])
        t0 = time.perf_counter()
        stats = generate(gen_config, path, env=env, rollout=rollout)
        stats["wall_s_including_compile"] = time.perf_counter() - t0
        res["generation"] = stats
        size = path.stat().st_size
        from gsrl_jax.data.robomimic_io import RobomimicDataset

        with RobomimicDataset(path) as ds:
            transitions = ds.total
            cams = tuple(k[: -len("_image")] for k in ds.demos["demo_0"].obs_keys if k.endswith("_image"))
        res["dataset"] = {"bytes": size, "demos": args.num_demos, "transitions": transitions,
                          "bytes_per_transition": size / transitions,
                          "projected_bytes_200_demos": size / args.num_demos * 200}
        # same batch size as generation: the compiled rollout is reused
        res["expert_mjx"] = expert_success_rate(task, max(args.expert_episodes, args.batch_size),
                                                batch_size=args.batch_size, rollout=rollout)
        if args.robosuite_episodes:
            from gsrl_jax.data.experts.robosuite_rollout import robosuite_success_rate

            res["expert_robosuite"] = robosuite_success_rate(task, args.robosuite_episodes)
        keys = ("robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos") + tuple(
            f"{c}_image" for c in cams)
        reps = 3 if args.quick else 50
        res["sampling"] = [time_sampler(path, keys, T, 100, budget, reps)
                           for T in (1, 10) for budget in (4 << 30, 0)]
        res["transforms"] = time_transforms(path, task, cams, 8 if args.quick else 100,
                                            256 if args.quick else 4096, 16 if args.quick else 64,
                                            2 if args.quick else 20)
        results["tasks"][task] = res
        print(_json({task: res}), flush=True)
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(_json(results))
    return 0


if __name__ == "__main__":
    sys.exit(main())
