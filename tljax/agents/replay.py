"""A circular replay buffer inside jit: fixed-size arrays, masked insertion, uniform sampling.

Written here rather than taken from flashbax because the pre-training loop needs one thing
flashbax's item buffer lacks: inserting a *variable* number of items per step (the valid prefix
of a relabelled HER episode) with static shapes. For the fixed-size part (add ``num_envs *
n_step`` rows, sample a batch) the two cost the same inside a scan: 183 vs 186 us per iteration
for Maze transitions, 28 vs 29 us for Letter (quiet 2-core CPU, ``python benchmarks/replay.py``),
under 1% of a pre-training iteration either way. Items are any pytree of arrays sharing a
leading axis.
"""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp
from flax import struct


class ReplayState(struct.PyTreeNode):
    """Replay storage.

    Attributes:
        items: pytree of arrays, each ``[capacity, ...]``.
        insert_pos: int32[], slot the next item is written to.
        size: int32[], number of filled slots (<= capacity).
    """

    items: chex.ArrayTree
    insert_pos: jax.Array
    size: jax.Array

    @property
    def capacity(self) -> int:
        """Static number of slots."""
        return jax.tree.leaves(self.items)[0].shape[0]


def replay_init(example: chex.ArrayTree, capacity: int) -> ReplayState:
    """An empty buffer whose slots look like ``example`` (one unbatched item).

    Args:
        example: pytree of arrays for one item (leaves keep their dtypes).
        capacity: number of slots, > 0.

    Raises:
        ValueError: capacity is not positive.
    """
    if capacity <= 0:
        raise ValueError(f"capacity must be positive, got {capacity}")
    items = jax.tree.map(
        lambda x: jnp.zeros((capacity, *jnp.shape(x)), jnp.asarray(x).dtype), example
    )
    return ReplayState(
        items=items, insert_pos=jnp.zeros((), jnp.int32), size=jnp.zeros((), jnp.int32)
    )


def replay_add(state: ReplayState, batch: chex.ArrayTree, valid: jax.Array) -> ReplayState:
    """Appends the rows of ``batch`` where ``valid`` holds, in order, overwriting the oldest.

    Args:
        state: the buffer.
        batch: pytree of arrays ``[n, ...]`` shaped like the items.
        valid: ``bool[n]``; only these rows are written (in their order). ``n`` must not exceed
            the capacity.

    Returns:
        The buffer with the valid rows appended.
    """
    capacity = state.capacity
    valid = valid.astype(bool)
    n = valid.shape[0]
    if n > capacity:
        raise ValueError(f"cannot add {n} rows to a buffer of capacity {capacity}")
    offsets = jnp.cumsum(valid.astype(jnp.int32)) - 1
    slots = (state.insert_pos + offsets) % capacity
    # Invalid rows are sent out of range and dropped by the scatter.
    slots = jnp.where(valid, slots, capacity)
    items = jax.tree.map(
        lambda buf, new: buf.at[slots].set(new.astype(buf.dtype), mode="drop"), state.items, batch
    )
    count = valid.sum(dtype=jnp.int32)
    return ReplayState(
        items=items,
        insert_pos=(state.insert_pos + count) % capacity,
        size=jnp.minimum(state.size + count, capacity),
    )


def replay_sample(state: ReplayState, key: jax.Array, batch_size: int) -> chex.ArrayTree:
    """Samples ``batch_size`` items uniformly with replacement from the filled slots.

    Args:
        state: a buffer with ``size >= 1`` (sampling an empty buffer returns slot 0's zeros).
        key: PRNG key.
        batch_size: static number of items.

    Returns:
        Pytree of arrays ``[batch_size, ...]``.
    """
    idx = jax.random.randint(key, (batch_size,), 0, jnp.maximum(state.size, 1))
    return jax.tree.map(lambda buf: buf[idx], state.items)
