"""The static part of shield pre-training and the small functions every stage of it shares.

:class:`TrainSetup` holds what a run fixes before tracing: the config, the env and its params
(training params with a layout pool, evaluation params without), the network and the optimiser.
The stages (:mod:`tljax.agents.losses`, :mod:`tljax.agents.storage`,
:mod:`tljax.agents.evaluation`, :mod:`tljax.agents.train_step`) are top-level functions taking a
setup as their first argument; :func:`tljax.agents.pretrain.make_train` binds it.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import optax

from tljax.agents import policy
from tljax.agents.config import PretrainConfig
from tljax.agents.curriculum import sample_test_task, sample_training_task
from tljax.agents.policy import build_network
from tljax.logic import TaskState
from tljax.networks.shield import ShieldEnsemble, ShieldQNetwork

# fold_in salt of the training layout pool's key: a key of its own, apart from those a run splits
# from jax.random.key(seed), and fixed by the seed, so a resumed run rebuilds the same pool.
POOL_KEY_SALT = 0x9001


class TrainSetup(NamedTuple):
    """What a pre-training run fixes before tracing (static: closed over, never traced).

    Attributes:
        config: the run's config.
        env: the env (tljax env contract).
        train_params: env params of training resets (with a layout pool, see
            :func:`training_env_params`).
        eval_params: env params of evaluation (fresh layouts).
        network: the shield network (a :class:`ShieldEnsemble` with ``ensemble > 1``).
        optimizer: gradient clipping then Adam at ``config.learning_rate``.
        num_letters: the env's alphabet size.
        num_actions: the env's action count.
    """

    config: PretrainConfig
    env: Any
    train_params: Any
    eval_params: Any
    network: ShieldQNetwork | ShieldEnsemble
    optimizer: optax.GradientTransformation
    num_letters: int
    num_actions: int


def make_env(name: str, max_episode_steps: int):
    """``(env, params)`` for pre-training on a named env (:func:`tljax.envs.make`).

    The env's own time limit is set to ``max_episode_steps`` and, for the Maze,
    ``terminate_on_target`` is off (the offline task replaces the env reward); the toy grid
    (``Toy-<size>x<size>-<letters>``) has neither, the loop owning its time limit.

    Raises:
        ValueError: an unknown or malformed env name.
    """
    import tljax.envs

    if name.startswith("Toy-"):
        return tljax.envs.make(name)
    overrides = {"max_steps": max_episode_steps}
    if name.startswith("Maze"):
        overrides["terminate_on_target"] = False
    return tljax.envs.make(name, **overrides)


def training_env_params(env, params, pool_size: int, seed: int):
    """Training params: with a pool of ``pool_size`` pre-sampled layouts when the env supports
    one (cheap resets; 0 keeps fresh layouts on every reset). Evaluation always uses ``params``
    (fresh layouts, almost surely outside the pool)."""
    if pool_size <= 0 or not hasattr(env, "make_layout_pool"):
        return params
    key = jax.random.fold_in(jax.random.key(seed), POOL_KEY_SALT)
    return env.make_layout_pool(key, params, pool_size)


def build_setup(
    config: PretrainConfig, env=None, env_params=None, ensemble: int = 1
) -> TrainSetup:
    """The :class:`TrainSetup` of ``config`` (see :func:`tljax.agents.pretrain.make_train`).

    Raises:
        ValueError: ``ensemble < 1``, or ``mask_blocked_actions`` on an env without
            ``action_mask``.
    """
    if ensemble < 1:
        raise ValueError(f"ensemble must be at least 1, got {ensemble}")
    if env is None:
        env, env_params = make_env(config.env, config.max_episode_steps)
    if config.mask_blocked_actions and not hasattr(env, "action_mask"):
        raise ValueError(
            f"config field 'mask_blocked_actions' needs an env with action_mask; {config.env!r} "
            "has none"
        )
    num_letters, num_actions = int(env.num_letters), int(env.num_actions)
    network = build_network(config, num_actions, num_letters)
    if ensemble > 1:
        network = ShieldEnsemble(network, ensemble)
    return TrainSetup(
        config=config,
        env=env,
        train_params=training_env_params(env, env_params, config.layout_pool_size, config.seed),
        eval_params=env_params,
        network=network,
        optimizer=make_optimizer(config),
        num_letters=num_letters,
        num_actions=num_actions,
    )


def make_optimizer(config: PretrainConfig) -> optax.GradientTransformation:
    """Gradient clipping at ``max_grad_norm``, then Adam at ``learning_rate``. Either may be a
    traced scalar (a sweep member's, :mod:`tljax.agents.sweep`): the optimiser state has the
    same structure whatever the values."""
    return optax.chain(
        optax.clip_by_global_norm(config.max_grad_norm), optax.adam(config.learning_rate)
    )


def epsilon_at(iteration: jax.Array, config: PretrainConfig) -> jax.Array:
    """Linear epsilon schedule from ``epsilon_start`` to ``epsilon_end``."""
    return policy.linear_epsilon(
        iteration, config.epsilon_start, config.epsilon_end, config.epsilon_decay_iterations
    )


def reset_envs(setup: TrainSetup, keys: jax.Array, env_params: Any) -> tuple[jax.Array, Any]:
    """``(obs [N, ...], env states)``: one reset per key."""
    return jax.vmap(setup.env.reset, in_axes=(0, None))(keys, env_params)


def step_envs(setup: TrainSetup, keys: jax.Array, env_state: Any, action: jax.Array, env_params):
    """``env.step`` of ``[N]`` envs (one key each): ``(obs, state, reward, terminated,
    truncated, info)``, every leaf ``[N, ...]``."""
    return jax.vmap(setup.env.step, in_axes=(0, 0, 0, None))(keys, env_state, action, env_params)


def sample_level_task(setup: TrainSetup, key: jax.Array, level: jax.Array) -> TaskState:
    """A training task of curriculum ``level`` (:func:`sample_training_task`)."""
    config = setup.config
    return sample_training_task(
        key, level, num_letters=setup.num_letters, max_paths=config.max_paths,
        max_depth=config.max_depth, min_paths=config.min_paths,
        max_num_paths=config.max_num_paths, top_level=config.top_level,
        lower_level_fraction=config.lower_level_fraction,
        mixed_lower_fraction=config.mixed_lower_fraction, exclude_held_out=config.holdout,
    )  # fmt: skip


def exact_level_task(
    setup: TrainSetup, key: jax.Array, level: jax.Array, max_num_paths: int
) -> TaskState:
    """A test task whose paths all have length ``level`` (:func:`sample_test_task`)."""
    config = setup.config
    return sample_test_task(
        key, level, num_letters=setup.num_letters, max_paths=config.max_paths,
        max_depth=config.max_depth, min_paths=min(config.min_paths, max_num_paths),
        max_num_paths=max_num_paths, held_out_only=config.holdout,
    )  # fmt: skip


def task_q(setup: TrainSetup, params, obs: jax.Array, task: TaskState) -> jax.Array:
    """Task values ``[N, A]`` of batched observations and tasks."""
    return policy.task_q(setup.network, params, obs, task)


def allowed(setup: TrainSetup, obs: jax.Array) -> jax.Array | None:
    """``bool[N, A]`` actions that move the agent, or None when the config masks none."""
    return policy.allowed_actions(
        setup.env, setup.eval_params, obs, setup.config.mask_blocked_actions
    )


def act(
    setup: TrainSetup,
    params,
    key: jax.Array,
    obs: jax.Array,
    task: TaskState,
    epsilon: float | jax.Array = 0.0,
) -> jax.Array:
    """``int32[N]`` greedy actions on the task value, random with probability ``epsilon``."""
    return policy.act(key, task_q(setup, params, obs, task), allowed(setup, obs), epsilon)
