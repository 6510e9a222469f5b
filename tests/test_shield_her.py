"""Temporal-logic HER: the relabelled task is satisfied by the episode, and rewarded only then."""

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tljax.agents.dqn import path_status
from tljax.agents.her import relabel_episode
from tljax.logic import TaskState, is_subsequence, satisfied

PATHS = jnp.array([[0, 1, 2, -1, -1], [3, -1, -1, -1, -1], [-1] * 5, [-1] * 5], jnp.int8)
LETTERS = jnp.array([5, -1, 4, 4, 6, -1, 5, 7, -1, 2], jnp.int32)


_status = jax.jit(path_status)
_satisfied = jax.jit(satisfied)


def _check(rel, paths, letters, length):
    paths, letters = np.asarray(paths), np.asarray(letters)
    new_paths = np.asarray(rel.paths)
    row = int(rel.replaced)
    # Only the replaced row changed, and it was a valid row.
    assert paths[row, 0] >= 0
    np.testing.assert_array_equal(np.delete(new_paths, row, 0), np.delete(paths, row, 0))
    new_path = [int(x) for x in new_paths[row] if x >= 0]
    entered = [int(x) for x in letters[:length] if x >= 0]
    assert 1 <= len(new_path) <= paths.shape[1]
    assert is_subsequence(new_path, entered)
    keep = np.asarray(rel.keep)
    last = int(np.nonzero(keep)[0].max())
    assert keep[: last + 1].all() and not keep[last + 1 :].any()
    # Rewards from the stored task states (numpy, as path_status computes them): exactly one
    # rewarded step, the last kept one, on the new path; satisfied after it and not before.
    lengths = (new_paths >= 0).sum(-1)
    ptrs = np.asarray(rel.pointers).astype(int)  # [T + 1, P]
    finished = (lengths[None] > 0) & (ptrs >= lengths[None])  # [T + 1, P]
    assert not finished[: last + 1].any()
    assert finished[last + 1].tolist() == [r == row for r in range(len(lengths))]
    alive, completed = _status(rel.paths, rel.pointers[last], rel.pointers[last + 1])
    assert np.nonzero(np.asarray(completed))[0].tolist() == [row] and bool(alive[row])
    assert bool(_satisfied(TaskState(paths=rel.paths, pointers=rel.pointers[last + 1])))


@pytest.mark.parametrize("jit", [False, True])
def test_relabel_hand_example(jit):
    fn = jax.jit(relabel_episode) if jit else relabel_episode
    for seed in range(8 if jit else 1):  # eager dispatch is slow: one seed without jit
        rel = fn(jax.random.key(seed), PATHS, LETTERS, jnp.int32(9))  # last step (letter 2) cut
        assert bool(rel.ok)
        _check(rel, PATHS, LETTERS, 9)
        new_path = [int(x) for x in np.asarray(rel.paths[rel.replaced]) if x >= 0]
        assert 2 not in new_path  # the step at t = 9 is beyond the episode's length


def test_relabel_cut_at_first_satisfaction():
    # Letters 4, 4: a path "4" chosen from the second 4 is finished by the first one already.
    letters = jnp.array([4, 4, -1, -1], jnp.int32)
    paths = jnp.array([[0, -1], [-1, -1]], jnp.int8)
    fn = jax.jit(relabel_episode)
    for seed in range(10):
        rel = fn(jax.random.key(seed), paths, letters, jnp.int32(4))
        if int(np.sum(np.asarray(rel.paths[0]) >= 0)) == 1:
            np.testing.assert_array_equal(np.asarray(rel.keep), [True, False, False, False])
        _check(rel, paths, letters, 4)


def test_relabel_nothing_entered():
    letters = jnp.full((6,), -1, jnp.int32)
    rel = jax.jit(relabel_episode)(jax.random.key(0), PATHS, letters, jnp.int32(6))
    assert not bool(rel.ok)
    assert not np.asarray(rel.keep).any()


def test_relabel_random_episodes_vmapped():
    key_l, key_r = jax.random.split(jax.random.key(1))
    n, horizon = 64, 12
    # Letters 4..6 only: the original paths (letters 0..3) are never finished, as HER requires.
    letters = jax.random.randint(key_l, (n, horizon), -1, 3)
    letters = jnp.where(letters < 0, -1, letters + 4)
    lengths = jnp.arange(n, dtype=jnp.int32) % horizon + 1
    paths = jnp.broadcast_to(PATHS, (n, *PATHS.shape))
    rels = jax.jit(jax.vmap(relabel_episode))(jax.random.split(key_r, n), paths, letters, lengths)
    chex.assert_shape(rels.pointers, (n, horizon + 1, PATHS.shape[0]))
    rels, letters, lengths = jax.tree.map(np.asarray, (rels, letters, lengths))
    for i in range(n):
        rel = jax.tree.map(lambda x, i=i: x[i], rels)
        entered = np.asarray(letters[i, : int(lengths[i])])
        assert bool(rel.ok) == bool((entered >= 0).any())
        if bool(rel.ok):
            _check(rel, PATHS, letters[i], int(lengths[i]))
