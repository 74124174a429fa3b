"""The gpu_fast preset's code path end to end on the CPU, at tiny sizes through --set.

Every size that sets the cost is overridden, and everything else is gpu_fast's own: its
networks (full size), learning-rate floor, planner KL, raster capacity and evaluation protocol
fields. IRIS on Gaussians is the README's main job, so this also runs the default modality's
whole path: demos, multi-view renders, both encoder stages, the encoded dataset, the learner
and a batched rollout with the encoder inside. It also turns on the object pretraining with
re-placed views and a frozen encoder (which no preset enables yet), so that the learner trains
on precomputed features drawn on the device while the rollout runs the encoder live.
"""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

from experiments.presets import GPU_FAST

TINY_SIZES = ["num_demos=2", "demo_batch_size=2", "demo_horizon=120", "image_size=16", "multiview_states=4",
              "multiview_arc_views=2", "encoder_image_size=16", "encoder_depth_steps=2", "encoder_render_steps=2",
              "num_gaussians=64", "encoder_gaussians=64", "num_points=64", "learner_steps=2", "eval_every=2", "batch_size=4",
              "num_rollouts=2", "horizon=3", "video_envs=1", "checkpoint_every=2"]
PRETRAINING = ["object_pretrain_steps=2", "freeze_pretrained_encoder=true", "object_pretrain_replacements=1"]


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    out = tmp_path_factory.mktemp("gpu_fast")
    env = dict(os.environ, GSRL_JAX_CACHE=str(out / "machine_cache"))
    args = ["--task", "lift", "--algo", "iris", "--modality", "gaussians", "--preset", "gpu_fast"]
    for item in TINY_SIZES + PRETRAINING:
        args += ["--set", item]
    proc = subprocess.run([sys.executable, str(ROOT / "experiments" / "run.py"), *args, "--out", str(out)],
                          capture_output=True, text=True, cwd=ROOT, env=env, timeout=1800)
    assert proc.returncode == 0, proc.stderr[-4000:]
    return out, json.loads((out / "lift_iris_gaussians_seed0_gpu_fast" / "results.json").read_text())


def test_gpu_fast_runs_every_stage(run):
    _, results = run
    preset = results["config"]["preset"]
    assert preset["name"] == "gpu_fast" and preset["small_networks"] is False
    assert preset["learner_lr_floor"] == GPU_FAST.learner_lr_floor
    # batches are drawn on the device from the dataset held there (data.device_sampler)
    assert preset["sample_on_device"] is True
    assert [e["step"] for e in results["evaluations"]] == [2]
    assert results["encoder"]["steps"] == 4 and results["num_gaussians"] == 64
    for stage in ("dataset", "encoder", "encode_dataset", "evaluate", "learner_train"):
        assert results["timings_s"][stage] > 0, stage


def test_results_book_compile_seconds_per_stage(run):
    """results.json says where compiling went: per stage, and the slowest jitted functions."""
    _, results = run
    compile_s = results["compile_s"]
    assert compile_s["per_stage"]["evaluate"] > 0 and compile_s["per_stage"]["learner"] > 0
    top = compile_s["top_functions"]
    assert top and all(v["total"] >= v.get("backend", 0.0) >= 0 for v in top.values())
    # the rollout's compile is part of the evaluation stage's wall time
    assert compile_s["per_stage"]["evaluate"] <= results["timings_s"]["evaluate"] * 1.05


def test_the_frozen_pretrained_encoder_trains_on_precomputed_features(run):
    out, results = run
    workdir = out / "lift_iris_gaussians_seed0_gpu_fast"
    pretraining = results["config"]["object_pretraining"]
    assert pretraining["steps"] == 2 and pretraining["replaced_per_batch"] > 0
    for stage in ("object_replacements", "encode_replacements", "object_pretrain", "frozen_features"):
        assert results["timings_s"][stage] > 0, stage
    import h5py

    from gsrl_jax.rl import iris

    with h5py.File(workdir / "frozen_features.hdf5", "r") as f:
        demo = f["data"][sorted(f["data"])[0]]
        assert list(demo["obs"]) == [iris.FROZEN_FEATURES_KEY]
    with h5py.File(workdir / "encoded_replacements.hdf5", "r") as f:
        assert "gaussians" in f["data"][sorted(f["data"])[0]]["obs"]
