"""The Maze diagnosis script's breadth-first search of a task's optimal number of moves, checked
against the env itself by exhaustive search over action sequences on a hand-built layout."""

from __future__ import annotations

import itertools

import experiment_scripts
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from test_envs_maze import ENV, PARAMS, toy_grid, toy_state

from tljax.envs.maze import FIRST_LETTER


@pytest.fixture(scope="module")
def key_split():
    return experiment_scripts.load("maze_key_split")


def shortest_by_env(state, letter: int, max_moves: int) -> int:
    """Fewest moves after which the env reports entering ``letter`` (every action sequence)."""
    for moves in range(1, max_moves + 1):
        seqs = jnp.asarray(list(itertools.product(range(4), repeat=moves)), jnp.int32)

        def run(actions):
            def body(s, a):
                _, s, _, _, _, info = ENV.step(jax.random.key(0), s, a, PARAMS)
                return s, info["letter"] == letter

            return jax.lax.scan(body, state, actions)[1].any()

        if bool(jax.jit(jax.vmap(run))(seqs).any()):
            return moves
    return -1


def test_optimal_steps_matches_the_env(key_split):
    grid, start = toy_grid(), np.array([2, 2])
    num_letters = int(ENV.num_letters)
    # Letter f (5) is behind door 0; its key is one move away: 1 + 4 + 3 moves.
    assert key_split.optimal_steps(grid, start, np.array([5, -1]), num_letters) == 8
    assert key_split.optimal_steps(grid, start, np.array([0, -1]), num_letters) == 2
    assert key_split.optimal_steps(grid, start, np.array([5, 0]), num_letters) == 2  # either path
    assert key_split.optimal_steps(grid, start, np.array([3, -1]), num_letters) == -1  # absent
    state = toy_state((2, 2))
    assert shortest_by_env(state, 0, 3) == 2
    assert shortest_by_env(state, 5, 8) == 8  # no sequence of 1..7 moves does it
    # Without key 0, f is reached the long way: through the open corridors to room BR, key 1,
    # door 1 (3 + 5 + 4 + 4 + 2 moves); with neither key, not at all.
    no_key = grid.copy()
    no_key[1, 2] = 0
    assert key_split.optimal_steps(no_key, start, np.array([5, -1]), num_letters) == 18
    no_key[8, 8] = 0
    assert key_split.optimal_steps(no_key, start, np.array([5, -1]), num_letters) == -1
    assert grid[3, 7] == FIRST_LETTER + 5
