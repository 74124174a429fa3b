"""A robomimic image file in the published layout, written by hand with h5py (not by
DatasetWriter): no camera matrices, depth (T, H, W, 1) in metres, env_args with env_version.

The reader computes the matrices from the stored states with the port's camera model; they must
equal the ones the port's own observer computes for the same states (1e-6), and the points,
voxels and Gaussians modalities, `states_to_obs` and the sampler must run on the file. Bad
inputs (another task's file, NaN images, normalised depth) must fail with an error naming them.
"""

import json

import h5py
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gsrl_jax.data import modalities
from gsrl_jax.data.observe import batched_observer, observe_states, port_env, states_to_obs
from gsrl_jax.data.robomimic_io import (
    DatasetError,
    RobomimicDataset,
    camera_keys,
    require_obs,
    robosuite_version,
    write_dataset,
)
from gsrl_jax.data.sampler import OfflineSampler, SamplerConfig
from gsrl_jax.types import Camera, Gaussians

SIZE = 16
CAMS = ("agentview", "robot0_eye_in_hand")
LENGTHS = (5, 4)
PROPRIO = ("robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos")
CHUNK = 8


@pytest.fixture(scope="module")
def env():
    return port_env("lift")  # the reader's default camera model: one env, one compile


def _flat_states(env, length: int, demo: int) -> np.ndarray:
    """length + 1 Lift states, the arm moving between them (so the eye-in-hand camera moves)."""
    m = env.mj_model
    robot = env.robots[0]
    qpos0 = np.asarray(m.qpos0, np.float64).copy()
    qpos0[np.asarray(robot.gripper_qpos)] = env.meta["gripper_init_qpos"][0]
    arm = np.asarray(env.meta["init_qpos"][0])
    direction = np.array([1.0, -0.6, 0.4, 0.8, -0.5, 0.3, 0.7]) * (1 + demo)
    out = []
    for t in range(length + 1):
        qpos = qpos0.copy()
        qpos[np.asarray(robot.arm_qpos)] = arm + 0.04 * t * direction
        out.append(np.concatenate([[0.05 * t], qpos, np.zeros(m.nv)]))
    return np.stack(out)


@pytest.fixture(scope="module")
def rendered(env):
    """Per demo: its length + 1 states and the observer's frames (images, depth, matrices)."""
    observe = batched_observer(env, CAMS, SIZE, SIZE, True)
    out = []
    for d, length in enumerate(LENGTHS):
        states = _flat_states(env, length, d)
        out.append((states, observe_states(observe, states.astype(np.float32), CHUNK)))
    return out


def write_robomimic_file(path, rendered, env_name="Lift", states_fn=None, image_fn=None, depth_fn=None):
    """robomimic's published layout, by hand: data/demo_i/{actions, states, rewards, dones,
    obs/..., next_obs/...}, data attrs total + env_args, demo attrs num_samples + model_file,
    mask/{train, valid}; depth (T, H, W, 1) float32 metres; no camera matrices."""
    rng = np.random.default_rng(0)
    env_args = {"env_name": env_name, "env_version": "1.4.1", "type": 1,
                "env_kwargs": {"robots": ["Panda"], "control_freq": 20, "camera_names": list(CAMS),
                               "camera_heights": SIZE, "camera_widths": SIZE, "camera_depths": True}}
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        total = 0
        for d, (states, frames) in enumerate(rendered):
            T = len(states) - 1
            grp = data.create_group(f"demo_{d}")
            stored = states[:-1] if states_fn is None else states_fn(states[:-1])
            grp.create_dataset("states", data=stored)
            grp.create_dataset("actions", data=rng.uniform(-1, 1, (T, 7)))
            grp.create_dataset("rewards", data=np.eye(T)[-1])
            grp.create_dataset("dones", data=np.eye(T, dtype=np.int64)[-1])
            for group, rows in (("obs", slice(0, T)), ("next_obs", slice(1, T + 1))):
                for key in PROPRIO:
                    grp.create_dataset(f"{group}/{key}", data=frames[key][rows].astype(np.float64))
                for cam in CAMS:
                    keys = camera_keys(cam)
                    image = frames[keys["image"]][rows]
                    depth = frames[keys["depth"]][rows][..., None]
                    grp.create_dataset(f"{group}/{keys['image']}", data=image if image_fn is None else image_fn(image))
                    grp.create_dataset(f"{group}/{keys['depth']}", data=depth if depth_fn is None else depth_fn(depth))
            grp.attrs["num_samples"] = T
            grp.attrs["model_file"] = "<mujoco model='base'/>"
            total += T
        data.attrs["total"] = total
        data.attrs["env_args"] = json.dumps(env_args)
        f.create_dataset("mask/train", data=np.array([b"demo_0"]))
        f.create_dataset("mask/valid", data=np.array([b"demo_1"]))
    return path


