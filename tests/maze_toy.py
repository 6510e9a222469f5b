"""The toy Maze layout (walls, keys, doors, two letters) and a step recorder that the Maze env
tests and the Maze diagnostics tests share."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from tljax.envs import MazeEnv, MazeLayout
from tljax.envs.maze import EMPTY, FIRST_LETTER, WALL, door_code, key_code

ENV = MazeEnv(room_size=4)
PARAMS = ENV.default_params()  # target letter 5 ('f'), terminates on it
STEP = jax.jit(ENV.step)
RESET = jax.jit(ENV.reset)
KEY = jax.random.key(0)
L = ENV.num_letters
KEY0, KEY1 = key_code(L, 0), key_code(L, 1)
DOOR0, DOOR1 = door_code(L, 0), door_code(L, 1)


def toy_grid() -> np.ndarray:
    """11x11: walls; corridor TL-TR at (2,5) locked by door 0; TL-BL open at (5,2);
    TR-BR locked by door 1 at (5,7); BL-BR open at (7,5). Key 0 at (1,2), key 1 at (8,8) (BR, behind
    door 1: unsolvable unless reached via BL-BR). Letter a at (1,1), f at (3,7)."""
    grid = np.zeros((11, 11), np.int8)
    grid[0, :] = grid[-1, :] = grid[:, 0] = grid[:, -1] = WALL
    grid[5, :] = grid[:, 5] = WALL
    grid[2, 5] = DOOR0
    grid[5, 2] = EMPTY
    grid[5, 7] = DOOR1
    grid[7, 5] = EMPTY
    grid[1, 2] = KEY0
    grid[8, 8] = KEY1
    grid[1, 1] = FIRST_LETTER + 0
    grid[3, 7] = FIRST_LETTER + 5
    return grid


def toy_state(start=(2, 2)):
    layout = MazeLayout(grid=jnp.asarray(toy_grid()), agent_start=jnp.asarray(start, jnp.int32))
    return ENV.state_from_layout(layout)


def run(state, actions, params=PARAMS):
    events = []
    for action in actions:
        _, state, reward, terminated, truncated, info = STEP(KEY, state, action, params)
        events.append(
            (
                int(info["letter"]),
                float(reward),
                tuple(int(v) for v in np.asarray(state.position)),
                bool(terminated),
                bool(truncated),
            )
        )
    return state, events
