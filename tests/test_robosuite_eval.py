"""The robosuite backend of the evaluation (gsrl_jax/robosuite_eval.py, experiments/eval_robosuite.py).

- its keys are evaluate.make_rollout's (a fake env records what make_rollout hands out);
- from the same state, robosuite's observation equals the MJX observer's in every low-dim key and
  in the camera matrices (and robosuite's own camera_utils), and its depth is the port's depth in
  metres, rows top-first;
- the scripted expert succeeds from the port's reset states in both backends (robosuite in two
  spawned workers), and the MJX expert's actions replayed in robosuite succeed there too;
- a bad run folder is named with a clear error, before anything heavy starts.
"""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import struct

from gsrl_jax import evaluate
from gsrl_jax import robosuite_eval as rse
from gsrl_jax.data.observe import make_observer
from gsrl_jax.data.robomimic_io import camera_keys
from gsrl_jax.sim.env import EnvConfig, make_env


SIZE = 32  # the cpu preset's camera size
HORIZON = 120  # the cpu preset's evaluation horizon; the Lift expert succeeds in ~40-100 steps
CAMS = ("agentview", "robot0_eye_in_hand")


# ------------------------------------------------------------------------------------ keys
@struct.dataclass
class _FakeState:
    reset_key: jax.Array
    success: jax.Array
    info: dict


class _FakeEnv:
    """An env whose state is its reset key; a step turns it unstable when the action says the
    policy saw other keys than expected (actions are clipped to [-1, 1], so the policy compares
    and the action carries only the verdict)."""

    horizon = 3
    action_dim = 1

    def reset(self, key):
        return _FakeState(reset_key=key, success=jnp.zeros((), bool), info={"unstable": jnp.zeros((), bool)})

    def step(self, state, action):
        match = action[0] > 0
        return state.replace(success=match, info={"unstable": state.info["unstable"] | ~match})


def test_keys_are_those_of_make_rollout():
    n, key = 3, jax.random.PRNGKey(11)
    reset, step = rse.rollout_keys(key, n)
    expected = np.zeros((n, 3, 6), np.uint32)  # per env and step: reset, observation, policy keys
    for i in range(n):
        for t in range(3):
            k_obs, k_act = rse.step_keys(step[i], t)
            expected[i, t] = np.concatenate([np.asarray(reset[i]), np.asarray(k_obs), np.asarray(k_act)])

    def observe(state, k):
        return {"reset_key": state.reset_key, "obs_key": k}

    def policy_step(table, obs, t, k):
        seen = jnp.concatenate([obs["reset_key"], obs["obs_key"], k])
        match = jnp.any(jnp.all(table[:, t] == seen, axis=-1))
        return jnp.where(match, 1.0, -1.0)[None], t + 1

    rollout = evaluate.make_rollout(_FakeEnv(), observe, policy_step, lambda s: jnp.zeros((), jnp.int32),
                                    evaluate.EvalConfig(num_rollouts=n, horizon=3))
    out = rollout(jnp.asarray(expected), key)
    assert np.asarray(out.success).all()
    assert not np.asarray(out.unstable).any(), "make_rollout hands out other keys than rollout_keys/step_keys"
    # the check can fail: the keys of another evaluation key match nowhere
    out = rollout(jnp.asarray(expected), jax.random.PRNGKey(12))
    assert np.asarray(out.unstable).all()


# ------------------------------------------------------------------------------------ fixtures
@pytest.fixture(scope="module")
def port():
    return make_env("lift", EnvConfig(horizon=HORIZON))


@pytest.fixture(scope="module")
def mjx_expert(port):
    """The Lift expert closed loop in MJX from the port's reset states of an evaluation key:
    (flat states (N, S) float64, step keys, per-step flat states (T+1, N, S), actions (T, N, A),
    success (T, N))."""
    from gsrl_jax.data.experts import make_expert

    expert = make_expert("lift")
    flats, keys = rse.initial_states(port, jax.random.PRNGKey(3), 2)

    @jax.jit
    def unroll(flat0):
        states = jax.vmap(port.state_from_flat)(flat0)
        es = jax.vmap(expert.init)(jax.random.split(jax.random.PRNGKey(0), len(flat0)), states.obs)

        def body(carry, t):
            s, es = carry
            keys = jax.random.split(jax.random.fold_in(jax.random.PRNGKey(1), t), len(flat0))
            action, es = jax.vmap(expert.act)(es, s.obs, keys)
            s = jax.vmap(port.step)(s, jnp.clip(action, -1, 1))
            return (s, es), (jax.vmap(port.flat_state)(s), jnp.clip(action, -1, 1), s.success)

        _, out = jax.lax.scan(body, (states, es), jnp.arange(HORIZON))
        return out

    traj, actions, success = (np.asarray(a) for a in unroll(jnp.asarray(flats, jnp.float32)))
    return flats, keys, np.concatenate([flats[None], traj]), actions, success


@pytest.fixture(scope="module")
def runner():
    r = rse.Runner(rse.BackendConfig("lift", SIZE, depth=True, horizon=HORIZON, camera_names=CAMS),
                   rse.ReplayPolicySpec(np.zeros((1, 7))))
    yield r
    r.close()


