"""Temporal-logic hindsight experience replay (paper section 4.2.1).

An unsuccessful episode with task ``phi`` is stored a second time with a relabelled task
``phi'``: one randomly chosen (valid) path of ``phi`` is replaced by a random subsequence of the
letters the agent actually entered, so ``phi'`` is satisfied on the same trajectory. Task states
are recomputed by replaying the episode's letters through ``tljax.logic.progress`` from fresh
pointers, and the relabelled episode is cut at the first step where ``phi'`` is satisfied (that
step is its termination, with reward 1 on the completed path; no later step is kept). Because the
original episode satisfied none of its paths, only the new path can complete.

Choice of "part of the letter sequence": a length ``k`` uniform in ``1..min(n, max_depth)``, where
``n`` is the number of letters entered, then ``k`` of the ``n`` letter events uniformly without
replacement, kept in time order. Greedy matching may finish the new path before the last chosen
event; the cut uses the recomputed states, so rewards always agree with the states.
"""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp
from flax import struct

from tljax.logic import PAD, TaskState, progress, satisfied


class Relabelled(struct.PyTreeNode):
    """One relabelled episode (unbatched).

    Attributes:
        paths: ``int8[max_paths, max_depth]``, the new task's paths.
        pointers: ``int8[T + 1, max_paths]``; ``pointers[t]`` is the state before step ``t``.
        keep: ``bool[T]``, steps of the relabelled episode (up to and including its success).
        ok: ``bool[]``, a relabelling exists (at least one letter was entered).
        replaced: ``int32[]``, row of the replaced path.
    """

    paths: jax.Array
    pointers: jax.Array
    keep: jax.Array
    ok: jax.Array
    replaced: jax.Array


def relabel_episode(
    key: jax.Array, paths: jax.Array, letters: jax.Array, length: jax.Array
) -> Relabelled:
    """Relabels one episode so that its task is satisfied by its own trajectory.

    Args:
        key: PRNG key.
        paths: ``int8[max_paths, max_depth]`` the episode's task (at least one valid row).
        letters: ``int[T]`` letter entered at each step, -1 for none; entries at ``t >= length``
            are ignored.
        length: ``int32[]`` number of steps in the episode (``<= T``).

    Returns:
        The relabelled episode; ``ok`` is False when no letter was entered (nothing to relabel,
        and ``keep`` is all False).
    """
    chex.assert_rank([paths, letters, length], [2, 1, 0])
    max_paths, max_depth = paths.shape
    horizon = letters.shape[0]
    key_row, key_len, key_pick = jax.random.split(key, 3)
    steps = jnp.arange(horizon, dtype=jnp.int32)
    letters = letters.astype(jnp.int32)
    events = (letters >= 0) & (steps < length)
    num_events = events.sum(dtype=jnp.int32)
    ok = num_events > 0

    # Row to replace: uniform among the valid rows.
    row_valid = paths[:, 0] >= 0
    row_scores = jnp.where(row_valid, jax.random.uniform(key_row, (max_paths,)), -1.0)
    row = jnp.argmax(row_scores).astype(jnp.int32)

    # k uniform in 1..min(n, max_depth); then k events uniformly without replacement.
    k = jax.random.randint(key_len, (), 1, jnp.minimum(jnp.maximum(num_events, 1), max_depth) + 1)
    scores = jnp.where(events, jax.random.uniform(key_pick, (horizon,)), -1.0)
    rank = jnp.argsort(jnp.argsort(-scores))  # 0 = highest score
    chosen = events & (rank < k)
    order = jnp.argsort(jnp.where(chosen, steps, horizon + steps))  # chosen steps first, in time
    first = order[:max_depth]
    new_path = jnp.where(jnp.arange(max_depth) < k, letters[first], PAD).astype(paths.dtype)
    new_paths = paths.at[row].set(new_path)

    def body(task: TaskState, letter: jax.Array):
        nxt = progress(task, letter)
        return nxt, nxt.pointers

    start = TaskState(paths=new_paths, pointers=jnp.zeros((max_paths,), jnp.int8))
    _, after = jax.lax.scan(body, start, jnp.where(steps < length, letters, PAD))
    pointers = jnp.concatenate([start.pointers[None], after], axis=0)  # [T + 1, P]
    done_after = jax.vmap(lambda p: satisfied(TaskState(paths=new_paths, pointers=p)))(after)
    done_before = jnp.concatenate([jnp.zeros((1,), bool), done_after[:-1]])
    keep = ok & (steps < length) & ~done_before
    return Relabelled(paths=new_paths, pointers=pointers, keep=keep, ok=ok, replaced=row)
