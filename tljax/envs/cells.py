"""The Maze world's cell codes, shared by the env (``maze.py``) and its pictures
(``rendering.py``): ``EMPTY``, ``WALL``, then the letters, the keys and the locked doors."""

from __future__ import annotations

import jax

EMPTY = 0
WALL = 1
FIRST_LETTER = 2  # code of letter i is FIRST_LETTER + i
NUM_DOORS = 2


def key_code(num_letters: int, k: int | jax.Array) -> int | jax.Array:
    """Cell code of key ``k``."""
    return FIRST_LETTER + num_letters + k


def door_code(num_letters: int, k: int | jax.Array) -> int | jax.Array:
    """Cell code of (locked) door ``k``."""
    return FIRST_LETTER + num_letters + NUM_DOORS + k
