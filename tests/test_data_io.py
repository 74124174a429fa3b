"""robomimic hdf5 writer/reader round trip, validation errors, and the offline sampler."""

import json

import h5py
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gsrl_jax.data.robomimic_io import (
    DatasetError,
    DatasetWriter,
    RobomimicDataset,
    dones_mode_2,
    make_env_args,
    robosuite_version,
    write_dataset,
)
from gsrl_jax.data import device_sampler
from gsrl_jax.data.sampler import OfflineSampler, SamplerConfig

H = W = 8
CAMS = ("agentview", "robot0_eye_in_hand")


def synthetic_demo(rng, length, state_dim=10, action_dim=7):
    """A demo whose obs[t+1] == next_obs[t], as robomimic's dataset_states_to_obs writes it."""
    frames = {
        "robot0_eef_pos": rng.normal(size=(length + 1, 3)).astype(np.float32),
        "robot0_eef_quat": rng.normal(size=(length + 1, 4)).astype(np.float32),
        "robot0_gripper_qpos": rng.normal(size=(length + 1, 2)).astype(np.float32),
    }
    for cam in CAMS:
        frames[f"{cam}_image"] = rng.integers(0, 256, (length + 1, H, W, 3), dtype=np.uint8)
        frames[f"{cam}_depth"] = rng.uniform(0.5, 2.0, (length + 1, H, W)).astype(np.float32)
        frames[f"{cam}_intrinsics"] = np.tile(np.eye(3, dtype=np.float32), (length + 1, 1, 1))
        frames[f"{cam}_extrinsics"] = np.tile(np.eye(4, dtype=np.float32), (length + 1, 1, 1))
    success = np.zeros(length, bool)
    success[-3:] = True
    return {
        "states": rng.normal(size=(length, state_dim)),
        "actions": rng.uniform(-1, 1, (length, action_dim)),
        "rewards": success.astype(np.float64),
        "dones": dones_mode_2(success),
        "obs": {k: v[:-1] for k, v in frames.items()},
        "next_obs": {k: v[1:] for k, v in frames.items()},
        "model_file": "<mujoco model='synthetic'/>",
    }


ENV_ARGS = make_env_args("Lift", {"robots": ["Panda"], "control_freq": 20})


@pytest.fixture(scope="module")
def demos():
    rng = np.random.default_rng(0)
    return [synthetic_demo(rng, n) for n in (12, 7, 15, 9, 11)]


@pytest.fixture(scope="module")
def dataset_path(tmp_path_factory, demos):
    path = tmp_path_factory.mktemp("ds") / "lift.hdf5"
    write_dataset(path, demos, ENV_ARGS, valid_fraction=0.2)
    return path


def test_round_trip_layout_key_by_key(dataset_path, demos):
    with h5py.File(dataset_path, "r") as f:
        data = f["data"]
        assert int(data.attrs["total"]) == sum(len(d["actions"]) for d in demos)
        env_args = json.loads(data.attrs["env_args"])
        assert env_args["env_name"] == "Lift" and env_args["type"] == 1
        assert env_args["env_version"] == robosuite_version()
        assert env_args["env_kwargs"]["control_freq"] == 20
        assert sorted(data.keys()) == sorted(f"demo_{i}" for i in range(len(demos)))
        for i, demo in enumerate(demos):
            grp = data[f"demo_{i}"]
            assert int(grp.attrs["num_samples"]) == len(demo["actions"])
            assert grp.attrs["model_file"] == demo["model_file"]
            for key in ("states", "actions", "rewards", "dones"):
                np.testing.assert_array_equal(grp[key][()], demo[key], err_msg=f"demo_{i}/{key}")
            for group in ("obs", "next_obs"):
                assert sorted(grp[group].keys()) == sorted(demo[group].keys())
                for key, value in demo[group].items():
                    stored = grp[group][key]
                    assert stored.dtype == value.dtype, (i, group, key)
                    if key.endswith("_depth"):  # written as robomimic's (T, H, W, 1)
                        value = value[..., None]
                    np.testing.assert_array_equal(stored[()], value, err_msg=f"{group}/{key}")
            assert grp["obs/agentview_image"].dtype == np.uint8
            assert grp["obs/agentview_image"].shape[1:] == (H, W, 3)
        train = [m.decode() for m in f["mask/train"][:]]
        valid = [m.decode() for m in f["mask/valid"][:]]
        assert sorted(train + valid) == sorted(data.keys()) and len(valid) == 1
        assert not set(train) & set(valid)
    with RobomimicDataset(dataset_path) as ds:
        assert ds.env_name == "Lift" and ds.total == sum(len(d["actions"]) for d in demos)
        back = ds.read_demo("demo_2")
        np.testing.assert_array_equal(back["obs"]["agentview_depth"], demos[2]["obs"]["agentview_depth"])
        assert ds.demo_names("valid") == ["demo_4"]


