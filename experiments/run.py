#!/usr/bin/env python3
"""One command from task to success rate (dataset -> encoder -> learner -> evaluation).

    python experiments/run.py --task lift --algo iris [--modality gaussians] [--preset cpu|gpu]

Stages: sim -> data -> encoder (gaussians only) -> learner -> evaluate -> report.
Each stage caches its product under --out and resumes from it.
"""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

import gsrl_jax  # noqa: E402  (sets XLA flags before jax starts)

TASKS = ("lift", "can", "square", "transport")
ALGOS = ("bcq", "iql", "iris")
MODALITIES = ("image", "points", "voxels", "gaussians")
PRESETS = ("cpu", "gpu", "gpu_fast", "tiny")

# The module each stage needs, in the order the stages run.
STAGE_MODULES = (
    ("sim (MJX task)", "gsrl_jax.sim.env"),
    ("camera rendering", "gsrl_jax.sim.render"),
    ("data (robomimic hdf5 demos + observations)", "gsrl_jax.data.generate"),
    ("encoder (generalizable Gaussian encoder)", "gsrl_jax.encoder.train"),
    ("learner (offline RL)", "gsrl_jax.rl.bcq"),
    ("evaluate (batched rollouts)", "gsrl_jax.evaluate"),
    ("pipeline (stage runner)", "pipeline"),
)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="run.py",
        description=(
            "Train an offline-RL policy on a robomimic task from one observation modality and "
            "report its success rate in batched MJX rollouts (GSRL, Table I)."
        ),
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument("--task", required=True, choices=TASKS, help="robomimic task")
    p.add_argument("--algo", required=True, choices=ALGOS, help="offline RL algorithm")
    p.add_argument(
        "--modality",
        default="gaussians",
        choices=MODALITIES,
        help="observation the policy sees: stacked multiview images, fused point cloud, "
        "64^3 voxels, or Gaussians from the frozen encoder",
    )
    p.add_argument(
        "--preset",
        default="cpu",
        choices=PRESETS,
        help="cpu: small data/steps for a fresh machine (<= 20 min on 2 cores); "
        "gpu: the paper's scale (200 demos, 84x84, robomimic step counts, 50 rollouts); "
        "tiny: a smoke test of every stage (the test suite's)",
    )
    p.add_argument("--seed", type=_non_negative_int, default=0, help="random seed")
    p.add_argument("--out", type=Path, default=Path("runs"), help="results and cache folder")
    p.add_argument("--dataset", type=Path, default=None, help="a robomimic hdf5 file to use instead of generated demos")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="FIELD=VALUE",
                   help="override one preset field (see experiments/presets.py), e.g. --set learner_steps=5000")
    p.add_argument("--devices", type=_positive_int, default=1,
                   help="data-parallel devices: the batch and the eval envs are sharded over a mesh")
    return p


def _non_negative_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a non-negative integer, got {text!r}") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"expected a non-negative integer, got {value}")
    return value


def _positive_int(text: str) -> int:
    value = _non_negative_int(text)
    if value == 0:
        raise argparse.ArgumentTypeError("expected a positive integer, got 0")
    return value


def missing_stages() -> list[tuple[str, str]]:
    return [(name, mod) for name, mod in STAGE_MODULES if importlib.util.find_spec(mod) is None]


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.dataset is not None and not args.dataset.is_file():
        print(f"run.py: error: --dataset {args.dataset} is not a file", file=sys.stderr)
        return 2
    from presets import PRESETS as PRESET_TABLE, apply_overrides

    try:
        args.preset_obj = apply_overrides(PRESET_TABLE[args.preset], args.overrides)
    except ValueError as err:
        print(f"run.py: error: {err}", file=sys.stderr)
        return 2
    import jax

    if args.devices > len(jax.devices()):
        print(f"run.py: error: --devices {args.devices}, but jax sees {len(jax.devices())}: {jax.devices()}",
              file=sys.stderr)
        return 2
    missing = missing_stages()
    if missing:
        name, mod = missing[0]
        print(
            f"run.py: stage '{name}' is not implemented yet (module {mod} is missing); "
            f"nothing was run. Missing stages: {', '.join(m[0] for m in missing)}.",
            file=sys.stderr,
        )
        return 3
    # Compiled programs (MJX steps, renderers, learners) are cached across runs and resumes.
    import os

    from gsrl_jax.io_utils import cache_dir

    if "JAX_COMPILATION_CACHE_DIR" not in os.environ:
        jax.config.update("jax_compilation_cache_dir", str(cache_dir("xla")))
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 2.0)
    pipeline = importlib.import_module("pipeline")
    from gsrl_jax.data.robomimic_io import DatasetError

    try:
        return pipeline.run(args)
    except (DatasetError, pipeline.StaleRunError) as err:
        print(f"run.py: error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
