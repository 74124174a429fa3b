"""Random scene translation of training batches: one rigid horizontal offset per sample."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gsrl_jax.data.scene_shift import shift_batch
from gsrl_jax.nets.set_inputs import set_inputs
from gsrl_jax.types import Batch

B, T, N = 5, 4, 6
PROPRIO = ("robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos")


def sequence_batch(key, modality="gaussians", width=14):
    ks = jax.random.split(key, 5)

    def obs(k):
        a, b, c = jax.random.split(k, 3)
        x = jax.random.uniform(a, (B, T, N, width))
        if modality == "gaussians":  # slot 2 of every set is empty: all zeros
            x = x.at[:, :, 2].set(0.0)
        return {modality: x, "robot0_eef_pos": jax.random.normal(b, (B, T, 3)),
                "robot0_eef_quat": jax.random.normal(c, (B, T, 4)), "robot0_gripper_qpos": jnp.ones((B, T, 2))}

    return Batch(obs(ks[0]), jax.random.normal(ks[1], (B, T, 7)), jnp.zeros((B, T)), obs(ks[2]), jnp.zeros((B, T)))


@pytest.mark.parametrize("modality,width", [("gaussians", 14), ("points", 6)])
def test_one_horizontal_offset_per_sample_moves_sets_and_hands(modality, width):
    batch = sequence_batch(jax.random.PRNGKey(0), modality, width)
    out = shift_batch(batch, jax.random.PRNGKey(1), 0.03)
    d_hand = np.asarray(out.obs["robot0_eef_pos"] - batch.obs["robot0_eef_pos"], np.float64)
    offset = d_hand[:, :1]  # (B, 1, 3)
    np.testing.assert_allclose(d_hand, np.broadcast_to(offset, d_hand.shape), atol=1e-6)  # every step alike
    np.testing.assert_allclose(np.asarray(out.next_obs["robot0_eef_pos"] - batch.next_obs["robot0_eef_pos"]),
                               np.broadcast_to(offset, d_hand.shape), atol=1e-6)  # next_obs alike
    assert np.all(np.abs(offset[..., :2]) <= 0.03) and np.all(offset[..., 2] == 0.0)
    assert len({tuple(np.round(o[0], 6)) for o in offset}) == B  # each sample its own offset
    x, y = np.asarray(batch.obs[modality], np.float64), np.asarray(out.obs[modality], np.float64)
    moved = y[..., :3] - x[..., :3]
    filled = np.ones(x.shape[:-1], bool)
    if modality == "gaussians":
        filled[:, :, 2] = False
        assert np.all(y[:, :, 2] == 0.0)  # empty slots stay empty
    np.testing.assert_allclose(moved[filled], np.broadcast_to(offset[:, :, None], moved.shape)[filled], atol=1e-6)
    np.testing.assert_array_equal(y[..., 3:], x[..., 3:])  # rotation, scale, colour, opacity kept
    for key in ("robot0_eef_quat", "robot0_gripper_qpos"):
        np.testing.assert_array_equal(out.obs[key], batch.obs[key])
    np.testing.assert_array_equal(out.actions, batch.actions)


def test_the_scene_relative_to_the_hand_does_not_change():
    """What the set encoder sees in the hand's frame is the same before and after the shift."""
    batch = sequence_batch(jax.random.PRNGKey(2))
    out = shift_batch(batch, jax.random.PRNGKey(3), 0.05)

    def hand_frame(obs):
        flat = {k: v.reshape((-1,) + v.shape[2:]) for k, v in obs.items()}
        return np.asarray(set_inputs(flat["gaussians"], flat, PROPRIO)[..., 3:6])

    np.testing.assert_allclose(hand_frame(out.obs)[:, [0, 1, 3, 4, 5]], hand_frame(batch.obs)[:, [0, 1, 3, 4, 5]],
                               atol=1e-5)
