"""Bit-row flood fill equals the boolean one; the Letter validity test keeps its answers."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tljax.envs import LetterEnv, bitboard, letter_layout_valid
from tljax.envs.grid import flood_fill, neighbours_any
from tljax.envs.letter import EMPTY


def from_bits(rows: jax.Array, width: int) -> np.ndarray:
    rows = np.asarray(rows, np.uint64)
    return ((rows[:, None] >> np.arange(width, dtype=np.uint64)) & 1).astype(bool)


@pytest.mark.parametrize("shape", [(3, 3), (7, 7), (5, 12), (4, 32)])
def test_bit_rows_fill_like_the_boolean_grid(shape):
    height, width = shape
    rng = np.random.default_rng(height * 100 + width)

    @jax.jit
    def both(start, passable):
        bits = bitboard.to_bits(passable)
        with_bits = (bitboard.flood_fill_bits(bitboard.to_bits(start), bits, width),
                     bitboard.neighbours_any_bits(bits, width))  # fmt: skip
        return with_bits, (flood_fill(start, passable), neighbours_any(passable))

    for _ in range(20):
        passable = rng.random(shape) < 0.6
        start = np.zeros(shape, bool)
        start[rng.integers(height), rng.integers(width)] = True
        (filled, neighbours), (expected, expected_neighbours) = both(start, passable)
        np.testing.assert_array_equal(from_bits(filled, width), np.asarray(expected))
        np.testing.assert_array_equal(from_bits(neighbours, width), np.asarray(expected_neighbours))


def test_too_wide_for_bit_rows_is_a_value_error():
    with pytest.raises(ValueError, match="width=33"):
        bitboard.to_bits(jnp.zeros((2, 33), bool))


def boolean_validity(layout):
    """The Letter validity test on boolean grids (the reference the bit rows must match)."""
    free = layout.letters == EMPTY
    row, col = layout.agent_start[0], layout.agent_start[1]
    start = jnp.zeros(free.shape, bool).at[row, col].set(True)
    reached = flood_fill(start, free)
    letters_ok = jnp.all(free | reached | neighbours_any(reached))
    region_ok = jnp.all(~layout.reward_region | reached)
    return letters_ok & region_ok & free[row, col] & ~layout.reward_region[row, col]


@pytest.mark.parametrize("sizes", [(7, 7, 8, 16), (9, 13, 8, 40), (5, 33, 4, 40)])
def test_letter_validity_unchanged_on_raw_draws(sizes):
    env = LetterEnv(*sizes)
    keys = jax.random.split(jax.random.key(0), 512)
    layouts, valid = jax.jit(jax.vmap(env._draw_layout))(keys)
    expected = jax.jit(jax.vmap(boolean_validity))(layouts)
    np.testing.assert_array_equal(np.asarray(valid), np.asarray(expected))
    assert 0 < int(expected.sum()) < 512  # both answers occur
    np.testing.assert_array_equal(
        np.asarray(jax.jit(jax.vmap(letter_layout_valid))(layouts)), np.asarray(expected)
    )
