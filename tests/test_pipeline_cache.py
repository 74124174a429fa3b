"""run.py's stage caches: a cached product is reused only for the inputs it was made from.

No physics or encoder is compiled here: the datasets are tiny hand-written robomimic files and the
"encoder" is a toy closure, so each test runs in seconds.
"""

import argparse
import dataclasses
import shutil
from pathlib import Path

import h5py
import jax.numpy as jnp
import numpy as np
import pytest

from experiments import learner_configs, learner_loop, pipeline, run_keys
from gsrl_jax.data import encoded_dataset
from experiments.presets import CPU

from config_fields import nested_values

from gsrl_jax.data.robomimic_io import DatasetWriter, RobomimicDataset, camera_keys  # noqa: E402
from gsrl_jax.types import Gaussians  # noqa: E402

SIZE, N = 16, 32


def _tiny_dataset(path: Path, shade: int) -> Path:
    """Two 3-step Lift demos whose images are one flat grey level `shade`."""
    rng = np.random.default_rng(shade)
    with DatasetWriter(path, {"env_name": "Lift", "type": 1, "env_kwargs": {}}) as writer:
        for _ in range(2):
            obs = {"robot0_eef_pos": rng.normal(size=(3, 3)).astype(np.float32),
                   "robot0_eef_quat": rng.normal(size=(3, 4)).astype(np.float32),
                   "robot0_gripper_qpos": rng.normal(size=(3, 2)).astype(np.float32)}
            for cam in pipeline.task_cameras("lift"):
                keys = camera_keys(cam)
                obs[keys["image"]] = np.full((3, SIZE, SIZE, 3), shade, np.uint8)
                obs[keys["intrinsics"]] = np.tile(np.eye(3, dtype=np.float32), (3, 1, 1))
                obs[keys["extrinsics"]] = np.tile(np.eye(4, dtype=np.float32), (3, 1, 1))
                obs[keys["depth"]] = np.full((3, SIZE, SIZE), 0.5 + shade / 1000, np.float32)
            writer.add_demo({"states": rng.normal(size=(3, 5)), "actions": rng.uniform(-1, 1, (3, 7)),
                             "rewards": np.zeros(3), "dones": np.array([0, 0, 1]),
                             "obs": obs, "next_obs": obs})
    return path


def _toy_encoder(offset: float):
    """(V, H, W, 3) images -> N Gaussians whose colours are the mean image value + offset, plus
    the mean depth when it is given (the real-depth variant)."""
    def encode(images, cameras, depths=None):
        del cameras
        level = jnp.mean(images) + offset + (0.0 if depths is None else jnp.mean(depths))
        return Gaussians(means=jnp.tile(jnp.array([0.0, 0.0, 1.0]), (N, 1)), quats=jnp.tile(jnp.array([1.0, 0, 0, 0]), (N, 1)),
                         scales=jnp.ones((N, 3)), colors=jnp.full((N, 3), level), opacities=jnp.ones((N, 1)))
    return encode


def _colors(path: Path) -> np.ndarray:
    with RobomimicDataset(path) as ds:
        return ds.read("demo_0", "obs/gaussians")[..., 10:13]


MOD = learner_loop.modality_config("gaussians", "lift", pipeline.task_cameras("lift"),
                               dataclasses.replace(CPU, num_gaussians=N, encoder_gaussians=N))


def test_encoded_dataset_follows_its_source_and_encoder(tmp_path):
    a, b = _tiny_dataset(tmp_path / "a.hdf5", 40), _tiny_dataset(tmp_path / "b.hdf5", 200)
    out = tmp_path / "run" / "encoded.hdf5"
    out.parent.mkdir()
    encoded_dataset.encode_dataset(a, out, MOD, _toy_encoder(0.0), 0, chunk=4, encoder_id="enc0")
    first = _colors(out)
    np.testing.assert_allclose(first, 40 / 255, rtol=1e-5)
    stamp = out.stat().st_mtime_ns
    encoded_dataset.encode_dataset(a, out, MOD, _toy_encoder(0.0), 0, chunk=4, encoder_id="enc0")
    assert out.stat().st_mtime_ns == stamp  # same inputs: reused, nothing recomputed
    # another source dataset into the same run folder: its own Gaussians, not the cached ones
    encoded_dataset.encode_dataset(b, out, MOD, _toy_encoder(0.0), 0, chunk=4, encoder_id="enc0")
    np.testing.assert_allclose(_colors(out), 200 / 255, rtol=1e-5)
    # a retrained encoder (another fingerprint) re-encodes too
    encoded_dataset.encode_dataset(b, out, MOD, _toy_encoder(0.5), 0, chunk=4, encoder_id="enc1")
    np.testing.assert_allclose(_colors(out), 200 / 255 + 0.5, rtol=1e-5)
    # the real-depth variant (paper Table IV) re-encodes, and its encoder gets the depth maps
    real = dataclasses.replace(MOD, real_depth=True)
    encoded_dataset.encode_dataset(b, out, real, _toy_encoder(0.5), 0, chunk=4, encoder_id="enc1")
    np.testing.assert_allclose(_colors(out), 200 / 255 + 0.5 + 0.7, rtol=1e-5)


