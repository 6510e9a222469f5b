"""The toy letter grid is a registered env with the shared API."""

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tljax.envs import DOWN, LEFT, RIGHT, UP, AutoResetWrapper, ToyLetterEnv, ToyState, make


def test_toy_is_made_by_name_and_keeps_the_env_contract():
    env, params = make("Toy-4x4-3")
    assert isinstance(env, ToyLetterEnv) and env.name == "Toy-4x4-3" and env.num_letters == 3
    keys = jax.random.split(jax.random.key(0), 16)
    reset = jax.jit(jax.vmap(env.reset, in_axes=(0, None)))
    obs, state = reset(keys, params)
    assert obs.shape == (16, *env.observation_shape(params)) == (16, 7, 7, 4)
    assert obs.dtype == jnp.uint8
    # Each layout holds every letter once, the agent elsewhere.
    grids, positions = np.asarray(state.letter_grid), np.asarray(state.position)
    for grid, position in zip(grids, positions, strict=True):
        assert sorted(grid[grid >= 0].tolist()) == [0, 1, 2] and grid[tuple(position)] == -1
    v_step = chex.assert_max_traces(n=1)(lambda *a: jax.vmap(env.step, in_axes=(0, 0, 0, None))(*a))
    step = jax.jit(v_step)
    for t in range(3):
        actions = jnp.full((16,), t % 4, jnp.int32)
        obs, state, reward, terminated, truncated, info = step(keys, state, actions, params)
    assert info["letter"].dtype == jnp.int32 and not terminated.any() and not truncated.any()
    wrapped = AutoResetWrapper(env)  # no episode ends by itself: the reset never fires
    _, state_w = jax.jit(jax.vmap(wrapped.reset, in_axes=(0, None)))(keys, params)
    out = jax.jit(jax.vmap(wrapped.step, in_axes=(0, 0, 0, None)))(keys, state_w, actions, params)
    chex.assert_trees_all_equal(out[1], jax.jit(jax.vmap(env.step, in_axes=(0, 0, 0, None)))(
        keys, state_w, actions, params)[1])  # fmt: skip


def test_toy_moves_enter_letters_and_stop_at_the_edge():
    env, params = make("Toy-3x3-2")
    grid = jnp.asarray([[-1, 0, -1], [-1, -1, 1], [-1, -1, -1]], jnp.int8)
    state = ToyState(letter_grid=grid, position=jnp.asarray([0, 0], jnp.int32))
    step = jax.jit(env.step)
    obs, state, *_, info = step(jax.random.key(0), state, jnp.int32(RIGHT), params)
    assert int(info["letter"]) == 0 and state.position.tolist() == [0, 1]
    assert obs[2, 2, 0] == 1  # the agent is on letter 0, at the centre of the view
    _, state, *_, info = step(jax.random.key(0), state, jnp.int32(UP), params)
    assert int(info["letter"]) == -1 and state.position.tolist() == [0, 1]  # off the grid
    _, state, *_, info = step(jax.random.key(0), state, jnp.int32(DOWN), params)
    _, state, *_, info = step(jax.random.key(0), state, jnp.int32(RIGHT), params)
    assert int(info["letter"]) == 1
    obs, *_ = step(jax.random.key(0), state, jnp.int32(LEFT), params)
    assert obs[2, 4, 2] == 1  # beyond the right edge is outside the grid


@pytest.mark.parametrize(
    "name, message",
    [
        ("Toy-4x5-3", "expected Toy-<size>x<size>-<letters>"),
        ("Toy-4x4", "expected Toy-<size>x<size>-<letters>"),
        ("Toy-1x1-1", "size must be >= 2"),
        ("Toy-2x2-4", "num_letters must be in 1..3"),
    ],
)
def test_bad_toy_names_are_value_errors(name, message):
    with pytest.raises(ValueError, match=message):
        make(name)


def test_toy_params_cannot_be_overridden():
    with pytest.raises(ValueError, match="no field 'max_steps'"):
        make("Toy-4x4-3", max_steps=10)
