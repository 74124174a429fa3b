"""How fast does a policy's set encoder learn where the cube is? A probe on a run's own data.

A set encoder (the policy's `ObsEncoder` on Gaussians, plus a linear head) regresses the cube's
position relative to the hand (robosuite's `gripper_to_cube_pos`) from the frozen encoder's
Gaussians and the proprioception, on the first `--train-demos` demos, and is scored on held-out
demos. It isolates the perception half of an IRIS update: if this probe cannot place the cube
within a few centimetres in the learner's step budget, no actor trained through it can grasp.

Variants change what the policy is given (how many Gaussians the encoder keeps, the workspace
floor, the sample size) and the set encoder's shape, each with `--variant NAME:key=value,...`:

    python benchmarks/set_encoder_probe.py --dataset D.hdf5 --encoder ENCODER_DIR \
        --variant base: --variant floor:floor=0.805 --variant all:encoder_gaussians=0 \
        --steps 500 --out benchmarks/results/set_encoder_probe_<date>.json

keys: floor (workspace low z, m), encoder_gaussians (0 = every pixel), num_gaussians (policy set
size), resample (1: every training batch draws its sets afresh from all the kept Gaussians, as an
augmentation; the held-out sets stay fixed), masked (1: the encoder's own Gaussians, those outside
the workspace emptied and masked out of the set encoder's attention, no sampling), set_dim, set_heads, set_inducing, set_blocks,
set_keypoints, feature_dim.
"""

from __future__ import annotations

import argparse
import dataclasses
import platform
import time
from pathlib import Path

import gsrl_jax  # noqa: F401  (XLA flags before jax starts)

import jax
import jax.numpy as jnp
import numpy as np
import optax

from gsrl_jax.data import modalities
from gsrl_jax.data.robomimic_io import RobomimicDataset
from gsrl_jax.encoder.model import encode
from gsrl_jax.encoder.train import load_encoder
from harness import write_results
from gsrl_jax.nets.obs_encoder import ObsEncoderConfig, ObsEncoder
from gsrl_jax.sim.specs import TASK_SPECS, is_eye_in_hand

TARGET = "gripper_to_cube_pos"  # robosuite Lift's object observation, metres
PROPRIO = TASK_SPECS["lift"].proprio_keys
CAMERAS = TASK_SPECS["lift"].camera_names
ENCODER_KEYS = ("encoder_gaussians",)
MODALITY_KEYS = ("floor", "num_gaussians", "resample", "masked")
NET_KEYS = ("set_dim", "set_heads", "set_inducing", "set_blocks", "set_keypoints", "feature_dim")


def parse_variant(text: str) -> tuple[str, dict]:
    name, _, rest = text.partition(":")
    if not name:
        raise SystemExit(f"--variant {text!r}: expected NAME:key=value,...")
    settings = {}
    for item in filter(None, rest.split(",")):
        key, sep, value = item.partition("=")
        if not sep or key not in ENCODER_KEYS + MODALITY_KEYS + NET_KEYS:
            raise SystemExit(f"--variant {text!r}: unknown or malformed setting {item!r}; keys: "
                             f"{ENCODER_KEYS + MODALITY_KEYS + NET_KEYS}")
        settings[key] = float(value) if key == "floor" else int(value)
    return name, settings


def read_demos(path: Path, names: list[str]) -> dict[str, np.ndarray]:
    """Every step of `names`, concatenated: camera images and matrices, proprio and the target."""
    keys = [k for c in CAMERAS for k in (f"{c}_image", f"{c}_intrinsics", f"{c}_extrinsics")]
    keys += list(PROPRIO) + [TARGET]
    out = {k: [] for k in keys}
    with RobomimicDataset(path) as data:
        for name in names:
            for k in keys:
                out[k].append(data.read(name, f"obs/{k}"))
    return {k: np.concatenate(v) for k, v in out.items()}


def encode_all(steps: dict, encoder_dir: Path, encoder_gaussians: int | None, chunk: int = 32) -> np.ndarray:
    """(T, M, 14) Gaussians of every step; M = the encoder's count, or every pixel if 0."""
    params = load_encoder(encoder_dir)
    if encoder_gaussians is not None:
        params = dataclasses.replace(params, config=dataclasses.replace(
            params.config, num_gaussians=encoder_gaussians or None))
    is_hand = tuple(is_eye_in_hand(c) for c in CAMERAS)

    @jax.jit
    @jax.vmap
    def features(obs):
        images = jnp.stack([obs[f"{c}_image"] for c in CAMERAS]).astype(jnp.float32) / 255.0
        cameras = modalities.cameras_from_obs(obs, CAMERAS)
        return encode(params, images, cameras, is_hand=is_hand).features().reshape(-1, 14)

    n = len(steps[TARGET])
    outs = []
    for start in range(0, n, chunk):
        part = {k: v[start:start + chunk] for k, v in steps.items()}
        pad = chunk - len(part[TARGET])
        if pad:
            part = {k: np.concatenate([v, np.repeat(v[-1:], pad, 0)]) for k, v in part.items()}
        outs.append(np.asarray(features(part))[: chunk - pad])
    return np.concatenate(outs)


