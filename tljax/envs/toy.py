"""A minimal letter grid (``Toy-<size>x<size>-<letters>``): tiny and fast, for tests and examples.

Layout: a ``size x size`` open grid (no inner walls, no wrap), ``num_letters`` letters on
distinct random cells, the agent on another random cell. Moving off the grid leaves the agent in
place (no letter event); :meth:`ToyLetterEnv.action_mask` reads those moves off an observation.
Observation ``uint8[2 * size - 1, 2 * size - 1, num_letters + 1]``, egocentric (the agent on the
centre cell): one plane per letter, then one for "outside the grid". The env never terminates
nor truncates by itself (the pre-training loop owns the time limit) and pays no reward.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from tljax.envs.types import MOVES, Environment, move_offsets


class ToyParams(struct.PyTreeNode):
    """Sizes of the toy grid (static: they fix array shapes, so they cannot be vmapped).

    Attributes:
        size: grid side.
        num_letters: distinct letters placed.
    """

    size: int = struct.field(pytree_node=False, default=5)
    num_letters: int = struct.field(pytree_node=False, default=4)


class ToyState(struct.PyTreeNode):
    """Per-episode state.

    Attributes:
        letter_grid: int8[size, size], letter index per cell or -1.
        position: int32[2], the agent's ``(row, col)``.
    """

    letter_grid: jax.Array
    position: jax.Array


class ToyLetterEnv(Environment[ToyParams, ToyState]):
    """The toy letter grid; the object holds only its sizes.

    Args:
        size: grid side (>= 2).
        num_letters: letters placed (1 .. size * size - 1).

    Raises:
        ValueError: naming the size that does not fit.
    """

    def __init__(self, size: int = 5, num_letters: int = 4):
        if size < 2:
            raise ValueError(f"size must be >= 2, got {size}")
        if not 1 <= num_letters < size * size:
            raise ValueError(f"num_letters must be in 1..{size * size - 1}, got {num_letters}")
        self.size = size
        self.num_letters = num_letters
        self.name = f"Toy-{size}x{size}-{num_letters}"

    def default_params(self) -> ToyParams:
        return ToyParams(size=self.size, num_letters=self.num_letters)

    def observation_shape(self, params: ToyParams | None = None) -> tuple[int, int, int]:
        side = 2 * self.size - 1
        return (side, side, self.num_letters + 1)

    def reset_state(self, key: jax.Array, params: ToyParams) -> ToyState:
        cells = jax.random.permutation(key, self.size * self.size)
        grid = jnp.full((self.size * self.size,), -1, jnp.int8)
        grid = grid.at[cells[: self.num_letters]].set(jnp.arange(self.num_letters, dtype=jnp.int8))
        start = cells[self.num_letters]
        position = jnp.stack([start // self.size, start % self.size]).astype(jnp.int32)
        return ToyState(letter_grid=grid.reshape(self.size, self.size), position=position)

    def step_state(self, key, state: ToyState, action, params: ToyParams):
        del key  # the dynamics are deterministic
        target = jnp.clip(state.position + move_offsets()[action], 0, self.size - 1)
        moved = jnp.any(target != state.position)
        cell = state.letter_grid[target[0], target[1]].astype(jnp.int32)
        letter = jnp.where(moved, cell, -1).astype(jnp.int32)
        return (
            state.replace(position=target),
            jnp.zeros((), jnp.float32),
            jnp.zeros((), bool),
            jnp.zeros((), bool),
            {"letter": letter},
        )

    def get_obs(self, state: ToyState, params: ToyParams) -> jax.Array:
        size, side = self.size, 2 * self.size - 1
        rows = jnp.arange(side) - (size - 1) + state.position[0]
        cols = jnp.arange(side) - (size - 1) + state.position[1]
        inside = (rows[:, None] >= 0) & (rows[:, None] < size)
        inside = inside & (cols[None] >= 0) & (cols[None] < size)
        cell = state.letter_grid[jnp.clip(rows, 0, size - 1)][:, jnp.clip(cols, 0, size - 1)]
        cell = jnp.where(inside, cell, -1)
        letters = cell[..., None] == jnp.arange(self.num_letters)[None, None]
        return jnp.concatenate([letters, ~inside[..., None]], axis=-1).astype(jnp.uint8)

    def action_mask(self, obs: jax.Array, params: ToyParams) -> jax.Array:
        """``bool[..., 4]``: the move does not leave the grid (the "outside" plane next to the
        agent's centre cell is 0 there)."""
        del params
        centre = self.size - 1
        outside = jnp.stack(
            [obs[..., centre + dr, centre + dc, self.num_letters] for dr, dc in MOVES], axis=-1
        )
        return outside == 0

