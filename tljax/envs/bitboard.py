"""Flood fill on a wrapping grid held as bit rows: one ``uint32`` per row, bit ``c`` = column c.

The layout samplers test reachability once per draw, and a draw is rejected about one time in
five on the Letter world, so the fill runs several times per reset. On bit rows one growth step
is a few integer operations per row instead of four rolls of an ``H x W`` boolean grid: on the
2-core CPU, under ``vmap`` over 1024 layouts, the Letter validity test took 0.6 us per layout
against 2.9 us with :func:`tljax.envs.grid.flood_fill` (same answers, tested), and sampling a
valid Letter layout 20 us against 41 us.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

MAX_WIDTH = 32  # bits in a row word


def to_bits(mask: jax.Array) -> jax.Array:
    """uint32[H]: bit ``c`` of row ``r`` is ``mask[r, c]``.

    Args:
        mask: bool[H, W] with ``W <= 32``.
    """
    width = mask.shape[1]
    if width > MAX_WIDTH:
        raise ValueError(f"bit rows hold at most {MAX_WIDTH} columns, got width={width}")
    weights = jnp.left_shift(jnp.uint32(1), jnp.arange(width, dtype=jnp.uint32))
    return jnp.sum(jnp.where(mask, weights, jnp.uint32(0)), axis=1, dtype=jnp.uint32)


def neighbours_any_bits(rows: jax.Array, width: int) -> jax.Array:
    """uint32[H]: cells with a 4-neighbour set in ``rows``, on a map that wraps both ways."""
    full = jnp.uint32((1 << width) - 1)
    left = ((rows << 1) | (rows >> (width - 1))) & full  # from the column to the left
    right = ((rows >> 1) | (rows << (width - 1))) & full  # from the column to the right
    return left | right | jnp.roll(rows, 1) | jnp.roll(rows, -1)


def flood_fill_bits(start: jax.Array, passable: jax.Array, width: int) -> jax.Array:
    """uint32[H]: cells reachable from ``start`` through ``passable`` (4-neighbours, wrapping).

    The bit-row form of :func:`tljax.envs.grid.flood_fill`: start cells count as reached even
    if not passable.

    Args:
        start: uint32[H] bit rows of the start cells.
        passable: uint32[H] bit rows.
        width: columns of the map (<= 32).
    """

    def grow(carry: tuple[jax.Array, jax.Array]) -> tuple[jax.Array, jax.Array]:
        reached, _ = carry
        grown = reached | (neighbours_any_bits(reached, width) & passable)
        return grown, jnp.any(grown != reached)

    reached, _ = jax.lax.while_loop(lambda carry: carry[1], grow, (start, jnp.bool_(True)))
    return reached