def test_params_fingerprint_tells_encoders_apart():
    p = {"w": np.arange(6.0).reshape(2, 3), "b": np.zeros(3)}
    q = {"w": np.arange(6.0).reshape(2, 3), "b": np.array([0.0, 0.0, 1e-6])}
    assert run_keys.params_fingerprint(p) == run_keys.params_fingerprint({k: v.copy() for k, v in p.items()})
    assert run_keys.params_fingerprint(p) != run_keys.params_fingerprint(q)


def _args(tmp_path, dataset=None):
    return argparse.Namespace(out=tmp_path, task="lift", seed=0, dataset=dataset)


def test_resume_refuses_a_learner_trained_with_other_settings(tmp_path):
    args = _args(tmp_path)
    key = {**run_keys.run_key(args, CPU), "encoder_id": "e"}
    longer = dataclasses.replace(CPU, learner_steps=2 * CPU.learner_steps, eval_every=7)
    run_keys.check_resumable(key, {**run_keys.run_key(args, longer), "encoder_id": "e"}, tmp_path)  # resumes
    bigger = dataclasses.replace(CPU, batch_size=CPU.batch_size + 1)
    with pytest.raises(run_keys.StaleRunError, match="batch_size"):
        run_keys.check_resumable(key, {**run_keys.run_key(args, bigger), "encoder_id": "e"}, tmp_path)
    with pytest.raises(run_keys.StaleRunError, match="encoder_id"):
        run_keys.check_resumable(key, {**run_keys.run_key(args, CPU), "encoder_id": "f"}, tmp_path)
    mine = _tiny_dataset(tmp_path / "mine.hdf5", 40)
    other_data = {**run_keys.run_key(_args(tmp_path, mine), CPU), "encoder_id": "e"}
    with pytest.raises(run_keys.StaleRunError, match="dataset"):
        run_keys.check_resumable(key, other_data, tmp_path)


def test_encoder_cache_is_keyed_by_its_training_settings(tmp_path):
    args, data = _args(tmp_path), _tiny_dataset(tmp_path / "d.hdf5", 40)
    base = pipeline.encoder_dir(args, CPU, data, 32)
    assert pipeline.encoder_dir(args, dataclasses.replace(CPU, learner_steps=9), data, 32) == base
    assert pipeline.encoder_dir(args, dataclasses.replace(CPU, encoder_render_steps=9), data, 32) != base
    assert pipeline.encoder_dir(args, dataclasses.replace(CPU, encoder_raster_capacity=2048), data, 32) != base
    assert pipeline.encoder_dir(args, CPU, _tiny_dataset(tmp_path / "other.hdf5", 200), 32) != base


def test_caches_follow_dataset_content_not_its_path(tmp_path):
    """A copied or moved dataset keeps its encoder and encoded dataset; one changed state does not."""
    args, data = _args(tmp_path), _tiny_dataset(tmp_path / "d.hdf5", 40)
    moved = tmp_path / "elsewhere" / "renamed.hdf5"
    moved.parent.mkdir()
    shutil.copy(data, moved)
    assert pipeline.encoder_dir(args, CPU, moved, 32) == pipeline.encoder_dir(args, CPU, data, 32)
    assert run_keys.run_key(_args(tmp_path, moved), CPU) == run_keys.run_key(_args(tmp_path, data), CPU)
    out = tmp_path / "encoded.hdf5"
    encoded_dataset.encode_dataset(data, out, MOD, _toy_encoder(0.0), 0, chunk=4, encoder_id="enc0")
    stamp = out.stat().st_mtime_ns
    encoded_dataset.encode_dataset(moved, out, MOD, _toy_encoder(0.0), 0, chunk=4, encoder_id="enc0")
    assert out.stat().st_mtime_ns == stamp
    with h5py.File(moved, "r+") as f:
        f["data/demo_1/states"][2, 0] += 1e-3
    assert pipeline.encoder_dir(args, CPU, moved, 32) != pipeline.encoder_dir(args, CPU, data, 32)
    with h5py.File(moved, "r+") as f:  # same states, another last image (as from another renderer)
        f["data/demo_1/states"][2, 0] -= 1e-3
        f["data/demo_1/obs/agentview_image"][2] = 7
    assert run_keys.dataset_fingerprint(moved) != run_keys.dataset_fingerprint(data)


