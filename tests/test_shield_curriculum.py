"""Curriculum levels and the held-out split of skeleton paths."""

import jax
import jax.numpy as jnp
import numpy as np

from tljax.agents.curriculum import (
    held_out,
    make_held_out,
    path_hash,
    sample_test_task,
    sample_training_task,
)

KW = dict(num_letters=8, max_paths=2, max_depth=5, min_paths=1, max_num_paths=2)


def test_hash_by_hand():
    # "ab c" = letters 0, 1, 2: 0 * 2 + 1 * 3 + 2 * 1 = 5 (mod 8); "d" alone is never held out.
    paths = jnp.array([[0, 1, 2, -1, -1], [3, -1, -1, -1, -1]], jnp.int8)
    np.testing.assert_array_equal(path_hash(paths, 8), [5, 3])
    fixed = make_held_out(paths, 8)
    np.testing.assert_array_equal(fixed[0, :2], [0, 1])  # only the last letter changes
    assert int(path_hash(fixed, 8)[0]) == 0
    np.testing.assert_array_equal(held_out(fixed, 8), [True, False])


def test_training_tasks_exclude_and_test_tasks_are_held_out():
    keys = jax.random.split(jax.random.key(0), 512)

    @jax.jit
    def draw(level):
        train = jax.vmap(lambda k: sample_training_task(
            k, level, top_level=5, lower_level_fraction=0.0, mixed_lower_fraction=0.5,
            exclude_held_out=True, **KW))(keys)  # fmt: skip
        test = jax.vmap(lambda k: sample_test_task(k, level, held_out_only=True, **KW))(keys)
        return train, test

    for level in (2, 4):
        train, test = draw(jnp.int32(level))
        valid_train = np.asarray(train.paths[..., 0] >= 0)
        valid_test = np.asarray(test.paths[..., 0] >= 0)
        assert not np.asarray(held_out(train.paths, 8)).any()
        assert np.asarray(held_out(test.paths, 8))[valid_test].all()
        # Curriculum: every path of a level-k task has length k (lower_level_fraction = 0).
        lengths_train = np.asarray((train.paths >= 0).sum(-1))[valid_train]
        lengths_test = np.asarray((test.paths >= 0).sum(-1))[valid_test]
        assert (lengths_train == level).all() and (lengths_test == level).all()


def test_mixed_phase_covers_all_lengths():
    keys = jax.random.split(jax.random.key(1), 512)
    tasks = jax.jit(jax.vmap(lambda k: sample_training_task(
        k, jnp.int32(6), top_level=5, lower_level_fraction=0.0, mixed_lower_fraction=0.5,
        exclude_held_out=False, **KW)))(keys)  # fmt: skip
    lengths = np.asarray((tasks.paths >= 0).sum(-1))[np.asarray(tasks.paths[..., 0] >= 0)]
    assert set(lengths.tolist()) == {1, 2, 3, 4, 5}
    assert (lengths == 5).mean() > 0.4  # half the tasks are top-level, plus a fifth of the rest
