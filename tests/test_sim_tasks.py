"""Task logic against robosuite: success, reward and observations on shared states, placement.

Only kinematics are compiled here (state_from_flat, reset), never the physics step.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gsrl_jax.sim import build
from gsrl_jax.sim.env import make_env

PORTED = [t for t in build.TASKS if t in build.TASK_SPECS]
OBS_KEYS = ["robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos", "robot0_joint_pos", "object"]


@pytest.fixture(scope="module", params=PORTED)
def task_pair(request):
    task = request.param
    rs = build.make_robosuite_env(task)
    rs.reset()
    env = make_env(task)
    yield task, rs, env, jax.jit(env.state_from_flat)
    rs.close()


def _perturbed_states(task, rs, rng, n):
    """robosuite states around its reset, with objects moved so that some states succeed."""
    sim = rs.sim
    base = sim.get_state().flatten()
    states = []
    for i in range(n):
        flat = base.copy()
        nq = sim.model.nq
        qpos = flat[1 : 1 + nq]
        qpos[:7] += rng.normal(0.0, 0.2, 7)
        if task == "lift":
            adr = sim.model.get_joint_qpos_addr("cube_joint0")[0]
            qpos[adr : adr + 3] += [rng.uniform(-0.1, 0.1), rng.uniform(-0.1, 0.1), [0.0, 0.2][i % 2] * rng.uniform()]
            quat = rng.normal(size=4)
            qpos[adr + 3 : adr + 7] = quat / np.linalg.norm(quat)
        states.append(flat)
    return states


def test_success_reward_observations_match_robosuite(task_pair):
    task, rs, env, from_flat = task_pair
    rng = np.random.default_rng(0)
    n_success = 0
    for flat in _perturbed_states(task, rs, rng, 24):
        rs.sim.set_state_from_flattened(flat)
        rs.sim.forward()
        expected_obs = rs._get_observations(force_update=True)
        expected_obs["object"] = expected_obs["object-state"]
        state = from_flat(jnp.asarray(flat, jnp.float32))
        success = bool(rs._check_success())
        n_success += success
        assert bool(state.success) == success
        assert float(state.reward) == pytest.approx(rs.reward(None), abs=1e-6)
        for key in OBS_KEYS:
            np.testing.assert_allclose(np.asarray(state.obs[key]), expected_obs[key], atol=2e-5, err_msg=key)
        np.testing.assert_allclose(np.asarray(env.flat_state(state)), flat, atol=1e-6)
    assert 0 < n_success < 24  # both outcomes were checked


def test_flat_state_rejects_wrong_size(task_pair):
    _, _, env, _ = task_pair
    with pytest.raises(ValueError, match="expected 1 \\+ nq \\+ nv"):
        env.state_from_flat(jnp.zeros(3))


def test_reset_distribution_matches_robosuite_samplers(task_pair):
    task, rs, env, _ = task_pair
    states = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(0), 256))
    qpos = np.asarray(states.data.qpos)
    meta = env.meta
    init = np.array(meta["init_qpos"][0])
    noise = qpos[:, :7] - init
    assert 0.015 < noise.std() < 0.025  # robosuite "default" initialization noise, 0.02 rad
    np.testing.assert_allclose(qpos[:, 7:9], np.broadcast_to(meta["gripper_init_qpos"][0], (256, 2)), atol=1e-6)
    assert not np.asarray(states.success).any()
    assert (np.asarray(states.info["step"]) == 0).all()
    if task == "lift":
        adr = rs.sim.model.get_joint_qpos_addr("cube_joint0")[0]
        cube = qpos[:, adr : adr + 7]
        assert np.abs(cube[:, :2]).max() <= 0.03 and np.abs(cube[:, :2]).max() > 0.025
        half = -meta["objects"]["cube"]["bottom_offset"][2]
        np.testing.assert_allclose(cube[:, 2], 0.8 + 0.01 + half, atol=1e-6)
        # z-axis rotations only, angles spread over the full circle
        np.testing.assert_allclose(cube[:, 4:6], 0.0, atol=1e-7)
        angles = 2 * np.arctan2(cube[:, 6], cube[:, 3]) % (2 * np.pi)
        assert angles.min() < 0.3 and angles.max() > 2 * np.pi - 0.3
