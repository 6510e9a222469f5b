"""Rejection sampling that redraws only the refused lanes equals the plain loop, bit for bit;
the pairwise argsort equals the stable sort; the Letter and Maze samplers built on them give the
layouts of the plain loop and of jnp.argsort."""

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tljax.envs import LetterEnv, MazeEnv
from tljax.envs.grid import argsort_small, rank_small
from tljax.envs.rejection import rejection_sample


def plain_loop(draw):
    """The rejection loop as written for one key; under vmap every lane redraws until all pass."""

    def sample(key):
        key_first, key_rest = jax.random.split(key)
        drawn, valid = draw(key_first)

        def redraw(carry):
            key, _, _ = carry
            key, key_draw = jax.random.split(key)
            return (key, *draw(key_draw))

        return jax.lax.while_loop(lambda c: ~c[2], redraw, (key_rest, drawn, valid))[1]

    return sample


def rare_draw(key):
    """A draw passed 1 time in 4: an int and a float, so the pytree has two leaves."""
    u = jax.random.uniform(key, (2,))
    return {"value": u[0], "count": (u[1] * 100).astype(jnp.int32)}, u[0] < 0.25


@pytest.mark.parametrize("lanes", [1, 5, 16, 17, 200])
def test_batched_redraws_equal_the_plain_loop(lanes):
    keys = jax.random.split(jax.random.key(lanes), lanes)
    fast = jax.jit(jax.vmap(rejection_sample(rare_draw, blocks=(4, 16))))(keys)
    slow = jax.jit(jax.vmap(plain_loop(rare_draw)))(keys)
    chex.assert_trees_all_equal(fast, slow)
    assert np.all(np.asarray(fast["value"]) < 0.25)
    # Unbatched, it is the plain loop itself.
    one = jax.jit(rejection_sample(rare_draw))(keys[0])
    chex.assert_trees_all_equal(one, jax.tree.map(lambda x: x[0], slow))


def test_nested_vmap_and_an_unbatched_key():
    keys = jax.random.split(jax.random.key(7), (3, 40))
    nested = jax.jit(jax.vmap(jax.vmap(rejection_sample(rare_draw, blocks=(8,)))))(keys)
    chex.assert_trees_all_equal(nested, jax.jit(jax.vmap(jax.vmap(plain_loop(rare_draw))))(keys))
    key = jax.random.key(8)  # one key for every lane: every lane gets the same sample
    same = jax.vmap(lambda _, k: rejection_sample(rare_draw)(k), in_axes=(0, None))(
        jnp.arange(6), key
    )
    expected = plain_loop(rare_draw)(key)
    for lane in range(6):
        chex.assert_trees_all_equal(jax.tree.map(lambda x, i=lane: x[i], same), expected)


def test_bad_blocks_are_value_errors():
    with pytest.raises(ValueError, match="blocks"):
        rejection_sample(rare_draw, blocks=())
    with pytest.raises(ValueError, match="blocks"):
        rejection_sample(rare_draw, blocks=(4, 0))


def test_letter_layouts_are_those_of_the_plain_loop():
    env = LetterEnv()
    keys = jax.random.split(jax.random.key(11), 300)
    fast = jax.jit(jax.vmap(env.sample_layout))(keys)
    slow = jax.jit(jax.vmap(plain_loop(env._draw_layout)))(keys)
    chex.assert_trees_all_equal(fast, slow)


@pytest.mark.parametrize("shape", [(1,), (4,), (6,), (4, 16), (50, 9)])
def test_argsort_small_is_the_stable_sort(shape):
    key_float, key_int = jax.random.split(jax.random.key(sum(shape)))
    floats = jax.random.uniform(key_float, shape)
    ties = jax.random.randint(key_int, shape, 0, 3)  # many equal entries: ties in index order
    for values in (floats, ties, -floats):
        order = argsort_small(values)
        assert order.dtype == jnp.int32
        np.testing.assert_array_equal(order, jnp.argsort(values, axis=-1, stable=True))
        np.testing.assert_array_equal(
            rank_small(values), jnp.argsort(jnp.argsort(values, axis=-1, stable=True), axis=-1)
        )


def test_maze_layouts_are_those_of_the_sorting_sampler(monkeypatch):
    import tljax.envs.maze as maze

    env = MazeEnv()
    keys = jax.random.split(jax.random.key(12), 256)
    fast = jax.jit(jax.vmap(env.sample_layout))(keys)
    monkeypatch.setattr(maze, "argsort_small", lambda v: jnp.argsort(v, axis=-1, stable=True))
    sorted_ = jax.jit(jax.vmap(MazeEnv().sample_layout))(keys)
    chex.assert_trees_all_equal(fast, sorted_)
