"""Resetting only the envs that are done, even under ``vmap``.

An auto-reset written as ``where(done, reset(key), stepped)`` computes a reset for every env on
every step once it is vmapped, because ``vmap`` turns ``lax.cond`` into a select of both
branches. Sampling a fresh layout costs a few microseconds per env on a CPU (Letter about 5,
Maze about 2), against well under 0.5 us for a step, so that reset made whole rollouts many times
slower than with a layout pool (Letter about 30x, Maze about 4x: ``benchmarks/envs.py --reset
fresh-select pool``).

:func:`masked_reset` keeps the one-env meaning (``lax.cond``) and gives the function a batching
rule (``jax.custom_batching.custom_vmap``): under ``vmap`` it lists the done lanes
(``jnp.nonzero`` with a static size), resets them in blocks of a few static sizes inside a
``lax.while_loop`` whose trip count is the number of done lanes over the block size, and
scatters the fresh states back (:func:`tljax.envs.lanes.map_lanes`). The cost then follows the
number of episodes that end, not the number of envs. Keys and params are read per lane, so the
states are exactly those of the select (tested bit for bit). Nested ``vmap`` (e.g. seeds x envs)
works: the rule itself is vmappable.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import jax
from jax.custom_batching import custom_vmap

from tljax.envs.lanes import DEFAULT_BLOCKS, broadcast_unbatched, check_blocks, map_lanes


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
    blocks = check_blocks(blocks)

    @custom_vmap
    def reset_where(done, key, params, stepped):
        return jax.lax.cond(done, lambda: reset_state(key, params), lambda: stepped)

    @reset_where.def_vmap
    def batched(axis_size, in_batched, done, key, params, stepped):
        done_batched, key_batched, params_batched, stepped_batched = in_batched
        state = broadcast_unbatched(stepped, stepped_batched, axis_size)
        done = broadcast_unbatched(done, done_batched, axis_size)
        key = broadcast_unbatched(key, key_batched, axis_size)
        # Batched params leaves are read per lane; the others (a layout pool) are shared.
        leaves, treedef = jax.tree.flatten(params)
        flags = jax.tree.leaves(params_batched)
        lane_leaves = [leaf for leaf, flag in zip(leaves, flags, strict=True) if flag]

        def reset_lane(args):
            lane_key, lane_params = args
            lane_params = iter(lane_params)
            merged = [
                next(lane_params) if flag else leaf
                for leaf, flag in zip(leaves, flags, strict=True)
            ]
            return reset_state(lane_key, jax.tree.unflatten(treedef, merged))

        state = map_lanes(reset_lane, done, (key, lane_leaves), state, blocks)
        return state, jax.tree.map(lambda _: True, state)

    return reset_where
