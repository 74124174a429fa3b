"""Does a trained IRIS policy's own encoder know where the cube is? A linear probe of its features.

For each learner checkpoint of a Gaussians run (run.py's RUN_DIR), IRIS's encoder features z(s)
(proprioception plus the set encoder's output, standardized as the planner and actor see them)
are computed on every step of the run's encoded dataset, and a ridge regression from z(s) to the
cube's position relative to the hand (robosuite's `gripper_to_cube_pos`) is fitted on the first
demos and scored on the held-out last ones. Two baselines frame it: the same probe on an
untrained encoder (step 0) and on the proprioception alone. `benchmarks/set_encoder_probe.py`
gives the other end: a set encoder trained for this target.

    python benchmarks/policy_feature_probe.py RUN_DIR [--test-demos 2] [--ckpt-dir DIR] [--out FILE]
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path

import gsrl_jax  # noqa: F401  (XLA flags before jax starts)

import jax
import jax.numpy as jnp
import numpy as np

from experiments.learner_configs import learner_config
from experiments.presets import apply_overrides, preset_from_record
from gsrl_jax.data.robomimic_io import RobomimicDataset
from gsrl_jax.rl import checkpoint, iris, policy_average
from harness import write_results

TARGET = "gripper_to_cube_pos"


def read(path: Path, names: list[str], keys: list[str]) -> dict[str, np.ndarray]:
    with RobomimicDataset(path) as data:
        return {k: np.concatenate([data.read(n, f"obs/{k}") for n in names]) for k in keys}


def ridge_error_cm(x_train, y_train, x_test, y_test, alpha: float = 1e-3) -> float:
    """Mean Euclidean held-out error (cm) of a ridge fit with a bias."""
    def design(x):
        return np.concatenate([x, np.ones((len(x), 1))], axis=1)
    a = design(x_train)
    w = np.linalg.solve(a.T @ a + alpha * len(a) * np.eye(a.shape[1]), a.T @ y_train)
    return float(100 * np.linalg.norm(design(x_test) @ w - y_test, axis=-1).mean())


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("run_dir", type=Path)
    p.add_argument("--test-demos", type=int, default=2)
    p.add_argument("--ckpt-dir", type=Path, default=None,
                   help="learner checkpoints to probe (default RUN_DIR/learner/ckpt), e.g. cpu_preset_diag.py "
                        "--save-checkpoints on the run's encoded dataset with another IRIS setting")
    p.add_argument("--preset-set", action="append", default=[], metavar="FIELD=VALUE",
                   help="the preset the checkpoints were trained with differs from the run's in this field "
                        "(e.g. set_keypoints=8 for cpu_preset_diag.py checkpoints of the present cpu preset)")
    p.add_argument("--out", type=Path)
    args = p.parse_args()

    results = json.loads((args.run_dir / "results.json").read_text())
    if results.get("algo") != "iris" or results.get("modality") != "gaussians":
        raise SystemExit(f"{args.run_dir}: the probe reads IRIS runs on Gaussians, got "
                         f"{results.get('algo')} on {results.get('modality')}")
    preset = apply_overrides(preset_from_record(results["config"]["preset"]), args.preset_set)
    encoded = args.run_dir / "encoded_dataset.hdf5"
    with RobomimicDataset(encoded) as data:
        names = data.demo_names()
    train_names, test_names = names[: -args.test_demos], names[-args.test_demos:]
    proprio = ["robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos"]
    obs = {split: read(encoded, ns, proprio + ["gaussians"]) for split, ns in
           (("train", train_names), ("test", test_names))}
    target = {split: read(Path(results["dataset"]), ns, [TARGET])[TARGET] for split, ns in
              (("train", train_names), ("test", test_names))}

    config = learner_config("iris", preset)
    spec = {k: jax.ShapeDtypeStruct(v.shape[1:], jnp.float32) for k, v in obs["train"].items()}
    template = iris.init(jax.random.PRNGKey(0), spec, 7, config)
    # the features the policy acts with: the averaged encoder where the preset keeps one
    features = jax.jit(lambda state, obs: iris.features(policy_average.policy_view(state), obs))

    def probe(state) -> float:
        z = {s: np.concatenate([np.asarray(features(state, {k: jnp.asarray(v[i:i + 64]) for k, v in obs[s].items()}))
                                for i in range(0, len(target[s]), 64)]) for s in ("train", "test")}
        return ridge_error_cm(z["train"], target["train"], z["test"], target["test"])

    ckpt_dir = args.ckpt_dir or args.run_dir / "learner" / "ckpt"
    rows = [{"step": 0, "heldout_error_cm": probe(template), "what": "untrained encoder"}]
    print(f"[probe] untrained encoder: {rows[0]['heldout_error_cm']:.2f} cm", flush=True)
    for step in checkpoint.all_steps(ckpt_dir):
        err = probe(checkpoint.restore(ckpt_dir, template, step))
        rows.append({"step": step, "heldout_error_cm": err, "what": "trained encoder"})
        print(f"[probe] step {step}: {err:.2f} cm", flush=True)
    only_proprio = ridge_error_cm(np.concatenate([obs["train"][k] for k in proprio], 1), target["train"],
                                  np.concatenate([obs["test"][k] for k in proprio], 1), target["test"])
    mean_guess = float(100 * np.linalg.norm(target["test"] - target["train"].mean(0), axis=-1).mean())
    print(f"[probe] proprioception alone: {only_proprio:.2f} cm; the training mean: {mean_guess:.2f} cm")
    report = {"benchmark": "policy_feature_probe", "run_dir": str(args.run_dir), "ckpt_dir": str(ckpt_dir), "train_demos": train_names,
              "test_demos": test_names, "target": TARGET, "rows": rows, "proprio_only_cm": only_proprio,
              "mean_guess_cm": mean_guess, "evaluations": results["evaluations"],
              "device": jax.devices()[0].device_kind, "jax": jax.__version__,
              "python": platform.python_version(), "date": time.strftime("%Y-%m-%d")}
    if args.out:
        write_results(args.out, report)
        print(f"[probe] wrote {args.out}")


if __name__ == "__main__":
    main()
