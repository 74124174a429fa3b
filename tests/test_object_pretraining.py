"""Pretraining an observation encoder on the object state, and IRIS starting from it, frozen."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gsrl_jax.nets.obs_encoder import ObsEncoderConfig
from gsrl_jax.rl import iris, object_pretraining, object_targets

from experiments import presets
from experiments.learner_configs import learner_config
from test_object_targets import OBJECT_DIM, SPEC, config, scene_batch

ENCODER = ObsEncoderConfig().small()


def _split(batch):
    obs, targets = object_targets.split(batch.obs)
    return obs, targets[object_targets.OBJECT_TARGET]


@pytest.fixture(scope="module")
def pretrained():
    state = object_pretraining.init(jax.random.PRNGKey(0), SPEC, ENCODER, OBJECT_DIM, 3e-3)
    losses = []
    for step in range(300):
        obs, target = _split(scene_batch(jax.random.PRNGKey(100 + step)))
        state, metrics = object_pretraining.update(state, obs, target, jax.random.PRNGKey(step))
        losses.append(float(metrics["loss"]))
    return state, losses


def test_pretraining_reads_the_object_on_fresh_scenes(pretrained):
    """Against the baseline of predicting the targets' mean (its error is the targets' spread),
    the head on the pretrained encoder places the red point's offset from the hand far closer,
    in metres, on scenes it never saw."""
    state, losses = pretrained
    obs, target = _split(scene_batch(jax.random.PRNGKey(9999)))
    error = float(jnp.mean(jnp.linalg.norm(object_pretraining.read_objects(state, obs) - target, axis=-1)))
    baseline = float(jnp.mean(jnp.linalg.norm(target - state.moments.mean, axis=-1)))
    assert np.mean(losses[:10]) > 0.6
    assert error < 0.5 * baseline, (error, baseline, losses[::50])


def test_pretraining_needs_a_target():
    with pytest.raises(ValueError, match=">= 1 dimension"):
        object_pretraining.init(jax.random.PRNGKey(0), SPEC, ENCODER, 0, 1e-3)


def test_iris_starts_from_the_pretrained_encoder_and_keeps_it_frozen(pretrained):
    state_pre, _ = pretrained
    spec = {k: v for k, v in SPEC.items() if not object_targets.is_target(k)}
    learner = iris.init(jax.random.PRNGKey(1), spec, 3, config(encoder=ENCODER, freeze_encoder=True))
    learner = iris.load_encoder(learner, object_pretraining.encoder_params(state_pre))
    batch = scene_batch(jax.random.PRNGKey(5))
    batch = batch.replace(obs=_split(batch)[0], next_obs=_split(batch)[0])
    new, _ = iris.update(learner, batch)
    for before, after in zip(jax.tree.leaves(object_pretraining.encoder_params(state_pre)),
                             jax.tree.leaves(new.actor.params["encoder"])):
        np.testing.assert_array_equal(np.asarray(before), np.asarray(after))
    moved = max(float(jnp.max(jnp.abs(a - b))) for a, b in zip(
        jax.tree.leaves(learner.actor.params["head"]), jax.tree.leaves(new.actor.params["head"])))
    assert moved > 1e-5  # the actor still learns
    # unfrozen, the same update moves the encoder
    free = iris.load_encoder(iris.init(jax.random.PRNGKey(1), spec, 3, config(encoder=ENCODER)),
                             object_pretraining.encoder_params(state_pre))
    free_new, _ = iris.update(free, batch)
    assert max(float(jnp.max(jnp.abs(a - b))) for a, b in zip(
        jax.tree.leaves(free.actor.params["encoder"]), jax.tree.leaves(free_new.actor.params["encoder"]))) > 1e-6


def test_load_encoder_refuses_parameters_of_another_encoder(pretrained):
    state_pre, _ = pretrained
    spec = {k: v for k, v in SPEC.items() if not object_targets.is_target(k)}
    wider = dataclasses.replace(ENCODER, set_dim=32)
    learner = iris.init(jax.random.PRNGKey(1), spec, 3, config(encoder=wider))
    with pytest.raises(ValueError, match="do not fit"):
        iris.load_encoder(learner, object_pretraining.encoder_params(state_pre))


def test_preset_switches_reach_iris_and_a_frozen_untrained_encoder_is_refused():
    paper = presets.GPU  # the paper's learners: no pretraining
    preset = presets.apply_overrides(paper, ["object_pretrain_steps=10", "freeze_pretrained_encoder=true"])
    assert learner_config("iris", preset).freeze_encoder
    assert not learner_config("iris", paper).freeze_encoder
    assert learner_config("iris", presets.CPU).freeze_encoder
    with pytest.raises(ValueError, match="needs object_pretrain_steps >= 1"):
        presets.apply_overrides(paper, ["freeze_pretrained_encoder=true"])
    with pytest.raises(ValueError, match="only the object pretraining reads"):
        presets.apply_overrides(paper, ["object_pretrain_replacements=1"])
    with pytest.raises(ValueError, match="must lie in"):
        presets.apply_overrides(presets.CPU, ["object_pretrain_replaced_share=1.0"])
    new_fields = ("object_pretrain_steps", "freeze_pretrained_encoder", "object_pretrain_replacements",
                  "object_pretrain_replaced_share")
    old = {k: v for k, v in dataclasses.asdict(presets.CPU).items() if k not in new_fields}
    restored = presets.preset_from_record(old)
    assert restored.object_pretrain_steps == 0 and not restored.freeze_pretrained_encoder
    assert restored.object_pretrain_replacements == 0


def test_object_shift_moves_the_object_and_its_label_alike():
    from gsrl_jax.data.object_shift import layout_for, shift_object

    layout = layout_for("lift")
    cube = np.array([0.02, -0.01, 0.83])
    hand = np.array([0.0, 0.0, 1.0])
    target = jnp.asarray(np.concatenate([cube, [0, 0, 0, 1], cube - hand]), jnp.float32)
    xyz = np.array([cube + [0.01, 0.0, 0.01],  # on the cube
                    cube + [0.0, 0.02, -0.005],  # on the cube, below its centre
                    cube + [0.03, 0.0, -0.025],  # the table beside it
                    cube + [0.0, 0.0, 0.2],  # the hand, above it
                    cube + [0.005, 0.0, 0.0]])  # an empty slot at the cube
    gaussians = np.zeros((5, 14), np.float32)
    gaussians[:, :3] = xyz
    gaussians[:4, -1] = 0.9
    moved, shifted = shift_object(jax.random.PRNGKey(3), jnp.asarray(gaussians), target, layout, 0.03)
    offset = np.asarray(shifted[0:3] - target[0:3])
    assert 1e-4 < np.abs(offset[:2]).max() <= 0.03 and offset[2] == 0.0
    np.testing.assert_allclose(np.asarray(shifted[7:10] - target[7:10]), offset, atol=1e-7)
    np.testing.assert_array_equal(np.asarray(shifted[3:7]), np.asarray(target[3:7]))
    np.testing.assert_allclose(np.asarray(moved[:2, :3]) - xyz[:2], np.stack([offset] * 2), atol=1e-6)
    np.testing.assert_array_equal(np.asarray(moved[2:]), gaussians[2:])
    np.testing.assert_array_equal(np.asarray(moved[:, 3:]), gaussians[:, 3:])
    with pytest.raises(ValueError, match="not 'can'"):
        layout_for("can")


def _points_dataset(path, demos=4, steps=20, n=16):
    """Lift-like demos whose sets are grey points on a table plus four red points on a cube;
    `obs/object` is robosuite's Lift layout (cube position, quaternion, offset from the hand)."""
    from gsrl_jax.data.robomimic_io import DatasetWriter

    rng = np.random.default_rng(0)
    with DatasetWriter(path, {"env_name": "Lift", "type": 1, "env_kwargs": {}}) as writer:
        for _ in range(demos):
            cube = np.array([*rng.uniform(-0.03, 0.03, 2), 0.82])
            eef = np.stack([np.array([0.0, 0.0, 1.0]) + (cube - [0, 0, 1.0]) * t / steps for t in range(steps)])
            table = np.concatenate([rng.uniform(-0.2, 0.2, (steps, n - 4, 2)), np.full((steps, n - 4, 1), 0.8)], -1)
            red = cube + rng.uniform(-0.015, 0.015, (steps, 4, 3))
            xyz = np.concatenate([table, red], 1)
            rgb = np.concatenate([np.full((steps, n - 4, 3), 0.5), np.tile([1.0, 0.0, 0.0], (steps, 4, 1))], 1)
            obs = {"robot0_eef_pos": eef.astype(np.float32),
                   "robot0_eef_quat": np.tile([1.0, 0, 0, 0], (steps, 1)).astype(np.float32),
                   "robot0_gripper_qpos": np.zeros((steps, 2), np.float32),
                   "points": np.concatenate([xyz, rgb], -1).astype(np.float32),
                   "object": np.concatenate([np.tile(cube, (steps, 1)), np.tile([0, 0, 0, 1.0], (steps, 1)),
                                             cube - eef], -1).astype(np.float32)}
            writer.add_demo({"states": np.zeros((steps, 5)), "actions": rng.uniform(-1, 1, (steps, 7)),
                             "rewards": np.zeros(steps), "dones": np.eye(steps)[-1], "obs": obs, "next_obs": obs})
    return path


