"""Maze world: hand-built toy layouts (walls, keys, doors, letters) and solvable sampled layouts."""

from __future__ import annotations

from collections import deque

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from maze_toy import (
    DOOR0,
    DOOR1,
    ENV,
    KEY,
    KEY0,
    KEY1,
    PARAMS,
    RESET,
    STEP,
    L,
    run,
    toy_grid,
    toy_state,
)

from tljax.envs import DOWN, LEFT, RIGHT, UP, MazeEnv, MazeLayout, maze_layout_solvable
from tljax.envs.maze import EMPTY, FIRST_LETTER, WALL, absolute_grid


def test_walls_block_without_events():
    state = toy_state(start=(1, 1))  # on letter a, top-left corner of room 0
    state, events = run(state, [UP, LEFT])
    assert [e[2] for e in events] == [(1, 1), (1, 1)]
    assert [e[0] for e in events] == [-1, -1]  # bumping adds no letter event


def test_letter_event_only_on_entering():
    state = toy_state(start=(2, 1))
    state, events = run(state, [UP, UP, RIGHT, LEFT, DOWN, UP])
    # (2,1)->(1,1)=a ; up: wall, stay ; right ->(1,2) key0 ; left -> a ; down ; up -> a
    assert [e[0] for e in events] == [0, -1, -1, 0, -1, 0]
    assert [e[2] for e in events][:3] == [(1, 1), (1, 1), (1, 2)]


def test_locked_door_key_pickup_and_opening():
    state = toy_state(start=(2, 4))
    # The door (2,5) is locked: the move is blocked.
    state, events = run(state, [RIGHT])
    assert events[0][2] == (2, 4)
    assert int(absolute_grid(state)[2, 5]) == DOOR0
    # Fetch key 0 at (1,2): up, left, left.
    state, events = run(state, [UP, LEFT, LEFT])
    assert events[-1][2] == (1, 2)
    assert bool(state.held_keys[0]) and not bool(state.held_keys[1])
    assert int(absolute_grid(state)[1, 2]) == EMPTY  # the key left the map
    # Back and through: the door opens and the agent stands in the doorway.
    state, events = run(state, [RIGHT, RIGHT, DOWN, RIGHT])
    assert events[-1][2] == (2, 5)
    assert int(absolute_grid(state)[2, 5]) == EMPTY
    # Key 0 does not open door 1 at (5,7): go to (4,7) and push down.
    state, events = run(state, [RIGHT, DOWN, DOWN, RIGHT, DOWN])
    assert events[-2][2] == (4, 7) and events[-1][2] == (4, 7)
    assert int(absolute_grid(state)[5, 7]) == DOOR1


def test_target_letter_rewards_and_terminates():
    state = toy_state(start=(3, 8))
    state, events = run(state, [LEFT])
    assert events[0][:2] == (5, 1.0) and events[0][3] and not events[0][4]
    no_stop = PARAMS.replace(terminate_on_target=jnp.bool_(False))
    _, events = run(toy_state(start=(3, 8)), [LEFT], no_stop)
    assert events[0][:2] == (5, 1.0) and not events[0][3]


def test_truncation_is_not_termination():
    params = PARAMS.replace(max_steps=jnp.int32(2))
    _, events = run(toy_state(start=(3, 3)), [UP, DOWN], params)
    assert [(e[3], e[4]) for e in events] == [(False, False), (False, True)]