@pytest.fixture(scope="module")
def real_file(tmp_path_factory, rendered):
    return write_robomimic_file(tmp_path_factory.mktemp("real") / "lift_image.hdf5", rendered)


def test_camera_matrices_from_states_equal_the_observers(real_file, rendered):
    with RobomimicDataset(real_file) as ds:
        for d, (_, frames) in enumerate(rendered):
            name = f"demo_{d}"
            T = LENGTHS[d]
            info = ds.demos[name]
            for cam in CAMS:
                for kind in ("intrinsics", "extrinsics"):
                    key = camera_keys(cam)[kind]
                    assert key in info.obs_keys and key in info.next_obs_keys
                    ref = frames[key]
                    obs = ds.read(name, f"obs/{key}")
                    nxt = ds.read(name, f"next_obs/{key}")
                    assert obs.dtype == np.float32 and obs.shape == ref[:T].shape
                    np.testing.assert_allclose(obs, ref[:T], atol=1e-6, rtol=0, err_msg=f"{name} obs/{key}")
                    np.testing.assert_allclose(nxt[:-1], ref[1:T], atol=1e-6, rtol=0, err_msg=f"{name} next_obs/{key}")
                    # no state after the last action: the last next_obs repeats the last state's
                    np.testing.assert_array_equal(nxt[-1], obs[-1])
                    np.testing.assert_array_equal(ds.read(name, f"obs/{key}", [1, 3]), obs[[1, 3]])
            K = ds.read(name, f"obs/{camera_keys('agentview')['intrinsics']}")
            np.testing.assert_allclose(K[:, :2, 2], SIZE / 2)  # the stored images' size, 16 px
            hand = ds.read(name, f"obs/{camera_keys('robot0_eye_in_hand')['extrinsics']}")
            fixed = ds.read(name, f"obs/{camera_keys('agentview')['extrinsics']}")
            assert np.abs(hand[-1] - hand[0]).max() > 1e-2  # the test sees a moving camera
            np.testing.assert_allclose(fixed, np.broadcast_to(fixed[0], fixed.shape), atol=1e-6)


def test_depth_read_as_hw_and_layout_checks(real_file, rendered):
    with h5py.File(real_file, "r") as f:
        assert f["data/demo_0/obs/agentview_depth"].shape == (LENGTHS[0], SIZE, SIZE, 1)
        assert "agentview_intrinsics" not in f["data/demo_0/obs"]
    with RobomimicDataset(real_file) as ds:
        depth = ds.read("demo_0", "obs/agentview_depth")
        assert depth.shape == (LENGTHS[0], SIZE, SIZE)
        np.testing.assert_array_equal(depth, rendered[0][1]["agentview_depth"][: LENGTHS[0]])
        require_obs(ds, [camera_keys(c)[k] for c in CAMS for k in ("intrinsics", "extrinsics")])
        ds.check_task("lift")
        assert ds.content_fingerprint() == ds.content_fingerprint()