def test_the_stage_pretrains_from_a_robomimic_file_with_object_shifts(tmp_path):
    from experiments.learner_loop import make_batch_transform, select_keys, with_object_target
    from experiments.object_pretraining_stage import pretrain_encoder
    from gsrl_jax.data.object_shift import layout_for
    from gsrl_jax.data.sampler import SamplerConfig

    path = _points_dataset(tmp_path / "points.hdf5")
    policy_keys = ("robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos", "points")
    transform = make_batch_transform(with_object_target(select_keys(policy_keys)), False)
    spec = {k: v for k, v in SPEC.items() if k != object_targets.OBJECT_TARGET}
    spec["points"] = jax.ShapeDtypeStruct((16, 6), jnp.float32)
    with pytest.raises(ValueError, match="obs/object"):
        pretrain_encoder(path, policy_keys, SamplerConfig(batch_size=8, seq_length=3), transform, spec,
                         ENCODER, 3e-3, 2, jax.random.PRNGKey(0))
    params, record = pretrain_encoder(path, policy_keys + ("object",), SamplerConfig(batch_size=8, seq_length=3),
                                      transform, spec, ENCODER, 3e-3, 200, jax.random.PRNGKey(0),
                                      set_key="points", shift=(layout_for("lift"), 0.03), log_every=20)
    assert record["target_dim"] == 10 and len(record["curve"]) == 10
    first, last = record["curve"][0]["loss"], np.mean([c["loss"] for c in record["curve"][-3:]])
    assert last < 0.7 * first, record["curve"]
    learner = iris.init(jax.random.PRNGKey(1), spec, 7, config(encoder=ENCODER))
    iris.load_encoder(learner, params)  # fits the learner's encoder