def test_dataset_fingerprint_sees_rewards_masks_and_every_low_dim_step(tmp_path):
    """What a learner reads must move the fingerprint: a relabelled reward, another done, a
    changed next_obs step or another train/valid split are other datasets."""
    data = _tiny_dataset(tmp_path / "d.hdf5", 40)
    base = run_keys.dataset_fingerprint(data)
    edits = [("data/demo_0/rewards", 1, 1.0), ("data/demo_0/dones", 0, 1),
             ("data/demo_1/next_obs/robot0_eef_pos", 1, 0.5), ("data/demo_1/obs/agentview_image", 1, 9)]
    for i, (key, step, value) in enumerate(edits):
        copy = tmp_path / f"edit{i}.hdf5"
        shutil.copy(data, copy)
        with h5py.File(copy, "r+") as f:
            f[key][step] = value
        assert run_keys.dataset_fingerprint(copy) != base, key
    copy = tmp_path / "split.hdf5"
    shutil.copy(data, copy)
    with h5py.File(copy, "r+") as f:
        del f["mask/train"]
        f.create_dataset("mask/train", data=np.array(["demo_1"], dtype="S"))
    assert run_keys.dataset_fingerprint(copy) != base


def test_encoder_hand_flags_follow_the_task_cameras():
    assert pipeline.encoder_is_hand("lift") == (False, True)
    # Transport's four cameras: two shoulder views, then both eye-in-hand views
    assert pipeline.encoder_is_hand("transport") == (False, False, True, True)


def test_cpu_preset_learner_rates_and_planner_kl():
    """The cpu preset raises every learner rate to its floor (nested configs too) and sets
    IRIS's subgoal-cVAE KL; the gpu preset keeps the algorithms' own (paper) configs."""
    from experiments.presets import GPU

    from gsrl_jax.rl import bcq, iql, iris

    cpu_iris = learner_configs.learner_config("iris", CPU)
    assert cpu_iris.actor_lr == cpu_iris.planner_lr == CPU.learner_lr_floor
    assert cpu_iris.value.vae_lr == cpu_iris.value.critic_lr == CPU.learner_lr_floor
    assert cpu_iris.planner_vae.kl_weight == CPU.planner_kl_weight
    cpu_iql = learner_configs.learner_config("iql", CPU)
    assert cpu_iql.actor_lr == cpu_iql.critic_lr == cpu_iql.vf_lr == CPU.learner_lr_floor
    # a rate above the floor is kept
    high = dataclasses.replace(CPU, learner_lr_floor=1e-5)
    assert learner_configs.learner_config("bcq", high).critic_lr == bcq.Config().critic_lr
    assert learner_configs.learner_config("iris", GPU) == iris.Config()
    assert learner_configs.learner_config("iql", GPU) == iql.Config()
    assert learner_configs.learner_config("bcq", GPU) == bcq.Config()


def _set_encoders(config) -> list:
    """Every observation encoder config in a (nested) learner config."""
    from gsrl_jax.nets.obs_encoder import ObsEncoderConfig

    return nested_values(config, lambda name, value: isinstance(value, ObsEncoderConfig))


@pytest.mark.parametrize("algo", ["bcq", "iql", "iris"])
def test_presets_set_every_set_encoder_width_and_keypoints(algo):
    """A preset's set_width (0: the learner's own), set_keypoints and set_compute_dtype reach every encoder,
    nested ones (IRIS's value BCQ) included."""
    from experiments.presets import GPU_FAST

    fast = _set_encoders(learner_configs.learner_config(algo, GPU_FAST))
    assert fast and all(e.set_dim == GPU_FAST.set_width and e.set_keypoints == GPU_FAST.set_keypoints
                        and e.set_compute_dtype == "bfloat16" for e in fast)
    cpu = _set_encoders(learner_configs.learner_config(algo, CPU))
    small = cpu[0].small()
    assert all(e.set_dim == small.set_dim and e.set_keypoints == CPU.set_keypoints
               and e.set_keypoint_scores == CPU.set_keypoint_scores
               and e.set_compute_dtype == "float32" for e in cpu)
    content = dataclasses.replace(CPU, set_keypoints=4, set_keypoint_scores="content")
    chosen = _set_encoders(learner_configs.learner_config(algo, content))
    assert chosen and all(e.set_keypoints == 4 and e.set_keypoint_scores == "content" for e in chosen)


