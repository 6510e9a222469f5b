"""The Maze diagnoses' pieces (``tljax.envs.maze_search``): the breadth-first search of a
task's optimal number of moves, checked against the env itself by exhaustive search over action
sequences on a hand-built layout; the letters rebuilt from positions, the behind-a-door test, the
cycle period; and the run-log summary of ``experiments/diagnostics/maze_probes.py``."""

from __future__ import annotations

import csv
import json
import pathlib
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from maze_toy import ENV, PARAMS, run, toy_grid, toy_state

from tljax.envs import maze_search
from tljax.envs.maze import FIRST_LETTER, absolute_grid
from tljax.logic.encoding import TaskState

EXPERIMENTS = pathlib.Path(__file__).resolve().parents[1] / "experiments"


FRONTIER = 256  # lanes of the env's breadth-first search (one compile for every depth)


@jax.jit
def _step_every_action(states):
    """States [FRONTIER] -> the states after each of the 4 actions and whether each entered a
    letter: ([FRONTIER * 4], int32[FRONTIER * 4] the letter entered or -1)."""

    def step(s, a):
        _, s, _, _, _, info = ENV.step(jax.random.key(0), s, a, PARAMS)
        return s, info["letter"]

    nxt, letter = jax.vmap(lambda s: jax.vmap(step, (None, 0))(s, jnp.arange(4)))(states)
    return jax.tree.map(lambda x: x.reshape(-1, *x.shape[2:]), nxt), letter.reshape(-1)


def _take(states, index: np.ndarray):
    """The states at ``index`` of a batch of states (numpy leaves)."""
    return jax.tree.map(lambda x: x[index], states)


def shortest_by_env(state, letter: int, max_moves: int) -> int:
    """Fewest moves after which the env reports entering ``letter`` (-1: no sequence of up to
    ``max_moves`` moves does): every action sequence, stepped by the env itself, breadth first;
    sequences that reach the same env state are kept once (the env is deterministic, so their
    futures are the same)."""
    frontier = jax.tree.map(lambda x: np.asarray(x)[None], state)
    for moves in range(1, max_moves + 1):
        n = len(frontier.time)
        assert n <= FRONTIER
        # Padded with copies of state 0, stepped and then dropped.
        padded = _take(frontier, np.concatenate([np.arange(n), np.zeros(FRONTIER - n, int)]))
        nxt, entered = jax.tree.map(np.asarray, _step_every_action(padded))
        if (entered[: 4 * n] == letter).any():
            return moves
        rows = np.concatenate(
            [x[: 4 * n].reshape(4 * n, -1).astype(np.int32) for x in jax.tree.leaves(nxt)], 1
        )
        frontier = _take(nxt, np.sort(np.unique(rows, axis=0, return_index=True)[1]))
    return -1


def test_optimal_steps_matches_the_env():
    grid, start = toy_grid(), np.array([2, 2])
    num_letters = int(ENV.num_letters)
    # Letter f (5) is behind door 0; its key is one move away: 1 + 4 + 3 moves.
    assert maze_search.optimal_steps(grid, start, np.array([5, -1]), num_letters) == 8
    assert maze_search.optimal_steps(grid, start, np.array([0, -1]), num_letters) == 2
    assert maze_search.optimal_steps(grid, start, np.array([5, 0]), num_letters) == 2  # either path
    assert maze_search.optimal_steps(grid, start, np.array([3, -1]), num_letters) == -1  # absent
    state = toy_state((2, 2))
    assert shortest_by_env(state, 0, 3) == 2
    assert shortest_by_env(state, 5, 8) == 8  # no sequence of 1..7 moves does it
    # Without key 0, f is reached the long way: through the open corridors to room BR, key 1,
    # door 1 (3 + 5 + 4 + 4 + 2 moves); with neither key, not at all.
    no_key = grid.copy()
    no_key[1, 2] = 0
    assert maze_search.optimal_steps(no_key, start, np.array([5, -1]), num_letters) == 18
    no_key[8, 8] = 0
    assert maze_search.optimal_steps(no_key, start, np.array([5, -1]), num_letters) == -1
    assert grid[3, 7] == FIRST_LETTER + 5


def test_entered_letters_rebuilt_from_positions_match_the_env():
    """The letters rebuilt from the positions of a random walk are the env's ``info["letter"]``."""
    params = PARAMS.replace(target_letter=jnp.int32(-1))  # never terminates
    keys = jax.random.split(jax.random.key(3), 4)

    def walk(key):
        key_reset, key_act = jax.random.split(key)
        _, state = ENV.reset(key_reset, params)

        def body(s, k):
            _, s, _, _, _, info = ENV.step(k, s, jax.random.randint(k, (), 0, 4), params)
            return s, (s.position, info["letter"])

        _, (positions, letters) = jax.lax.scan(body, state, jax.random.split(key_act, 300))
        rebuilt = maze_search.entered_letters(
            absolute_grid(state), positions, state.position, int(ENV.num_letters)
        )
        return letters, rebuilt

    letters, rebuilt = jax.jit(jax.vmap(walk))(keys)
    assert (np.asarray(letters) >= 0).sum() > 10  # the walks do enter letters
    np.testing.assert_array_equal(np.asarray(rebuilt), np.asarray(letters))


