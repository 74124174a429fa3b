#!/usr/bin/env python3
"""IRIS update steps/s at a preset's sizes, for this tree's gsrl_jax/rl/iris.py beside the same
file at other git revisions, in one process on one machine (a before/after of an IRIS change).

    python benchmarks/iris_update.py --revisions 6b04deb WORKTREE --preset cpu --out iris.json
    python benchmarks/iris_update.py --preset gpu_fast --set num_gaussians=1024 --set encoder_gaussians=1024 --out iris.json

Each revision's iris.py is read with `git show` and imported as a module of its own; the rest
of gsrl_jax (BCQ, the networks) is this tree's. The batch is synthetic, with the preset's batch
size, IRIS's sequence length and the preset's Gaussian count; the config is the preset's
(learner_configs.learner_config), restricted to the fields each revision's Config has. Also reports
where an update's time goes: the actor's encoder alone, forward and backward, over the batch,
and XLA's own count of an update's floating-point operations and bytes moved on this backend.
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


def xla_cost(compiled) -> dict:
    """XLA's count of one call's floating-point operations and bytes accessed on this backend."""
    cost = compiled.cost_analysis()
    cost = cost[0] if isinstance(cost, list) else cost
    memory = compiled.memory_analysis()
    return {"xla_tflop": cost.get("flops", 0.0) / 1e12, "xla_gb_accessed": cost.get("bytes accessed", 0.0) / 1e9,
            "temp_gib": getattr(memory, "temp_size_in_bytes", 0) / 2**30}


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--revisions", nargs="+", default=["WORKTREE"])
    p.add_argument("--preset", default="cpu")
    p.add_argument("--steps", type=int, default=20)
    p.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                   help="override a preset field (as run.py --set), e.g. num_gaussians=1024 (with encoder_gaussians=1024)")
    p.add_argument("--encoder", action="append", default=[], metavar="FIELD=VALUE",
                   help="override an ObsEncoderConfig field of IRIS's encoder, e.g. set_compute_dtype=bfloat16")
    p.add_argument("--skip-encoder-row", action="store_true", help="time the whole update only")
    p.add_argument("--out", type=Path, required=True)
    args = p.parse_args()
    from experiments import learner_configs
    from experiments.presets import PRESETS, apply_overrides

    preset = apply_overrides(PRESETS[args.preset], args.set)
    base = learner_configs.learner_config("iris", preset)
    if args.encoder:
        fields = {f.name: f for f in dataclasses.fields(base.encoder)}
        changes = {}
        for item in args.encoder:
            name, _, text = item.partition("=")
            if name not in fields:
                raise SystemExit(f"--encoder {item!r}: no ObsEncoderConfig field {name!r}")
            changes[name] = type(getattr(base.encoder, name))(text)
        base = dataclasses.replace(base, encoder=dataclasses.replace(base.encoder, **changes))
    seq = learner_configs.sequence_length("iris", base)
    spec = {"robot0_eef_pos": (3,), "robot0_eef_quat": (4,), "robot0_gripper_qpos": (2,),
            "gaussians": (preset.num_gaussians, 14)}
    spec = {k: jax.ShapeDtypeStruct(s, jnp.float32) for k, s in spec.items()}
    batch = synthetic_batch(jax.random.PRNGKey(1), spec, (preset.batch_size, seq))
    rows = []
    if not args.skip_encoder_row:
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
        t0 = time.perf_counter()
        update = module.update.lower(state, batch).compile()  # once: timed and costed
        compile_s = time.perf_counter() - t0
        state, _ = update(state, batch)
        first, rate = first_call_and_rate(lambda s, b: update(s, b)[1], state, batch, steps=args.steps)
        rows.append({"what": f"iris.update at {rev}", "steps_per_s": rate, "compile_s": compile_s,
                     **xla_cost(update)})
        print(json.dumps(rows[-1]), flush=True)
    out = {"preset": args.preset, "overrides": args.set, "encoder_overrides": args.encoder,
           "batch": preset.batch_size, "seq": seq,
           "num_gaussians": preset.num_gaussians, "set_dim": base.encoder.set_dim,
           "set_keypoints": base.encoder.set_keypoints, "command": " ".join(sys.argv),
           "jax": jax.__version__, "device": str(jax.devices()[0]), "machine": platform.processor() or platform.machine(),
           "date": time.strftime("%Y-%m-%d"), "rows": rows}
    write_results(args.out, out)
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
