"""run.py end to end on the tiny preset: every stage runs, artifacts appear, a rerun resumes.

One module-scoped run (2 demos, 2 gradient steps, 2 rollouts of 3 steps) then a second call with
more steps that must resume from the first's checkpoint instead of starting over. BCQ on voxels:
the tiny preset pretrains the encoder on the object state and freezes it, so BCQ trains on the
voxel encoder's features computed once from the images and depth.
"""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
BASE = ["--task", "lift", "--algo", "bcq", "--modality", "voxels", "--preset", "tiny"]


def _run(args, out: Path) -> subprocess.CompletedProcess:
    env = dict(os.environ)
    env["GSRL_JAX_CACHE"] = str(out / "machine_cache")
    return subprocess.run([sys.executable, str(ROOT / "experiments" / "run.py"), *args, "--out", str(out)],
                          capture_output=True, text=True, cwd=ROOT, env=env, timeout=1500)


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    out = tmp_path_factory.mktemp("e2e")
    first = _run(BASE + ["--set", "learner_steps=2"], out)
    assert first.returncode == 0, first.stderr[-4000:]
    second = _run(BASE + ["--set", "learner_steps=4"], out)
    assert second.returncode == 0, second.stderr[-4000:]
    return out, first, second


def test_artifacts(runs):
    out, first, _ = runs
    workdir = out / "lift_bcq_voxels_seed0_tiny"
    results = json.loads((workdir / "results.json").read_text())
    for key in ("task", "algo", "modality", "seed", "evaluations", "best_success_rate",
                "final_success_rate", "config", "versions", "timings_s"):
        assert key in results
    assert 0.0 <= results["best_success_rate"] <= 1.0
    assert results["evaluations"][-1]["num_rollouts"] == 2
    assert (workdir / "learning_curve.png").stat().st_size > 1000
    assert (workdir / "rollouts.gif").read_bytes()[:3] == b"GIF"
    assert (workdir / "metrics.csv").read_text().startswith("step,")
    assert any((workdir / "tb").iterdir())
    datasets = list((out / "cache" / "datasets").glob("*.hdf5"))
    assert len(datasets) == 1
    import h5py
    import numpy as np

    with h5py.File(datasets[0]) as f:  # images re-rendered from states see the scene, not background
        depth = f["data/demo_0/obs/agentview_depth"][:]
        image = f["data/demo_0/obs/agentview_image"][:]
    assert np.mean(depth < 5.0) > 0.9 and image.mean() > 20
    assert "best success" in first.stdout
    assert results["config"]["object_pretraining"]["steps"] == 2  # BCQ starts from the pretrained encoder
    with h5py.File(workdir / "frozen_features.hdf5") as f:  # and trains on its features
        assert list(f["data/demo_0/obs"]) == ["frozen_features"]


def test_rerun_resumes_from_checkpoint(runs):
    out, _, second = runs
    assert "resumed learner at step 2" in second.stdout
    results = json.loads((out / "lift_bcq_voxels_seed0_tiny" / "results.json").read_text())
    assert [e["step"] for e in results["evaluations"]] == [2, 4]
    assert "'reused': True" in second.stdout or '"reused": true' in second.stdout


def test_resumed_run_keeps_timings_and_video(runs):
    """A process that resumes sums the earlier processes' stage times into results.json."""
    out, _, _ = runs
    results = json.loads((out / "lift_bcq_voxels_seed0_tiny" / "results.json").read_text())
    timings = results["timings_s"]
    assert timings["processes"] == 2
    assert timings["total"] >= timings["dataset"] + timings["learner_train"] > 0
    assert Path(results["artifacts"]["video"]).read_bytes()[:3] == b"GIF"


def test_table_reads_the_results(runs):
    out, _, _ = runs
    table = subprocess.run([sys.executable, str(ROOT / "experiments" / "table.py"), str(out), "--table", "1"],
                           capture_output=True, text=True, check=True)
    assert "1 runs under" in table.stdout
    assert "(n=1)" in table.stdout  # the lift/bcq/voxels cell is filled


def test_dataset_that_is_not_robomimic(tmp_path):
    bogus = tmp_path / "not_a_dataset.hdf5"
    bogus.write_bytes(b"this is not hdf5")
    out = _run(BASE + ["--dataset", str(bogus)], tmp_path)
    assert out.returncode == 2
    assert "cannot be opened as HDF5" in out.stderr


def test_bad_preset_override(tmp_path):
    out = _run(BASE + ["--set", "learner_stepz=3"], tmp_path)
    assert out.returncode == 2 and "expected FIELD=VALUE" in out.stderr


def test_process_resuming_after_the_last_evaluation(runs):
    """Killed after its final checkpoint but before results.json: the next process evaluates
    nothing, yet reports every evaluation, the video of the last one and all the time spent."""
    out, _, _ = runs
    workdir = out / "lift_bcq_voxels_seed0_tiny"
    before = json.loads((workdir / "results.json").read_text())
    (workdir / "results.json").unlink()
    third = _run(BASE + ["--set", "learner_steps=4"], out)
    assert third.returncode == 0, third.stderr[-4000:]
    assert "eval @" not in third.stdout
    results = json.loads((workdir / "results.json").read_text())
    assert results["evaluations"] == before["evaluations"]
    assert results["artifacts"]["video"] == before["artifacts"]["video"] is not None
    assert results["timings_s"]["processes"] == 3
    assert results["timings_s"]["learner_train"] >= 0.9 * before["timings_s"]["learner_train"]
