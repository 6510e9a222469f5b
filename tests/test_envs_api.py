"""Env API contracts: registry, jit/vmap/scan structure, no retracing, wrappers, gymnax adapter."""

from __future__ import annotations

import functools

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import tljax.envs
from tljax.envs import (
    RIGHT,
    AutoResetWrapper,
    GymnaxAdapter,
    LetterLayout,
    TaskEnvState,
    TaskWrapper,
    make,
)
from tljax.logic import MTA, remaining_suffixes

NAMES = ("Letter-7x7", "Maze-11x11")
KEY = jax.random.key(0)


@functools.cache
def pooled(name: str, size: int = 16, **overrides):
    """(env, params with a layout pool): compiled once per name for the whole module."""
    env, params = make(name, **overrides)
    return env, env.make_layout_pool(jax.random.key(0), params, size)


def test_registry_and_contract_attributes():
    assert set(NAMES) <= set(tljax.envs.registered_envs())
    letter, letter_params = make("Letter-7x7")
    maze, maze_params = make("Maze-11x11", max_steps=50, target_letter=2)
    assert letter.num_actions == maze.num_actions == 4
    assert (letter.num_letters, maze.num_letters) == (8, 6)
    assert letter.observation_shape(letter_params) == (7, 7, 10)
    assert maze.observation_shape(maze_params) == (11, 11, 14)
    assert int(maze_params.max_steps) == 50 and maze_params.max_steps.dtype == jnp.int32
    assert int(maze_params.target_letter) == 2
    with pytest.raises(ValueError, match="unknown env name"):
        make("Letter-9x9")
    with pytest.raises(ValueError, match="no field 'speed'"):
        make("Letter-7x7", speed=3)


@pytest.mark.parametrize("name", NAMES)
def test_structure_and_dtypes_through_jit_vmap_and_scan(name):
    env, params = make(name)
    n, steps = 8, 5
    obs, state = jax.jit(jax.vmap(env.reset, in_axes=(0, None)))(
        jax.random.split(jax.random.key(0), n), params
    )
    chex.assert_shape(obs, (n, *env.observation_shape(params)))
    assert obs.dtype == jnp.uint8

    def body(state, key):
        key_action, key_step = jax.random.split(key)
        actions = jax.random.randint(key_action, (n,), 0, 4)
        obs, state, reward, terminated, truncated, info = jax.vmap(
            env.step, in_axes=(0, 0, 0, None)
        )(jax.random.split(key_step, n), state, actions, params)
        return state, (obs, reward, terminated, truncated, info["letter"])

    final, (obs, reward, terminated, truncated, letter) = jax.jit(
        lambda s, k: jax.lax.scan(body, s, jax.random.split(k, steps))
    )(state, jax.random.key(1))
    chex.assert_trees_all_equal_shapes_and_dtypes(final, state)  # carry keeps its dtypes
    chex.assert_shape(obs, (steps, n, *env.observation_shape(params)))
    assert obs.dtype == jnp.uint8
    assert reward.dtype == jnp.float32 and reward.shape == (steps, n)
    assert terminated.dtype == jnp.bool_ and truncated.dtype == jnp.bool_
    assert letter.dtype == jnp.int32 and letter.shape == (steps, n)
    assert np.all((np.asarray(letter) >= -1) & (np.asarray(letter) < env.num_letters))
    # Under lax.cond too (both branches must agree on structure and dtypes).
    pred = jnp.bool_(True)
    one = jax.tree.map(lambda x: x[0], state)
    chosen = jax.lax.cond(
        pred, lambda s: env.step_state(None, s, RIGHT, params)[0], lambda s: s, one
    )
    chex.assert_trees_all_equal_shapes_and_dtypes(chosen, one)


@pytest.mark.parametrize("name", NAMES)
def test_no_retrace_across_layouts(name):
    chex.clear_trace_counter()
    env, params = make(name)

    @jax.jit
    @chex.assert_max_traces(n=1)
    def step(state, action):
        return env.step(jax.random.key(0), state, action, params)

    reset = jax.jit(env.reset)
    for seed in range(4):  # four different layouts, one trace
        _, state = reset(jax.random.key(seed), params)
        step(state, jnp.int32(seed % 4))
    # A pooled params object is new data, not a new structure per layout either.
    _, pool_params = pooled(name)
    reset = jax.jit(chex.assert_max_traces(n=1)(lambda key: env.reset(key, pool_params)))
    for seed in range(3):
        reset(jax.random.key(seed))


