"""Letter world: hand-stepped toy layouts, observation layout, and validity of sampled layouts."""

from __future__ import annotations

from collections import deque

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tljax.envs import DOWN, LEFT, RIGHT, UP, LetterEnv, LetterLayout, letter_layout_valid
from tljax.envs.letter import letters_grid, reward_region_grid

ENV = LetterEnv()
PARAMS = ENV.default_params()
STEP = jax.jit(ENV.step)
RESET = jax.jit(ENV.reset)
KEY = jax.random.key(0)


def toy_layout() -> LetterLayout:
    """Letters a(0) at (0,3) and (6,6), b(1) at (1,3); region rows 4-5, cols 4-5; start (0,0)."""
    letters = np.full((7, 7), -1, np.int8)
    letters[0, 3] = 0
    letters[6, 6] = 0
    letters[1, 3] = 1
    region = np.zeros((7, 7), bool)
    region[4:6, 4:6] = True
    return LetterLayout(
        letters=jnp.asarray(letters),
        reward_region=jnp.asarray(region),
        agent_start=jnp.asarray([0, 0], jnp.int32),
    )


def run(state, actions):
    """Steps ``actions``; returns the final state and per-step (letter, reward, position)."""
    events = []
    for action in actions:
        _, state, reward, terminated, truncated, info = STEP(KEY, state, action, PARAMS)
        events.append((int(info["letter"]), float(reward), tuple(np.asarray(state.position))))
        assert not bool(terminated)
    return state, events


def test_wrap_around_and_letter_events():
    state = ENV.state_from_layout(toy_layout())
    # up from (0,0) wraps to (6,0); left from (6,0) wraps to (6,6) where 'a' is.
    state, events = run(state, [UP, LEFT])
    assert events[0] == (-1, 0.0, (6, 0))
    assert events[1] == (0, 0.0, (6, 6))
    # right from (6,6) wraps to (6,0): no letter; down wraps to (0,0).
    state, events = run(state, [RIGHT, DOWN])
    assert events == [(-1, 0.0, (6, 0)), (-1, 0.0, (0, 0))]


def test_letter_event_only_on_entering_and_on_each_entry():
    state = ENV.state_from_layout(toy_layout())
    # (0,0) -> (0,1) -> (0,2) -> (0,3)='a' -> (1,3)='b' -> (0,3)='a' again -> (0,4)
    state, events = run(state, [RIGHT, RIGHT, RIGHT, DOWN, UP, RIGHT])
    assert [e[0] for e in events] == [-1, -1, 0, 1, 0, -1]


def test_reward_region_pays_once():
    state = ENV.state_from_layout(toy_layout())
    # to (3,4) then into the region (4,4), move inside, leave, re-enter.
    moves = [DOWN, DOWN, DOWN, RIGHT, RIGHT, RIGHT, RIGHT, DOWN, RIGHT, UP, DOWN]
    state, events = run(state, moves)
    rewards = [e[1] for e in events]
    positions = [e[2] for e in events]
    assert positions[7] == (4, 4)
    assert rewards == [0.0] * 7 + [1.0, 0.0, 0.0, 0.0]
    assert bool(state.reward_collected)


def test_truncation_at_time_limit():
    params = PARAMS.replace(max_steps=jnp.int32(3))
    state = ENV.state_from_layout(toy_layout())
    flags = []
    for _ in range(3):
        _, state, _, terminated, truncated, _ = STEP(KEY, state, RIGHT, params)
        flags.append((bool(terminated), bool(truncated)))
    assert flags == [(False, False), (False, False), (False, True)]