def _crop_sizes(config) -> list[int]:
    """Every observation encoder's crop_size in a (nested) learner config."""
    return [encoder.crop_size for encoder in _set_encoders(config)]


def _apply_obs_encoder(spec: dict, config, train_modes=(False,)) -> None:
    """Init and apply a policy observation encoder on zeros of `spec` (batch 2); finite output."""
    import jax

    from gsrl_jax.nets.obs_encoder import ObsEncoder, example_obs, parse_obs_spec

    name, proprio = parse_obs_spec(spec)
    encoder = ObsEncoder(name, proprio, config)
    obs = example_obs(spec, (2,))
    key = jax.random.PRNGKey(0)
    params = encoder.init({"params": key, "crop": key}, obs, train=False)
    for train in train_modes:
        out = encoder.apply(params, obs, train=train, rngs={"crop": key})
        assert out.shape[0] == 2 and bool(jnp.isfinite(out).all())


@pytest.mark.parametrize("preset_name", ["cpu", "tiny", "gpu"])
def test_image_crop_follows_the_preset_image_size(preset_name):
    """robomimic crops 76 of 84 px; every observation encoder of every learner crops the preset's
    images by that ratio. A fixed 76 made `--modality image` fail at the cpu preset's 32 px."""
    import jax

    from experiments.presets import PRESETS

    preset = PRESETS[preset_name]
    expected = {"gpu": 76, "cpu": 29, "tiny": 14}[preset_name]
    for algo in ("bcq", "iql", "iris"):
        crops = _crop_sizes(learner_configs.learner_config(algo, preset))
        assert crops and set(crops) == {expected}, (algo, crops)
    if preset_name == "gpu":
        return  # the full ResNet18 is not compiled here; 76 of 84 is robomimic's own setting
    size = preset.image_size
    spec = {"robot0_eef_pos": jax.ShapeDtypeStruct((3,), jnp.float32),
            "robot0_eef_quat": jax.ShapeDtypeStruct((4,), jnp.float32),
            "robot0_gripper_qpos": jax.ShapeDtypeStruct((2,), jnp.float32),
            "image": jax.ShapeDtypeStruct((size, size, 6), jnp.uint8)}
    _apply_obs_encoder(spec, learner_configs.learner_config("bcq", preset).encoder, train_modes=(True, False))


@pytest.mark.parametrize("preset_name", ["cpu", "tiny"])
def test_voxel_grid_follows_the_preset(preset_name):
    """The voxel transform and the policy's voxel encoder run at the preset's grid side (the gpu
    preset: the paper's 64). At 64^3 the cpu preset's IRIS took 43 s per step on 2 cores."""
    import jax

    from experiments.presets import GPU, PRESETS

    from gsrl_jax.data import modalities
    from gsrl_jax.nets.obs_encoder import PROPRIO_SHAPES

    assert learner_loop.modality_config("voxels", "lift", ("agentview",), GPU).voxel_resolution == 64
    preset = PRESETS[preset_name]
    cams = ("agentview", "robot0_eye_in_hand")
    config = learner_loop.modality_config("voxels", "lift", cams, preset)
    size = preset.image_size
    shapes = {"image": (size, size, 3), "depth": (size, size), "intrinsics": (3, 3), "extrinsics": (4, 4)}
    obs = {k: jnp.zeros(PROPRIO_SHAPES[k.split("_", 1)[1]], jnp.float32) for k in config.proprio_keys}
    for cam in cams:
        for kind, key in camera_keys(cam).items():
            if kind in shapes:
                obs[key] = jnp.ones(shapes[kind], jnp.uint8 if kind == "image" else jnp.float32)
    missing = set(modalities.required_obs_keys(config)) - set(obs)
    assert not missing, missing
    grid = jax.jit(modalities.make_transform(config))(obs, jax.random.PRNGKey(0))["voxels"]
    side = preset.voxel_resolution
    assert grid.shape == (side, side, side, 4)
    spec = {k: jax.ShapeDtypeStruct(v.shape, v.dtype) for k, v in obs.items() if k in config.proprio_keys}
    spec["voxels"] = jax.ShapeDtypeStruct(grid.shape, grid.dtype)
    _apply_obs_encoder(spec, learner_configs.learner_config("iris", preset).encoder)
