"""Pictures of a finished episode for a person to judge: its path drawn in ASCII on the map,
and its frames from the env's own RGB renderer (as an animated GIF for the labelling page)."""

from __future__ import annotations

import functools
from collections.abc import Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from tljax.envs.types import Environment

PATH, START, END = "*", "S", "E"
_EMPTY_CHARS = ".~,@"  # empty cell, reward region (fresh, collected), the agent at the start


@functools.partial(jax.jit, static_argnums=0)
def _step(env: Environment, state: Any, action: jax.Array, params: Any) -> tuple[Any, jax.Array]:
    """One replayed step: the next state and the letter entered (-1 for none).

    ``env`` is static (hashed by identity), so every picture of one env reuses one compile,
    whatever the episode's length.
    """
    # The Letter and Maze dynamics are deterministic: the key is never read.
    state, _, _, _, info = env.step_state(jax.random.key(0), state, action, params)
    return state, info["letter"]


def _replay_states(
    env: Environment, env_params: Any, start_state: Any, actions: Sequence[int]
) -> tuple[list[Any], list[int]]:
    """The state after each action and the letter entered by each (-1 for none)."""
    state, states, letters = start_state, [], []
    for action in actions:
        state, letter = _step(env, state, jnp.int32(action), env_params)
        states.append(state)
        letters.append(int(letter))
    return states, letters


def _replay(
    env: Environment, env_params: Any, start_state: Any, actions: Sequence[int]
) -> tuple[list[tuple[int, int]], list[int]]:
    """The agent's absolute ``(row, col)`` after each action and the letters entered (>= 0)."""
    states, letters = _replay_states(env, env_params, start_state, actions)
    positions = [tuple(int(v) for v in np.asarray(state.position)) for state in states]
    return positions, [letter for letter in letters if letter >= 0]


@functools.partial(jax.jit, static_argnums=0)
def _render_all(env: Environment, states: Any, params: Any) -> jax.Array:
    return jax.vmap(env.render, in_axes=(0, None))(states, params)


def episode_frames(
    env: Environment, env_params: Any, start_state: Any, actions: Sequence[int]
) -> list[np.ndarray]:
    """The episode's frames from ``env.render``: the start state, then one per action.

    Args:
        env: a Letter or Maze env.
        env_params: the env's params.
        start_state: the episode's initial state, unbatched.
        actions: the episode's actions, in order.

    Returns:
        ``len(actions) + 1`` uint8[H, W, 3] images.
    """
    states, _ = _replay_states(env, env_params, start_state, actions)
    stacked = jax.tree.map(lambda *xs: jnp.stack(xs), start_state, *states)
    return list(np.asarray(_render_all(env, stacked, env_params)))


def ascii_episode(
    env: Environment, env_params: Any, start_state: Any, actions: Sequence[int]
) -> str:
    """The start map with the episode's path drawn on it, and a summary line below.

    The map is ``env.render_ascii(start_state, env_params)`` without its status line. Empty
    cells the agent visited (``.``, ``~``, ``,``) become ``*``, the start cell ``S``, the final
    cell ``E`` (``S`` when the agent ended where it started). Letter, wall, key and door
    characters are kept, so an episode ending on a letter shows the letter, not ``E``. Below
    the map: ``path: N steps, letters entered: a b c``.

    Args:
        env: a Letter or Maze env (its state has ``position``, int32[2] ``(row, col)``).
        env_params: the env's params.
        start_state: the episode's initial state, unbatched.
        actions: the episode's actions, in order, each in ``0..3``.

    Returns:
        The picture, one line per map row, then the summary line.
    """
    map_lines = env.render_ascii(start_state, env_params).split("\n")[:-1]  # last: status
    grid = [list(line) for line in map_lines]
    start = tuple(int(v) for v in np.asarray(start_state.position))
    positions, letters = _replay(env, env_params, start_state, actions)

    def mark(cell: tuple[int, int], char: str) -> None:
        row, col = cell
        if grid[row][col] in _EMPTY_CHARS + PATH:  # so the end may overwrite the path
            grid[row][col] = char

    for cell in positions:
        mark(cell, PATH)
    if positions:
        mark(positions[-1], END)
    grid[start[0]][start[1]] = START  # the '@' of the start map, on an empty cell in both envs
    entered = " ".join(chr(ord("a") + letter) for letter in letters) or "(none)"
    summary = f"path: {len(positions)} steps, letters entered: {entered}"
    return "\n".join(["".join(row) for row in grid] + [summary])
