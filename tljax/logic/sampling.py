"""Random tasks drawn inside jit, so that envs can sample thousands of them in one vmap."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from tljax.logic.encoding import PAD, TaskState


def sample_task(
    key: jax.Array,
    *,
    num_letters: int,
    max_paths: int,
    max_depth: int,
    min_length: int | jax.Array,
    max_length: int | jax.Array,
    min_paths: int | jax.Array = 1,
    max_num_paths: int | jax.Array | None = None,
) -> TaskState:
    """Samples a task: a uniform number of paths, each of uniform length, letters uniform.

    Shapes are fixed by ``max_paths`` and ``max_depth``; the counts may be traced values (a
    curriculum level sets ``min_length = max_length = level``), so nothing retraces when they
    change. Letters are drawn independently and uniformly, as in the paper's section 5.1, so a
    path may repeat a letter and one path may contain another (the task is then not canonical,
    which changes nothing in its semantics).

    Args:
        key: a PRNG key.
        num_letters: alphabet size; letters are ``0..num_letters-1``.
        max_paths: rows of the encoding (static).
        max_depth: columns of the encoding (static).
        min_length: shortest path length, in ``1..max_depth``.
        max_length: longest path length, in ``min_length..max_depth``.
        min_paths: fewest paths, ``>= 1``.
        max_num_paths: most paths, defaults to ``max_paths``.

    Returns:
        A :class:`TaskState` with ``paths`` int8[max_paths, max_depth] and zero pointers.
    """
    max_num_paths = max_paths if max_num_paths is None else max_num_paths
    key_count, key_lengths, key_letters = jax.random.split(key, 3)
    num_paths = jax.random.randint(key_count, (), min_paths, jnp.asarray(max_num_paths) + 1)
    lengths = jax.random.randint(key_lengths, (max_paths,), min_length, jnp.asarray(max_length) + 1)
    letters = jax.random.randint(key_letters, (max_paths, max_depth), 0, num_letters)
    in_path = (jnp.arange(max_depth)[None, :] < lengths[:, None]) & (
        jnp.arange(max_paths)[:, None] < num_paths
    )
    paths = jnp.where(in_path, letters, PAD).astype(jnp.int8)
    return TaskState(paths=paths, pointers=jnp.zeros((max_paths,), jnp.int8))