def test_depth_written_with_its_channel_and_old_files_read(tmp_path, rendered):
    states, frames = rendered[0]
    T = LENGTHS[0]
    obs = {k: frames[k][:T] for k in frames}
    demo = {"states": states[:T], "actions": np.zeros((T, 7)), "rewards": np.zeros(T),
            "dones": np.eye(T, dtype=np.int64)[-1], "obs": obs, "next_obs": obs}
    path = write_dataset(tmp_path / "ours.hdf5", [demo], {"env_name": "Lift", "type": 1, "env_kwargs": {}})
    with h5py.File(path, "r") as f:
        assert f["data/demo_0/obs/agentview_depth"].shape == (T, SIZE, SIZE, 1)
        assert json.loads(f["data"].attrs["env_args"])["env_version"] == robosuite_version()
    old = tmp_path / "old.hdf5"  # a file written before depth carried its channel: (T, H, W)
    with h5py.File(path, "r") as src, h5py.File(old, "w") as dst:
        src.copy("data", dst)
        del dst["data/demo_0/obs/agentview_depth"]
        dst["data/demo_0/obs/agentview_depth"] = obs["agentview_depth"]
    for p in (path, old):
        with RobomimicDataset(p) as ds:
            np.testing.assert_array_equal(ds.read("demo_0", "obs/agentview_depth"), obs["agentview_depth"])
            assert not ds.demos["demo_0"].derived  # stored matrices are read, not computed


def _batched_cameras(obs, cams):
    return jax.vmap(lambda o: modalities.cameras_from_obs(o, cams))(obs)


@pytest.fixture(scope="module")
def demo0(real_file):
    with RobomimicDataset(real_file) as ds:
        return ds.read_demo("demo_0")


def test_points_and_voxels_run_on_the_file(real_file, rendered, demo0):
    box = modalities.WORKSPACES["lift"]
    obs = {k: jnp.asarray(v) for k, v in demo0["obs"].items()}
    reference = dict(obs)
    for cam in CAMS:
        for kind in ("intrinsics", "extrinsics"):
            key = camera_keys(cam)[kind]
            reference[key] = jnp.asarray(rendered[0][1][key][: LENGTHS[0]])
    fuse = jax.jit(jax.vmap(lambda o: modalities.fused_points(o, CAMS, box)))
    values, mask = fuse(obs)
    ref_values, ref_mask = fuse(reference)
    np.testing.assert_array_equal(np.asarray(mask), np.asarray(ref_mask))
    assert np.asarray(mask).sum() > 50  # the table and cube lie in the box
    m = np.asarray(mask)
    np.testing.assert_allclose(np.asarray(values)[m], np.asarray(ref_values)[m], atol=1e-5)

    for modality, extra in (("points", {"num_points": 64}), ("voxels", {"voxel_resolution": 8})):
        config = modalities.ModalityConfig(modality=modality, camera_names=CAMS, proprio_keys=PROPRIO,
                                           workspace=box, **extra)
        sampler = OfflineSampler(real_file, modalities.required_obs_keys(config),
                                 SamplerConfig(batch_size=3, filter_key="train", seed=1), task="lift")
        batch = sampler.sample()
        transform = jax.jit(jax.vmap(modalities.make_transform(config)))
        out = transform(batch.obs, jax.random.split(jax.random.PRNGKey(0), 3))[modality]
        assert np.isfinite(np.asarray(out)).all()
        if modality == "points":
            assert out.shape == (3, 64, 6)
            xyz = np.asarray(out)[..., :3]
            assert (xyz >= np.asarray(box.low) - 1e-6).all() and (xyz <= np.asarray(box.high) + 1e-6).all()
        else:
            assert out.shape == (3, 8, 8, 8, 4) and float(out[..., 0].sum()) > 0


