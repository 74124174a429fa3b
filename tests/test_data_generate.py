"""Expert demos generated in the MJX port (Lift): layout, replay, rendered geometry, resume."""

import dataclasses
import json

import h5py
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gsrl_jax.data.experts import make_expert
from gsrl_jax.data.generate import (
    GenerateConfig,
    Rollout,
    _load_part,
    _split_per_env,
    _save_part,
    expert_success_rate,
    generate,
    keep_length,
    perturbation_scales,
)
from gsrl_jax.data.modalities import WORKSPACES, fused_points
from gsrl_jax.data.robomimic_io import RobomimicDataset

SIZE = 16
# horizon 120 (the cpu preset's): a scripted Lift demo succeeds in ~40-100 steps
CONFIG = GenerateConfig(task="lift", num_demos=2, batch_size=2, image_size=SIZE, render_chunk=8, horizon=120)


@pytest.fixture(scope="module")
def lift_env():
    from gsrl_jax.sim.env import make_env

    return make_env("lift")


@pytest.fixture(scope="module")
def lift_rollout(lift_env):
    # one compiled rollout (batch 2) serves generation, the success rate and the replays
    return Rollout(lift_env, make_expert("lift"), CONFIG.horizon, stop_after=CONFIG.hold_steps[1])


@pytest.fixture(scope="module")
def lift_dataset(tmp_path_factory, lift_env, lift_rollout):
    path = tmp_path_factory.mktemp("gen") / "lift.hdf5"
    stats = generate(CONFIG, path, progress=False, env=lift_env, rollout=lift_rollout)
    return path, stats


def test_generated_layout(lift_dataset, lift_env):
    path, stats = lift_dataset
    assert not path.with_name(path.name + ".parts").exists()  # assembled and cleaned up
    assert stats["demos"] == 2 and 0 < stats["expert_success_rate"] <= 1
    with RobomimicDataset(path) as ds:
        assert ds.env_name == "Lift" and len(ds.demos) == 2
        assert ds.env_kwargs["camera_heights"] == SIZE
        assert sorted(ds.masks) == ["train", "valid"]
        for name in ds.demo_names():
            d = ds.read_demo(name)
            T = len(d["actions"])
            assert d["states"].shape == (T, 1 + lift_env.mj_model.nq + lift_env.mj_model.nv)
            assert np.abs(d["actions"]).max() <= 1.0
            assert d["dones"][-1] == 1 and d["rewards"][-1] == 1.0
            # done_mode 2: every success step is done, and success is reached
            np.testing.assert_array_equal(d["dones"][:-1], d["rewards"][:-1] > 0)
            for cam in lift_env.camera_names:
                assert d["obs"][f"{cam}_image"].shape == (T, SIZE, SIZE, 3)
                assert d["obs"][f"{cam}_image"].dtype == np.uint8
                assert d["obs"][f"{cam}_depth"].shape == (T, SIZE, SIZE)
                assert d["obs"][f"{cam}_intrinsics"].shape == (T, 3, 3)
                assert d["obs"][f"{cam}_extrinsics"].shape == (T, 4, 4)
            for key in ("robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos", "object",
                        "agentview_image"):
                np.testing.assert_array_equal(d["next_obs"][key][:-1], d["obs"][key][1:], err_msg=key)
            assert len(ds.attrs(name)["model_file"]) > 1000  # robosuite's MJCF


def test_horizon_bounds_the_expert_episodes(lift_dataset, lift_env, lift_rollout):
    path, _ = lift_dataset
    assert CONFIG.horizon < lift_env.horizon
    flats, actions, _, success, _ = jax.device_get(lift_rollout.run_expert(jax.random.split(jax.random.PRNGKey(7), 2)))
    assert actions.shape[1] == CONFIG.horizon and flats.shape[1] == CONFIG.horizon + 1
    with RobomimicDataset(path) as ds:
        assert all(len(ds.read(n, "actions")) <= CONFIG.horizon for n in ds.demo_names())
    with h5py.File(path, "r") as f:
        assert json.loads(f["data"].attrs["generate_config"])["horizon"] == CONFIG.horizon


