"""Encoding a dataset with its demos packed into shared slices: every step's output lands on
its own demo and step, and the output does not depend on how the steps were packed.

The "encoder" is a toy closure and the datasets a few hand-written steps, so nothing heavy
compiles here.
"""

import dataclasses
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from experiments import learner_loop, pipeline
from experiments.presets import CPU
from gsrl_jax.data import encoded_dataset, modalities
from gsrl_jax.data.robomimic_io import DatasetWriter, RobomimicDataset, camera_keys
from gsrl_jax.types import Gaussians

SIZE, N, M = 8, 6, 20  # image side, the policy's Gaussians, the toy encoder's Gaussians
LENGTHS = (3, 9, 1, 5)  # steps per demo: a group boundary and a slice boundary fall inside demos


@pytest.mark.parametrize("chunk,group_steps", [(1, 1), (4, 1), (4, 6), (16, 2048), (5, 7)])
def test_apply_packed_returns_each_demos_own_outputs(chunk, group_steps):
    rng = np.random.default_rng(0)
    items = [(f"demo_{i}", {"x": rng.normal(size=(n, 3)), "y": rng.normal(size=(n,))}) for i, n in enumerate(LENGTHS)]
    calls = []

    def fn(part):
        calls.append(len(part["x"]))
        return part["x"] * 2.0 + part["y"][:, None]

    out = list(encoded_dataset.apply_packed(fn, iter(items), chunk, group_steps))
    assert [tag for tag, _ in out] == [tag for tag, _ in items]
    for (_, got), (_, steps) in zip(out, items):
        np.testing.assert_array_equal(got, steps["x"] * 2.0 + steps["y"][:, None])
    assert set(calls) == {chunk}  # static shapes: every call sees one slice size


def test_packing_pads_per_group_not_per_demo():
    items = [(i, {"x": np.zeros((n, 1))}) for i, n in enumerate(LENGTHS)]  # 18 steps
    calls = []
    list(encoded_dataset.apply_packed(lambda p: calls.append(1) or p["x"], iter(items), 4, 2048))
    assert len(calls) == 5  # ceil(18 / 4); one slice per demo at least would be 1 + 3 + 1 + 2 = 7


def test_step_keys_are_the_blocks_of_each_demo():
    key = jax.random.PRNGKey(3)
    keys = encoded_dataset.step_keys(key, 2, 20)
    block = encoded_dataset.KEY_BLOCK
    np.testing.assert_array_equal(keys[:block], jax.random.split(jax.random.fold_in(key, 200_000), block))
    np.testing.assert_array_equal(keys[block:], jax.random.split(jax.random.fold_in(key, 200_000 + block), block)[:4])


def _varied_dataset(path: Path) -> Path:
    """Demos of LENGTHS steps whose images are one grey level per demo and step."""
    rng = np.random.default_rng(1)
    with DatasetWriter(path, {"env_name": "Lift", "type": 1, "env_kwargs": {}}) as writer:
        for d, n in enumerate(LENGTHS):
            shades = (10 * d + np.arange(n + 1)).astype(np.uint8)  # one more: the last next_obs
            both = {}
            for cam in pipeline.task_cameras("lift"):
                keys = camera_keys(cam)
                both[keys["image"]] = np.broadcast_to(shades[:, None, None, None], (n + 1, SIZE, SIZE, 3)).copy()
                both[keys["intrinsics"]] = np.tile(np.eye(3, dtype=np.float32), (n + 1, 1, 1))
                both[keys["extrinsics"]] = np.tile(np.eye(4, dtype=np.float32), (n + 1, 1, 1))
            for k, size in (("robot0_eef_pos", 3), ("robot0_eef_quat", 4), ("robot0_gripper_qpos", 2)):
                both[k] = rng.normal(size=(n + 1, size)).astype(np.float32)
            writer.add_demo({"states": rng.normal(size=(n, 5)), "actions": rng.uniform(-1, 1, (n, 7)),
                             "rewards": np.zeros(n), "dones": np.r_[np.zeros(n - 1), 1],
                             "obs": {k: v[:-1] for k, v in both.items()},
                             "next_obs": {k: v[1:] for k, v in both.items()}})
    return path


def _toy_encoder(images, cameras):
    """M Gaussians inside Lift's workspace whose colours are the image's grey level + their index."""
    del cameras
    centre = (np.asarray(modalities.WORKSPACES["lift"].low) + np.asarray(modalities.WORKSPACES["lift"].high)) / 2
    level = jnp.mean(images) + jnp.arange(M)[:, None] / 1000.0
    return Gaussians(means=jnp.tile(jnp.asarray(centre, jnp.float32), (M, 1)), quats=jnp.tile(jnp.array([1.0, 0, 0, 0]), (M, 1)),
                     scales=jnp.ones((M, 3)), colors=jnp.broadcast_to(level, (M, 3)), opacities=jnp.ones((M, 1)))


def test_resampled_encoding_does_not_depend_on_the_packing(tmp_path):
    """With crop_fill="resample" each step's Gaussians are a draw keyed by its step key, so a
    step encoded in another slice, or with another step's key, gives other Gaussians."""
    source = _varied_dataset(tmp_path / "src.hdf5")
    mod = dataclasses.replace(
        learner_loop.modality_config("gaussians", "lift", pipeline.task_cameras("lift"),
                                     dataclasses.replace(CPU, num_gaussians=N, encoder_gaussians=N)),
        crop_fill="resample")
    outs = {}
    for chunk in (3, 16):
        outs[chunk] = tmp_path / f"enc{chunk}.hdf5"
        encoded_dataset.encode_dataset(source, outs[chunk], mod, _toy_encoder, 0, chunk=chunk, encoder_id="toy")
    key = jax.random.PRNGKey(0)
    with RobomimicDataset(source) as src, RobomimicDataset(outs[3]) as a, RobomimicDataset(outs[16]) as b:
        for i, name in enumerate(src.demo_names()):
            ga, gb = a.read(name, "obs/gaussians"), b.read(name, "obs/gaussians")
            np.testing.assert_allclose(ga, gb, rtol=0, atol=1e-6)  # the same draws; sums may round otherwise
            demo = src.read_demo(name)
            keys = encoded_dataset.step_keys(key, i, len(demo["actions"]) + 1)
            for t in range(len(demo["actions"])):
                obs = {k: demo["obs"][k][t] for k in demo["obs"]}
                want = modalities.gaussian_features(obs, keys[t], mod, _toy_encoder)
                np.testing.assert_allclose(ga[t], np.asarray(want), rtol=0, atol=1e-6)  # levels differ by >= 1e-3
                if t == 0:  # the draw follows the key: another step's key picks other Gaussians
                    other = modalities.gaussian_features(obs, keys[t + 1], mod, _toy_encoder)
                    assert not np.array_equal(np.asarray(other), ga[t])
            shade = ga[:, :, 10] * 255 - (10 * i + np.arange(len(ga)))[:, None]  # each step's own image
            assert np.all((shade > -0.01) & (shade < M * 255 / 1000 + 0.01))