@pytest.mark.parametrize("name", NAMES)
def test_random_policy_smoke_episode_with_auto_reset(name):
    env, params = pooled(name)
    params = params.replace(max_steps=jnp.int32(20))
    env = AutoResetWrapper(env)
    n, steps = 4, 60

    def body(state, key):
        key_action, key_step = jax.random.split(key)
        actions = jax.random.randint(key_action, (n,), 0, 4)
        obs, state, reward, terminated, truncated, info = jax.vmap(
            env.step, in_axes=(0, 0, 0, None)
        )(jax.random.split(key_step, n), state, actions, params)
        return state, (obs, reward, terminated | truncated, info["final_observation"], state.time)

    keys = jax.random.split(jax.random.key(1), n)
    _, state = jax.vmap(env.reset, in_axes=(0, None))(keys, params)
    _, (obs, reward, done, final_obs, time) = jax.jit(
        lambda s, k: jax.lax.scan(body, s, jax.random.split(k, steps))
    )(state, jax.random.key(2))
    chex.assert_tree_all_finite((reward, obs.astype(jnp.float32)))
    done, time = np.asarray(done), np.asarray(time)
    assert done.sum() >= n * 2  # 60 steps with a 20-step limit: at least two resets per env
    assert np.all(time[done] == 0) and np.all(time[~done] > 0)  # reset exactly when done
    assert final_obs.shape == obs.shape
    # At a reset the returned obs starts the next episode, final_observation ends the last one.
    assert not np.array_equal(np.asarray(obs)[done], np.asarray(final_obs)[done])
    np.testing.assert_array_equal(np.asarray(obs)[~done], np.asarray(final_obs)[~done])


def test_pool_of_one_fixes_the_layout_and_use_cond_agrees():
    env, params = make("Letter-7x7", max_steps=3)
    params = env.make_layout_pool(jax.random.key(3), params, 1)
    reset = jax.jit(env.reset)
    obs = [np.asarray(reset(jax.random.key(s), params)[0]) for s in range(3)]
    assert all(np.array_equal(obs[0], o) for o in obs[1:])
    selecting, branching = AutoResetWrapper(env), AutoResetWrapper(env, use_cond=True)
    _, state = reset(jax.random.key(0), params)
    a, b = state, state
    step_a, step_b = jax.jit(selecting.step), jax.jit(branching.step)
    for t in range(5):
        key = jax.random.key(t)
        out_a = step_a(key, a, jnp.int32(t % 4), params)
        out_b = step_b(key, b, jnp.int32(t % 4), params)
        chex.assert_trees_all_equal(out_a[:5], out_b[:5])
        a, b = out_a[1], out_b[1]


def toy_letter_state(env):
    letters = np.full((7, 7), -1, np.int8)
    letters[0, 1], letters[0, 2], letters[0, 3] = 0, 1, 2  # a, b, c to the right of the start
    layout = LetterLayout(
        letters=jnp.asarray(letters),
        reward_region=jnp.zeros((7, 7), bool).at[5:7, 5:7].set(True),
        agent_start=jnp.asarray([0, 0], jnp.int32),
    )
    return env.state_from_layout(layout)


def test_task_wrapper_pretrain_rewards_satisfaction_and_terminates():
    base, _ = make("Letter-7x7")
    env = TaskWrapper(base, mode="pretrain", max_paths=4, max_depth=3)
    params = env.with_task(env.default_params(), MTA.parse("ac | ba", "abcdefgh"))
    state = TaskEnvState(env=toy_letter_state(base), task=params.task)
    step = jax.jit(env.step)
    rewards, terms = [], []
    for _ in range(3):  # enters a, b, c: "ac" is satisfied on c (b alone is not "ba")
        _, state, reward, terminated, truncated, info = step(KEY, state, RIGHT, params)
        rewards.append(float(reward))
        terms.append(bool(terminated))
        assert not bool(truncated)
    assert rewards == [0.0, 0.0, 1.0] and terms == [False, False, True]
    assert bool(info["satisfied"])
    suffixes = np.asarray(remaining_suffixes(info["task"]))
    assert suffixes[0].tolist() == [-1, -1, -1]  # "ac" finished
    assert suffixes[1].tolist() == [0, -1, -1]  # "ba": b matched, a left