def test_horizon_is_validated(tmp_path, lift_rollout):
    with pytest.raises(ValueError, match="horizon must exceed"):
        GenerateConfig(horizon=CONFIG.hold_steps[1])
    other = dataclasses.replace(CONFIG, horizon=CONFIG.horizon + 10)
    with pytest.raises(ValueError, match="asks for"):
        generate(other, tmp_path / "x.hdf5", progress=False, rollout=lift_rollout)
    assert not list(tmp_path.iterdir())  # refused before writing anything


def test_replay_from_initial_state_reproduces_success(lift_dataset, lift_env, lift_rollout):
    path, _ = lift_dataset
    with RobomimicDataset(path) as ds:
        demos = [ds.read_demo(n) for n in ds.demo_names()]
    lengths = [len(d["actions"]) for d in demos]
    T = max(lengths)
    actions = np.zeros((len(demos), T, 7), np.float32)
    for i, d in enumerate(demos):
        actions[i, : lengths[i]] = d["actions"]
    flat0 = np.stack([d["states"][0] for d in demos])
    flats, _, _, success, unstable = jax.device_get(lift_rollout.replay(flat0, actions))
    nq = lift_env.mj_model.nq
    for i, d in enumerate(demos):
        L = lengths[i]
        assert not unstable[i]
        np.testing.assert_array_equal(success[i, :L], d["rewards"] > 0)  # same success steps
        assert success[i, L - 1]
        # the replay retraces the stored states (qpos)
        np.testing.assert_allclose(flats[i, :L, 1:1 + nq], d["states"][:, 1:1 + nq], atol=1e-4)


def test_expert_success_rate_in_mjx(lift_rollout):
    res = expert_success_rate("lift", 2, batch_size=2, seed=5, rollout=lift_rollout)
    assert res["backend"] == "mjx" and res["episodes"] == 2
    assert res["success_rate"] == 1.0


@pytest.fixture(scope="module")
def perturbed(lift_env, lift_rollout):
    """The same two episodes' keys, with and without DART's noise in the executed actions."""
    rollout = Rollout(lift_env, make_expert("lift"), CONFIG.horizon, stop_after=CONFIG.hold_steps[1],
                      perturbation=0.3)
    keys = jax.random.split(jax.random.PRNGKey(11), 2)
    return _split_per_env(keys), jax.device_get(rollout.run_expert(keys)), \
        jax.device_get(lift_rollout.run_expert(keys)), rollout


def test_perturbed_episodes_record_the_experts_actions_at_the_states_they_reach(perturbed, lift_env):
    (_, k_run), (flats, actions, _, success, _), (flats0, actions0, *_), _ = perturbed
    nq = lift_env.mj_model.nq
    # the first state and the expert's first action are the unperturbed episode's; the state it
    # leads to is not, since the env executed that action plus noise
    np.testing.assert_array_equal(flats[:, 0], flats0[:, 0])
    np.testing.assert_array_equal(actions[:, 0], actions0[:, 0])
    assert np.abs(flats[:, 1, 1:1 + nq] - flats0[:, 1, 1:1 + nq]).max() > 1e-5
    # every recorded action is what the expert answers to the state the perturbed episode was
    # in: re-run the expert alone along the recorded states, with the rollout's keys. The env's
    # observations after a step come from the substep's kinematics before its integration, and
    # a state rebuilt from the flat record from after it, so the two agree only to ~1e-3; the
    # executed actions differ from the labels by the episode's noise scale, checked to be >= 0.1.
    expert = make_expert("lift")
    k_style, k_loop = _split_per_env(k_run)
    scale = np.asarray(perturbation_scales(k_style, 0.3))
    assert (scale >= 0.1).all(), scale  # these keys perturb both episodes clearly
    steps = 40

    @jax.jit
    def relabel(flat_path, k_style, k_loop):
        obs0 = lift_env.state_from_flat(flat_path[0]).obs

        def body(carry, flat):
            es, key = carry
            key, k_act = jax.random.split(key)
            action, es = expert.act(es, lift_env.state_from_flat(flat).obs, k_act)
            return (es, key), action

        _, acts = jax.lax.scan(body, (expert.init(k_style, obs0), k_loop), flat_path)
        return acts

    for b in range(2):
        got = np.asarray(relabel(jnp.asarray(flats[b, :steps]), k_style[b], k_loop[b]))
        err = np.abs(got - actions[b, :steps])[:, :6]
        assert err.mean() < 0.1 * scale[b], (err.mean(), scale[b])
    assert success.any(axis=1).all()  # at 0.3 the expert still recovers and lifts


