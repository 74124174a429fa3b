#!/usr/bin/env python3
"""Run a grid of run.py configurations (the paper's Table I grid by default), one after another.

    python experiments/sweep.py --tasks lift --algos bcq iql iris --modalities image points voxels gaussians \
        --seeds 0 1 2 --preset gpu --out runs [--dry-run] [-- extra run.py args]

Each configuration is a separate run.py process, so a crash or a kill stops only that run; a
finished run is skipped (run.py reports it complete), an interrupted one resumes. The datasets
and encoders under --out/cache are shared by the grid. Then: python experiments/table.py OUT.
"""

from __future__ import annotations

import argparse
import itertools
import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent

from experiments.run import ALGOS, MODALITIES, PRESETS, TASKS


def commands(args, extra: list[str]) -> list[list[str]]:
    grid = itertools.product(args.tasks, args.algos, args.modalities, args.seeds)
    return [[sys.executable, str(HERE / "run.py"), "--task", t, "--algo", a, "--modality", m,
             "--seed", str(s), "--preset", args.preset, "--out", str(args.out), *extra]
            for t, a, m, s in grid]


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    extra = argv[argv.index("--") + 1:] if "--" in argv else []
    argv = argv[: argv.index("--")] if "--" in argv else argv
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--tasks", nargs="+", choices=TASKS, default=["lift"])
    p.add_argument("--algos", nargs="+", choices=ALGOS, default=list(ALGOS))
    p.add_argument("--modalities", nargs="+", choices=MODALITIES, default=list(MODALITIES))
    p.add_argument("--seeds", nargs="+", type=int, default=[0])
    p.add_argument("--preset", choices=PRESETS, default="cpu")
    p.add_argument("--out", type=Path, default=Path("runs"))
    p.add_argument("--dry-run", action="store_true", help="print the commands, run nothing")
    args = p.parse_args(argv)
    if any(s < 0 for s in args.seeds):
        p.error(f"seeds must be non-negative, got {args.seeds}")
    cmds = commands(args, extra)
    failed = []
    for i, cmd in enumerate(cmds, 1):
        print(f"[sweep {i}/{len(cmds)}] {' '.join(cmd[1:])}", flush=True)
        if not args.dry_run and subprocess.call(cmd) != 0:
            failed.append(" ".join(cmd[2:]))
    if failed:
        print(f"[sweep] {len(failed)} of {len(cmds)} runs failed:\n  " + "\n  ".join(failed), file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