def policy_sets(gaussians: np.ndarray, floor: float, num: int, seed: int) -> tuple[np.ndarray, dict]:
    """Crop to the Lift workspace with its low z at `floor` and draw `num` per step, as the
    dataset encoding does (`modalities.masked_sample`). Also counts what the sets hold."""
    box = modalities.WORKSPACES["lift"]
    box = modalities.WorkspaceBox((box.low[0], box.low[1], floor), box.high)
    feats = jnp.asarray(gaussians)
    mask = (feats[..., -1] > 0.0) & modalities.in_workspace(feats[..., :3], box)
    keys = jax.random.split(jax.random.PRNGKey(seed), len(gaussians))
    sets, _ = jax.jit(jax.vmap(lambda k, v, m: modalities.masked_sample(k, v, m, num)))(keys, feats, mask)
    valid = np.asarray(mask.sum(-1))
    return np.asarray(sets), np.asarray(mask), {"kept_per_step_median": float(np.median(valid)),
                                                "kept_per_step_min": int(valid.min())}


def probe(sets, steps, train_idx, test_idx, net: ObsEncoderConfig, num_steps: int, batch: int,
          lr: float, eval_every: int, seed: int, pool=None) -> dict:
    """Train and score one set encoder. `pool`: (gaussians (T, M, 14), kept mask (T, M), set
    size) to draw every training batch's sets from afresh; None trains on the fixed `sets`."""
    model = ObsEncoder("gaussians", PROPRIO, net)
    head = jax.nn.initializers.zeros

    def predict(params, obs):
        feats = model.apply(params["enc"], obs)
        return feats @ params["w"] + params["b"]

    def obs_at(idx):
        return {"gaussians": jnp.asarray(sets[idx]), **{k: jnp.asarray(steps[k][idx]) for k in PROPRIO}}

    if pool is not None:
        pool_feats, pool_mask, set_size = pool
        draw = jax.jit(jax.vmap(lambda k, v, m: modalities.masked_sample(k, v, m, set_size)[0]))
        draw_key = jax.random.PRNGKey(seed + 1)

    key = jax.random.PRNGKey(seed)
    enc = model.init(key, obs_at(train_idx[:2]))
    dim = jax.eval_shape(lambda: model.apply(enc, obs_at(train_idx[:2]))).shape[-1]
    params = {"enc": enc, "w": head(key, (dim, 3)), "b": jnp.zeros(3)}
    opt = optax.adam(lr)
    opt_state = opt.init(params)
    scale = 0.1  # decimetres, as the set inputs

    @jax.jit
    def update(params, opt_state, obs, target):
        def loss(p):
            return jnp.mean((predict(p, obs) - target / scale) ** 2)
        value, grads = jax.value_and_grad(loss)(params)
        updates, opt_state = opt.update(grads, opt_state, params)
        return optax.apply_updates(params, updates), opt_state, value

    @jax.jit
    def error_cm(params, obs, target):
        return 100 * jnp.linalg.norm(predict(params, obs) * scale - target, axis=-1)

    test_obs, test_target = obs_at(test_idx), jnp.asarray(steps[TARGET][test_idx])
    mean_guess = np.linalg.norm(steps[TARGET][test_idx] - steps[TARGET][train_idx].mean(0), axis=-1)
    # where grasping happens: the hand within 5 cm of the cube
    near_test = np.linalg.norm(steps[TARGET][test_idx], axis=-1) < 0.05
    rng = np.random.default_rng(seed)
    curve, t_update = [], 0.0
    for step in range(1, num_steps + 1):
        idx = rng.choice(train_idx, batch)
        obs, target = obs_at(idx), jnp.asarray(steps[TARGET][idx])
        if pool is not None:
            keys = jax.random.split(jax.random.fold_in(draw_key, step), batch)
            obs["gaussians"] = draw(keys, jnp.asarray(pool_feats[idx]), jnp.asarray(pool_mask[idx]))
        t0 = time.perf_counter()
        params, opt_state, value = update(params, opt_state, obs, target)
        value.block_until_ready()
        if step > 1:  # the first call compiles
            t_update += time.perf_counter() - t0
        if step % eval_every == 0 or step == num_steps:
            err = np.asarray(error_cm(params, test_obs, test_target))
            near = err[near_test]
            curve.append({"step": step, "heldout_error_cm_mean": float(err.mean()),
                          "heldout_error_cm_median": float(np.median(err)),
                          "heldout_error_cm_mean_within_5cm": float(near.mean())})
            print(f"    step {step}: held-out error {err.mean():.2f} cm (median {np.median(err):.2f}; "
                  f"{near.mean():.2f} where the cube is within 5 cm of the hand)", flush=True)
    return {"curve": curve, "predict_mean_error_cm": float(100 * mean_guess.mean()),
            "update_s": t_update / max(num_steps - 1, 1)}


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--dataset", type=Path, required=True, help="a Lift robomimic hdf5 with images and object obs")
    p.add_argument("--encoder", type=Path, required=True, help="a trained encoder's directory (save_encoder)")
    p.add_argument("--variant", action="append", default=[], help="NAME:key=value,... (repeatable)")
    p.add_argument("--train-demos", type=int, default=10)
    p.add_argument("--test-demos", type=int, default=10, help="taken from the end of the file")
    p.add_argument("--steps", type=int, default=500)
    p.add_argument("--eval-every", type=int, default=125)
    p.add_argument("--batch", type=int, default=384, help="an IRIS update encodes 32 x (10 + 2) sets")
    p.add_argument("--lr", type=float, default=1e-3, help="the cpu preset's learner_lr_floor")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path)
    args = p.parse_args()
    variants = [parse_variant(v) for v in args.variant] or [("base", {})]

    with RobomimicDataset(args.dataset) as data:
        names = data.demo_names()
    if args.train_demos + args.test_demos > len(names):
        raise SystemExit(f"{args.dataset} has {len(names)} demos; --train-demos + --test-demos "
                         f"= {args.train_demos + args.test_demos}")
    train_names, test_names = names[: args.train_demos], names[len(names) - args.test_demos:]
    steps = read_demos(args.dataset, train_names + test_names)
    with RobomimicDataset(args.dataset) as data:
        n_train = sum(data.read(n, "actions").shape[0] for n in train_names)
    train_idx, test_idx = np.arange(n_train), np.arange(n_train, len(steps[TARGET]))

    encoded: dict = {}
    results = []
    for name, settings in variants:
        print(f"[probe] {name}: {settings}", flush=True)
        eg = settings.get("encoder_gaussians")
        if eg not in encoded:
            t0 = time.perf_counter()
            encoded[eg] = encode_all(steps, args.encoder, eg)
            print(f"  encoded {len(steps[TARGET])} steps -> {encoded[eg].shape[1]} Gaussians each "
                  f"({time.perf_counter() - t0:.0f} s)", flush=True)
        floor = settings.get("floor", modalities.WORKSPACES["lift"].low[2])
        size = settings.get("num_gaussians", 512)
        sets, mask, counts = policy_sets(encoded[eg], floor, size, args.seed)
        if settings.get("masked"):
            sets = np.where(mask[..., None], encoded[eg], 0.0).astype(np.float32)
        cube_near = np.linalg.norm(sets[..., :3] - (steps["robot0_eef_pos"] + steps[TARGET])[:, None], axis=-1) < 0.035
        counts["within_3.5cm_of_cube_median"] = float(np.median(cube_near.sum(-1)))
        print(f"  sets: {counts}", flush=True)
        net = ObsEncoderConfig().small()
        net = dataclasses.replace(net, **{k: v for k, v in settings.items() if k in NET_KEYS})
        out = probe(sets, steps, train_idx, test_idx, net, args.steps, args.batch, args.lr,
                    args.eval_every, args.seed,
                    pool=(encoded[eg], mask, size) if settings.get("resample") else None)
        results.append({"variant": name, "settings": settings, "sets": counts,
                        "set_encoder": dataclasses.asdict(net), **out})

    report = {"benchmark": "set_encoder_probe", "dataset": str(args.dataset), "encoder": str(args.encoder),
              "train_demos": train_names, "test_demos": test_names, "steps": args.steps, "batch": args.batch,
              "lr": args.lr, "target": TARGET, "device": jax.devices()[0].device_kind,
              "jax": jax.__version__, "python": platform.python_version(),
              "date": time.strftime("%Y-%m-%d"), "results": results}
    if args.out:
        write_results(args.out, report)
        print(f"[probe] wrote {args.out}")


if __name__ == "__main__":
    main()