def test_replays_are_never_perturbed(perturbed, lift_env):
    _, (flats_p, actions_p, *_), (flats0, actions0, _, success0, _), rollout = perturbed
    nq = lift_env.mj_model.nq
    ran = flats0[0, :, 0] > 0  # the loop's steps (time > 0), before it stopped
    ran[0] = True
    flats, _, _, success, _ = jax.device_get(rollout.replay(flats0[:, 0], actions0))
    np.testing.assert_allclose(flats[:, ran, 1:1 + nq], flats0[:, ran, 1:1 + nq], atol=1e-5)
    np.testing.assert_array_equal(success, success0)
    # a perturbed episode's labels are not what its env executed: replayed, they leave its path
    flats, *_ = jax.device_get(rollout.replay(flats_p[:, 0], actions_p))
    assert np.abs(flats[:, 30, 1:1 + nq] - flats_p[:, 30, 1:1 + nq]).max() > 1e-3


def test_perturbation_is_validated(lift_rollout, tmp_path):
    with pytest.raises(ValueError, match="perturbation must be >= 0"):
        GenerateConfig(perturbation=-0.1)
    with pytest.raises(ValueError, match="perturbs by"):
        generate(dataclasses.replace(CONFIG, perturbation=0.2), tmp_path / "x.hdf5", progress=False,
                 rollout=lift_rollout)
    assert not list(tmp_path.iterdir())


