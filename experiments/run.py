#!/usr/bin/env python3
"""One command from task to success rate (dataset -> encoder -> learner -> evaluation).

    python experiments/run.py --task lift --algo iris [--modality gaussians] [--preset cpu|gpu]

Stages: sim -> data -> encoder (gaussians only) -> learner -> evaluate -> report.
Each stage caches its product under --out and resumes from it.
"""

from __future__ import annotations

import argparse
import importlib.util
import sys
from pathlib import Path


import gsrl_jax  # noqa: E402  (sets XLA flags before jax starts)

from gsrl_jax.sim.specs import TASKS  # noqa: E402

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
    ("pipeline (stage runner)", "experiments.pipeline"),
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
    # robosuite backend (gsrl_jax/robosuite_eval.py, experiments/eval_robosuite.py)
    p.add_argument("--backend", choices=("mjx", "robosuite"), default="mjx",
                   help="where the trained policy is scored: mjx (the batched evaluations during training) "
                   "or robosuite: after training, the final policy also acts in robosuite 1.5.1 itself "
                   "from the MJX evaluation's initial states; RUN_DIR/robosuite_eval.json gets both "
                   "success rates and the per-rollout agreement")
    p.add_argument("--robosuite-workers", type=_non_negative_int, default=2,
                   help="--backend robosuite: worker processes of the robosuite rollouts")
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


# A run folder needs at least this much free space (the tiny preset's dataset, checkpoints and
# reports take about 6 MiB); larger presets are checked demo by demo as the dataset is written.
MIN_FREE_BYTES = 32 * 2**20


def check_out(out: Path) -> str | None:
    """Why --out cannot hold a run (a file, not creatable, not writable, full), or None."""
    import shutil
    import tempfile

    if out.exists() and not out.is_dir():
        return f"--out {out} is a file, not a folder"
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        return f"--out {out}: cannot create the folder ({err.strerror})"
    try:
        with tempfile.TemporaryFile(dir=out):
            pass
    except OSError as err:
        return f"--out {out} is not writable ({err.strerror})"
    free = shutil.disk_usage(out).free
    if free < MIN_FREE_BYTES:
        return (f"--out {out} has {free / 2**20:.1f} MiB free; a run needs at least "
                f"{MIN_FREE_BYTES // 2**20} MiB")
    return None


def file_system_error(err: OSError) -> str | None:
    """A one-line message for the file-system errors a user can fix (full disk, read-only or
    forbidden folder), or None for the others (a bug: they keep their traceback)."""
    import errno

    from gsrl_jax.io_utils import DiskFullError

    if isinstance(err, DiskFullError):
        return str(err)
    fixable = (errno.ENOSPC, errno.EDQUOT, errno.EFBIG, errno.EROFS, errno.EACCES, errno.EPERM,
               errno.ENOTDIR, errno.EISDIR)
    if err.errno not in fixable:
        return None
    where = f": {err.filename}" if err.filename else ""
    return f"{err.strerror or err}{where}"


def missing_stages() -> list[tuple[str, str]]:
    return [(name, mod) for name, mod in STAGE_MODULES if importlib.util.find_spec(mod) is None]


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.dataset is not None and not args.dataset.is_file():
        print(f"run.py: error: --dataset {args.dataset} is not a file", file=sys.stderr)
        return 2
    problem = check_out(args.out)
    if problem:
        print(f"run.py: error: {problem}", file=sys.stderr)
        return 2
    from experiments.presets import PRESETS as PRESET_TABLE, apply_overrides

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
    from experiments import eval_robosuite, pipeline, run_keys
    from gsrl_jax.data.robomimic_io import DatasetError

    try:
        rc = pipeline.run(args)
        if rc == 0 and args.backend == "robosuite":  # the robosuite backend scores the final checkpoint
            eval_robosuite.evaluate_run(pipeline.run_dir(args, args.preset_obj), workers=args.robosuite_workers)
        return rc
    except (DatasetError, run_keys.StaleRunError, pipeline.RunLockedError, eval_robosuite.RunFolderError) as err:
        print(f"run.py: error: {err}", file=sys.stderr)
        return 2
    except OSError as err:
        message = file_system_error(err)
        if message is None:
            raise
        print(f"run.py: error: {message}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
