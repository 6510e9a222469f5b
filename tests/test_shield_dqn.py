"""DQN targets (termination vs truncation), losses, path status and the jitted replay buffer."""

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tljax.agents.dqn import path_status, reach_target, td_loss
from tljax.agents.replay import replay_add, replay_init, replay_sample


class TargetTest(chex.TestCase):
    @chex.all_variants(with_pmap=False, without_device=False)
    def test_termination_vs_truncation(self):
        target = self.variant(reach_target)
        next_q = jnp.array([0.2, 0.7, 0.1, 0.4], jnp.float32)
        # Completing the path: reward 1, no bootstrap (whatever next_q says).
        np.testing.assert_allclose(target(jnp.bool_(True), next_q, 0.9), 1.0)
        # Time-limit truncation or another path ending the episode: not completed, so the
        # target bootstraps from the next state's best action.
        np.testing.assert_allclose(target(jnp.bool_(False), next_q, 0.9), 0.9 * 0.7, rtol=1e-6)
        np.testing.assert_allclose(target(jnp.bool_(False), next_q, 0.0), 0.0)


def test_path_status_hand_values():
    paths = jnp.array([[0, 1, -1], [2, -1, -1], [-1, -1, -1], [1, 1, 1]], jnp.int8)
    pointers = jnp.array([1, 0, 0, 3], jnp.int8)
    next_pointers = jnp.array([2, 0, 0, 3], jnp.int8)
    alive, completed = jax.jit(path_status)(paths, pointers, next_pointers)
    np.testing.assert_array_equal(alive, [True, True, False, False])
    np.testing.assert_array_equal(completed, [True, False, False, False])


@pytest.mark.parametrize("kind", ["mse", "huber", "bce"])
def test_td_losses_minimised_at_target(kind):
    target = jnp.array([0.0, 0.3, 1.0])
    at = td_loss(target, target, kind)
    off = td_loss(jnp.clip(target + 0.2, 0.0, 1.0) * 0.9 + 0.05, target, kind)
    assert jnp.all(off > at - 1e-6) and jnp.all(off > 0)
    grad = jax.grad(lambda q: td_loss(q, jnp.float32(0.6), kind))(jnp.float32(0.2))
    assert grad < 0  # pushes q up toward the target


def test_td_loss_rejects_unknown_kind():
    with pytest.raises(ValueError, match="loss"):
        td_loss(jnp.zeros(2), jnp.zeros(2), "l1")


def test_replay_masked_insert_wraps_and_samples():
    example = {"x": jnp.zeros((2,), jnp.int32), "flag": jnp.zeros((), bool)}
    buf = replay_init(example, capacity=5)
    add = jax.jit(replay_add)
    rows = {"x": jnp.arange(8, dtype=jnp.int32).reshape(4, 2), "flag": jnp.ones((4,), bool)}
    buf = add(buf, rows, jnp.array([True, False, True, True]))
    assert int(buf.size) == 3 and int(buf.insert_pos) == 3
    np.testing.assert_array_equal(buf.items["x"][:3, 0], [0, 4, 6])
    buf = add(buf, rows, jnp.array([True, True, True, False]))  # wraps: 2 rows at 3, 4; 1 at 0
    assert int(buf.size) == 5 and int(buf.insert_pos) == 1
    np.testing.assert_array_equal(buf.items["x"][:, 0], [4, 4, 6, 0, 2])
    sample = jax.jit(replay_sample, static_argnums=2)(buf, jax.random.key(0), 64)
    chex.assert_shape(sample["x"], (64, 2))
    assert set(np.asarray(sample["x"][:, 0]).tolist()) <= {0, 2, 4, 6}


def test_replay_rejects_bad_capacity():
    with pytest.raises(ValueError, match="capacity"):
        replay_init({"x": jnp.zeros(())}, 0)
