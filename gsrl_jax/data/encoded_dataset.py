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
# The per-step keys' entry among the packed steps (no observation has this name).
STEP_KEY = "__step_key__"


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


def apply_packed(fn, items, chunk: int, group_steps: int = 2048):
    """fn(part) over the steps of many demos packed into shared slices of `chunk`.

    `items` yields (tag, steps dict of (L_i, ...) arrays); this yields (tag, outputs (L_i, ...))
    in the same order. Demos are gathered until they hold `group_steps` steps, concatenated and
    cut into slices, so only a group's last slice is padded, not every demo's: a demo of a few
    dozen steps in slices of 16 otherwise wastes up to a slice each (12-18% of the cpu preset's
    encodings). Memory stays bounded by the group. fn sees each step once, whatever the packing,
    so its outputs do not depend on `chunk` or `group_steps` as long as fn treats steps
    independently (per-step keys travel inside `steps`)."""
    group = []

    def flush():
        joined = {k: np.concatenate([steps[k] for _, steps in group]) for k in group[0][1]}
        out = apply_in_chunks(lambda part, start: fn(part), joined, chunk)
        bounds = np.cumsum([0] + [len(next(iter(steps.values()))) for _, steps in group])
        done = [(tag, out[a:b]) for (tag, _), a, b in zip(group, bounds[:-1], bounds[1:])]
        group.clear()
        return done

    held = 0
    for tag, steps in items:
        group.append((tag, steps))
        held += len(next(iter(steps.values())))
        if held >= group_steps:
            yield from flush()
            held = 0
    if group:
        yield from flush()


# Each demo's per-step keys are split in blocks of this many steps from fold_in(key, demo * 100_000
# + block start): fixed, so that the keys (and a resampled crop's Gaussians) do not depend on how
# the steps are packed for the encoder.
KEY_BLOCK = 16


def step_keys(key: jax.Array, demo_index: int, n: int) -> np.ndarray:
    """(n, 2) uint32 keys of a demo's n steps."""
    blocks = [np.asarray(jax.random.split(jax.random.fold_in(key, demo_index * 100_000 + start), KEY_BLOCK))
              for start in range(0, n, KEY_BLOCK)]
    return np.concatenate(blocks)[:n]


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
        names = src.demo_names()

        def demos():
            for i, name in enumerate(names):
                demo = src.read_demo(name)
                steps = demo_steps(demo, raw_keys)
                n = len(next(iter(steps.values())))
                yield demo, {**steps, STEP_KEY: step_keys(key, i, n)}

        def encode(part):
            return features({k: v for k, v in part.items() if k != STEP_KEY}, part[STEP_KEY])

        for demo, g in tqdm(apply_packed(encode, demos(), chunk), total=len(names), desc="encode dataset",
                            unit="demo"):
            g = g.astype(np.float32)
            kept = tuple(mod.proprio_keys) + tuple(k for k in KEPT_KEYS if k in demo["obs"])
            low_dim = {k: demo["obs"][k] for k in kept}
            next_low_dim = {k: demo["next_obs"][k] for k in kept if k in demo["next_obs"]}
            dst.add_demo({**{k: demo[k] for k in ("states", "actions", "rewards", "dones")},
                          "obs": {**low_dim, "gaussians": g[:-1]},
                          "next_obs": {**next_low_dim, "gaussians": g[1:]},
                          "model_file": demo.get("model_file", "")})
    return out
