"""Re-placed objects (gsrl_jax.data.object_replacement): which recorded states qualify, the new
placement and its label, and that the rendered image shows the object where the label says."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from gsrl_jax.data import object_replacement as rep
from gsrl_jax.data.robomimic_io import DatasetError, DatasetWriter, RobomimicDataset

SIZE = 32
CAMERAS = ("agentview", "robot0_eye_in_hand")


@pytest.fixture(scope="module")
def lift_env():
    from gsrl_jax.sim.env import make_env

    return make_env("lift")


def _source_states(env, still: int, lifted: int) -> np.ndarray:
    """One demo's flat states: the arm moving over an untouched cube for `still` steps, then the
    cube carried 6 cm up and 2 cm aside for `lifted` steps."""
    flat0 = np.asarray(env.flat_state(env.reset(jax.random.PRNGKey(3))), np.float64)
    nq = env.mj_model.nq
    arm = np.asarray(env.robots[0].arm_qpos)
    cube = rep.free_joints(env.mj_model, rep.placed_qpos(env))[0]
    out = []
    for t in range(still + lifted):
        flat = flat0.copy()
        flat[1 + arm] += 0.02 * t
        if t >= still:
            flat[1 + cube:1 + cube + 3] += [0.02, 0.0, 0.06]
        out.append(flat)
    assert out[0].shape == (1 + nq + env.mj_model.nv,)
    return np.stack(out)


@pytest.fixture(scope="module")
def source(lift_env, tmp_path_factory):
    from gsrl_jax.data.observe import batched_observer, observe_states

    states = _source_states(lift_env, still=5, lifted=2)
    frames = observe_states(batched_observer(lift_env, CAMERAS, SIZE, SIZE, True), states, 8)
    path = tmp_path_factory.mktemp("replace") / "lift.hdf5"
    n = len(states)
    with DatasetWriter(path, {"env_name": "Lift", "type": 1, "env_kwargs": {}}) as writer:
        writer.add_demo({"states": states, "actions": np.zeros((n, 7)), "rewards": np.zeros(n),
                         "dones": np.eye(n)[-1], "obs": frames, "next_obs": frames})
    return path, states


@pytest.fixture(scope="module")
def built(lift_env, source):
    path, _ = source
    out = path.with_name("replaced.hdf5")
    record = rep.build_replacements(path, out, rep.ReplacementConfig(per_state=2, seed=1), env=lift_env,
                                    progress=False)
    with RobomimicDataset(out) as ds:
        demo = ds.read_demo(ds.demo_names()[0])
    return out, record, demo


def test_eligible_steps_are_those_before_the_object_moves():
    states = np.zeros((6, 1 + 7 + 6))
    states[:, 1:4] = [0.1, 0.2, 0.83]
    states[1, 3] -= 0.01  # the reset's drop: falling is allowed
    states[2, 1] += 0.002  # settles 2 mm aside: within tolerance
    states[3, 3] += 0.01  # lifted
    states[4, 2] += 0.01  # pushed 1 cm
    np.testing.assert_array_equal(rep.eligible_steps(states, [0], 0.003), [0, 1, 2, 5])


def test_the_reset_sampler_places_the_cube(lift_env):
    m = lift_env.mj_model
    index = rep.placed_qpos(lift_env)
    joints = rep.free_joints(m, index)
    cube_joint = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, lift_env.meta["objects"]["cube"]["joint"])
    assert joints == [int(m.jnt_qposadr[cube_joint])]
    objects = rep.object_geoms(m, joints)
    assert objects.any() and not (objects & rep.robot_geoms(m)).any()
    assert rep.robot_geoms(m).sum() > 10


def test_a_cube_inside_the_fingers_touches_the_robot(lift_env):
    m = lift_env.mj_model
    d = mujoco.MjData(m)
    joints = rep.free_joints(m, rep.placed_qpos(lift_env))
    robot, objects = rep.robot_geoms(m), rep.object_geoms(m, joints)
    q = np.asarray(lift_env.flat_state(lift_env.reset(jax.random.PRNGKey(0))))[1:1 + m.nq].astype(np.float64)
    assert not rep.touches_robot(m, d, q, robot, objects)
    mujoco.mj_forward(m, d)
    grip = d.site_xpos[lift_env.robots[0].grip_site].copy()
    q[joints[0]:joints[0] + 3] = grip
    assert rep.touches_robot(m, d, q, robot, objects)


def test_each_eligible_step_is_placed_anew_and_its_label_follows(lift_env, source, built):
    _, states = source
    _, record, demo = built
    assert record["eligible"] == 5 and record["frames"] == 10 and record["unplaced"] == 0
    m = lift_env.mj_model
    a = rep.free_joints(m, rep.placed_qpos(lift_env))[0]
    new, old = demo["states"], np.repeat(states[:5], 2, axis=0)
    keep = np.ones(new.shape[1], bool)
    keep[1 + a:1 + a + 7] = False
    keep[1 + m.nq:] = False
    np.testing.assert_array_equal(new[:, keep], old[:, keep])  # the robot stays
    np.testing.assert_array_equal(new[:, 1 + a + 2], old[:, 1 + a + 2])  # the cube keeps its height
    table = np.asarray(lift_env.task_logic.table_offset)
    xy = new[:, 1 + a:1 + a + 2] - table[:2]
    assert np.all(np.abs(xy) <= 0.03 + 1e-6) and np.linalg.norm(new[:, 1 + a:1 + a + 2] - old[:, 1 + a:1 + a + 2], axis=-1).min() > 1e-4
    assert len({tuple(np.round(x, 6)) for x in xy}) == 10  # every draw its own
    quat = new[:, 1 + a + 3:1 + a + 7]
    np.testing.assert_allclose(np.linalg.norm(quat, axis=-1), 1.0, atol=1e-6)
    np.testing.assert_allclose(quat[:, 1:3], 0.0, atol=1e-6)  # turned about z only
    label = demo["obs"]["object"]
    np.testing.assert_allclose(label[:, :3], new[:, 1 + a:1 + a + 3], atol=1e-5)
    np.testing.assert_allclose(label[:, 7:10], label[:, :3] - demo["obs"]["robot0_eef_pos"], atol=1e-5)
    np.testing.assert_allclose(np.abs(label[:, 3:7]), np.abs(quat[:, [1, 2, 3, 0]]), atol=1e-5)  # xyzw


def test_the_image_shows_the_cube_where_its_label_puts_it(built):
    _, _, demo = built
    obs = demo["obs"]
    for cam in CAMERAS:
        for t in range(len(obs["object"])):
            rgb = obs[f"{cam}_image"][t].astype(int)
            red = (rgb[..., 0] > 120) & (rgb[..., 1] < 90) & (rgb[..., 2] < 90)
            if red.sum() == 0:
                continue  # out of the hand camera's view
            K, w2c = obs[f"{cam}_intrinsics"][t], obs[f"{cam}_extrinsics"][t]
            p = w2c[:3, :3] @ obs["object"][t, :3] + w2c[:3, 3]
            u, v = (K @ p)[:2] / p[2]
            rows, cols = np.nonzero(red)
            assert abs(cols.mean() + 0.5 - u) < 1.5 and abs(rows.mean() + 0.5 - v) < 1.5, (cam, t, u, v)
    assert (obs["agentview_image"][..., 0] > 120).any()


def test_a_second_build_reuses_the_file_and_a_new_config_rebuilds(lift_env, source, built):
    path, _ = source
    out, record, demo = built
    again = rep.build_replacements(path, out, rep.ReplacementConfig(per_state=2, seed=1), env=lift_env,
                                   progress=False)
    assert again["reused"] and again["frames"] == record["frames"]
    other = rep.build_replacements(path, out.with_name("other.hdf5"), rep.ReplacementConfig(per_state=1, seed=2),
                                   env=lift_env, progress=False)
    assert not other["reused"] and other["frames"] == 5


def _low_dim_file(states, path):
    """A one-demo dataset of `states` without camera images."""
    n = len(states)
    low = {"robot0_eef_pos": np.zeros((n, 3), np.float32)}
    with DatasetWriter(path, {"env_name": "Lift", "type": 1, "env_kwargs": {}}) as writer:
        writer.add_demo({"states": states, "actions": np.zeros((n, 7)), "rewards": np.zeros(n),
                         "dones": np.eye(n)[-1], "obs": low, "next_obs": low})
    return path


def test_a_file_without_images_is_refused(lift_env, source, tmp_path):
    path = _low_dim_file(source[1], tmp_path / "lowdim.hdf5")
    with pytest.raises(DatasetError, match="no camera images"):
        rep.build_replacements(path, tmp_path / "out.hdf5", env=lift_env, progress=False)
    with pytest.raises(ValueError, match="per_state"):
        rep.ReplacementConfig(per_state=0)


def test_a_build_on_a_background_thread_writes_the_same_file(lift_env, source, built):
    """experiments/replacements_ahead.py: the run's build beside the encoder stage."""
    from experiments.replacements_ahead import ReplacementsAhead

    path, _ = source
    out, record, demo = built
    ahead = ReplacementsAhead(path, out.with_name("ahead.hdf5"), rep.ReplacementConfig(per_state=2, seed=1), lift_env)
    got = ahead.result()
    assert not got["reused"] and got["frames"] == record["frames"] and got["built_ahead_s"] > 0
    with RobomimicDataset(got["path"]) as ds:
        again = ds.read_demo(ds.demo_names()[0])
    np.testing.assert_array_equal(again["states"], demo["states"])
    for key in demo["obs"]:
        np.testing.assert_array_equal(again["obs"][key], demo["obs"][key], err_msg=key)


def test_a_background_build_hands_its_error_to_the_caller(lift_env, source, tmp_path):
    from experiments.replacements_ahead import ReplacementsAhead

    path = _low_dim_file(source[1], tmp_path / "lowdim.hdf5")
    ahead = ReplacementsAhead(path, tmp_path / "out.hdf5", rep.ReplacementConfig(), lift_env)
    with pytest.raises(DatasetError, match="no camera images"):
        ahead.result()
    assert not (tmp_path / "out.hdf5").exists()
