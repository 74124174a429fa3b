"""What the palms' and the objects' collision hulls cost in MJX's collision step (issue 25).

    python benchmarks/sim_palm_collision.py --task lift --batch 16 --palm-mm full,1,2
    python benchmarks/sim_palm_collision.py --task can --batch 4 --palm-mm full,2 --object-mm full,1

Times `jit(vmap(mjx.collision))` for the task's model with the palms' full hulls and with hulls
reduced to within each given distance (EnvConfig.palm_hull_error), and the same for the task's
object meshes (EnvConfig.object_hull_error; every pair of the two lists), on the same reset states.
MJX evaluates every candidate pair at every call, touching or not, so the state does not change
the cost. The variants are timed in turns (--rounds rounds of --calls calls each), so a machine
whose load drifts shifts all of them alike; the median round is reported.
"""

from __future__ import annotations

import argparse
import time

import gsrl_jax  # noqa: F401  (sets XLA flags before jax starts)
import jax
import numpy as np
from mujoco import mjx

from gsrl_jax.sim import build
from gsrl_jax.sim.env import EnvConfig, make_env
from harness import write_results


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--task", default="lift")
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--palm-mm", default="full,1,2", help="comma list: full or a distance in mm")
    ap.add_argument("--object-mm", default="full", help="comma list: full or a distance in mm")
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--calls", type=int, default=10)
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    variants = {}
    mm = lambda name: None if name == "full" else 1e-3 * float(name)  # noqa: E731
    pairs = [(p, o) for p in args.palm_mm.split(",") for o in args.object_mm.split(",")]
    for palm_mm, object_mm in pairs:
        name = palm_mm if object_mm == "full" else f"{palm_mm}/object {object_mm}"
        env = make_env(args.task, EnvConfig(palm_hull_error=mm(palm_mm), object_hull_error=mm(object_mm)))
        model = env.mjx_model
        data = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(0), args.batch)).data
        fn = jax.jit(jax.vmap(lambda d, model=model: mjx.collision(model, d)))
        t = time.perf_counter()
        jax.block_until_ready(fn(data))
        patches = env.meta["patches"]
        variants[name] = {"fn": fn, "data": data, "compile_s": time.perf_counter() - t, "ms": [],
                          "palm_mm": palm_mm, "object_mm": object_mm,
                          "palm_vertices": patches.get("palm_hull", {}).get("vertices"),
                          "object_vertices": patches.get("object_hull", {}).get("vertices")}
    for _ in range(args.rounds):
        for v in variants.values():
            t = time.perf_counter()
            for _ in range(args.calls):
                out = v["fn"](v["data"])
            jax.block_until_ready(out)
            v["ms"].append((time.perf_counter() - t) / args.calls * 1e3)
    rows = []
    for name, v in variants.items():
        row = {"palm_mm": v["palm_mm"], "object_mm": v["object_mm"], "palm_vertices": v["palm_vertices"],
               "object_vertices": v["object_vertices"], "median_ms": float(np.median(v["ms"])),
               "min_ms": float(min(v["ms"])), "rounds_ms": v["ms"], "compile_s": v["compile_s"]}
        rows.append(row)
        print(f"{args.task} palm {name}: mjx.collision B={args.batch} median {row['median_ms']:.2f} ms "
              f"(min {row['min_ms']:.2f}), compile {v['compile_s']:.1f} s", flush=True)
    results = {"device": str(jax.devices()[0]), "jax": jax.__version__, "versions": build.versions(),
               "task": args.task, "batch": args.batch, "rows": rows}
    write_results(args.out, results, indent=1)
    return results


if __name__ == "__main__":
    main()