def test_gaussians_see_the_computed_cameras(real_file, rendered):
    """The Gaussians modality hands the encoder the cameras of the computed matrices; this toy
    encoder puts one Gaussian at each camera centre, so the features show what it got."""
    def encode(images, cameras):
        n = images.shape[0]
        return Gaussians(means=cameras.position, quats=jnp.tile(jnp.array([1.0, 0, 0, 0]), (n, 1)),
                         scales=jnp.ones((n, 3)), colors=jnp.mean(images, axis=(1, 2)),
                         opacities=jnp.ones((n, 1)))

    config = modalities.ModalityConfig(modality="gaussians", camera_names=CAMS, proprio_keys=PROPRIO,
                                       num_points=len(CAMS), crop_gaussians=False)
    sampler = OfflineSampler(real_file, modalities.required_obs_keys(config),
                             SamplerConfig(batch_size=4, filter_key=None, seed=2), task="lift")
    batch = sampler.sample()
    out = jax.jit(jax.vmap(modalities.make_transform(config, encode)))(
        batch.obs, jax.random.split(jax.random.PRNGKey(0), 4))["gaussians"]
    all_ref = np.concatenate([f[camera_keys(c)["extrinsics"]] for _, f in rendered for c in CAMS])
    centres = np.asarray(Camera(K=jnp.zeros((len(all_ref), 3, 3)), world_to_cam=jnp.asarray(all_ref),
                                height=SIZE, width=SIZE).position)
    for row in np.asarray(out)[..., :3].reshape(-1, 3):
        assert np.abs(centres - row).max(axis=1).min() < 1e-5  # a camera the observer computes


def test_states_to_obs_rerenders_the_file(real_file, rendered, env, tmp_path):
    out = tmp_path / "rerendered.hdf5"
    states_to_obs(real_file, out, CAMS, image_size=SIZE, env=env, chunk=CHUNK, progress=False)
    with RobomimicDataset(real_file) as src, RobomimicDataset(out) as dst:
        assert json.loads(dst.data_attrs["env_args"])["env_version"] == "1.4.1"  # the source's
        assert dst.masks == src.masks
        for d, (_, frames) in enumerate(rendered):
            name, T = f"demo_{d}", LENGTHS[d]
            assert not dst.demos[name].derived  # the observer stored its matrices
            for cam in CAMS:
                keys = camera_keys(cam)
                for kind in ("intrinsics", "extrinsics"):
                    np.testing.assert_allclose(dst.read(name, f"obs/{keys[kind]}"), src.read(name, f"obs/{keys[kind]}"),
                                               atol=1e-6, rtol=0)
                    np.testing.assert_allclose(dst.read(name, f"next_obs/{keys[kind]}")[:-1],
                                               src.read(name, f"next_obs/{keys[kind]}")[:-1], atol=1e-6, rtol=0)
                np.testing.assert_array_equal(dst.read(name, f"obs/{keys['image']}"), frames[keys["image"]][:T])
                np.testing.assert_allclose(dst.read(name, f"obs/{keys['depth']}"), frames[keys["depth"]][:T], atol=1e-6)
        with h5py.File(out, "r") as f:
            assert f["data/demo_0/obs/agentview_depth"].shape == (LENGTHS[0], SIZE, SIZE, 1)


# ------------------------------------------------------------------------------ bad inputs


