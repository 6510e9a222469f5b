"""Running a function on only some lanes of a ``vmap``: the lanes listed, in blocks, scattered back.

Under ``vmap`` both sides of a ``lax.cond`` run for every lane. When the expensive side is
needed by few lanes (the envs whose episode ended, the layouts a rejection sampler refused),
:func:`map_lanes` lists those lanes (``jnp.nonzero`` with a static size), runs the function on
them in blocks of a few static sizes inside a ``lax.while_loop`` whose trip count is the number
of listed lanes over the block size, and scatters the results back. The cost then follows the
number of listed lanes, not the batch. Used inside ``jax.custom_batching.custom_vmap`` rules
(:mod:`tljax.envs.masked_reset`, :mod:`tljax.envs.rejection`), which keep the one-lane meaning.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import jax
import jax.numpy as jnp

# Block sizes. Small blocks keep the cost near the number of listed lanes (a Maze episode ends at
# a random step, a few lanes at a time); the large one keeps the loop short when many lanes are
# listed together (episodes of one length started together). Random-policy steps/s at N=4096 on
# the 2-core CPU, median of 5 interleaved runs of 300 steps, auto-reset on fresh layouts: Letter
# 1.74e6 with (16, 128) against 1.59e6 with 16 alone and 1.53e6 with 128 alone; Maze 1.24e6
# against 0.89e6 and 0.73e6; (32, 256) and (8, 64, 512) were in between. With the faster
# samplers (rejection.py, argsort_small) (16, 512), (32, 256), (8, 64, 512) and (16, 128, 1024)
# came within 5% of (16, 128) on both envs, inside the noise.
DEFAULT_BLOCKS = (16, 128)


def check_blocks(blocks: Sequence[int]) -> tuple[int, ...]:
    """``blocks`` as a tuple, or a ValueError when it is empty or holds a size below 1."""
    if not blocks or min(blocks) < 1:
        raise ValueError(f"blocks must be non-empty sizes >= 1, got {tuple(blocks)}")
    return tuple(blocks)


def map_lanes(
    fn: Callable[[Any], Any],
    mask: jax.Array,
    lane_args: Any,
    state: Any,
    blocks: Sequence[int] = DEFAULT_BLOCKS,
) -> Any:
    """``state`` with lane ``i`` replaced by ``fn(lane_args[i])`` wherever ``mask[i]``.

    Args:
        fn: one lane's arguments -> one lane's state (vmapped over a block of lanes).
        mask: bool[N], the lanes to recompute.
        lane_args: pytree of [N, ...] leaves, read at the listed lanes.
        state: pytree of [N, ...] leaves, the structure ``fn`` returns with a leading [N].
        blocks: static block sizes (each >= 1).

    Returns:
        ``state`` with the listed lanes replaced; the others are untouched.
    """
    count = jnp.sum(mask, dtype=jnp.int32)
    # Listing the lanes (a cumulative sum and a scatter over all N) is skipped when none is set.
    return jax.lax.cond(
        count > 0, lambda s: _map_listed(fn, mask, count, lane_args, s, blocks), lambda s: s, state
    )


def _map_listed(fn, mask, count, lane_args, state, blocks):
    n = mask.shape[0]
    sizes = sorted({min(size, n) for size in blocks})
    # Listed lanes first, in order; the padding lane n is out of range, so its writes are dropped.
    lanes = jnp.nonzero(mask, size=n, fill_value=n)[0].astype(jnp.int32)
    lanes = jnp.concatenate([lanes, jnp.full((sizes[-1],), n, jnp.int32)])

    def block(size: int):
        def run_block(start, state):
            block_lanes = jax.lax.dynamic_slice(lanes, (start,), (size,))
            read = jnp.minimum(block_lanes, n - 1)
            fresh = jax.vmap(fn)(jax.tree.map(lambda leaf: leaf[read], lane_args))
            state = jax.tree.map(
                lambda old, new: old.at[block_lanes].set(new, mode="drop"), state, fresh
            )
            return start + size, state

        return run_block

    runs = [block(size) for size in sizes]
    thresholds = jnp.asarray(sizes, jnp.int32)

    def body(carry):
        start, state = carry
        # The largest block that the lanes still to run fill, else the smallest.
        which = jnp.maximum(jnp.sum(count - start >= thresholds) - 1, 0)
        return jax.lax.switch(which, runs, start, state)

    _, state = jax.lax.while_loop(lambda carry: carry[0] < count, body, (jnp.int32(0), state))
    return state


def broadcast_unbatched(tree: Any, is_batched: Any, size: int) -> Any:
    """Leaves of ``tree`` that a ``custom_vmap`` rule got unbatched, given a leading [size]."""
    return jax.tree.map(
        lambda leaf, batched: leaf if batched else jnp.broadcast_to(leaf, (size, *jnp.shape(leaf))),
        tree,
        is_batched,
    )
