"""Exact answers about Maze layouts, for diagnosing a policy: the Maze dynamics as a
breadth-first search over (position, held keys, opened doors, path pointers), giving the fewest
moves that satisfy a task (:func:`steps_to_satisfy`, :func:`optimal_steps`, host side), how far
a shield's start values are from the truth (:func:`start_value_errors`), whether a task's next
letters all lie behind locked doors (:func:`next_letter_behind_door`, jittable), the letters a
walk entered (:func:`entered_letters`) and whether it ended in a loop (:func:`cycle_period`).
Used by the Maze diagnostics in ``experiments/diagnostics/`` (``maze_key_split.py``,
``maze_level_failures.py``)."""

from __future__ import annotations

import collections

import jax
import jax.numpy as jnp
import numpy as np

from tljax.envs import maze
from tljax.envs.grid import flood_fill
from tljax.envs.types import MOVES
from tljax.logic.encoding import TaskState, valid_mask


def next_letter_behind_door(final: maze.MazeState, task: TaskState, num_letters: int) -> jax.Array:
    """bool[]: no unfinished path's next letter is reachable from the agent's last cell without
    passing a door whose key it does not hold."""
    grid = maze.absolute_grid(final).astype(jnp.int32)
    first_door = maze.door_code(num_letters, 0)
    door = (grid >= first_door) & (grid < first_door + maze.NUM_DOORS)
    held = final.held_keys[jnp.clip(grid - first_door, 0, maze.NUM_DOORS - 1)]
    start = jnp.zeros(grid.shape, bool).at[final.position[0], final.position[1]].set(True)
    reached = flood_fill(start, (grid != maze.WALL) & (~door | held))
    depth = task.paths.shape[-1]
    pointers = task.pointers.astype(jnp.int32)
    nxt = jnp.take_along_axis(task.paths.astype(jnp.int32),
                              jnp.minimum(pointers, depth - 1)[:, None], axis=1)[:, 0]  # fmt: skip
    unfinished = valid_mask(task) & (pointers < (task.paths >= 0).sum(-1))
    present = jnp.stack([jnp.any(reached & (grid == maze.FIRST_LETTER + i))
                         for i in range(num_letters)])  # fmt: skip
    return ~jnp.any(unfinished & present[jnp.maximum(nxt, 0)])


def move(grid: np.ndarray, node: tuple, offset: tuple[int, int], paths: list[tuple[int, ...]],
         num_letters: int) -> tuple | None:  # fmt: skip
    """The Maze dynamics on a search node ``(row, col, held keys, opened doors, pointers)`` (bit
    sets; one pointer per path): the node after one move, None where it leaves the agent in place
    (a wall, a locked door without its key). A key is picked up, a door opened, and a letter
    advances each path expecting it, on entering the cell."""
    r, c, held, opened, pointers = node
    h, w = grid.shape
    nr, nc = (r + offset[0]) % h, (c + offset[1]) % w
    code = int(grid[nr, nc])
    first_key, first_door = maze.key_code(num_letters, 0), maze.door_code(num_letters, 0)
    if code == maze.WALL:
        return None
    if first_door <= code < first_door + maze.NUM_DOORS:
        bit = 1 << (code - first_door)
        if not (opened | held) & bit:
            return None
        opened |= bit
    elif first_key <= code < first_key + maze.NUM_DOORS:
        held |= 1 << (code - first_key)
    elif maze.FIRST_LETTER <= code < maze.FIRST_LETTER + num_letters:
        letter = code - maze.FIRST_LETTER
        pointers = tuple(i + (i < len(path) and path[i] == letter)
                         for i, path in zip(pointers, paths, strict=True))  # fmt: skip
    return nr, nc, held, opened, pointers


def steps_to_satisfy(grid: np.ndarray, node: tuple, paths: list[tuple[int, ...]],
                     num_letters: int) -> int:  # fmt: skip
    """Fewest moves from a search node (see :func:`move`) until some path is matched to its end
    (0: already; -1: never), by breadth-first search over the nodes."""
    def finished(n):
        return any(i == len(path) for i, path in zip(n[4], paths, strict=True))

    if finished(node):
        return 0
    seen, queue = {node}, collections.deque([(node, 0)])
    while queue:
        current, d = queue.popleft()
        for offset in MOVES:
            nxt = move(grid, current, offset, paths, num_letters)
            if nxt is None or nxt in seen:
                continue
            if finished(nxt):
                return d + 1
            seen.add(nxt)
            queue.append((nxt, d + 1))
    return -1


def optimal_steps(
    grid: np.ndarray, start: np.ndarray, letters: np.ndarray, num_letters: int
) -> int:
    """Fewest moves from ``start`` [2] to entering a cell of one of ``letters`` [K] (entries < 0
    ignored; -1: none reachable): :func:`steps_to_satisfy` over one-letter paths."""
    paths = [(int(i),) for i in letters if i >= 0]
    node = (int(start[0]), int(start[1]), 0, 0, (0,) * len(paths))
    return steps_to_satisfy(grid, node, paths, num_letters)


def start_value_errors(
    q: np.ndarray, grid: np.ndarray, start: np.ndarray, paths: list, gamma: float, num_letters: int
) -> tuple[int, bool, float] | None:
    """At an episode's start: ``(d*, the greedy move is optimal, log max_a Q - log gamma^(d* -
    1))`` with ``d*`` the fewest moves to satisfy the task and ``q`` [A] the shield's task values;
    the true value of a move is gamma^(moves left after it). None: unsolvable."""
    node = (int(start[0]), int(start[1]), 0, 0, (0,) * len(paths))
    left = np.full(len(MOVES), -1)
    for a, offset in enumerate(MOVES):
        nxt = move(grid, node, offset, paths, num_letters)
        if nxt is not None:
            left[a] = steps_to_satisfy(grid, nxt, paths, num_letters)
    if (left < 0).all():
        return None
    best = left[left >= 0].min()
    greedy = int(np.argmax(np.where(left >= 0, q, -np.inf)))
    return int(best) + 1, bool(left[greedy] == best), float(np.log(q.max()) - best * np.log(gamma))


def entered_letters(grid0: jax.Array, positions: jax.Array, start: jax.Array,
                    num_letters: int) -> jax.Array:  # fmt: skip
    """int32[T]: the letter entered at each step (-1: none), as the env's ``info["letter"]``.

    Letters never leave the map, so the initial absolute grid ``grid0`` [H, W] names them;
    ``positions`` [T, 2] are the agent's cells after each step, ``start`` [2] before the first.
    """
    before = jnp.concatenate([start[None], positions[:-1]])
    moved = jnp.any(positions != before, axis=-1)
    code = grid0[positions[:, 0], positions[:, 1]].astype(jnp.int32)
    is_letter = (code >= maze.FIRST_LETTER) & (code < maze.FIRST_LETTER + num_letters)
    return jnp.where(moved & is_letter, code - maze.FIRST_LETTER, -1)


def cycle_period(positions: np.ndarray, max_period: int = 8) -> int:
    """Smallest p in 1..``max_period`` with ``positions[t] == positions[t - p]`` over all of
    ``positions`` [T, 2] (e.g. the tail of a failed episode); 0: none."""
    for p in range(1, max_period + 1):
        if (positions[p:] == positions[:-p]).all():
            return p
    return 0