def test_dones_mode_2():
    np.testing.assert_array_equal(dones_mode_2(np.array([0, 1, 0, 0], bool)), [0, 1, 0, 1])


def test_writer_failure_leaves_no_file(tmp_path, demos):
    path = tmp_path / "x.hdf5"
    with pytest.raises(RuntimeError):
        with DatasetWriter(path, ENV_ARGS) as w:
            w.add_demo(demos[0])
            raise RuntimeError("interrupted")
    assert not path.exists() and not list(tmp_path.iterdir())


def test_writer_rejects_out_of_range_actions(tmp_path, demos):
    bad = dict(demos[0], actions=demos[0]["actions"] * 3)
    with pytest.raises(DatasetError, match=r"demo_0: 'actions' must be finite and in \[-1, 1\]"):
        write_dataset(tmp_path / "bad.hdf5", [bad], ENV_ARGS)
    assert not (tmp_path / "bad.hdf5").exists()


def test_reader_rejects_truncated_file(tmp_path, dataset_path):
    raw = dataset_path.read_bytes()
    cut = tmp_path / "truncated.hdf5"
    cut.write_bytes(raw[: len(raw) // 2])
    with pytest.raises(DatasetError, match="truncated or corrupt"):
        RobomimicDataset(cut)


def _copy_and_edit(src, dst, edit):
    dst.write_bytes(src.read_bytes())
    with h5py.File(dst, "a") as f:
        edit(f)
    return dst


def test_reader_rejects_missing_actions(tmp_path, dataset_path):
    path = _copy_and_edit(dataset_path, tmp_path / "noact.hdf5", lambda f: f.__delitem__("data/demo_3/actions"))
    with pytest.raises(DatasetError, match=r"data/demo_3: missing 'actions'"):
        RobomimicDataset(path)


def test_reader_rejects_mismatched_lengths(tmp_path, dataset_path):
    def edit(f):
        short = f["data/demo_1/obs/robot0_eef_pos"][:-2]
        del f["data/demo_1/obs/robot0_eef_pos"]
        f["data/demo_1/obs/robot0_eef_pos"] = short

    path = _copy_and_edit(dataset_path, tmp_path / "mismatch.hdf5", edit)
    with pytest.raises(DatasetError, match=r"data/demo_1/obs/robot0_eef_pos: has 5 steps, 'actions' has 7"):
        RobomimicDataset(path)


def test_reader_rejects_bad_image_dtype_and_env_args(tmp_path, dataset_path):
    def edit(f):
        img = f["data/demo_0/next_obs/agentview_image"][()].astype(np.float32)
        del f["data/demo_0/next_obs/agentview_image"]
        f["data/demo_0/next_obs/agentview_image"] = img

    path = _copy_and_edit(dataset_path, tmp_path / "dtype.hdf5", edit)
    with pytest.raises(DatasetError, match=r"demo_0/next_obs/agentview_image: expected uint8"):
        RobomimicDataset(path)
    path = _copy_and_edit(dataset_path, tmp_path / "args.hdf5",
                          lambda f: f["data"].attrs.__setitem__("env_args", "{not json"))
    with pytest.raises(DatasetError, match="env_args'] is not JSON"):
        RobomimicDataset(path)


# --------------------------------------------------------------------------------- sampler

KEYS = ("robot0_eef_pos", "agentview_image", "agentview_depth")


@pytest.mark.parametrize("budget", [1 << 30, 0], ids=["in_memory", "streaming"])
def test_sampler_transitions_match_file(dataset_path, demos, budget):
    cfg = SamplerConfig(batch_size=16, seq_length=1, filter_key="train", memory_budget_bytes=budget)
    sampler = OfflineSampler(dataset_path, KEYS, cfg)
    assert sampler.in_memory == (budget > 0)
    assert len(sampler) == sum(len(d["actions"]) for d in demos[:4])
    batch = sampler.sample()
    assert batch.obs["agentview_image"].dtype == np.uint8
    assert batch.obs["agentview_image"].shape == (16, H, W, 3)
    assert batch.actions.shape == (16, 7) and batch.rewards.shape == (16,)
    # every sampled transition is a real (s, a, r, s', d) row of a train demo
    for b in range(16):
        found = False
        for demo in demos[:4]:
            hit = np.where(np.all(np.isclose(demo["actions"], batch.actions[b], atol=1e-6), axis=1))[0]
            for t in hit:
                np.testing.assert_array_equal(batch.obs["agentview_image"][b], demo["obs"]["agentview_image"][t])
                np.testing.assert_array_equal(batch.next_obs["robot0_eef_pos"][b], demo["next_obs"]["robot0_eef_pos"][t])
                assert batch.dones[b] == demo["dones"][t] and batch.rewards[b] == demo["rewards"][t]
                found = True
        assert found


@pytest.mark.parametrize("budget", [1 << 30, 0], ids=["in_memory", "streaming"])
def test_sampler_sequences_pad_with_last_step(dataset_path, demos, budget):
    cfg = SamplerConfig(batch_size=64, seq_length=10, memory_budget_bytes=budget, seed=3)
    batch = OfflineSampler(dataset_path, KEYS, cfg).sample()
    assert batch.actions.shape == (64, 10, 7)
    assert batch.next_obs["agentview_image"].shape == (64, 10, H, W, 3)
    padded = 0
    for b in range(64):
        demo = next(d for d in demos if np.isclose(d["actions"], batch.actions[b, 0]).all(axis=1).any())
        t0 = int(np.where(np.isclose(demo["actions"], batch.actions[b, 0]).all(axis=1))[0][0])
        steps = np.minimum(t0 + np.arange(10), len(demo["actions"]) - 1)
        padded += int(t0 + 10 > len(demo["actions"]))
        np.testing.assert_allclose(batch.actions[b], demo["actions"][steps], atol=1e-6)
        np.testing.assert_array_equal(batch.obs["robot0_eef_pos"][b], demo["obs"]["robot0_eef_pos"][steps])
        np.testing.assert_array_equal(batch.next_obs["agentview_image"][b], demo["next_obs"]["agentview_image"][steps])
    assert padded > 0  # the test exercised the end-of-demo padding


@pytest.mark.parametrize("seq_length", [1, 10])
def test_device_sampler_gathers_the_host_samplers_windows(dataset_path, seq_length):
    """The same window starts give the same batch on the device as OfflineSampler forms in numpy,
    including windows padded past a demo's end and the final next_obs."""
    host = OfflineSampler(dataset_path, KEYS, SamplerConfig(seq_length=seq_length, filter_key=None))
    data = device_sampler.to_device(host)
    picks = np.arange(len(host))  # every start step of every demo
    got = jax.jit(device_sampler.gather_windows, static_argnums=2)(data, jnp.asarray(picks), seq_length)
    for i, p in enumerate(picks):
        obs, nxt, rest = host._gather(host._demo_of[p], host._window(host._demo_of[p], host._start_of[p]))
        squeeze = (lambda x: x[0]) if seq_length == 1 else (lambda x: x)
        for key in KEYS:
            np.testing.assert_array_equal(np.asarray(got.obs[key][i]), squeeze(obs[key]), err_msg=key)
            np.testing.assert_array_equal(np.asarray(got.next_obs[key][i]), squeeze(nxt[key]), err_msg=key)
        for key in ("actions", "rewards", "dones"):
            np.testing.assert_array_equal(np.asarray(getattr(got, key)[i]), squeeze(rest[key]), err_msg=key)
    assert data.num_windows == len(host) and got.obs["agentview_image"].dtype == jnp.uint8


def test_device_sampler_draws_every_start_step_alike(dataset_path):
    """Uniform over start steps, as OfflineSampler draws: a demo's share of the draws is its share
    of the steps (chi-square over 4000 draws), and one key draws one batch."""
    host = OfflineSampler(dataset_path, KEYS, SamplerConfig(filter_key=None))
    data = device_sampler.to_device(host)
    draw = jax.jit(device_sampler.sample, static_argnums=(2, 3))
    batch = draw(data, jax.random.PRNGKey(0), 4000, 1)
    np.testing.assert_array_equal(np.asarray(draw(data, jax.random.PRNGKey(0), 4000, 1).actions),
                                  np.asarray(batch.actions))
    demo_of_row = np.concatenate([np.full(n, i) for i, n in enumerate(host.lengths)])
    actions = np.concatenate([d["actions"] for d in host.resident_demos()])
    rows = [int(np.where((actions == a).all(1))[0][0]) for a in np.asarray(batch.actions)]
    counts = np.bincount(demo_of_row[rows], minlength=len(host.lengths))
    expected = 4000 * host.lengths / host.lengths.sum()
    chi2 = float(((counts - expected) ** 2 / expected).sum())
    assert chi2 < 18.5, (counts, expected)  # p = 0.001 for 4 degrees of freedom


def test_device_sampler_refuses_a_streaming_sampler(dataset_path):
    host = OfflineSampler(dataset_path, KEYS, SamplerConfig(memory_budget_bytes=0))
    with pytest.raises(ValueError, match="over the sampler's memory budget"):
        device_sampler.to_device(host)


def test_sampler_names_missing_key(dataset_path):
    with pytest.raises(DatasetError, match=r"data/demo_0: missing 'obs/shouldercamera0_image'"):
        OfflineSampler(dataset_path, ("shouldercamera0_image",))


def test_sampler_resumes_its_draws_from_a_saved_rng_state(dataset_path):
    cfg = SamplerConfig(batch_size=8, seed=5)
    first = OfflineSampler(dataset_path, KEYS, cfg)
    first.sample()
    saved = json.loads(json.dumps(first.rng_state()))  # as progress.json stores it
    expected = first.sample()
    resumed = OfflineSampler(dataset_path, KEYS, cfg)
    resumed.set_rng_state(saved)
    np.testing.assert_array_equal(resumed.sample().actions, expected.actions)