def test_next_letter_behind_door_on_the_hand_built_layout():
    num_letters = int(ENV.num_letters)

    def behind(rows, pointers=(0, 0), held=(False, False)):
        paths = np.full((2, 3), -1, np.int8)
        for i, row in enumerate(rows):
            paths[i, : len(row)] = row
        task = TaskState(paths=jnp.asarray(paths), pointers=jnp.asarray(pointers, jnp.int8))
        state = toy_state((2, 2)).replace(held_keys=jnp.asarray(held))
        return bool(maze_search.next_letter_behind_door(state, task, num_letters))

    assert behind([[5]])  # f is behind door 0 (and door 1, whose key is behind it)
    assert not behind([[0]])  # a is in the agent's room
    assert not behind([[5]], held=(True, False))  # key 0 held: door 0 passable
    assert not behind([[5], [0]])  # either path will do
    assert behind([[5], [0]], pointers=(0, 1))  # a's path is finished: only f is next
    assert not behind([[0, 5]], pointers=(0, 0)) and behind([[0, 5]], pointers=(1, 0))


def test_cycle_period():
    still = np.zeros((16, 2), int)
    two = np.array([[1, 1], [1, 2]] * 8)
    three = np.array([[1, 1], [1, 2], [2, 2]] * 6)[:16]
    line = np.stack([np.arange(16), np.zeros(16, int)], -1)
    assert [maze_search.cycle_period(p) for p in (still, two, three, line)] == [1, 2, 3, 0]


def test_steps_to_satisfy_follows_the_env_on_the_hand_built_layout():
    grid, num_letters = toy_grid(), int(ENV.num_letters)
    for start in ((2, 2), (1, 3), (3, 3), (7, 7), (8, 2)):
        node = (*start, 0, 0, (0,))
        for letter in (0, 5):
            assert maze_search.steps_to_satisfy(grid, node, [(letter,)], num_letters) == (
                maze_search.optimal_steps(grid, np.array(start), np.array([letter]), num_letters)
            )  # the single-letter search, checked against the env by exhaustive search above
    # a then f: a, key 0 and door 0 on the way, 10 moves; the env agrees on one such sequence.
    node = (2, 2, 0, 0, (0,))
    assert maze_search.steps_to_satisfy(grid, node, [(0, 5)], num_letters) == 10
    _, events = run(toy_state((2, 2)), [0, 2, 3, 3, 3, 1, 3, 3, 3, 1])
    assert [e[0] for e in events].index(0) == 1 and events[-1][0] == 5 and events[-1][3]
    assert maze_search.steps_to_satisfy(grid, (1, 1, 1, 0, (1,)), [(0, 5)], num_letters) == 8
    assert maze_search.steps_to_satisfy(grid, (3, 7, 1, 1, (2,)), [(0, 5)], num_letters) == 0
    assert maze_search.steps_to_satisfy(grid, node, [(3,)], num_letters) == -1  # no letter d
    # Up and left are optimal first moves (10 moves in all), right is not (12).
    gamma = 0.95
    q = np.array([gamma**9, 0.0, 0.5 * gamma**9, 0.1])
    got = maze_search.start_value_errors(q, grid, np.array([2, 2]), [(0, 5)], gamma, num_letters)
    assert got[:2] == (10, True) and abs(got[2]) < 1e-9
    q = np.array([gamma**9, 0.0, gamma**9, gamma**8])
    got = maze_search.start_value_errors(q, grid, np.array([2, 2]), [(0, 5)], gamma, num_letters)
    assert got[:2] == (10, False) and np.isclose(got[2], np.log(gamma**-1))
    assert maze_search.steps_to_satisfy(grid, (2, 3, 0, 0, (0,)), [(0, 5)], num_letters) == 11


def test_probe_summary_bins_by_env_steps_with_an_offset(tmp_path):
    """``experiments/diagnostics/maze_probes.py``, run as a user runs it: mean in-loop success per
    (bin, level), the env steps at which each level was passed, a warm-started run's count
    shifted by its offset, rows before ``--from-steps`` left out."""
    rows = [  # env_steps, level, eval_success, eval_level
        (100, 1, 0.5, 1), (200, 1, -1.0, -1), (250, 1, 0.7, 1), (300, 2, 0.9, 1),
        (400, 2, 0.2, 2), (600, 2, 0.4, 2),
    ]  # fmt: skip
    path = tmp_path / "log.csv"
    with open(path, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=["env_steps", "level", "eval_success", "eval_level"])
        writer.writeheader()
        for steps, level, success, eval_level in rows:
            writer.writerow({"env_steps": steps, "level": level, "eval_success": success,
                             "eval_level": eval_level})  # fmt: skip

    def probes(*args):
        done = subprocess.run(
            [sys.executable, str(EXPERIMENTS / "diagnostics" / "maze_probes.py"), *args],
            capture_output=True, text=True, check=True,
        )
        lines = [json.loads(line) for line in done.stdout.splitlines()]
        means = {(d["env_steps_from"], d["level"]): d["mean_eval_success"]
                 for d in lines if "level" in d}  # fmt: skip
        (passed,) = [d["passed_level_at_env_steps"] for d in lines if "level" not in d]
        return means, passed

    means, passed = probes(f"run={path}", "--bin", "250")
    assert means == pytest.approx({(0, 1): 0.5, (250, 1): 0.8, (250, 2): 0.2, (500, 2): 0.4})
    assert passed == {"1": 300}
    means, passed = probes(f"run={path}", "--bin", "250", "--offset", "run=1000",
                           "--from-steps", "1300")  # fmt: skip
    assert means == pytest.approx({(1250, 1): 0.9, (1250, 2): 0.2, (1500, 2): 0.4})
    assert passed == {}
