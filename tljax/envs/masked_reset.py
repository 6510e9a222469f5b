"""Resetting only the envs that are done, even under ``vmap``.

An auto-reset written as ``where(done, reset(key), stepped)`` computes a reset for every env on
every step once it is vmapped, because ``vmap`` turns ``lax.cond`` into a select of both
branches. Sampling a fresh layout costs 10-30 us per env on a CPU, against well under 1 us for a
step, so that reset dominated whole rollouts (about 100x slower than with a layout pool).

:func:`masked_reset` keeps the one-env meaning (``lax.cond``) and gives the function a batching
rule (``jax.custom_batching.custom_vmap``): under ``vmap`` it lists the done lanes
(``jnp.nonzero`` with a static size), resets them in blocks of a few static sizes inside a
``lax.while_loop`` whose trip count is the number of done lanes over the block size, and
scatters the fresh states back. The cost then follows the number of episodes that end, not the
number of envs. Keys and params are read per lane, so the states are exactly those of the select
(tested bit for bit). Nested ``vmap`` (e.g. seeds x envs) works: the rule itself is vmappable.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import jax
import jax.numpy as jnp
from jax.custom_batching import custom_vmap

# Block sizes of the batched reset. Small blocks keep the cost near the number of done lanes
# (a Maze episode ends at a random step, a few lanes at a time); the large one keeps the loop
# short when many lanes end together (episodes of one length started together). Random-policy
# steps/s at N=4096 on the 2-core CPU, median of 5 interleaved runs of 300 steps: Letter 1.74e6
# with (16, 128) against 1.59e6 with 16 alone and 1.53e6 with 128 alone; Maze 1.24e6 against
# 0.89e6 and 0.73e6; (32, 256) and (8, 64, 512) were in between.
DEFAULT_BLOCKS = (16, 128)


def masked_reset(
    reset_state: Callable[[jax.Array, Any], Any], blocks: Sequence[int] = DEFAULT_BLOCKS
) -> Callable[[jax.Array, jax.Array, Any, Any], Any]:
    """``f(done, key, params, stepped) -> reset_state(key, params) if done else stepped``.

    Args:
        reset_state: ``(key, params) -> state`` of one env.
        blocks: static block sizes of the batched reset (each >= 1).

    Returns:
        A function of one env (``done`` bool[], ``key`` a PRNG key, ``params``, ``stepped`` a
        state) that ``jax.vmap`` batches by resetting only the done lanes.

    Raises:
        ValueError: an empty ``blocks`` or a size below 1.
    """
    if not blocks or min(blocks) < 1:
        raise ValueError(f"blocks must be non-empty sizes >= 1, got {tuple(blocks)}")

    @custom_vmap
    def reset_where(done, key, params, stepped):
        return jax.lax.cond(done, lambda: reset_state(key, params), lambda: stepped)

    @reset_where.def_vmap
    def batched(axis_size, in_batched, done, key, params, stepped):
        done_batched, key_batched, params_batched, stepped_batched = in_batched
        state = jax.tree.map(
            lambda leaf, is_batched: _broadcast(leaf, is_batched, axis_size),
            stepped,
            stepped_batched,
        )
        done = _broadcast(done, done_batched, axis_size)
        key = _broadcast(key, key_batched, axis_size)
        state = _reset_lanes(reset_state, blocks, done, key, params, params_batched, state)
        return state, jax.tree.map(lambda _: True, state)

    return reset_where


def _broadcast(leaf: jax.Array, is_batched: bool, size: int) -> jax.Array:
    return leaf if is_batched else jnp.broadcast_to(leaf, (size, *jnp.shape(leaf)))


def _reset_lanes(reset_state, blocks, done, keys, params, params_batched, state):
    """``state`` ([N, ...] leaves) with every lane where ``done`` ([N]) replaced by its reset."""
    n = done.shape[0]
    sizes = sorted({min(size, n) for size in blocks})
    count = jnp.sum(done, dtype=jnp.int32)
    # Done lanes first, in order; the padding lane n is out of range, so its writes are dropped.
    lanes = jnp.nonzero(done, size=n, fill_value=n)[0].astype(jnp.int32)
    lanes = jnp.concatenate([lanes, jnp.full((sizes[-1],), n, jnp.int32)])
    params_axes = jax.tree.map(lambda is_batched: 0 if is_batched else None, params_batched)

    def block(size: int):
        def reset_block(start, state):
            block_lanes = jax.lax.dynamic_slice(lanes, (start,), (size,))
            read = jnp.minimum(block_lanes, n - 1)
            block_params = jax.tree.map(
                lambda leaf, is_batched: leaf[read] if is_batched else leaf,
                params,
                params_batched,
            )
            fresh = jax.vmap(reset_state, in_axes=(0, params_axes))(keys[read], block_params)
            state = jax.tree.map(
                lambda old, new: old.at[block_lanes].set(new, mode="drop"), state, fresh
            )
            return start + size, state

        return reset_block

    resets = [block(size) for size in sizes]
    thresholds = jnp.asarray(sizes, jnp.int32)

    def body(carry):
        start, state = carry
        # The largest block that the lanes still to reset fill, else the smallest.
        which = jnp.maximum(jnp.sum(count - start >= thresholds) - 1, 0)
        return jax.lax.switch(which, resets, start, state)

    _, state = jax.lax.while_loop(lambda carry: carry[0] < count, body, (jnp.int32(0), state))
    return state
