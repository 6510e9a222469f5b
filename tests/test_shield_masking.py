"""Blocked-action masking (``mask_blocked_actions``): the Maze's ``action_mask`` is exactly the set
of moves that move the agent, and a masked shield never takes any other, in acting, evaluation,
rollouts and the replay it trains on."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import tljax.envs
from tljax.agents.config import default_config
from tljax.agents.pretrain import make_train
from tljax.envs.types import MOVES

SMALL = default_config("Maze-11x11").replace(
    num_envs=8, max_episode_steps=16, layout_pool_size=64, buffer_capacity=512, batch_size=16,
    learning_starts=32, her_episodes_per_iteration=2, features=8, obs_features=16, hidden=16,
    eval_every=1000, mask_blocked_actions=True,
)  # fmt: skip


def reset_batch(env):
    """``(keys [N], params) -> (obs, state)`` of N envs, jitted."""
    return jax.jit(jax.vmap(env.reset, in_axes=(0, None)))


def moved_by_each_action(env, params, state):
    """bool[4]: whether each action changes the agent's position from ``state``."""
    return jnp.stack(
        [(env.step_state(None, state, a, params)[0].position != state.position).any()
         for a in range(len(MOVES))]
    )  # fmt: skip


@pytest.mark.parametrize("name", ["Maze-11x11", "Maze-11x11-padded", "Maze-9x9"])
def test_maze_action_mask_is_exactly_the_moves_that_move(name):
    env, params = tljax.envs.make(name)

    def episode(key):
        key_reset, key_run = jax.random.split(key)
        obs, state = env.reset(key_reset, params)

        def body(carry, k):
            obs, state = carry
            agree = env.action_mask(obs, params) == moved_by_each_action(env, params, state)
            obs, state, *_ = env.step(k, state, jax.random.randint(k, (), 0, 4), params)
            return (obs, state), (agree.all(), env.action_mask(obs, params).any())

        _, (agree, some_move) = jax.lax.scan(body, (obs, state), jax.random.split(key_run, 60))
        return agree, some_move

    agree, some_move = jax.jit(jax.vmap(episode))(jax.random.split(jax.random.key(3), 32))
    assert bool(agree.all()) and bool(some_move.all())
    # Random walks do push into walls: the mask is not trivially all True.
    obs, _ = reset_batch(env)(jax.random.split(jax.random.key(4), 64), params)
    assert not bool(jax.jit(env.action_mask)(obs, params).all())


def test_action_mask_of_wall_free_and_wrapped_envs_is_all_true():
    env, params = tljax.envs.make("Letter-7x7")
    obs, _ = reset_batch(env)(jax.random.split(jax.random.key(0), 5), params)
    mask = jax.jit(env.action_mask)(obs, params)
    assert mask.shape == (5, 4) and bool(mask.all())
    wrapped = tljax.envs.TaskWrapper(tljax.envs.MazeEnv())
    wrapped_params = wrapped.default_params()
    obs, _ = jax.jit(wrapped.reset)(jax.random.key(1), wrapped_params)
    assert jax.jit(wrapped.action_mask)(obs, wrapped_params).shape == (4,)


@pytest.fixture(scope="module")
def trainer():
    return make_train(SMALL)


@pytest.mark.slow
@pytest.mark.parametrize("epsilon", [0.0, 1.0])
def test_masked_policy_always_moves(trainer, epsilon):
    env, params = tljax.envs.make("Maze-11x11", max_steps=SMALL.max_episode_steps)
    n = 64
    keys = jax.random.split(jax.random.key(5), 3)
    obs, state = reset_batch(env)(jax.random.split(keys[0], n), params)
    task = jax.jit(jax.vmap(trainer.sample_level_task, in_axes=(0, None)))(
        jax.random.split(keys[1], n), jnp.int32(1)
    )
    net_params = jax.jit(trainer.init)(jax.random.key(6)).params
    action = jax.jit(trainer.act)(net_params, keys[2], obs, task, epsilon)
    allowed = jax.jit(env.action_mask)(obs, params)
    assert bool(jnp.take_along_axis(allowed, action[:, None], 1).all())
    rollout = jax.jit(trainer.rollout)
    _, states = rollout(net_params, keys[2], obs, state, task, params, epsilon)
    positions = jnp.concatenate([state.position[None], states.position])  # [T + 1, n, 2]
    assert bool((positions[1:] != positions[:-1]).any(-1).all())

    # The check can fail: a uniformly random walk does stand still against walls.
    walk = jax.random.randint(keys[2], (n,), 0, 4)
    step = jax.jit(jax.vmap(env.step_state, in_axes=(None, 0, 0, None)))
    stepped = step(None, state, walk, params)[0]
    assert not bool((stepped.position != state.position).any(-1).all())


@pytest.mark.slow
def test_masked_training_stores_only_allowed_actions(trainer):
    env, params = tljax.envs.make("Maze-11x11")
    state = jax.jit(trainer.init)(jax.random.key(7))
    state, metrics = jax.jit(trainer.run, static_argnums=1)(state, 40)
    assert int(state.updates) > 0 and bool(jnp.isfinite(metrics.loss).all())
    items, size = state.replay.items, int(state.replay.size)
    allowed = jax.jit(env.action_mask)(items.obs[:size], params)
    assert bool(jnp.take_along_axis(allowed, items.action[:size, None], 1).all())
    assert np.unique(np.asarray(items.action[:size])).size == 4


def test_masking_needs_an_env_with_action_mask():
    """An env object of the plain contract (reset, step, sizes) without ``action_mask``."""
    toy, params = tljax.envs.make("Toy-4x4-3")

    class NoMask:
        num_actions, num_letters = toy.num_actions, toy.num_letters
        reset, step, observation_shape = toy.reset, toy.step, toy.observation_shape

    config = SMALL.replace(env="Toy-4x4-3", task_planes=0, n_step=1, max_depth=3, top_level=2)
    with pytest.raises(ValueError, match="mask_blocked_actions"):
        make_train(config, env=NoMask(), env_params=params)


def test_toy_action_mask_is_exactly_the_moves_that_move():
    env, params = tljax.envs.make("Toy-3x3-2")
    keys = jax.random.split(jax.random.key(4), 64)
    obs, state = reset_batch(env)(keys, params)
    mask = jax.jit(env.action_mask)(obs, params)
    moved = jax.jit(jax.vmap(lambda s: moved_by_each_action(env, params, s)))(state)
    np.testing.assert_array_equal(np.asarray(mask), np.asarray(moved))
    assert not bool(mask.all())  # some starts are on an edge
