"""The masked auto-reset (only done envs reset under vmap) equals the select, bit for bit."""

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tljax.envs import AutoResetWrapper, TaskWrapper, make
from tljax.envs.masked_reset import masked_reset


def rollout(env, params, keys, steps, params_axes=None):
    """Random-policy rollout of ``len(keys)`` envs: (obs, done, final_obs) per step, last state."""
    n = keys.shape[0]
    v_step = jax.vmap(env.step, in_axes=(0, 0, 0, params_axes))

    def body(state, key):
        key_action, key_step = jax.random.split(key)
        actions = jax.random.randint(key_action, (n,), 0, 4)
        obs, state, _, terminated, truncated, info = v_step(
            jax.random.split(key_step, n), state, actions, params
        )
        return state, (obs, terminated | truncated, info["final_observation"])

    def run(keys, params):
        _, state = jax.vmap(env.reset, in_axes=(0, params_axes))(keys, params)
        return jax.lax.scan(body, state, jax.random.split(jax.random.key(9), steps))

    return jax.jit(run)(keys, params)


@pytest.mark.parametrize("name", ["Letter-7x7", "Maze-11x11"])
def test_masked_equals_select_on_fresh_layouts(name):
    base, params = make(name)
    params = params.replace(max_steps=jnp.int32(7))  # many resets, some lanes at once
    # 150 lanes: a full reset takes blocks of 128, 16 and a part of 16 (DEFAULT_BLOCKS).
    keys = jax.random.split(jax.random.key(0), 150)
    masked = rollout(AutoResetWrapper(base), params, keys, 30)
    selected = rollout(AutoResetWrapper(base, reset="select"), params, keys, 30)
    chex.assert_trees_all_equal(masked, selected)
    done = np.asarray(masked[1][1])
    # At least 4 resets per lane, and steps where more lanes end than one large block holds.
    assert done.sum() >= 4 * 150 and done.sum(axis=1).max() > 128


@pytest.mark.slow
def test_masked_equals_select_with_a_task_and_maze_terminations():
    base, _ = make("Maze-11x11")
    env = TaskWrapper(base, mode="online", max_paths=4, max_depth=3)
    params = env.default_params()
    params = params.replace(env=params.env.replace(max_steps=jnp.int32(40)))
    keys = jax.random.split(jax.random.key(1), 24)
    masked = rollout(AutoResetWrapper(env), params, keys, 60)
    selected = rollout(AutoResetWrapper(env, reset="select"), params, keys, 60)
    chex.assert_trees_all_equal(masked, selected)


@pytest.mark.slow
def test_nested_vmap_and_batched_params_equal_select():
    base, params = make("Letter-7x7")
    # Two "members" with different episode lengths, each over 8 envs: params batched outside.
    member_params = jax.tree.map(lambda x: jnp.stack([x, x]), params)
    member_params = member_params.replace(max_steps=jnp.asarray([3, 5], jnp.int32))
    keys = jax.random.split(jax.random.key(2), (2, 8))

    def run(reset):
        env = AutoResetWrapper(base, reset=reset)
        return jax.vmap(lambda k, p: rollout(env, p, k, 12))(keys, member_params)

    chex.assert_trees_all_equal(run("masked"), run("select"))
    # And params batched per lane inside one vmap.
    lane_params = jax.tree.map(lambda x: jnp.stack([x] * 8), params)
    lane_params = lane_params.replace(max_steps=jnp.arange(2, 10, dtype=jnp.int32))
    masked = rollout(AutoResetWrapper(base), lane_params, keys[0], 12, params_axes=0)
    selected = rollout(AutoResetWrapper(base, reset="select"), lane_params, keys[0], 12, 0)
    chex.assert_trees_all_equal(masked, selected)


def test_unbatched_step_is_a_cond_and_agrees():
    base, params = make("Maze-11x11", max_steps=4)
    masked, selected = AutoResetWrapper(base), AutoResetWrapper(base, reset="select")
    step_masked = jax.jit(chex.assert_max_traces(n=1)(masked.step))
    step_selected = jax.jit(selected.step)
    _, state = jax.jit(masked.reset)(jax.random.key(0), params)
    a = b = state
    for t in range(10):  # two resets
        key = jax.random.key(t)
        out_a = step_masked(key, a, jnp.int32(t % 4), params)
        out_b = step_selected(key, b, jnp.int32(t % 4), params)
        chex.assert_trees_all_equal(out_a, out_b)
        a, b = out_a[1], out_b[1]
    assert int(a.time) == 10 % 4


def test_unbatched_key_and_done_are_broadcast():
    base, params = make("Letter-7x7")
    reset_where = masked_reset(base.reset_state, blocks=(2,))
    states = jax.jit(jax.vmap(base.reset_state, in_axes=(0, None)))(
        jax.random.split(jax.random.key(3), 5), params
    )
    key = jax.random.key(4)
    out = jax.jit(jax.vmap(reset_where, in_axes=(None, None, None, 0)))(True, key, params, states)
    fresh = jax.jit(base.reset_state)(key, params)
    for lane in range(5):  # every lane done, all reset from the same key
        chex.assert_trees_all_equal(jax.tree.map(lambda x, i=lane: x[i], out), fresh)


def test_bad_settings_are_value_errors():
    base, _ = make("Letter-7x7")
    with pytest.raises(ValueError, match="reset must be one of"):
        AutoResetWrapper(base, reset="sometimes")
    with pytest.raises(ValueError, match="blocks"):
        masked_reset(base.reset_state, blocks=(0, 4))
