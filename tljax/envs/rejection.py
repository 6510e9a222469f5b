"""Rejection sampling that redraws only the refused lanes under ``vmap``.

Written as ``while not valid: redraw``, a sampler under ``vmap`` redraws every lane until the
last one passes: with the Letter world's 9 in 10 layouts valid, a block of 128 lanes takes about
four draws per lane where 1.1 are needed. :func:`rejection_sample` keeps the one-lane loop and
gives it a batching rule (``jax.custom_batching.custom_vmap``): every lane draws once, then only
the refused lanes are redrawn (:func:`tljax.envs.lanes.map_lanes`) until all pass. Each lane
follows its own key chain, so the samples are exactly those of the plain loop (tested).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import jax
import jax.numpy as jnp
from jax.custom_batching import custom_vmap

from tljax.envs.lanes import DEFAULT_BLOCKS, broadcast_unbatched, check_blocks, map_lanes


def rejection_sample(
    draw: Callable[[jax.Array], tuple[Any, jax.Array]], blocks: Sequence[int] = DEFAULT_BLOCKS
) -> Callable[[jax.Array], Any]:
    """``key -> sample``: the first valid draw along the key chain of ``key``.

    The chain: ``key_first, key_rest = split(key)`` gives the first draw; each redraw splits
    ``key_rest`` into the next ``key_rest`` and the draw's key.

    Args:
        draw: ``key -> (sample, valid bool[])``, one unconditioned draw.
        blocks: static block sizes of the batched redraw (each >= 1).

    Returns:
        A function of one key that ``jax.vmap`` batches by redrawing only the refused lanes.

    Raises:
        ValueError: an empty ``blocks`` or a size below 1.
    """
    blocks = check_blocks(blocks)

    def first(key: jax.Array):
        key_first, key_rest = jax.random.split(key)
        sample, valid = draw(key_first)
        return key_rest, sample, valid

    def redraw(key: jax.Array):
        key, key_draw = jax.random.split(key)
        sample, valid = draw(key_draw)
        return key, sample, valid

    @custom_vmap
    def sample(key):
        _, drawn, _ = jax.lax.while_loop(lambda c: ~c[2], lambda c: redraw(c[0]), first(key))
        return drawn

    @sample.def_vmap
    def batched(axis_size, in_batched, key):
        key = broadcast_unbatched(key, in_batched[0], axis_size)
        carry = jax.vmap(first)(key)

        def redraw_refused(carry):
            return map_lanes(redraw, ~carry[2], carry[0], carry, blocks)

        _, drawn, _ = jax.lax.while_loop(lambda c: ~jnp.all(c[2]), redraw_refused, carry)
        return drawn, jax.tree.map(lambda _: True, drawn)

    return sample