def test_task_wrapper_online_flags_violation_at_episode_end():
    base, _ = make("Letter-7x7", max_steps=2)
    env = TaskWrapper(base, mode="online", max_paths=4, max_depth=3)
    params = env.default_params()
    params = params.replace(env=params.env.replace(max_steps=jnp.int32(2)))
    params = env.with_task(params, "c")
    step = jax.jit(env.step)
    state = TaskEnvState(env=toy_letter_state(base), task=params.task)
    outs = []
    for _ in range(2):  # enters a, b: never c, truncated on step 2
        _, state, reward, terminated, truncated, info = step(KEY, state, RIGHT, params)
        outs.append((bool(truncated), bool(info["violation"]), bool(info["satisfied"])))
    assert outs == [(False, False, False), (True, True, False)]
    params3 = params.replace(env=params.env.replace(max_steps=jnp.int32(3)))
    state = TaskEnvState(env=toy_letter_state(base), task=params.task)
    for _ in range(3):
        _, state, _, _, truncated, info = step(KEY, state, RIGHT, params3)
    assert bool(truncated) and bool(info["satisfied"]) and not bool(info["violation"])


def test_task_step_rules_of_both_modes():
    """``task_step``, the rules the TaskWrapper and pre-training share: in "pretrain" only the
    task's satisfaction terminates (reward 1), an env's end without it is a truncation, and one
    with it is not; "online" hands the env's reward and ends through."""
    from tljax.envs import task_step
    from tljax.logic import encode

    task = encode(MTA.parse("a | bc", "abc"), max_paths=2, max_depth=2)
    cases = {  # (letter, env terminated, env truncated) -> pretrain's (reward, term, trunc)
        (2, False, False): (0.0, False, False),
        (2, True, False): (0.0, False, True),
        (1, False, True): (0.0, False, True),
        (0, False, False): (1.0, True, False),
        (0, True, True): (1.0, True, False),
    }
    for (letter, term, trunc), expected in cases.items():
        args = (task, jnp.int32(letter), jnp.float32(0.5), jnp.bool_(term), jnp.bool_(trunc))
        after, done, reward, terminated, truncated = task_step(*args)
        assert bool(done) == (letter == 0)
        assert (float(reward), bool(terminated), bool(truncated)) == expected
        _, _, reward, terminated, truncated = task_step(*args, "online")
        assert (float(reward), bool(terminated), bool(truncated)) == (0.5, term, trunc)
    no = jnp.bool_(False)
    after, done, *_ = task_step(task, jnp.int32(1), jnp.float32(0.0), no, no)
    assert np.asarray(after.pointers).tolist() == [0, 1] and not bool(done)
    with pytest.raises(ValueError, match="mode"):
        task_step(task, jnp.int32(1), jnp.float32(0.0), no, no, "train")


def test_task_wrapper_samples_levels_and_vmaps():
    base, _ = make("Maze-11x11")
    env = TaskWrapper(base, mode="pretrain")
    params = env.with_level(env.default_params(), 3)
    assert not bool(params.env.terminate_on_target)  # pretraining ignores the env's target
    pool_params = pooled("Maze-11x11")[1].replace(terminate_on_target=jnp.bool_(False))
    params = params.replace(env=pool_params)
    _, states = jax.jit(jax.vmap(env.reset, in_axes=(0, None)))(
        jax.random.split(jax.random.key(0), 64), params
    )
    paths = np.asarray(states.task.paths)
    lengths = (paths >= 0).sum(-1)
    valid = paths[..., 0] >= 0
    assert np.all(lengths[valid] == 3) and np.all(paths[paths >= 0] < base.num_letters)
    assert len({p.tobytes() for p in paths}) > 60  # distinct tasks across envs
    with pytest.raises(ValueError, match="level"):
        env.with_level(params, 6)
    with pytest.raises(ValueError, match="mode"):
        TaskWrapper(base, mode="train")


def test_gymnax_adapter_tiny_rollout():
    env, params = make("Letter-7x7", max_steps=10)
    gym_env = GymnaxAdapter(env)
    assert gym_env.action_space(params).n == 4
    assert gym_env.observation_space(params).shape == (7, 7, 10)
    assert gym_env.num_actions == 4

    def body(carry, key):
        obs, state = carry
        key_action, key_step = jax.random.split(key)
        action = gym_env.action_space(params).sample(key_action)
        obs, state, reward, done, info = gym_env.step(key_step, state, action, params)
        return (obs, state), (reward, done, info["discount"], info["truncated"])

    obs, state = jax.jit(gym_env.reset)(jax.random.key(0), params)
    _, (reward, done, discount, truncated) = jax.jit(
        lambda c, k: jax.lax.scan(body, c, jax.random.split(k, 25))
    )((obs, state), jax.random.key(1))
    done = np.asarray(done)
    assert done.sum() == 2 and done[9] and done[19]  # time limit of 10, auto-reset
    np.testing.assert_array_equal(np.asarray(truncated), done)
    assert np.all(np.asarray(discount) == 1.0)  # truncation keeps the bootstrap
    chex.assert_tree_all_finite(reward)
