"""Sharded learner updates and evaluation equal their single-device versions (4 fake CPU devices)."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

HERE = Path(__file__).resolve().parent


CASES = ("regression_update", "rollout_equality", "indivisible_batch_message", "learner_updates",
         "evaluator_rollouts")


@pytest.fixture(scope="module")
def results() -> dict:
    """All cases in one subprocess: the fake device count must be set before jax starts."""
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    env["PYTHONPATH"] = os.pathsep.join([str(HERE.parent), env.get("PYTHONPATH", "")])
    out = subprocess.run([sys.executable, str(HERE / "parallel_cases.py"), *CASES],
                         capture_output=True, text=True, env=env, timeout=1500)
    assert out.returncode == 0, out.stderr[-3000:]
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_sharded_update_equals_single_device(results):
    r = results["regression_update"]
    assert r["devices"] == 4
    assert r["param_specs"] in (["P()"], ["PartitionSpec()"])  # parameters stay replicated
    assert r["param_diff"] < 1e-5
    for single, sharded in r["losses"]:
        assert sharded == pytest.approx(single, rel=1e-5, abs=1e-7)
    assert r["losses"][-1][0] < r["losses"][0][0]  # and it actually trains


def test_sharded_rollout_equals_unsharded(results):
    r = results["rollout_equality"]
    assert r["num_shards"] == 4
    assert r["diff"] < 1e-6


def test_indivisible_batch_is_rejected_with_shape(results):
    r = results["indivisible_batch_message"]
    assert r["message"] and "(6, 2)" in r["message"] and "4 devices" in r["message"]


@pytest.mark.parametrize("algo", ["bcq", "iql"])
def test_sharded_learner_update_equals_single_device(results, algo):
    r = results["learner_updates"][algo]
    # Losses (computed from the whole global batch) agree to float rounding, relative to their
    # size where it is above 1. A parameter whose gradient is ~0 may take Adam's full step
    # (~lr * sign(g)) either way when rounding flips the sign, so it may differ by up to 2 lr a
    # step (the set keypoints' softmax leaves a few such parameters); all but a few of them
    # must agree to half a step.
    assert r["metric_diff"] < 1e-4
    assert r["param_diff"] <= 2.0 * r["lr"] * r["steps"]
    assert r["fraction_over_half_lr"] < 0.01


def test_sharded_evaluation_equals_unsharded(results):
    r = results["evaluator_rollouts"]
    assert r["num_shards"] == 4
    assert r["same_success"] and r["same_length"]
    assert r["success_rate"] > 0.5  # the proportional policy reaches the goal: the test can see success