@pytest.fixture(scope="module")
def observations(port, mjx_expert, runner):
    """(robosuite obs, MJX obs, robosuite's own camera matrices) at three states of an expert
    episode: the reset, mid-reach and after the first success (arm moved, gripper closed)."""
    from robosuite.utils import camera_utils

    flats, _, traj, _, success = mjx_expert
    lifted = int(np.argmax(success[:, 0])) + 1
    picks = [traj[0, 0], traj[30, 0], traj[lifted, 0]]
    observer = jax.jit(make_observer(port, CAMS, SIZE, SIZE, depth=True))
    out = []
    for flat in picks:
        rs_obs = runner.observer(rse.set_sim_state(runner.rs, flat))
        sim = runner.rs.sim
        reference = {c: (camera_utils.get_camera_intrinsic_matrix(sim, c, SIZE, SIZE),
                         camera_utils.get_camera_extrinsic_matrix(sim, c)) for c in CAMS}
        mjx_obs = {k: np.asarray(v) for k, v in observer(jnp.asarray(flat, jnp.float32)).items()}
        out.append((rs_obs, mjx_obs, reference))
    return out


# ------------------------------------------------------------------------------------ observations
def test_low_dim_observations_match_the_port(observations):
    for rs_obs, mjx_obs, _ in observations:
        low_dim = [k for k, v in mjx_obs.items() if v.ndim <= 1]
        assert {"robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos", "cube_pos"} <= set(low_dim)
        for k in low_dim:
            assert k in rs_obs, k
            np.testing.assert_allclose(rs_obs[k], mjx_obs[k], atol=1e-4, err_msg=k)


def test_camera_matrices_match_the_port_and_robosuite(observations):
    for rs_obs, mjx_obs, reference in observations:
        for cam in CAMS:
            keys = camera_keys(cam)
            for k in (keys["intrinsics"], keys["extrinsics"]):
                assert rs_obs[k].dtype == np.float32
                np.testing.assert_allclose(rs_obs[k], mjx_obs[k], atol=1e-4, err_msg=k)
            K, cam_to_world = reference[cam]  # robosuite's OpenCV-axis camera pose in the world
            np.testing.assert_allclose(rs_obs[keys["intrinsics"]], K, rtol=1e-5)
            np.testing.assert_allclose(np.linalg.inv(rs_obs[keys["extrinsics"]]), cam_to_world, atol=1e-4)
    # the eye-in-hand camera moved with the hand between the states
    hand = camera_keys("robot0_eye_in_hand")["extrinsics"]
    assert np.abs(observations[0][0][hand] - observations[2][0][hand]).max() > 0.01


def test_images_have_the_port_layout_and_depth_is_metres_top_first(observations):
    for rs_obs, mjx_obs, _ in observations:
        for cam in CAMS:
            keys = camera_keys(cam)
            assert rs_obs[keys["image"]].shape == mjx_obs[keys["image"]].shape == (SIZE, SIZE, 3)
            assert rs_obs[keys["image"]].dtype == np.uint8
            ours, port_depth = rs_obs[keys["depth"]], mjx_obs[keys["depth"]]
            assert ours.shape == port_depth.shape == (SIZE, SIZE) and ours.dtype == np.float32
            err = np.median(np.abs(ours - port_depth))
            flipped = np.median(np.abs(ours[::-1] - port_depth))
            assert err < 0.01, (cam, err)  # metres: a [0, 1] depth buffer would be off by ~0.1-1
            assert flipped > 3 * err, (cam, err, flipped)  # row order matters at this pose


def test_port_images_are_the_ports_renders_of_robosuites_state(port, mjx_expert, runner, observations):
    """BackendConfig(images="port"): robosuite steps the physics, the port draws the cameras."""
    from gsrl_jax.sim.render import RenderConfig

    port_observer = rse.Observer(runner.rs, port, CAMS, SIZE, True, port_render=RenderConfig())
    _, _, traj, _, _ = mjx_expert
    for flat, (rs_obs, mjx_obs, _) in zip([traj[0, 0], traj[30, 0]], observations):
        mixed = port_observer(rse.set_sim_state(runner.rs, flat))
        for cam in CAMS:
            keys = camera_keys(cam)
            np.testing.assert_array_equal(mixed[keys["image"]], mjx_obs[keys["image"]])
            np.testing.assert_allclose(mixed[keys["depth"]], mjx_obs[keys["depth"]], atol=1e-5)
            assert mixed[keys["image"]].dtype == np.uint8
            # robosuite's own frame of the same state differs (its lighting): the images were swapped
            assert np.abs(mixed[keys["image"]].astype(int) - rs_obs[keys["image"]]).mean() > 1.0
        for k in ("robot0_eef_pos", "cube_pos"):  # the low-dim observations stay robosuite's
            np.testing.assert_array_equal(mixed[k], rs_obs[k])
    with pytest.raises(ValueError, match="images must be one of"):
        rse.BackendConfig("lift", SIZE, depth=False, horizon=2, images="mujoco")


