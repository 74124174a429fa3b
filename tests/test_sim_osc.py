"""OSC_POSE and gripper controllers against robosuite's own controller objects (float64)."""

import jax
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from gsrl_jax.sim import build, osc


@pytest.fixture(scope="module")
def lift_robosuite():
    env = build.make_robosuite_env("lift")
    env.reset()
    yield env
    env.close()


@pytest.fixture(scope="module")
def lift_model():
    return build.load_model("lift")


def _random_state(rng, rs_env, init_qpos):
    data = rs_env.sim.data
    data.qpos[:7] = init_qpos + rng.normal(0.0, 0.4, 7)
    data.qpos[7:9] = rng.uniform([0.0, -0.04], [0.04, 0.0])
    data.qvel[:9] = rng.normal(0.0, 0.5, 9)
    rs_env.sim.forward()


def test_osc_torques_match_robosuite(lift_robosuite, lift_model):
    m, meta = lift_model
    idx = osc.RobotIndex.from_names(m, meta["robots"][0])
    robot = lift_robosuite.robots[0]
    controller = robot.part_controllers["right"]
    init_qpos = np.array(meta["init_qpos"][0])
    rng = np.random.default_rng(0)
    ours = mujoco.MjData(m)
    with jax.enable_x64(True):
        mx = mjx.put_model(m)

        @jax.jit
        def torques(d, action, initial_joint):
            goal_pos, goal_rot = osc.osc_goal(d, idx, action)
            return osc.osc_torques(mx, d, idx, goal_pos, goal_rot, initial_joint)

        worst = 0.0
        for _ in range(40):
            _random_state(rng, lift_robosuite, init_qpos)
            initial_joint = init_qpos + rng.normal(0.0, 0.1, 7)
            controller.update_initial_joints(initial_joint)
            robot.composite_controller.update_state()
            # beyond [-1, 1] on purpose: the input clipping is part of the controller
            action = rng.uniform(-1.3, 1.3, 6)
            controller.set_goal(action)
            expected = np.array(controller.run_controller())

            ours.qpos[:] = lift_robosuite.sim.data.qpos
            ours.qvel[:] = lift_robosuite.sim.data.qvel
            mujoco.mj_forward(m, ours)
            got = np.asarray(torques(mjx.put_data(m, ours), action, initial_joint))
            assert got.dtype == np.float64
            rel = np.abs(got - expected).max() / np.abs(expected).max()
            worst = max(worst, rel)
            assert rel < 1e-4, (got, expected)
    assert worst > 0.0  # the comparison ran on real numbers


def test_gripper_controller_matches_robosuite(lift_robosuite, lift_model):
    m, meta = lift_model
    idx = osc.RobotIndex.from_names(m, meta["robots"][0])
    robot = lift_robosuite.robots[0]
    gripper_model = robot.gripper["right"]
    gripper_ctrl = robot.part_controllers["right_gripper"]
    gripper_model.current_action = np.zeros(1 * 2)
    rng = np.random.default_rng(1)
    command = np.zeros(2)
    for _ in range(30):
        a = rng.uniform(-1, 1, 1) * (rng.uniform() > 0.1)  # include exact zeros
        expected_cmd = gripper_model.format_action(a)
        gripper_ctrl.set_goal(expected_cmd)
        expected_ctrl = np.clip(gripper_ctrl.run_controller(), idx.gripper_ctrlrange[:, 0], idx.gripper_ctrlrange[:, 1])
        command = np.asarray(osc.gripper_command(command, a[0]))
        np.testing.assert_allclose(command, expected_cmd, atol=1e-6)
        got = osc.clip_ctrl(osc.gripper_ctrl(idx, command), idx.gripper_ctrlrange)
        np.testing.assert_allclose(got, expected_ctrl, atol=1e-7)


def test_axisangle_matches_robosuite():
    import robosuite.utils.transform_utils as T

    rng = np.random.default_rng(2)
    for vec in [np.zeros(3), *rng.normal(0, 0.4, (10, 3))]:
        expected = T.quat2mat(T.axisangle2quat(vec))
        np.testing.assert_allclose(osc.axisangle_to_mat(vec), expected, atol=1e-6)
