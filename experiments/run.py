#!/usr/bin/env python3
"""One command from task to success rate (the data path of DESIGN.md).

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

import gsrl_jax  # noqa: E402  (sets XLA flags before jax starts)

TASKS = ("lift", "can", "square", "transport")
ALGOS = ("bcq", "iql", "iris")
MODALITIES = ("image", "points", "voxels", "gaussians")
PRESETS = ("cpu", "gpu")

# The module each stage needs, in the order the stages run.
STAGE_MODULES = (
    ("sim (MJX task)", "gsrl_jax.sim.env"),
    ("data (robomimic hdf5 demos + observations)", "gsrl_jax.data.dataset"),
    ("encoder (generalizable Gaussian encoder)", "gsrl_jax.encoder.train"),
    ("learner (offline RL)", "gsrl_jax.rl.bcq"),
    ("evaluate (batched rollouts)", "gsrl_jax.evaluate"),
    ("pipeline (stage runner)", "gsrl_jax.pipeline"),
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
        "gpu: the paper's scale (200 demos, 84x84, robomimic step counts, 50 rollouts)",
    )
    p.add_argument("--seed", type=_non_negative_int, default=0, help="random seed")
    p.add_argument("--out", type=Path, default=Path("runs"), help="results and cache folder")
    p.add_argument("--dataset", type=Path, default=None, help="a robomimic hdf5 file to use instead of generated demos")
    return p


def _non_negative_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a non-negative integer, got {text!r}") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"expected a non-negative integer, got {value}")
    return value


def missing_stages() -> list[tuple[str, str]]:
    return [(name, mod) for name, mod in STAGE_MODULES if importlib.util.find_spec(mod) is None]


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.dataset is not None and not args.dataset.is_file():
        print(f"run.py: error: --dataset {args.dataset} is not a file", file=sys.stderr)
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
    pipeline = importlib.import_module("gsrl_jax.pipeline")
    return pipeline.run(args)


if __name__ == "__main__":
    sys.exit(main())
