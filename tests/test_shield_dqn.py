"""DQN targets (termination vs truncation), losses, path status and the jitted replay buffer."""

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tljax.agents.dqn import (
    bootstrap_q,
    n_step_target,
    n_step_window,
    path_status,
    reach_target,
    td_loss,
)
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


def test_n_step_target_hand_values():
    target = jax.jit(n_step_target)
    next_q = jnp.array([0.2, 0.7, 0.1, 0.4], jnp.float32)
    # Completed on the 3rd of 4 steps: two zero-reward steps discount the reward 1 twice.
    np.testing.assert_allclose(target(jnp.int8(3), jnp.int8(4), next_q, 0.9), 0.81, rtol=1e-6)
    # Not completed within 4 steps: bootstrap discounted 4 times.
    np.testing.assert_allclose(
        target(jnp.int8(0), jnp.int8(4), next_q, 0.9), 0.9**4 * 0.7, rtol=1e-6
    )
    # One step is the one-step target, completed or not.
    for completed in (True, False):
        np.testing.assert_allclose(
            target(jnp.int8(completed), jnp.int8(1), next_q, 0.9),
            reach_target(jnp.bool_(completed), next_q, 0.9),
        )


def test_bootstrap_skips_blocked_actions():
    """A blocked action's value never enters the target's max (plain and double DQN)."""
    target_q = jnp.array([[0.9, 0.2, 0.5, 0.1], [0.3, 0.8, 0.6, 0.7]], jnp.float32)
    online_q = jnp.array([[0.9, 0.1, 0.3, 0.2], [0.1, 0.9, 0.2, 0.3]], jnp.float32)
    allowed = jnp.array([[False, True, True, False], [True, False, True, True]])
    fn = jax.jit(bootstrap_q)
    plain = fn(target_q, allowed)
    np.testing.assert_allclose(plain.max(-1), [0.5, 0.7])  # unmasked maxima would be 0.9, 0.8
    np.testing.assert_allclose(fn(target_q).max(-1), [0.9, 0.8])
    # Double DQN: the online net's best *allowed* action (2, then 3), valued by the target net.
    np.testing.assert_allclose(fn(target_q, allowed, online_q)[..., 0], [0.5, 0.7])
    np.testing.assert_allclose(fn(target_q, None, online_q)[..., 0], [0.9, 0.8])
    # Broadcast over paths, as in the loss: mask [B, 1, A] against values [B, P, A].
    per_path = fn(jnp.stack([target_q, target_q[::-1]], 1), allowed[:, None])
    np.testing.assert_allclose(per_path.max(-1), [[0.5, 0.8], [0.7, 0.9]])
    np.testing.assert_allclose(n_step_target(jnp.int8(0), jnp.int8(1), plain[0], 0.9), 0.45)


def test_n_step_window_hand_values():
    # Two paths of lengths 2 and 1 (and a padding row); an episode of 5 steps.
    # Path 0 reaches its length at row 4 (during step 3), path 1 at row 2 (during step 1).
    history = jnp.array(
        [[0, 0, 0], [1, 0, 0], [1, 1, 0], [1, 1, 0], [2, 1, 0], [2, 1, 0], [7, 7, 7]], jnp.int8
    )  # the last row is stale (past the episode's end) and must be ignored
    lengths = jnp.array([2, 1, 0], jnp.int32)
    window = jax.jit(n_step_window, static_argnums=4)
    cases = {  # start -> (stop, reach_steps) with n = 3 and end = 5
        0: (3, [0, 2, 0]),  # path 1 on the 2nd step; path 0 not within 3 steps
        1: (4, [3, 1, 0]),
        2: (5, [2, 0, 0]),  # path 1 was already finished before step 2
        3: (5, [1, 0, 0]),
        4: (5, [0, 0, 0]),  # a 1-step tail: nothing left to complete
    }
    for start, (stop, reach) in cases.items():
        got_stop, got_reach = window(history, lengths, jnp.int32(start), jnp.int32(5), 3)
        assert int(got_stop) == stop, start
        np.testing.assert_array_equal(got_reach, reach, err_msg=f"start {start}")
    # n = 1 is the one-step view: stop = start + 1, reach = completed by that step.
    _, reach = window(history, lengths, jnp.int32(3), jnp.int32(5), 1)
    np.testing.assert_array_equal(reach, [1, 0, 0])


def test_path_status_hand_values():
    paths = jnp.array([[0, 1, -1], [2, -1, -1], [-1, -1, -1], [1, 1, 1]], jnp.int8)
    pointers = jnp.array([1, 0, 0, 3], jnp.int8)
    next_pointers = jnp.array([2, 0, 0, 3], jnp.int8)
    alive, completed = jax.jit(path_status)(paths, pointers, next_pointers)
    np.testing.assert_array_equal(alive, [True, True, False, False])
    np.testing.assert_array_equal(completed, [True, False, False, False])


@pytest.mark.parametrize("kind", ["mse", "huber", "bce", "log"])
def test_td_losses_minimised_at_target(kind):
    target = jnp.array([0.0, 0.3, 1.0])
    at = td_loss(target, target, kind)
    off = td_loss(jnp.clip(target + 0.2, 0.0, 1.0) * 0.9 + 0.05, target, kind)
    assert jnp.all(off > at - 1e-6) and jnp.all(off > 0)
    grad = jax.grad(lambda q: td_loss(q, jnp.float32(0.6), kind))(jnp.float32(0.2))
    assert grad < 0  # pushes q up toward the target


def test_log_td_loss_weighs_an_error_in_moves_alike_near_and_far():
    """The "log" loss is Huber on log values: an error of one move (a factor gamma) costs the same
    and pulls log q as hard at 40 moves from the goal as at 2, where squared error (and BCE) on
    the values themselves weigh the far state's by its small value."""
    gamma, delta = 0.95, 1.0
    near, far = jnp.float32(gamma**2), jnp.float32(gamma**40)

    def log_grad(kind, target):  # d loss / d log q at q = target * gamma (one move low)
        return jax.grad(lambda lq: td_loss(jnp.exp(lq), target, kind, delta))(
            jnp.log(target * gamma)
        )

    np.testing.assert_allclose(td_loss(near * gamma, near, "log"), td_loss(far * gamma, far, "log"),
                               rtol=1e-4)  # fmt: skip
    np.testing.assert_allclose(
        td_loss(far * gamma, far, "log"), 0.5 * np.log(gamma) ** 2, rtol=1e-4
    )
    np.testing.assert_allclose(log_grad("log", near), log_grad("log", far), rtol=1e-3)
    assert log_grad("log", far) < 0
    for kind in ("mse", "bce"):
        assert abs(log_grad(kind, far)) < 0.1 * abs(log_grad(kind, near))
    # clipped at LOG_FLOOR: a zero target is finite, as is the loss of q = 0
    assert jnp.isfinite(td_loss(jnp.float32(0.0), jnp.float32(0.0), "log"))
    assert jnp.isfinite(td_loss(jnp.float32(0.5), jnp.float32(0.0), "log"))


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
