#!/usr/bin/env python3
"""IRIS update steps/s at a preset's sizes, for this tree's gsrl_jax/rl/iris.py beside the same
file at other git revisions, in one process on one machine (a before/after of an IRIS change).

    python benchmarks/iris_update.py --revisions 6b04deb WORKTREE --preset cpu --out iris.json

Each revision's iris.py is read with `git show` and imported as a module of its own; the rest
of gsrl_jax (BCQ, the networks) is this tree's. The batch is synthetic, with the preset's batch
size, IRIS's sequence length and the preset's Gaussian count; the config is the preset's
(pipeline.learner_config), restricted to the fields each revision's Config has. Also reports
where an update's time goes: the actor's encoder alone, forward and backward, over the batch.
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib.util
import json
import platform
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

import gsrl_jax  # noqa: E402,F401  (XLA flags before jax starts)
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

from gsrl_jax.rl import common  # noqa: E402
from harness import first_call_and_rate, write_results  # noqa: E402
from learners import synthetic_batch  # noqa: E402


def load_revision(rev: str):
    source = ((ROOT / "gsrl_jax/rl/iris.py").read_text() if rev == "WORKTREE" else
              subprocess.run(["git", "show", f"{rev}:gsrl_jax/rl/iris.py"], cwd=ROOT, check=True,
                             capture_output=True, text=True).stdout)
    path = Path(f"/tmp/iris_{rev}.py")
    path.write_text(source)
    spec = importlib.util.spec_from_file_location(f"iris_{rev}", path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses resolve their module while the file runs
    spec.loader.exec_module(module)
    return module


def config_for(module, config):
    names = {f.name for f in dataclasses.fields(module.Config)}
    return module.Config(**{k: getattr(config, k) for k in names if hasattr(config, k)})


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--revisions", nargs="+", default=["WORKTREE"])
    p.add_argument("--preset", default="cpu")
    p.add_argument("--steps", type=int, default=20)
    p.add_argument("--out", type=Path, required=True)
    args = p.parse_args()
    from experiments import pipeline
    from experiments.presets import PRESETS

    preset = PRESETS[args.preset]
    base = pipeline.learner_config("iris", preset)
    seq = pipeline.sequence_length("iris", base)
    spec = {"robot0_eef_pos": (3,), "robot0_eef_quat": (4,), "robot0_gripper_qpos": (2,),
            "gaussians": (preset.num_gaussians, 14)}
    spec = {k: jax.ShapeDtypeStruct(s, jnp.float32) for k, s in spec.items()}
    batch = synthetic_batch(jax.random.PRNGKey(1), spec, (preset.batch_size, seq))
    rows = []
    # the actor's encoder alone over one (B, T) batch, forward + backward: the part of an
    # update that grows with the Gaussian count
    info = common.ObsInfo.from_spec(spec)
    encoder = info.encoder(base.encoder)
    params = common.init_encoder(encoder, jax.random.PRNGKey(0), info, None)
    grad = jax.jit(jax.grad(lambda p, o: jnp.sum(encoder.apply({"params": p}, o) ** 2)))
    first, rate = first_call_and_rate(grad, params, batch.obs, steps=args.steps)
    rows.append({"what": "actor encoder fwd+bwd over (B, T)", "calls_per_s": rate, "first_call_s": first})
    for rev in args.revisions:
        module = load_revision(rev)
        state = module.init(jax.random.PRNGKey(0), spec, 7, config_for(module, base))
        update = module.update
        state, _ = update(state, batch)  # compile
        first, rate = first_call_and_rate(lambda s, b: update(s, b)[1], state, batch, steps=args.steps)
        rows.append({"what": f"iris.update at {rev}", "steps_per_s": rate, "first_call_s": first})
        print(json.dumps(rows[-1]), flush=True)
    out = {"preset": args.preset, "batch": preset.batch_size, "seq": seq, "num_gaussians": preset.num_gaussians,
           "jax": jax.__version__, "device": str(jax.devices()[0]), "machine": platform.processor() or platform.machine(),
           "date": time.strftime("%Y-%m-%d"), "rows": rows}
    write_results(args.out, out)
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