def test_rendered_depth_unprojects_onto_the_cube_and_table(lift_dataset, lift_env):
    path, _ = lift_dataset
    m = lift_env.mj_model
    import mujoco

    cube_geom = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "cube_g0")
    half = m.geom_size[cube_geom]
    with RobomimicDataset(path) as ds:
        d = ds.read_demo("demo_0")
    obs = {k: v[0] for k, v in d["obs"].items()}
    values, mask = fused_points(obs, ("agentview",), WORKSPACES["lift"])
    xyz = np.asarray(values)[np.asarray(mask), :3].astype(np.float64)
    assert len(xyz) > 20
    # cube frame from the stored object obs: pos, quat (xyzw)
    pos, quat = obs["cube_pos"].astype(np.float64), obs["cube_quat"].astype(np.float64)
    x, y, z, w = quat / np.linalg.norm(quat)
    R = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                  [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                  [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
    local = (xyz - pos) @ R
    near_cube = np.all(np.abs(local) < half + 0.004, axis=1)
    assert near_cube.sum() >= 2
    # a point on the cube lies on one of its faces: its largest |coordinate / half| is 1
    ratio = np.max(np.abs(local[near_cube]) / half, axis=1)
    assert np.all(np.abs(ratio - 1.0) < 0.15), ratio
    # every other point within the table's footprint lies on the table top (z = 0.8) or above
    assert np.all(xyz[:, 2] > 0.8 - 2e-3)
    assert np.mean(np.abs(xyz[:, 2] - 0.8) < 2e-3) > 0.3


def test_second_run_reuses_the_file(lift_dataset, lift_env):
    path, _ = lift_dataset
    before = path.stat().st_mtime_ns
    assert generate(CONFIG, path, progress=False, env=lift_env)["reused"]  # nothing recomputed
    assert path.stat().st_mtime_ns == before


def test_a_dataset_from_another_renderer_is_not_reused(lift_dataset, lift_env, tmp_path):
    from gsrl_jax.data.robomimic_io import DatasetError
    from gsrl_jax.sim.render import RENDERER

    path, _ = lift_dataset
    with RobomimicDataset(path) as ds:
        assert ds.data_attrs["renderer"] == RENDERER
    stale = tmp_path / "stale.hdf5"
    stale.write_bytes(path.read_bytes())
    with h5py.File(stale, "r+") as f:
        f["data"].attrs["renderer"] = "gsrl_jax.sim.render (ray-cast convex proxies)"  # before versions
    with pytest.raises(DatasetError, match="another renderer"):
        generate(CONFIG, stale, progress=False, env=lift_env)
    assert stale.exists()  # refused, not overwritten


def test_keep_length_and_parts_round_trip(tmp_path):
    success = np.array([0, 0, 1, 1, 1, 1, 1, 1], bool)
    assert keep_length(success, False, 3) == 6
    assert keep_length(success, False, 30) == 8
    assert keep_length(success, True, 3) == 0
    assert keep_length(np.zeros(8, bool), False, 3) == 0
    rng = np.random.default_rng(0)
    demo = {"states": rng.normal(size=(4, 5)), "actions": rng.uniform(-1, 1, (4, 7)),
            "rewards": np.zeros(4), "dones": np.array([0, 0, 0, 1]),
            "obs": {"agentview_image": rng.integers(0, 255, (4, 2, 2, 3), dtype=np.uint8)},
            "next_obs": {"agentview_image": rng.integers(0, 255, (4, 2, 2, 3), dtype=np.uint8)}}
    _save_part(tmp_path / "batch_00000.npz", [demo, demo], {"kept": 2, "attempts": 2})
    back, meta = _load_part(tmp_path / "batch_00000.npz")
    assert meta["kept"] == 2 and len(back) == 2
    for key in ("states", "actions", "rewards", "dones"):
        np.testing.assert_array_equal(back[1][key], demo[key])
    np.testing.assert_array_equal(back[0]["next_obs"]["agentview_image"], demo["next_obs"]["agentview_image"])


def test_resume_refuses_parts_from_other_settings(tmp_path):
    out = tmp_path / "lift.hdf5"
    parts = tmp_path / "lift.hdf5.parts"
    parts.mkdir()
    (parts / "config.json").write_text(json.dumps({"task": "lift", "image_size": 32}))
    with pytest.raises(ValueError, match="other settings"):
        generate(CONFIG, out, progress=False)


def test_resume_assembles_finished_parts_without_new_rollouts(tmp_path, lift_env):
    from gsrl_jax.data.generate import _config_record

    out = tmp_path / "resumed.hdf5"
    parts = tmp_path / "resumed.hdf5.parts"
    parts.mkdir()
    (parts / "config.json").write_text(json.dumps(_config_record(CONFIG)))
    rng = np.random.default_rng(1)
    demos = [{"states": rng.normal(size=(3, 5)), "actions": rng.uniform(-1, 1, (3, 7)),
              "rewards": np.array([0.0, 1, 1]), "dones": np.array([0, 1, 1]),
              "obs": {"robot0_eef_pos": rng.normal(size=(3, 3)).astype(np.float32)},
              "next_obs": {"robot0_eef_pos": rng.normal(size=(3, 3)).astype(np.float32)}}
             for _ in range(2)]
    _save_part(parts / "batch_00000.npz", demos[:1], {"batch": 0, "kept": 1, "attempts": 2})
    _save_part(parts / "batch_00001.npz", demos[1:], {"batch": 1, "kept": 1, "attempts": 2})
    stats = generate(CONFIG, out, progress=False, env=lift_env)
    assert stats["episodes"] == 4 and not parts.exists()
    with RobomimicDataset(out) as ds:
        np.testing.assert_array_equal(ds.read("demo_1", "actions"), demos[1]["actions"])


def test_camera_poses_match_mujoco(lift_env):
    """The states the observer renders carry mj_camlight's camera poses (mjx.kinematics alone
    leaves cam_xpos/cam_xmat at zero)."""
    import mujoco

    m = lift_env.mj_model
    state = lift_env.reset(jax.random.PRNGKey(3))
    flat = np.asarray(lift_env.flat_state(state))
    data = lift_env.state_from_flat(flat).data
    ref = mujoco.MjData(m)
    ref.qpos[:] = flat[1:1 + m.nq]
    mujoco.mj_forward(m, ref)
    np.testing.assert_allclose(np.asarray(data.cam_xpos), ref.cam_xpos, atol=1e-5)
    np.testing.assert_allclose(np.asarray(data.cam_xmat).reshape(-1, 9), ref.cam_xmat, atol=1e-5)
