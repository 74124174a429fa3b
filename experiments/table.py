#!/usr/bin/env python3
"""Build the paper's tables from a folder of run results, ours beside the paper's numbers.

    python experiments/table.py RESULTS_DIR [--table 1 2 3 4]

Every `results.json` under RESULTS_DIR (written by run.py) is one (task, algo, modality, seed)
run; a cell reports mean +- std over seeds of each run's best evaluation (robomimic's protocol).
Table III rows come from runs whose config names `encoder_steps`; Table IV from the
`encoder_eval.json` files the encoder benchmark writes.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
from collections import defaultdict
from pathlib import Path


from experiments import paper_numbers as paper

REQUIRED_KEYS = ("task", "algo", "modality", "seed", "best_success_rate")


def load_runs(root: Path) -> list[dict]:
    runs = []
    for path in sorted(root.rglob("results.json")):
        try:
            record = json.loads(path.read_text())
        except json.JSONDecodeError as err:
            raise ValueError(f"{path}: not valid JSON ({err})") from None
        missing = [k for k in REQUIRED_KEYS if k not in record]
        if missing:
            raise ValueError(f"{path}: results file lacks keys {missing}")
        record["_path"] = str(path)
        runs.append(record)
    return runs


def mean_std(values: list[float]) -> tuple[float, float]:
    return statistics.fmean(values), (statistics.pstdev(values) if len(values) > 1 else 0.0)


def _cell(values: list[float] | None) -> str:
    if not values:
        return "-"
    m, s = mean_std([100.0 * v for v in values])
    return f"{m:.1f}±{s:.1f} (n={len(values)})"


def table1(runs: list[dict]) -> str:
    grouped: dict[tuple, list[float]] = defaultdict(list)
    for r in runs:
        if r.get("table", "1") == "1":
            grouped[(r["task"], r["algo"], r["modality"])].append(r["best_success_rate"])
    tasks = [t for t in paper.TASKS if any(k[0] == t for k in grouped)] or list(paper.TASKS)
    header = "| modality | " + " | ".join(f"{t} {a}" for t in tasks for a in paper.ALGOS) + " |"
    lines = ["**Table I** success rate %, ours (paper)", header,
             "|" + "---|" * (1 + 3 * len(tasks))]
    for mod in paper.MODALITIES:
        cells = []
        for t in tasks:
            for a in paper.ALGOS:
                pm, ps = paper.TABLE1[(t, a, mod)]
                cells.append(f"{_cell(grouped.get((t, a, mod)))} ({pm:.1f}±{ps:.1f})")
        lines.append(f"| {mod} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def table2(runs: list[dict]) -> str:
    grouped: dict[tuple, list[float]] = defaultdict(list)
    for r in runs:
        if r["algo"] == "bcq" and r["modality"] == "gaussians" and r.get("num_gaussians"):
            grouped[(r["task"], int(r["num_gaussians"]))].append(r["best_success_rate"])
    lines = ["**Table II** BCQ success % vs number of Gaussians, ours (paper)",
             "| task | 2048 | 4096 | 8192 |", "|---|---|---|---|"]
    for task, paper_row in paper.TABLE2.items():
        cells = [f"{_cell(grouped.get((task, n)))} ({paper_row[n]:.1f})" for n in (2048, 4096, 8192)]
        lines.append(f"| {task} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def table3(runs: list[dict]) -> str:
    grouped: dict[int, dict] = defaultdict(lambda: defaultdict(list))
    for r in runs:
        steps = (r.get("encoder") or {}).get("steps")
        if r["algo"] == "bcq" and r["modality"] == "gaussians" and steps:
            grouped[int(steps)][r["task"]].append(r["best_success_rate"])
            if (r.get("encoder") or {}).get("psnr") is not None:
                grouped[int(steps)]["psnr"].append(r["encoder"]["psnr"])
    lines = ["**Table III** encoder steps -> PSNR, BCQ success %, ours (paper)",
             "| steps | PSNR | lift | can | square |", "|---|---|---|---|---|"]
    for steps, (ppsnr, pl, pc, ps) in paper.TABLE3.items():
        lines.append(f"| {steps} (paper) | {ppsnr} | {pl} | {pc} | {ps} |")
    for steps in sorted(grouped):
        g = grouped[steps]
        psnr = f"{statistics.fmean(g['psnr']):.2f}" if g["psnr"] else "-"
        lines.append(f"| {steps} (ours) | {psnr} | {_cell(g.get('lift'))} | {_cell(g.get('can'))} | {_cell(g.get('square'))} |")
    return "\n".join(lines)


def table4(root: Path) -> str:
    ours: dict[str, dict] = {}
    for path in sorted(root.rglob("encoder_eval*.json")):
        record = json.loads(path.read_text())
        for variant, metrics in (record.get("ablations") or {}).items():
            ours[variant] = metrics
    lines = ["**Table IV** encoder ablations, ours (paper)", "| variant | PSNR | SSIM | LPIPS |",
             "|---|---|---|---|"]
    for variant, (p_psnr, p_ssim, p_lpips) in paper.TABLE4.items():
        m = ours.get(variant, {})
        fmt = lambda k, d: f"{m[k]:.{d}f}" if m.get(k) is not None else "-"  # noqa: E731
        lines.append(f"| {variant} | {fmt('psnr', 2)} ({p_psnr}) | {fmt('ssim', 3)} ({p_ssim}) | "
                     f"{fmt('lpips', 3)} ({p_lpips}) |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("results", type=Path, help="folder searched recursively for results.json files")
    p.add_argument("--table", nargs="+", type=int, choices=(1, 2, 3, 4), default=[1, 2, 3, 4])
    p.add_argument("--preset", default=None, help="only runs of this preset (needed when the folder mixes presets)")
    args = p.parse_args(argv)
    if not args.results.is_dir():
        p.error(f"results folder {args.results} does not exist")
    try:
        runs = load_runs(args.results)
    except ValueError as err:
        print(f"table.py: error: {err}", file=sys.stderr)
        return 2
    # A cpu-preset run and a gpu-preset run of one cell are different experiments: never average them.
    preset_of = lambda r: str(r.get("preset", "unnamed"))  # noqa: E731
    presets = sorted({preset_of(r) for r in runs})
    if args.preset is not None:
        runs = [r for r in runs if preset_of(r) == args.preset]
        presets = [args.preset]
    elif len(presets) > 1:
        print(f"table.py: error: {args.results} mixes runs of presets {presets}; choose one with --preset",
              file=sys.stderr)
        return 2
    blocks = {1: lambda: table1(runs), 2: lambda: table2(runs), 3: lambda: table3(runs),
              4: lambda: table4(args.results)}
    print(f"{len(runs)} runs under {args.results}, preset {', '.join(presets) or '-'}\n")
    print("\n\n".join(blocks[t]() for t in args.table))
    return 0


if __name__ == "__main__":
    sys.exit(main())
