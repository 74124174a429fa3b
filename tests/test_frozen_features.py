"""A frozen IRIS encoder's features computed once (experiments/frozen_features.py) stand in for
the encoder exactly: the same update, the same policy, the same sampler draws."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gsrl_jax.rl import iris, object_targets
from gsrl_jax.types import Batch

from test_object_targets import SPEC, config, scene_batch

POLICY_SPEC = {k: v for k, v in SPEC.items() if not object_targets.is_target(k)}
POLICY_KEYS = tuple(POLICY_SPEC)


def _with_features(state, batch: Batch) -> Batch:
    def swap(obs):
        return {iris.FROZEN_FEATURES_KEY: iris.raw_features(state, {k: obs[k] for k in POLICY_KEYS})}
    return batch.replace(obs=swap(batch.obs), next_obs=swap(batch.next_obs))


def _policy_batch(key) -> Batch:
    batch = scene_batch(key)
    drop = lambda obs: {k: obs[k] for k in POLICY_KEYS}  # noqa: E731
    return batch.replace(obs=drop(batch.obs), next_obs=drop(batch.next_obs))


def test_precomputed_features_give_the_frozen_update_exactly():
    frozen = iris.init(jax.random.PRNGKey(0), POLICY_SPEC, 3, config(freeze_encoder=True))
    a = b = frozen
    for step in range(3):
        batch = _policy_batch(jax.random.PRNGKey(10 + step))
        a, metrics_a = iris.update(a, batch)
        b, metrics_b = iris.update(b, _with_features(b, batch))
    for k in metrics_a:
        np.testing.assert_allclose(np.asarray(metrics_a[k]), np.asarray(metrics_b[k]), rtol=2e-5, atol=1e-6, err_msg=k)
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=2e-5, atol=1e-6)
    for x, y in zip(jax.tree.leaves(a.actor.params["encoder"]), jax.tree.leaves(frozen.actor.params["encoder"])):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))  # neither path moved the encoder
    # and the policy acts on the observations, through the encoder
    obs = jax.tree.map(lambda x: x[0, 0], _policy_batch(jax.random.PRNGKey(20)).obs)
    action_a, _ = iris.policy_step(a, obs, iris.initial_policy_state(a), jax.random.PRNGKey(1))
    action_b, _ = iris.policy_step(b, obs, iris.initial_policy_state(b), jax.random.PRNGKey(1))
    np.testing.assert_allclose(np.asarray(action_a), np.asarray(action_b), rtol=1e-4, atol=1e-6)


def test_a_trained_encoder_refuses_precomputed_features():
    state = iris.init(jax.random.PRNGKey(0), POLICY_SPEC, 3, config())
    with pytest.raises(ValueError, match="frozen"):
        iris.update(state, _with_features(state, _policy_batch(jax.random.PRNGKey(1))))


def _points_file(path, demos=3, steps=12):
    from gsrl_jax.data.robomimic_io import DatasetWriter

    rng = np.random.default_rng(0)
    with DatasetWriter(path, {"env_name": "Lift", "type": 1, "env_kwargs": {}}) as writer:
        for _ in range(demos):
            obs = {"robot0_eef_pos": rng.normal(size=(steps, 3)).astype(np.float32),
                   "robot0_eef_quat": np.tile([1.0, 0, 0, 0], (steps, 1)).astype(np.float32),
                   "robot0_gripper_qpos": np.zeros((steps, 2), np.float32),
                   "points": rng.uniform(-0.3, 0.3, (steps, 6, 6)).astype(np.float32),
                   "object": rng.normal(size=(steps, 3)).astype(np.float32)}
            nxt = {k: np.concatenate([v[1:], v[-1:] + 0.01]) for k, v in obs.items()}
            writer.add_demo({"states": np.zeros((steps, 5)), "actions": rng.uniform(-1, 1, (steps, 3)),
                             "rewards": np.zeros(steps), "dones": np.eye(steps)[-1], "obs": obs, "next_obs": nxt})
    return path


def test_the_feature_file_holds_each_steps_features_and_draws_the_same_steps(tmp_path):
    from experiments.frozen_features import write_frozen_features
    from gsrl_jax.data.robomimic_io import RobomimicDataset
    from gsrl_jax.data.sampler import OfflineSampler, SamplerConfig

    source = _points_file(tmp_path / "points.hdf5")
    state = iris.init(jax.random.PRNGKey(0), POLICY_SPEC, 3, config(freeze_encoder=True))
    out = write_frozen_features(source, tmp_path / "features.hdf5", state, POLICY_KEYS, ("object",), chunk=5)
    with RobomimicDataset(source) as src, RobomimicDataset(out) as dst:
        assert dst.demo_names() == src.demo_names()
        for name in src.demo_names():
            a, b = src.read_demo(name), dst.read_demo(name)
            for part in ("obs", "next_obs"):
                want = iris.raw_features(state, {k: jnp.asarray(a[part][k]) for k in POLICY_KEYS})
                np.testing.assert_allclose(b[part][iris.FROZEN_FEATURES_KEY], np.asarray(want), rtol=1e-5, atol=1e-6)
                np.testing.assert_array_equal(b[part]["object"], a[part]["object"])
            np.testing.assert_array_equal(b["actions"], a["actions"])
    config_ = SamplerConfig(batch_size=4, seq_length=3, seed=5)
    s_src = OfflineSampler(source, ("object",), config_)
    s_src.sample()
    s_feat = OfflineSampler(out, ("object",), config_)
    s_feat.set_rng_state(s_src.rng_state())
    np.testing.assert_array_equal(s_src.sample().actions, s_feat.sample().actions)
    assert write_frozen_features(source, out, state, POLICY_KEYS, ("object",)) == out  # reused
    trained = iris.init(jax.random.PRNGKey(0), POLICY_SPEC, 3, config())
    with pytest.raises(ValueError, match="frozen encoder only"):
        write_frozen_features(source, tmp_path / "x.hdf5", trained, POLICY_KEYS)