def reference_obs(letters: np.ndarray, region: np.ndarray, collected: bool, pos) -> np.ndarray:
    """Numpy egocentric observation from the absolute map (the documented channel order)."""
    h, w = letters.shape
    obs = np.zeros((h, w, ENV.num_letters + 2), np.uint8)
    for i in range(h):
        for j in range(w):
            r, c = (pos[0] + i - h // 2) % h, (pos[1] + j - w // 2) % w
            if letters[r, c] >= 0:
                obs[i, j, letters[r, c]] = 1
            if region[r, c] and not collected:
                obs[i, j, ENV.num_letters] = 1
    obs[h // 2, w // 2, ENV.num_letters + 1] = 1
    return obs


def test_observation_matches_numpy_reference_along_an_episode():
    layout = toy_layout()
    letters, region = np.asarray(layout.letters), np.asarray(layout.reward_region)
    obs, state = RESET(KEY, PARAMS)  # a sampled layout first: shape and centre
    assert obs.shape == ENV.observation_shape(PARAMS) == (7, 7, 10)
    assert obs.dtype == jnp.uint8
    assert obs[3, 3, 9] == 1 and int(obs[..., 9].sum()) == 1
    state = ENV.state_from_layout(layout)
    pos = np.array([0, 0])
    actions = np.asarray(jax.random.randint(jax.random.key(1), (40,), 0, 4))
    collected = False
    offsets = np.array([(-1, 0), (1, 0), (0, -1), (0, 1)])
    for action in actions:
        obs, state, *_ = STEP(KEY, state, int(action), PARAMS)
        pos = (pos + offsets[action]) % 7
        collected = collected or bool(region[pos[0], pos[1]])
        np.testing.assert_array_equal(np.asarray(state.position), pos)
        expected = reference_obs(letters, region, collected, pos)
        np.testing.assert_array_equal(np.asarray(obs), expected)
        np.testing.assert_array_equal(np.asarray(letters_grid(state, 8)), letters)
        np.testing.assert_array_equal(np.asarray(reward_region_grid(state, 8)), region)


def python_layout_ok(letters: np.ndarray, region: np.ndarray, start) -> bool:
    """Independent BFS: each letter cell / region cell reachable through letter-free cells."""
    h, w = letters.shape
    start = tuple(int(v) for v in start)
    if letters[start] >= 0 or region[start]:
        return False
    seen = {start}
    queue = deque([start])
    touched = set()
    while queue:
        r, c = queue.popleft()
        for dr, dc in ((-1, 0), (1, 0), (0, -1), (0, 1)):
            cell = ((r + dr) % h, (c + dc) % w)
            touched.add(cell)
            if letters[cell] < 0 and cell not in seen:
                seen.add(cell)
                queue.append(cell)
    cells_ok = all((cell in touched) for cell in zip(*np.nonzero(letters >= 0), strict=True))
    region_ok = all((cell in seen) for cell in zip(*np.nonzero(region), strict=True))
    return cells_ok and region_ok


def test_sampled_layouts_valid_over_1000_keys():
    keys = jax.random.split(jax.random.key(7), 1000)
    layouts = jax.jit(jax.vmap(ENV.sample_layout))(keys)
    letters = np.asarray(layouts.letters)
    region = np.asarray(layouts.reward_region)
    starts = np.asarray(layouts.agent_start)
    assert np.all(np.asarray(jax.jit(jax.vmap(letter_layout_valid))(layouts)))
    for i in range(1000):
        counts = np.bincount(letters[i][letters[i] >= 0], minlength=8)
        assert (letters[i] >= 0).sum() == 16 and np.all(counts == 2)
        assert region[i].sum() == 4 and not np.any(region[i] & (letters[i] >= 0))
        assert python_layout_ok(letters[i], region[i], starts[i]), i
    # Layouts differ across keys (nothing fixed): nearly all distinct.
    assert len({letters[i].tobytes() for i in range(1000)}) > 990


def test_validity_check_rejects_an_enclosed_letter():
    layout = toy_layout()
    enclosed = np.full((7, 7), -1, np.int8)
    enclosed[3, 3] = 0
    for r, c in ((2, 3), (4, 3), (3, 2), (3, 4)):
        enclosed[r, c] = 1
    # 'a' at (3,3) is walled in by four 'b's: its neighbours are reachable, it is not.
    bad = layout.replace(letters=jnp.asarray(enclosed))
    assert bool(letter_layout_valid(layout))
    assert not bool(letter_layout_valid(bad))
    assert not python_layout_ok(enclosed, np.asarray(layout.reward_region), (0, 0))
    # A start on a letter or in the region is invalid too.
    assert not bool(letter_layout_valid(layout.replace(agent_start=jnp.asarray([0, 3]))))
    assert not bool(letter_layout_valid(layout.replace(agent_start=jnp.asarray([4, 4]))))


def test_determinism_for_a_key():
    obs_a, state_a = RESET(jax.random.key(3), PARAMS)
    obs_b, state_b = RESET(jax.random.key(3), PARAMS)
    obs_c, _ = RESET(jax.random.key(4), PARAMS)
    np.testing.assert_array_equal(np.asarray(obs_a), np.asarray(obs_b))
    np.testing.assert_array_equal(np.asarray(state_a.cells), np.asarray(state_b.cells))
    assert not np.array_equal(np.asarray(obs_a), np.asarray(obs_c))


def test_bad_input_raises():
    with pytest.raises(ValueError, match="num_letter_cells"):
        LetterEnv(num_letter_cells=4, num_letters=8)
    with pytest.raises(ValueError, match="reward_shape"):
        LetterEnv(reward_shape=(8, 1))
    state = ENV.state_from_layout(toy_layout())
    with pytest.raises(ValueError, match="action"):
        ENV.step(KEY, state, 4, PARAMS)
    with pytest.raises(ValueError, match="pool size"):
        ENV.make_layout_pool(KEY, PARAMS, 0)
