"""Where a Lift policy's features put the cube: on the demos' states and in its own rollouts.

For a run trained with the auxiliary object loss (`aux_object_weight` > 0; gsrl_jax.rl.object_targets)
the learner holds a linear head that reads robosuite's object state back from IRIS's features.
This script applies that head
  - to every step of the run's encoded dataset (the states it trained on), and
  - to every step of the run's final policy rolled out at its evaluation key
    (rollout_outcomes.paths, so the rollouts are the run's own),
and reports how far the read-out cube (its offset from the hand, and its world position) lies
from the true one. A policy whose features place the cube well on the demos and badly in its
rollouts has learned the demos' placements, not the cube.

With `--fit-linear` the head is instead a least-squares fit (ridge, on standardized features)
of the object state on IRIS's features over every step of the encoded dataset, so any IRIS run
can be read: one without the auxiliary loss, or one whose encoder was pretrained on the object
state and then frozen (Preset.object_pretrain_steps), whose features a linear head reads by
construction.

    python benchmarks/rollout_object_readout.py RUN_DIR [--fit-linear] [--out FILE]
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path

import gsrl_jax  # noqa: F401  (XLA flags before jax starts)

import h5py
import jax.numpy as jnp
import numpy as np

from gsrl_jax.data.object_shift import LAYOUTS
from harness import write_results
from rollout_outcomes import paths

LIFT = LAYOUTS["lift"]
# robosuite's Lift `object` observation: cube_pos (3), cube_quat (4), gripper_to_cube_pos (3)
CUBE_POS, CUBE_FROM_HAND = slice(*LIFT.position), slice(*LIFT.offsets[0])
PROPRIO = ("robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos")


def dataset_steps(run_dir: Path):
    """Every step of the run's encoded dataset: (policy observations, the object state)."""
    obs, objects = {k: [] for k in PROPRIO + ("gaussians",)}, []
    with h5py.File(run_dir / "encoded_dataset.hdf5", "r") as f:
        for name in f["data"]:
            g = f[f"data/{name}/obs"]
            for k in obs:
                obs[k].append(g[k][:])
            objects.append(g["object"][:])
    return {k: np.concatenate(v) for k, v in obs.items()}, np.concatenate(objects)


RIDGE = 1e-3  # on standardized features: keeps near-constant features from blowing the fit up


def in_chunks(fn, obs: dict, n: int, chunk: int = 256) -> np.ndarray:
    """fn over the first n rows of obs, `chunk` rows at a time (bounded memory), concatenated."""
    return np.concatenate([np.asarray(fn({k: jnp.asarray(v[i:i + chunk]) for k, v in obs.items()}))
                           for i in range(0, n, chunk)])


def fit_linear_readout(state, obs: dict, objects: np.ndarray):
    """readout(state, obs) -> object state, a ridge fit of `objects` on IRIS's features of
    `state` over the dataset's observations `obs`."""
    from gsrl_jax.rl import iris

    feats = in_chunks(lambda o: iris.features(state, o), obs, len(objects)).astype(np.float64)
    x = np.concatenate([feats, np.ones((len(feats), 1))], axis=1)
    weights = np.linalg.solve(x.T @ x + RIDGE * len(x) * np.eye(x.shape[1]), x.T @ objects.astype(np.float64))
    w, b = jnp.asarray(weights[:-1], jnp.float32), jnp.asarray(weights[-1], jnp.float32)
    return lambda state, obs: iris.features(state, obs) @ w + b


def make_readout():
    from gsrl_jax.rl import iris, moments, object_targets

    def readout(state, obs):
        if state.object_moments is None:
            raise SystemExit("this run has no object head: it was trained with aux_object_weight = 0")
        head = object_targets.ObjectHead(state.object_moments.mean.shape[0])
        z = head.apply({"params": state.actor.params["object_head"]}, iris.features(state, obs))
        return moments.unstandardize(state.object_moments, z)

    return readout


def median_cm(x) -> float | None:
    return float(np.median(x) * 100) if np.size(x) else None


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("run_dir", type=Path)
    ap.add_argument("--checkpoint", default="final")
    ap.add_argument("--fit-linear", action="store_true",
                    help="read with a least-squares head fit on the dataset, not the run's auxiliary head")
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()
    obs, objects = dataset_steps(args.run_dir)
    readouts = []  # the readout made from the restored state, for the dataset's steps below

    def reader_for(state):
        readout = fit_linear_readout(state, obs, objects) if args.fit_linear else make_readout()
        readouts.append(readout)
        return lambda state, obs: jnp.concatenate([readout(state, obs), obs["robot0_eef_pos"]], -1)

    results, step, p, cube0, cube, eef, grip, success, seconds, pred = paths(args.run_dir, args.checkpoint,
                                                                          readout_for=reader_for)
    readout = readouts[0]
    # the readout sees the observation before each step; the recorded cube is after it
    cube_before = np.concatenate([cube0[:, None], cube[:, :-1]], axis=1)
    hand_before = pred[..., -3:]
    pred = pred[..., :-3]
    offset_err = np.linalg.norm(pred[..., CUBE_FROM_HAND] - (cube_before - hand_before), axis=-1)
    pos_err = np.linalg.norm(pred[..., CUBE_POS] - cube_before, axis=-1)
    near = np.linalg.norm(cube_before - hand_before, axis=-1) < 0.05
    ok = success.any(axis=1)

    got = in_chunks(lambda o: readout(p.state, o), obs, len(objects))
    data_err = np.linalg.norm(got[:, CUBE_FROM_HAND] - objects[:, CUBE_FROM_HAND], axis=-1)

    report = {
        "head": "least-squares fit on the dataset" if args.fit_linear else "the run's auxiliary head",
        "success": int(ok.sum()), "rollouts": int(p.n), "step": step,
        "cube_from_hand_error_cm": {
            "dataset_steps": median_cm(data_err),
            "rollouts_all_steps": median_cm(offset_err),
            "rollouts_hand_within_5cm": median_cm(offset_err[near]),
            "successful_rollouts": median_cm(offset_err[ok]),
            "failed_rollouts": median_cm(offset_err[~ok]),
        },
        "cube_position_error_cm_first_10_steps": {
            "successful_rollouts": median_cm(pos_err[ok, :10]),
            "failed_rollouts": median_cm(pos_err[~ok, :10]),
        },
        "cube_start_spread_cm": float(np.linalg.norm(cube0[:, :2] - cube0[:, :2].mean(0), axis=-1).mean() * 100),
    }
    print(json.dumps(report, indent=1))
    if args.out:
        write_results(args.out, {"run_dir": str(args.run_dir), **report, "seconds": seconds,
                                 "machine": platform.processor() or platform.machine(),
                                 "date": time.strftime("%Y-%m-%d")})


if __name__ == "__main__":
    main()