def test_a_file_of_another_task_is_named(tmp_path, real_file, rendered, env):
    with RobomimicDataset(real_file) as ds:
        with pytest.raises(DatasetError, match=r"a file of another task: env_name 'Lift'.*'can'"):
            ds.check_task("can")
    with pytest.raises(DatasetError, match="a file of another task"):
        OfflineSampler(real_file, PROPRIO, task="square")
    # env_name says Lift, the states are Can's width (1 + 37 + 33)
    wrong = write_robomimic_file(tmp_path / "mislabelled.hdf5", rendered,
                                 states_fn=lambda s: np.zeros((len(s), 71)))
    with RobomimicDataset(wrong) as ds:
        with pytest.raises(DatasetError, match=r"demo_0/states: shape \(5, 71\).*32 wide \(a file of another task\?\)"):
            ds.read("demo_0", "obs/agentview_extrinsics")
        with pytest.raises(DatasetError, match=r"another task"):
            ds.check_task("lift")
    with pytest.raises(DatasetError, match="a file of another task"):
        states_to_obs(wrong, tmp_path / "x.hdf5", CAMS, image_size=SIZE, env=env, progress=False)
    # another task's env_name: the can model would be built, so check the name before
    can = write_robomimic_file(tmp_path / "can.hdf5", rendered, env_name="PickPlaceCan")
    with pytest.raises(DatasetError, match=r"env_name 'PickPlaceCan'.*but the env given is 'lift'"):
        states_to_obs(can, tmp_path / "y.hdf5", CAMS, image_size=SIZE, env=env, progress=False)
    assert not (tmp_path / "x.hdf5").exists() and not (tmp_path / "y.hdf5").exists()


def test_images_with_nan_are_named(tmp_path, rendered, demo0):
    def nan_images(image):
        image = image.astype(np.float32) / 255.0
        image[-1, 0, 0, 0] = np.nan
        return image

    path = write_robomimic_file(tmp_path / "nan.hdf5", rendered, image_fn=nan_images)
    with pytest.raises(DatasetError, match=r"obs/agentview_image: expected uint8, got float32; it holds 1 NaN values, first at step 4"):
        RobomimicDataset(path)
    obs = {**demo0["obs"], "agentview_image": nan_images(demo0["obs"]["agentview_image"])}
    bad = {**{k: demo0[k] for k in ("states", "actions", "rewards", "dones")}, "obs": obs}
    with pytest.raises(DatasetError, match=r"'obs/agentview_image' must be uint8 \(0-255\), got float32 holding 1 NaN"):
        write_dataset(tmp_path / "written.hdf5", [bad], {"env_name": "Lift"})
    assert not (tmp_path / "written.hdf5").exists()

    def nan_depth(depth):
        depth = depth.copy()
        depth[2, 3, 3, 0] = np.nan
        return depth

    path = write_robomimic_file(tmp_path / "nan_depth.hdf5", rendered, depth_fn=nan_depth)
    with pytest.raises(DatasetError, match=r"demo_0/obs/agentview_depth: holds 1 NaN values, first at step 2"):
        RobomimicDataset(path)


def test_normalised_depth_is_named(tmp_path, rendered, env):
    m = env.mj_model
    near, far = m.vis.map.znear * m.stat.extent, m.vis.map.zfar * m.stat.extent

    def normalise(depth):  # robosuite's depth buffer, the inverse of get_real_depth_map
        return ((1.0 - near / depth) / (1.0 - near / far)).astype(np.float32)

    for cam_depth in (rendered[0][1]["agentview_depth"], rendered[0][1]["robot0_eye_in_hand_depth"]):
        assert 0.9 < np.median(normalise(cam_depth)) < 1.0  # what such a file holds
    path = write_robomimic_file(tmp_path / "normalised.hdf5", rendered, depth_fn=normalise)
    with pytest.raises(DatasetError, match=r"demo_0/obs/agentview_depth: looks normalised to \[0, 1\].*not metres"):
        RobomimicDataset(path)


def test_nan_in_any_float_dataset_names_its_step(tmp_path, demo0):
    states = demo0["states"].copy()
    states[3, 2] = np.nan
    demo = {**{k: demo0[k] for k in ("actions", "rewards", "dones")}, "states": states}
    path = write_dataset(tmp_path / "nan_states.hdf5", [demo], {"env_name": "Lift"})
    with RobomimicDataset(path) as ds:
        for index in (slice(None), 3, [1, 3], slice(2, 5)):
            with pytest.raises(DatasetError, match=r"demo_0/states: holds 1 NaN values, first at step 3"):
                ds.read("demo_0", "states", index)
        assert np.isfinite(ds.read("demo_0", "states", [0, 1, 2])).all()