# ------------------------------------------------------------------------------------ rollouts
def test_expert_succeeds_in_both_backends_from_the_same_states(mjx_expert):
    flats, keys, _, _, success = mjx_expert
    assert success.any(axis=0).all(), "the expert must lift the cube in MJX"
    config = rse.BackendConfig("lift", SIZE, depth=False, horizon=HORIZON, camera_names=CAMS)
    rows = rse.run_rollouts(config, rse.ExpertPolicySpec("lift"), flats, keys, workers=2)
    assert [r["index"] for r in rows] == [0, 1]
    assert len({r["worker"] for r in rows}) == 2  # one rollout per spawned worker
    assert all(r["success"] for r in rows), rows
    agree = rse.agreement(success.any(axis=0), [r["success"] for r in rows])
    assert agree["agree"] == 2 and agree["both"] == 2


def test_replayed_mjx_actions_succeed_in_robosuite(mjx_expert, runner):
    flats, keys, _, actions, success = mjx_expert
    first = int(np.argmax(success[:, 0])) + 1
    runner.policy = rse.ReplayPolicySpec(actions[:, 0]).build(None)
    row = runner.run(flats[0], keys[0])
    assert row["success"], row
    # open loop from the same state: success within a few control steps of the port's
    assert abs(row["episode_length"] - first) <= 5, (row["episode_length"], first)
    # the same actions from a state with the cube elsewhere miss it
    import mujoco

    m = runner.port_env.mj_model
    cube_x = 1 + m.jnt_qposadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, "cube_joint0")]
    moved = flats[0].copy()
    moved[cube_x] += 0.05  # the cube 5 cm from where the actions grasp
    row = runner.run(moved, keys[0])
    assert not row["success"]


def test_agreement_counts_and_rejects_mismatched_lengths():
    agree = rse.agreement([True, True, False, False], [True, False, True, False])
    assert (agree["agree"], agree["both"], agree["neither"], agree["mjx_only"], agree["robosuite_only"]) == (2, 1, 1, 1, 1)
    assert agree["table"][1] == {"rollout": 1, "mjx_success": True, "robosuite_success": False}
    with pytest.raises(ValueError, match="shapes"):
        rse.agreement([True], [True, False])


# ------------------------------------------------------------------------------------ run folders
def _main(argv, capsys):
    from experiments import eval_robosuite

    rc = eval_robosuite.main(argv)
    return rc, capsys.readouterr().err


def test_bad_run_folders_get_clear_errors(tmp_path, capsys):
    rc, err = _main([str(tmp_path / "nope")], capsys)
    assert rc == 2 and "is not a directory" in err
    rc, err = _main([str(tmp_path)], capsys)
    assert rc == 2 and "no results.json" in err
    (tmp_path / "results.json").write_text("{not json")
    rc, err = _main([str(tmp_path)], capsys)
    assert rc == 2 and "not valid JSON" in err
    (tmp_path / "results.json").write_text(json.dumps({"task": "lift"}))
    rc, err = _main([str(tmp_path)], capsys)
    assert rc == 2 and "lacks" in err and "algo" in err
    rc, err = _main([str(tmp_path), "--rollouts", "0"], capsys)
    assert rc == 2 and "--rollouts" in err


def test_checkpoint_choice_names_the_kept_steps(tmp_path):
    from experiments import eval_robosuite

    ckpt = tmp_path / "ckpt"
    with pytest.raises(eval_robosuite.RunFolderError, match="no learner checkpoint"):
        eval_robosuite.choose_step({}, eval_robosuite.checkpoint_steps(ckpt), "final", ckpt)
    for step in (1000, 1250, 1500):
        (ckpt / str(step)).mkdir(parents=True)
    steps = eval_robosuite.checkpoint_steps(ckpt)
    assert eval_robosuite.choose_step({}, steps, "final", ckpt) == 1500
    assert eval_robosuite.choose_step({"best_step": 1250}, steps, "best", ckpt) == 1250
    with pytest.raises(eval_robosuite.RunFolderError, match=r"step 750 .*kept: \[1000, 1250, 1500\]"):
        eval_robosuite.choose_step({"best_step": 750}, steps, "best", ckpt)
    with pytest.raises(eval_robosuite.RunFolderError, match="expected final, best or a step"):
        eval_robosuite.choose_step({}, steps, "last", ckpt)


def test_a_worker_that_cannot_start_raises_instead_of_hanging(tmp_path, mjx_expert):
    flats, keys, *_ = mjx_expert
    spec = rse.LearnerPolicySpec(algo="bcq", learner_config=None, obs_spec=(), action_dim=7,
                                 checkpoint_dir=str(tmp_path / "no_checkpoint"), step=1,
                                 modality=rse.modalities.ModalityConfig())
    config = rse.BackendConfig("lift", SIZE, depth=False, horizon=2, camera_names=CAMS)
    with pytest.raises(RuntimeError, match="failed to start"):
        rse.run_rollouts(config, spec, flats[:1], keys[:1], workers=1)
