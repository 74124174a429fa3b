"""The sweep helper expands the grid; table.py aggregates seeds and rejects bad results files."""

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_sweep_dry_run_lists_the_grid(tmp_path):
    out = subprocess.run([sys.executable, str(ROOT / "experiments" / "sweep.py"), "--algos", "bcq", "iris",
                          "--modalities", "points", "gaussians", "--seeds", "0", "1", "--out", str(tmp_path),
                          "--dry-run", "--", "--set", "learner_steps=5"],
                         capture_output=True, text=True, check=True)
    lines = [l for l in out.stdout.splitlines() if l.startswith("[sweep")]
    assert len(lines) == 8 and lines[0].startswith("[sweep 1/8]")
    assert all("--set learner_steps=5" in l for l in lines)
    assert not any(tmp_path.iterdir())  # a dry run writes nothing


def _write(path: Path, record: dict) -> None:
    path.mkdir(parents=True)
    (path / "results.json").write_text(json.dumps(record))


def test_table_mean_and_std_over_seeds(tmp_path):
    for seed, best in ((0, 0.9), (1, 0.7)):
        _write(tmp_path / f"r{seed}", {"task": "lift", "algo": "bcq", "modality": "gaussians", "seed": seed,
                                        "best_success_rate": best, "num_gaussians": 4096})
    out = subprocess.run([sys.executable, str(ROOT / "experiments" / "table.py"), str(tmp_path)],
                         capture_output=True, text=True, check=True).stdout
    assert "80.0±10.0 (n=2) (98.5±1.5)" in out  # ours (population std) beside the paper's Lift/BCQ
    assert "| lift | - (98.5) | 80.0±10.0 (n=2) (99.0) | - (98.5) |" in out  # Table II, 4096 column


def test_table_names_a_bad_results_file(tmp_path):
    _write(tmp_path / "bad", {"task": "lift", "algo": "bcq"})
    out = subprocess.run([sys.executable, str(ROOT / "experiments" / "table.py"), str(tmp_path)],
                         capture_output=True, text=True)
    assert out.returncode == 2 and "lacks keys" in out.stderr and "bad" in out.stderr


def test_table_never_averages_two_presets(tmp_path):
    for preset, best in (("cpu", 0.2), ("gpu", 0.9)):
        _write(tmp_path / preset, {"task": "lift", "algo": "iris", "modality": "gaussians", "seed": 0,
                                   "best_success_rate": best, "preset": preset})
    table = [sys.executable, str(ROOT / "experiments" / "table.py"), str(tmp_path)]
    mixed = subprocess.run(table, capture_output=True, text=True)
    assert mixed.returncode == 2 and "['cpu', 'gpu']" in mixed.stderr and "--preset" in mixed.stderr
    out = subprocess.run(table + ["--preset", "cpu", "--table", "1"], capture_output=True, text=True, check=True).stdout
    assert "1 runs under" in out and "preset cpu" in out and "20.0±0.0 (n=1) (100.0±0.0)" in out
