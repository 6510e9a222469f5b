"""A minimal letter grid obeying the env contract the shield pre-training loop relies on.

Used by the shield tests (tiny, fast) and as a readable statement of that contract::

    obs, state = env.reset(key, params)
    obs, state, reward, terminated, truncated, info = env.step(key, state, action, params)
    info["letter"]  # int32[], letter entered this step, -1 if none
    env.num_actions, env.num_letters, env.observation_shape(params)

Layout: ``size x size`` open grid (no inner walls), ``num_letters`` letters on distinct random
cells, the agent on a random empty cell. Observation: egocentric ``(2*size-1, 2*size-1,
num_letters + 1)`` bool image centred on the agent, one channel per letter plus one for "outside
the grid". The env never terminates or truncates by itself; the training loop owns the time limit.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

ACTION_DELTAS = jnp.array([[-1, 0], [1, 0], [0, -1], [0, 1]], jnp.int32)  # up, down, left, right


class ToyParams(struct.PyTreeNode):
    """Static layout parameters.

    Attributes:
        size: grid side (static: sets shapes).
        num_letters: number of distinct letters placed (static: sets shapes).
    """

    # WARN: pytree_node=False, so you CAN NOT vmap on them (they fix array shapes).
    size: int = struct.field(pytree_node=False, default=5)
    num_letters: int = struct.field(pytree_node=False, default=4)


class ToyState(struct.PyTreeNode):
    """Per-episode state.

    Attributes:
        letter_grid: int8[size, size], letter index per cell or -1.
        position: int32[2], agent (row, col).
    """

    letter_grid: jax.Array
    position: jax.Array


class ToyLetterEnv:
    """Stateless env object (all data lives in params/state)."""

    num_actions = 4

    def __init__(self, params: ToyParams):
        self.num_letters = params.num_letters

    def observation_shape(self, params: ToyParams) -> tuple[int, int, int]:
        """``(2*size-1, 2*size-1, num_letters+1)``."""
        side = 2 * params.size - 1
        return (side, side, params.num_letters + 1)

    def _obs(self, state: ToyState, params: ToyParams) -> jax.Array:
        size, side = params.size, 2 * params.size - 1
        rows = jnp.arange(side) - (size - 1) + state.position[0]
        cols = jnp.arange(side) - (size - 1) + state.position[1]
        inside = (rows[:, None] >= 0) & (rows[:, None] < size)
        inside = inside & (cols[None] >= 0) & (cols[None] < size)
        cell = state.letter_grid[jnp.clip(rows, 0, size - 1)][:, jnp.clip(cols, 0, size - 1)]
        cell = jnp.where(inside, cell, -1)
        letters = cell[..., None] == jnp.arange(params.num_letters)[None, None]
        return jnp.concatenate([letters, ~inside[..., None]], axis=-1)

    def reset(self, key: jax.Array, params: ToyParams):
        """Random layout; returns ``(obs, state)``."""
        cells = jax.random.permutation(key, params.size * params.size)
        grid = jnp.full((params.size * params.size,), -1, jnp.int8)
        letters = jnp.arange(params.num_letters, dtype=jnp.int8)
        grid = grid.at[cells[: params.num_letters]].set(letters)
        start = cells[params.num_letters]
        position = jnp.stack([start // params.size, start % params.size]).astype(jnp.int32)
        state = ToyState(letter_grid=grid.reshape(params.size, params.size), position=position)
        return self._obs(state, params), state

    def step(self, key: jax.Array, state: ToyState, action: jax.Array, params: ToyParams):
        """Moves; returns ``(obs, state, reward, terminated, truncated, info)``."""
        del key
        target = jnp.clip(state.position + ACTION_DELTAS[action], 0, params.size - 1)
        moved = jnp.any(target != state.position)
        cell = state.letter_grid[target[0], target[1]].astype(jnp.int32)
        letter = jnp.where(moved, cell, -1).astype(jnp.int32)
        state = state.replace(position=target)
        info = {"letter": letter}
        return (
            self._obs(state, params),
            state,
            jnp.zeros((), jnp.float32),
            jnp.zeros((), bool),
            jnp.zeros((), bool),
            info,
        )


def make_toy(size: int = 5, num_letters: int = 4) -> tuple[ToyLetterEnv, ToyParams]:
    """The toy env and its params."""
    params = ToyParams(size=size, num_letters=num_letters)
    return ToyLetterEnv(params), params
