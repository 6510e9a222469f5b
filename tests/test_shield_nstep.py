"""n-step transitions in the pre-training replay: what an ``n_step`` run stores equals the n-step
transitions rebuilt by hand from a one-step run of the same trajectories."""

import collections
import functools

import jax
import numpy as np
import pytest
from shield_tiny import TINY

from tljax.agents.pretrain import make_train
from tljax.logic import TaskState, satisfied

ITERATIONS = 40
# Random actions and no updates, so that runs with different n_step follow the same trajectories.
SAME_PATHS = TINY.replace(
    her=False, epsilon_start=1.0, epsilon_end=1.0, learning_starts=10**9, eval_every=1000
)


@functools.cache
def run(config):
    trainer = make_train(config)
    state = jax.jit(trainer.init)(jax.random.key(3))
    state, _ = jax.jit(trainer.run, static_argnums=1)(state, ITERATIONS)
    return jax.device_get(state)


FIELDS = ("obs", "action", "next_obs", "paths", "pointers", "next_pointers", "steps",
          "reach_steps", "far_obs", "far_pointers")  # fmt: skip


def row_key(*values):
    """A hashable row (in FIELDS order)."""
    return tuple(np.asarray(v).tobytes() if np.ndim(v) else int(v) for v in values)


def stored_rows(state):
    items, size = state.replay.items, int(state.replay.size)
    return collections.Counter(
        row_key(*(getattr(items, f)[i] for f in FIELDS)) for i in range(size)
    )


def rebuilt_rows(one_step_state, n, num_envs, horizon):
    """n-step rows rebuilt from a one-step replay: row ``i * num_envs + e`` is env ``e``'s step
    at iteration ``i``; an episode ends on success or after ``horizon`` steps."""
    it = one_step_state.replay.items
    episodes = []  # (rows, ended)
    for env in range(num_envs):
        rows = []
        for i in range(ITERATIONS):
            rows.append(i * num_envs + env)
            task = TaskState(paths=it.paths[rows[-1]], pointers=it.next_pointers[rows[-1]])
            if bool(satisfied(task)) or len(rows) == horizon:
                episodes.append((rows, True))
                rows = []
        episodes.append((rows, False))
    out = collections.Counter()
    for rows, ended in episodes:
        # An ended episode stores every step (its last ones shorter); a running one only the
        # steps whose n successors are known.
        for s in range(len(rows) if ended else len(rows) - n + 1):
            k = min(n, len(rows) - s)
            first, last = rows[s], rows[s + k - 1]
            lengths = (it.paths[first] >= 0).sum(-1)
            reach = np.zeros(len(lengths), np.int8)
            for p, length in enumerate(lengths):
                if length == 0 or it.pointers[first][p] >= length:
                    continue
                done_at = [j for j in range(k) if it.next_pointers[rows[s + j]][p] >= length]
                reach[p] = done_at[0] + 1 if done_at else 0
            out[row_key(it.obs[first], it.action[first], it.next_obs[first], it.paths[first],
                        it.pointers[first], it.next_pointers[first], k, reach, it.next_obs[last],
                        it.next_pointers[last])] += 1  # fmt: skip
    return out


@pytest.mark.slow
@pytest.mark.parametrize("n", [3])
def test_n_step_replay_matches_transitions_rebuilt_from_one_step_run(n):
    one = run(SAME_PATHS)
    multi = run(SAME_PATHS.replace(n_step=n))
    np.testing.assert_array_equal(one.envs.obs, multi.envs.obs)  # the same trajectories
    assert int(one.replay.size) == ITERATIONS * TINY.num_envs
    # Every step is stored once, except the last n - 1 of each running episode (pending).
    pending = np.minimum(multi.envs.t, n - 1).sum()
    assert int(multi.replay.size) == ITERATIONS * TINY.num_envs - pending
    expected = rebuilt_rows(one, n, TINY.num_envs, TINY.max_episode_steps)
    got = stored_rows(multi)
    assert got == expected
    steps = multi.replay.items.steps[: int(multi.replay.size)]
    reach = multi.replay.items.reach_steps[: int(multi.replay.size)]
    assert (steps == n).any() and (steps < n).any()  # full windows and episode-end tails
    assert (reach > 1).any()  # a completion inside a window, not on its first step


@pytest.mark.slow
def test_n_step_her_rows_are_consistent():
    config = TINY.replace(n_step=3, learning_starts=10**9, eval_every=1000)
    state = run(config)
    items, size = state.replay.items, int(state.replay.size)
    assert size > ITERATIONS * TINY.num_envs  # HER rows are in
    steps = items.steps[:size].astype(int)
    reach = items.reach_steps[:size].astype(int)
    lengths = (items.paths[:size] >= 0).sum(-1)
    alive = (lengths > 0) & (items.pointers[:size] < lengths)
    finished = items.far_pointers[:size] >= lengths
    assert ((steps >= 1) & (steps <= 3)).all()
    assert (reach <= steps[:, None]).all()
    # A path is completed within the window exactly when it was alive and is finished after it.
    np.testing.assert_array_equal(reach > 0, alive & finished)
    assert (reach > 0).any()
