"""Lift trajectories in the port against robosuite: reach, grasp and lift from the same states.

robosuite runs a closed-loop scripted grasp; its actions are replayed open loop in the port,
batched (vmap over two episodes) and scanned over time: one compile of the physics step.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gsrl_jax.sim import build
from gsrl_jax.sim.env import make_env

STEPS = 50


def scripted_grasp(obs, t):
    """Move to the cube with the gripper open, close, then lift (robosuite observations)."""
    a = np.zeros(7)
    if t < 18:
        target, a[6] = obs["cube_pos"], -1.0
    elif t < 26:
        target, a[6] = obs["cube_pos"], 1.0
    else:
        target, a[6] = obs["cube_pos"] + np.array([0.0, 0.0, 0.2]), 1.0
    a[:3] = np.clip(10.0 * (target - obs["robot0_eef_pos"]), -1.0, 1.0)
    return a


def robosuite_episode(rs, seed):
    np.random.seed(seed)
    obs = rs.reset()
    flat0 = rs.sim.get_state().flatten()
    actions, eef, cube, success = [], [], [], []
    for t in range(STEPS):
        a = scripted_grasp(obs, t)
        obs, _, _, _ = rs.step(a)
        actions.append(a)
        eef.append(obs["robot0_eef_pos"])
        cube.append(obs["cube_pos"])
        success.append(rs._check_success())
    return flat0, np.array(actions), np.array(eef), np.array(cube), np.array(success)


@pytest.fixture(scope="module")
def lift_rollouts():
    rs = build.make_robosuite_env("lift")
    episodes = [robosuite_episode(rs, seed) for seed in (1, 2)]
    rs.close()
    env = make_env("lift")

    def rollout(flat0, actions):
        def body(state, a):
            state = env.step(state, a)
            return state, (state.obs["robot0_eef_pos"], state.obs["cube_pos"], state.success, state.info["unstable"])

        return jax.lax.scan(body, env.state_from_flat(flat0), actions)

    # a third env starts blown up (NaN joint speed): it must be flagged, alone
    broken = episodes[0][0].copy()
    broken[1 + env.mj_model.nq] = np.nan
    flat0 = jnp.asarray(np.stack([e[0] for e in episodes] + [broken]), jnp.float32)
    actions = jnp.asarray(np.stack([e[1] for e in episodes] + [episodes[0][1]]), jnp.float32)
    final, (eef, cube, success, unstable) = jax.jit(jax.vmap(rollout))(flat0, actions)
    return env, episodes, final, np.asarray(eef), np.asarray(cube), np.asarray(success), np.asarray(unstable)


def test_lift_trajectory_follows_robosuite(lift_rollouts):
    _, episodes, _, eef, cube, success, unstable = lift_rollouts
    for i, (_, _, rs_eef, rs_cube, rs_success) in enumerate(episodes):  # the two sane envs
        assert rs_success[-1], "the scripted grasp must lift the cube in robosuite"
        eef_err = np.linalg.norm(eef[i] - rs_eef, axis=-1)
        cube_err = np.linalg.norm(cube[i] - rs_cube, axis=-1)
        assert cube_err.max() < 0.01, cube_err  # issue goal: <= 1 cm object divergence over 50 steps
        assert eef_err.max() < 0.01, eef_err
        assert cube[i][-1, 2] - cube[i][0, 2] > 0.04  # the port lifted it too
        assert (success[i] == rs_success).mean() >= 0.95
        assert success[i][-1]
        assert not unstable[i].any()


def test_rollout_state_bookkeeping(lift_rollouts):
    env, episodes, final, *_ = lift_rollouts
    np.testing.assert_array_equal(np.asarray(final.info["step"]), [STEPS] * 3)
    # horizon 400 not reached: only the blown-up env is done
    np.testing.assert_array_equal(np.asarray(final.done), [False, False, True])
    np.testing.assert_allclose(np.asarray(final.data.time)[:2], STEPS * 0.05, rtol=1e-5)
    # gripper closed: command saturated at (-1, 1) after 5 closing steps
    np.testing.assert_allclose(np.asarray(final.info["gripper_command"])[:2], [[[-1.0, 1.0]]] * 2)
    flat = np.asarray(jax.vmap(env.flat_state)(final))
    assert flat.shape == (3, 1 + env.mj_model.nq + env.mj_model.nv)
    assert np.isfinite(flat[:2]).all()


def test_blown_up_env_is_flagged_from_its_first_step(lift_rollouts):
    *_, unstable = lift_rollouts
    assert unstable[2].all()
    assert not unstable[:2].any()


def test_tracing_a_step_raises_no_numpy_warning(lift_rollouts):
    """MJX's convex collision casts float64 max to float32 at trace time; env.step1 silences that
    one warning, so a trace under warnings-as-errors must succeed (and others still surface)."""
    import warnings

    from gsrl_jax.sim.env import step1

    env = lift_rollouts[0]
    state = env.reset(jax.random.PRNGKey(0))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        jax.eval_shape(lambda d: step1(env.mjx_model, d), state.data)


def _equations(jaxpr):
    """Every equation of a jaxpr and of the jaxprs nested in it (scan bodies, cond branches)."""
    for eqn in jaxpr.eqns:
        yield eqn
        for param in eqn.params.values():
            for sub in param if isinstance(param, (tuple, list)) else (param,):
                inner = getattr(sub, "jaxpr", None)
                if inner is not None and hasattr(inner, "eqns"):
                    yield from _equations(inner)
                elif hasattr(sub, "eqns"):
                    yield from _equations(sub)


def test_osc_goal_stays_a_branch_under_vmap(lift_rollouts):
    """The control step computes the OSC goal under a cond on the substep index. Vmapped, it must
    stay a cond: a batched predicate would make it a select, and the goal would run 25 times."""
    env = lift_rollouts[0]
    batch = 2
    states = jax.vmap(env.reset)(jax.random.split(jax.random.PRNGKey(0), batch))
    jaxpr = jax.make_jaxpr(jax.vmap(env.step))(states, jnp.zeros((batch, env.action_dim))).jaxpr
    goal_conds = [e for e in _equations(jaxpr) if e.primitive.name == "cond"
                  and [tuple(v.aval.shape) for v in e.outvars] == [(batch, 3), (batch, 3, 3)]]
    assert len(goal_conds) == 1
    assert goal_conds[0].invars[0].aval.shape == ()  # the predicate (branch index) is not batched
