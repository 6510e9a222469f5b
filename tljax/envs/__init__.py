"""Grid worlds of the paper's section 5 as pure JAX functions: Letter and Maze.

>>> env, params = make("Letter-7x7")
>>> obs, state = env.reset(jax.random.key(0), params)
>>> obs, state, reward, terminated, truncated, info = env.step(key, state, action, params)

``info["letter"]`` is the letter entered this step (-1 if none). ``make("Toy-4x4-3")`` gives a
tiny letter grid for tests and examples (:mod:`tljax.envs.toy`). See ``types`` for the
conventions, ``wrappers`` for auto-reset and the task carrier, ``gymnax_adapter`` for gymnax
code, ``rendering`` for pictures and ``python -m tljax.envs.episode_gif`` for episode GIFs.
"""

from tljax.envs.gymnax_adapter import GymnaxAdapter
from tljax.envs.letter import (
    LetterEnv,
    LetterLayout,
    LetterParams,
    LetterState,
    ascii_letter,
    letter_layout_valid,
    render_letter,
)
from tljax.envs.maze import (
    MazeEnv,
    MazeLayout,
    MazeParams,
    MazeState,
    ascii_maze,
    maze_layout_solvable,
    render_maze,
)
from tljax.envs.registry import make, registered_envs
from tljax.envs.toy import ToyLetterEnv, ToyParams, ToyState
from tljax.envs.types import ACTION_NAMES, DOWN, LEFT, NO_LETTER, RIGHT, UP, Environment, Wrapper
from tljax.envs.wrappers import (
    AutoResetWrapper,
    TaskEnvState,
    TaskParams,
    TaskWrapper,
    task_step,
)

__all__ = [
    "ACTION_NAMES",
    "DOWN",
    "LEFT",
    "NO_LETTER",
    "RIGHT",
    "UP",
    "AutoResetWrapper",
    "Environment",
    "GymnaxAdapter",
    "LetterEnv",
    "LetterLayout",
    "LetterParams",
    "LetterState",
    "MazeEnv",
    "ToyLetterEnv",
    "ToyParams",
    "ToyState",
    "MazeLayout",
    "MazeParams",
    "MazeState",
    "TaskEnvState",
    "TaskParams",
    "TaskWrapper",
    "Wrapper",
    "ascii_letter",
    "ascii_maze",
    "letter_layout_valid",
    "make",
    "maze_layout_solvable",
    "registered_envs",
    "render_letter",
    "render_maze",
    "task_step",
]
