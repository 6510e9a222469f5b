"""Grid helpers shared by the Letter and Maze worlds: egocentric views, flood fill, one-hot."""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp


def egocentric(grid: jax.Array, position: jax.Array) -> jax.Array:
    """Rolls ``grid`` (toroidally) so that ``position`` lands on the centre cell.

    The centre is ``(H // 2, W // 2)``. On the Letter world the map itself wraps, so this is the
    agent's true neighbourhood; on the Maze world the outer wall marks where the map ends.

    Args:
        grid: [H, W, ...] any dtype.
        position: int32[2], ``(row, col)``.

    Returns:
        [H, W, ...] the rolled grid.
    """
    height, width = grid.shape[:2]
    # Two static-size gathers of whole rows / columns; cheaper under vmap than jnp.roll's
    # concatenate + dynamic_slice, which vmap turns into a general gather.
    rows = (jnp.arange(height, dtype=jnp.int32) + position[0] - height // 2) % height
    cols = (jnp.arange(width, dtype=jnp.int32) + position[1] - width // 2) % width
    return grid[rows][:, cols]


def absolute(view: jax.Array, position: jax.Array) -> jax.Array:
    """Inverse of :func:`egocentric`: the map in absolute ``(row, col)`` from the agent-frame view.

    Args:
        view: [H, W, ...], the map rolled so that the agent is on the centre cell.
        position: int32[2], the agent's absolute ``(row, col)``.

    Returns:
        [H, W, ...] the map with cell ``(row, col)`` at index ``[row, col]``.
    """
    height, width = view.shape[:2]
    rows = (jnp.arange(height, dtype=jnp.int32) - position[0] + height // 2) % height
    cols = (jnp.arange(width, dtype=jnp.int32) - position[1] + width // 2) % width
    return view[rows][:, cols]


def shift_view(view: jax.Array, action: jax.Array) -> jax.Array:
    """The agent-frame view after the agent moves one cell by ``action`` on a wrapping map.

    Moving by offset ``(dr, dc)`` rolls the view by ``(-dr, -dc)``. The four static rolls are
    elementwise and picked with ``where``: under vmap this vectorises, where a roll by a traced
    amount would become a gather.

    Args:
        view: [H, W, ...].
        action: int scalar in ``0..3`` (up, down, left, right).

    Returns:
        [H, W, ...] the shifted view.
    """
    up = jnp.roll(view, 1, axis=0)
    down = jnp.roll(view, -1, axis=0)
    left = jnp.roll(view, 1, axis=1)
    right = jnp.roll(view, -1, axis=1)
    return select_by_action((up, down, left, right), action)


def select_by_action(values: Any, action: jax.Array) -> jax.Array:
    """``values[action]`` over the 4 actions, as a ``where`` chain (vectorises under vmap).

    Args:
        values: [4, ...] array, or a sequence of 4 arrays, one entry per action.
        action: int scalar in ``0..3``.
    """
    return jnp.where(
        action == 0,
        values[0],
        jnp.where(action == 1, values[1], jnp.where(action == 2, values[2], values[3])),
    )


def rank_small(values: jax.Array) -> jax.Array:
    """int32[..., n]: each entry's place in the stable ascending order of its row (ties in index
    order), by pairwise comparisons; the inverse permutation of :func:`argsort_small`.

    Args:
        values: [..., n] floats (no NaNs) or ints.
    """
    n = values.shape[-1]
    index = jnp.arange(n, dtype=jnp.int32)
    earlier = index[None, :] < index[:, None]  # [i, j]: j comes before i among equals
    mine, other = values[..., :, None], values[..., None, :]
    return jnp.sum((other < mine) | ((other == mine) & earlier), axis=-1, dtype=jnp.int32)


def argsort_small(values: jax.Array) -> jax.Array:
    """``jnp.argsort(values, axis=-1)`` (stable) for a short last axis, by pairwise comparisons.

    Equal to the stable sort for every input without NaNs. XLA's CPU sort calls a comparator per
    comparison; under vmap this ``O(n^2)`` form is about 4x faster for a 4x16 batch of rows
    (1.6 against 6.0 us per row set, the Maze sampler's shape).

    Args:
        values: [..., n] floats (no NaNs) or ints.

    Returns:
        int32[..., n]: the indices that sort each row, ties in index order.
    """
    index = jnp.arange(values.shape[-1], dtype=jnp.int32)
    rank = rank_small(values)
    # order[k] = the i of rank k
    return jnp.sum(jnp.where(rank[..., None, :] == index[:, None], index, 0), axis=-1)


def neighbours_any(mask: jax.Array) -> jax.Array:
    """bool[H, W]: cells with at least one 4-neighbour in ``mask`` (the map wraps)."""
    return (
        jnp.roll(mask, 1, axis=0)
        | jnp.roll(mask, -1, axis=0)
        | jnp.roll(mask, 1, axis=1)
        | jnp.roll(mask, -1, axis=1)
    )


def flood_fill(start: jax.Array, passable: jax.Array) -> jax.Array:
    """Cells reachable from ``start`` moving through ``passable`` cells (4-neighbours, wrapping).

    A non-wrapping map is handled by giving it a border of impassable cells.

    Args:
        start: bool[H, W], the start cells (they count as reached even if not passable).
        passable: bool[H, W].

    Returns:
        bool[H, W], the reached cells.
    """

    def grow(carry: tuple[jax.Array, jax.Array]) -> tuple[jax.Array, jax.Array]:
        reached, _ = carry
        grown = reached | (neighbours_any(reached) & passable)
        return grown, jnp.any(grown != reached)

    reached, _ = jax.lax.while_loop(lambda carry: carry[1], grow, (start, jnp.bool_(True)))
    return reached


def one_hot_planes(codes: jax.Array, first: int, count: int) -> jax.Array:
    """uint8[H, W, count]: plane ``k`` is 1 where ``codes == first + k``.

    Args:
        codes: int[H, W] cell codes.
        first: code of plane 0.
        count: number of planes.
    """
    values = jnp.arange(first, first + count, dtype=codes.dtype)
    return (codes[..., None] == values).astype(jnp.uint8)


def centre_plane(height: int, width: int) -> jax.Array:
    """uint8[H, W, 1]: 1 on the centre cell (the agent in an egocentric view), else 0."""
    plane = jnp.zeros((height, width, 1), jnp.uint8)
    return plane.at[height // 2, width // 2, 0].set(1)


def draw_from_pool(key: jax.Array, pool: Any) -> Any:
    """One entry of a pool (a pytree with leading axis ``[pool_size]``), chosen from ``key``.

    Uses raw bits modulo the pool size (cheaper than ``randint``; exactly uniform for a power of
    two, otherwise biased by at most ``pool_size / 2**32``).
    """
    pool_size = jax.tree.leaves(pool)[0].shape[0]
    index = jax.random.bits(key, (), jnp.uint32) % jnp.uint32(pool_size)
    return jax.tree.map(lambda leaf: leaf[index], pool)