def reference_obs(grid: np.ndarray, held, pos) -> np.ndarray:
    h, w = grid.shape
    obs = np.zeros((h, w, L + 8), np.uint8)
    for i in range(h):
        for j in range(w):
            code = grid[(pos[0] + i - h // 2) % h, (pos[1] + j - w // 2) % w]
            if code >= WALL:
                obs[i, j, code - WALL] = 1
    obs[:, :, L + 5] = held[0]
    obs[:, :, L + 6] = held[1]
    obs[h // 2, w // 2, L + 7] = 1
    return obs


def test_observation_matches_numpy_reference():
    state = toy_state(start=(2, 4))
    actions = [UP, LEFT, LEFT, RIGHT, RIGHT, DOWN, RIGHT, RIGHT, DOWN, DOWN, LEFT]
    for action in actions:
        obs, state, *_ = STEP(KEY, state, action, PARAMS)
        grid = np.asarray(absolute_grid(state))
        expected = reference_obs(grid, np.asarray(state.held_keys), np.asarray(state.position))
        np.testing.assert_array_equal(np.asarray(obs), expected)
    assert obs.shape == ENV.observation_shape(PARAMS) == (11, 11, 14)


def reference_padded_obs(grid: np.ndarray, held, pos) -> np.ndarray:
    """The 21x21 view: the map on a wall canvas, cut around the agent."""
    h, w = grid.shape
    canvas = np.full((3 * h - 2, 3 * w - 2), WALL, np.int8)
    canvas[h - 1 : 2 * h - 1, w - 1 : 2 * w - 1] = grid
    view = canvas[pos[0] : pos[0] + 2 * h - 1, pos[1] : pos[1] + 2 * w - 1]
    obs = np.zeros((*view.shape, L + 8), np.uint8)
    for code in range(WALL, DOOR1 + 1):
        obs[..., code - WALL] = view == code
    obs[..., L + 5] = held[0]
    obs[..., L + 6] = held[1]
    obs[h - 1, w - 1, L + 7] = 1
    return obs


def test_padded_view_matches_numpy_reference():
    env = MazeEnv(room_size=4, view="padded")
    step = jax.jit(env.step)
    layout = MazeLayout(grid=jnp.asarray(toy_grid()), agent_start=jnp.asarray((2, 4), jnp.int32))
    state = env.state_from_layout(layout)
    obs = env.get_obs(state, PARAMS)
    # Corners of the map: every reachable offset of the 21x21 canvas is used at some position.
    actions = [UP, LEFT, LEFT, RIGHT, RIGHT, DOWN, RIGHT, RIGHT, DOWN, DOWN, LEFT, DOWN, DOWN]
    for action in [None, *actions]:
        if action is not None:
            obs, state, *_ = step(KEY, state, action, PARAMS)
        grid = np.asarray(absolute_grid(state))
        pos = np.asarray(state.position)
        expected = reference_padded_obs(grid, np.asarray(state.held_keys), pos)
        np.testing.assert_array_equal(np.asarray(obs), expected)
    assert obs.shape == env.observation_shape(PARAMS) == (21, 21, 14)
    assert env.name == "Maze-11x11-padded"
    # The same dynamics as the torus view: identical positions and events.
    torus_state = toy_state(start=(2, 4))
    padded_state = env.state_from_layout(layout)
    for action in actions:
        *_, torus_state, r_t, _, _, info_t = STEP(KEY, torus_state, action, PARAMS)
        *_, padded_state, r_p, _, _, info_p = step(KEY, padded_state, action, PARAMS)
        assert int(info_t["letter"]) == int(info_p["letter"]) and float(r_t) == float(r_p)
        np.testing.assert_array_equal(torus_state.position, padded_state.position)


def python_solvable(grid: np.ndarray, start) -> bool:
    """Independent BFS over (cell, held keys): every letter and key reachable."""
    start = (int(start[0]), int(start[1]))
    targets = {tuple(c) for c in np.argwhere((grid >= FIRST_LETTER) & (grid < DOOR0))}
    seen = {(start, (False, False))}
    queue = deque(seen)
    visited_cells = {start}
    while queue:
        (r, c), held = queue.popleft()
        for dr, dc in ((-1, 0), (1, 0), (0, -1), (0, 1)):
            cell = (r + dr, c + dc)
            code = grid[cell]
            if code == WALL or (code >= DOOR0 and not held[code - DOOR0]):
                continue
            new_held = list(held)
            if KEY0 <= code < DOOR0:
                new_held[code - KEY0] = True
            node = (cell, tuple(new_held))
            if node not in seen:
                seen.add(node)
                visited_cells.add(cell)
                queue.append(node)
    return targets <= visited_cells and grid[start] == EMPTY


def test_solvability_check_on_toy_layouts():
    grid = toy_grid()
    ok = MazeLayout(grid=jnp.asarray(grid), agent_start=jnp.asarray([2, 2], jnp.int32))
    assert bool(maze_layout_solvable(ok, L)) and python_solvable(grid, (2, 2))
    # Key 1 moved behind door 1 with the BL-BR corridor walled: unsolvable.
    closed = grid.copy()
    closed[7, 5] = WALL
    closed[8, 8], closed[3, 8] = EMPTY, KEY1  # key 1 in TR, reachable via door 0: still fine
    closed_ok = MazeLayout(grid=jnp.asarray(closed), agent_start=jnp.asarray([2, 2], jnp.int32))
    assert bool(maze_layout_solvable(closed_ok, L)) and python_solvable(closed, (2, 2))
    behind = closed.copy()
    behind[3, 8], behind[8, 8] = EMPTY, KEY1  # key 1 in BR, only behind door 1 itself
    bad = MazeLayout(grid=jnp.asarray(behind), agent_start=jnp.asarray([2, 2], jnp.int32))
    assert not bool(maze_layout_solvable(bad, L))
    assert not python_solvable(behind, (2, 2))


def test_sampled_layouts_solvable_over_1000_keys():
    keys = jax.random.split(jax.random.key(11), 1000)
    layouts = jax.jit(jax.vmap(ENV.sample_layout))(keys)
    grids, starts = np.asarray(layouts.grid), np.asarray(layouts.agent_start)
    solvable = jax.jit(jax.vmap(lambda layout: maze_layout_solvable(layout, L)))(layouts)
    assert np.all(np.asarray(solvable))
    walls = np.asarray(ENV.walls())
    rooms_seen = set()
    for i in range(1000):
        grid = grids[i]
        for letter in range(L):
            assert (grid == FIRST_LETTER + letter).sum() == 1
        for code in (KEY0, KEY1, DOOR0, DOOR1):
            assert (grid == code).sum() == 1
        # Doors sit in the wall cross, and exactly two corridor gaps are open.
        assert walls[grid == DOOR0].all() and walls[grid == DOOR1].all()
        assert (walls & (grid == EMPTY)).sum() == 2
        assert (grid[~walls] == WALL).sum() == 0
        rooms_seen.add((starts[i][0] > 5, starts[i][1] > 5))
        assert python_solvable(grid, starts[i]), i
    assert len(rooms_seen) == 4  # the agent starts in every room
    assert len({grids[i].tobytes() for i in range(1000)}) > 990


def test_determinism_and_bad_input():
    obs_a, _ = RESET(jax.random.key(5), PARAMS)
    obs_b, _ = RESET(jax.random.key(5), PARAMS)
    np.testing.assert_array_equal(np.asarray(obs_a), np.asarray(obs_b))
    with pytest.raises(ValueError, match="room_size"):
        MazeEnv(room_size=1)
    with pytest.raises(ValueError, match="num_letters"):
        MazeEnv(num_letters=3)
    with pytest.raises(ValueError, match="view"):
        MazeEnv(view="fisheye")
    with pytest.raises(ValueError, match="action"):
        ENV.step(KEY, toy_state(), -1, PARAMS)
