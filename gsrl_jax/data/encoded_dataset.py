"""A robomimic dataset re-written with a frozen Gaussian encoder's output as its observations."""

from __future__ import annotations

import json
from pathlib import Path

import jax
import numpy as np

from gsrl_jax.data import modalities
from gsrl_jax.data.robomimic_io import DatasetWriter, RobomimicDataset, dataset_fingerprint, derived_record


# Low-dim keys copied as they are beside the Gaussians: robosuite's object state, which a
# learner may train on as an auxiliary target (gsrl_jax.rl.object_targets) but never acts on.
KEPT_KEYS = ("object",)


def demo_steps(demo: dict, keys) -> dict[str, np.ndarray]:
    """Every step of a read demo, (L + 1, ...) per key: its observations and the last next one."""
    return {k: np.concatenate([demo["obs"][k], demo["next_obs"][k][-1:]]) for k in keys}


def apply_in_chunks(fn, steps: dict[str, np.ndarray], chunk: int) -> np.ndarray:
    """fn(part, start) over `steps` in slices of `chunk` (static shapes: the last slice padded
    with its final step, its padded outputs dropped) -> the outputs concatenated, (L, ...)."""
    n = len(next(iter(steps.values())))
    outs = []
    for start in range(0, n, chunk):
        part = {k: v[start:start + chunk] for k, v in steps.items()}
        pad = chunk - len(next(iter(part.values())))
        part = {k: np.concatenate([v, np.repeat(v[-1:], pad, 0)]) if pad else v for k, v in part.items()}
        outs.append(np.asarray(fn(part, start))[: chunk - pad])
    return np.concatenate(outs)


def encode_dataset(dataset: Path, out: Path, mod: modalities.ModalityConfig, encode_fn, seed: int,
                   chunk: int = 16, encoder_id: str = "") -> Path:
    """A copy of `dataset` whose observations are the frozen encoder's Gaussians (N, 14).

    The encoder is frozen, so its output for a dataset step never changes: computing it once
    here (rather than inside every gradient step) is exact and makes training as cheap as for
    point clouds. Evaluation runs the encoder live, inside the rollout's jit. An existing `out`
    is reused only if it was made from the same dataset, encoder (`encoder_id`), Gaussian
    count, workspace crop and depth source; otherwise it is encoded again. The proprioception
    and robosuite's object state (KEPT_KEYS, where the source has it) are copied unchanged.
    """
    crop = [list(mod.workspace.low), list(mod.workspace.high)] if mod.crop_gaussians else None
    made_from = {"source": dataset_fingerprint(dataset), "encoder_id": encoder_id, "num_gaussians": mod.num_points,
                 "seed": seed, "cropped_to": crop, "real_depth": mod.real_depth, "crop_fill": mod.crop_fill,
                 "kept_keys": list(KEPT_KEYS)}
    if out.exists():
        if derived_record(out, "made_from") == made_from:
            return out
        print(f"[run] {out} was encoded from other inputs; encoding again", flush=True)
    features = jax.jit(jax.vmap(lambda o, k: modalities.gaussian_features(o, k, mod, encode_fn)))
    raw_keys = [k for k in modalities.required_obs_keys(mod) if k not in mod.proprio_keys]
    key = jax.random.PRNGKey(seed)
    from tqdm import tqdm

    attrs = {"source": str(dataset), "encoded_with": "gsrl_jax.encoder (frozen)", "made_from": json.dumps(made_from)}
    with RobomimicDataset(dataset) as src, DatasetWriter(out, src.env_args, attrs=attrs) as dst:
        for i, name in enumerate(tqdm(src.demo_names(), desc="encode dataset", unit="demo")):
            demo = src.read_demo(name)
            g = apply_in_chunks(
                lambda part, start: features(part, jax.random.split(jax.random.fold_in(key, i * 100_000 + start), chunk)),
                demo_steps(demo, raw_keys), chunk).astype(np.float32)
            kept = tuple(mod.proprio_keys) + tuple(k for k in KEPT_KEYS if k in demo["obs"])
            low_dim = {k: demo["obs"][k] for k in kept}
            next_low_dim = {k: demo["next_obs"][k] for k in kept if k in demo["next_obs"]}
            dst.add_demo({**{k: demo[k] for k in ("states", "actions", "rewards", "dones")},
                          "obs": {**low_dim, "gaussians": g[:-1]},
                          "next_obs": {**next_low_dim, "gaussians": g[1:]},
                          "model_file": demo.get("model_file", "")})
    return out
