"""Task distributions of shield pre-training: curriculum levels and a held-out split of paths.

Level ``k`` draws tasks whose paths have length ``k`` (with a share from ``1..k``); the level
after ``top_level`` is a mixed phase over ``1..top_level``, so lower levels are not forgotten.

Held-out split (for "unseen tasks"): a path of length >= 2 is *held out* when
``hash(path) = (last letter + sum_i (i + 2) * letter_i over the other letters) mod num_letters``
is 0, about one path in ``num_letters``. Training tasks never contain a held-out path (rejection
inside ``lax.while_loop``); test tasks consist only of held-out paths (the last letter is set to
make the hash 0, which keeps test paths uniform over the held-out set). Paths of length 1 cannot
be held out (a letter never asked for could not be learnt), so level-1 tests use random letters.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from tljax.logic import PAD, TaskState, sample_task


def path_hash(paths: jax.Array, num_letters: int) -> jax.Array:
    """``int32[...]``: the held-out hash of each path (rows of ``int8[..., max_depth]``)."""
    letters = paths.astype(jnp.int32)
    valid = letters >= 0
    lengths = valid.sum(-1)
    position = jnp.arange(paths.shape[-1], dtype=jnp.int32)
    is_last = position == (lengths[..., None] - 1)
    weights = jnp.where(is_last, 1, position + 2)
    return (jnp.where(valid, letters * weights, 0).sum(-1)) % num_letters


def held_out(paths: jax.Array, num_letters: int) -> jax.Array:
    """``bool[...]``: which paths belong to the held-out test split."""
    lengths = (paths >= 0).sum(-1)
    return (lengths >= 2) & (path_hash(paths, num_letters) == 0)


def make_held_out(paths: jax.Array, num_letters: int) -> jax.Array:
    """Rewrites the last letter of every path of length >= 2 so that it is held out.

    Args:
        paths: ``int8[max_paths, max_depth]``, -1 padded.
        num_letters: alphabet size.

    Returns:
        ``int8[max_paths, max_depth]``.
    """
    letters = paths.astype(jnp.int32)
    lengths = (letters >= 0).sum(-1)
    position = jnp.arange(paths.shape[-1], dtype=jnp.int32)
    is_last = position[None] == (lengths[:, None] - 1)
    others = jnp.where((letters >= 0) & ~is_last, letters * (position[None] + 2), 0).sum(-1)
    last = (-others) % num_letters
    fixed = jnp.where(is_last & (lengths[:, None] >= 2), last[:, None], letters)
    return jnp.where(paths >= 0, fixed, PAD).astype(paths.dtype)


def sample_training_task(
    key: jax.Array,
    level: jax.Array,
    *,
    num_letters: int,
    max_paths: int,
    max_depth: int,
    min_paths: int,
    max_num_paths: int,
    top_level: int,
    lower_level_fraction: float,
    mixed_lower_fraction: float,
    exclude_held_out: bool,
) -> TaskState:
    """A training task of curriculum ``level`` (``top_level + 1`` = mixed phase).

    At level ``k <= top_level`` the paths have length ``k``, except with probability
    ``lower_level_fraction`` lengths uniform in ``1..k``; in the mixed phase, lengths are uniform
    in ``1..top_level`` with probability ``mixed_lower_fraction``, else ``top_level``.
    With ``exclude_held_out``, tasks holding a held-out path are redrawn.
    """
    key_mix, key_task = jax.random.split(key)
    mixed = level > top_level
    fraction = jnp.where(mixed, mixed_lower_fraction, lower_level_fraction)
    lower = jax.random.uniform(key_mix) < fraction
    hi = jnp.minimum(level, top_level).astype(jnp.int32)
    lo = jnp.where(lower, jnp.int32(1), hi)

    def draw(k: jax.Array) -> TaskState:
        return sample_task(
            k, num_letters=num_letters, max_paths=max_paths, max_depth=max_depth,
            min_length=lo, max_length=hi, min_paths=min_paths, max_num_paths=max_num_paths,
        )  # fmt: skip

    task = draw(key_task)
    if not exclude_held_out:
        return task

    def bad(carry) -> jax.Array:
        return jnp.any(held_out(carry[1].paths, num_letters))

    def redraw(carry):
        k, _ = carry
        k, k_draw = jax.random.split(k)
        return k, draw(k_draw)

    # Under vmap the loop runs until every lane is clean (a few draws: ~1 in 8 paths is out).
    _, task = jax.lax.while_loop(bad, redraw, (jax.random.fold_in(key_task, 1), task))
    return task


def sample_test_task(
    key: jax.Array,
    level: jax.Array,
    *,
    num_letters: int,
    max_paths: int,
    max_depth: int,
    min_paths: int,
    max_num_paths: int,
    held_out_only: bool,
) -> TaskState:
    """A test task whose paths all have length ``level``; held-out paths when ``held_out_only``
    (and ``level >= 2``)."""
    length = jnp.clip(level, 1, max_depth).astype(jnp.int32)
    task = sample_task(
        key, num_letters=num_letters, max_paths=max_paths, max_depth=max_depth,
        min_length=length, max_length=length, min_paths=min_paths, max_num_paths=max_num_paths,
    )  # fmt: skip
    if held_out_only:
        task = task.replace(paths=make_held_out(task.paths, num_letters))
    return task
