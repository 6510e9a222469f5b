"""Scoring a shield: roll its policy out on fresh layouts and tasks, count satisfied tasks.

The in-loop evaluation (and the curriculum it steers) and ``evaluate-shield`` both use
:func:`evaluate`: fresh layouts from the evaluation params, fresh random tasks whose paths all
have the evaluated length (held-out paths only with ``config.holdout``), greedy actions.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import jax
import jax.numpy as jnp

from tljax.agents.train_setup import TrainSetup, act, exact_level_task, reset_envs, step_envs
from tljax.logic import TaskState, progress, satisfied

if TYPE_CHECKING:  # pretrain imports this module
    from tljax.agents.pretrain import Trainer

# fold_in salt of the final evaluation's key: its episodes depend on the seed only, so every
# checkpoint of a seed is scored on the same episodes, none drawn from the training keys.
FINAL_EVAL_KEY_SALT = 0xE7A1

_progress = jax.vmap(progress)
_satisfied = jax.vmap(satisfied)


def rollout(
    setup: TrainSetup,
    params,
    key: jax.Array,
    obs: jax.Array,
    env_state: Any,
    task: TaskState,
    rollout_params: Any,
    epsilon: float | jax.Array = 0.0,
) -> tuple[jax.Array, Any]:
    """Runs the policy of :func:`tljax.agents.train_setup.act` for ``max_episode_steps`` steps
    from a batch of ``[N]`` initial observations, env states and tasks (no resets).

    Returns:
        ``(done bool[N], env_states)``: whether each task was satisfied within the horizon,
        and the env states after each step, stacked ``[T, N, ...]``.
    """
    n = obs.shape[0]

    def body(carry, key_t):
        obs, env_state, task, done = carry
        key_act, key_step = jax.random.split(key_t)
        action = act(setup, params, key_act, obs, task, epsilon)
        obs, env_state, _, _, _, info = step_envs(
            setup, jax.random.split(key_step, n), env_state, action, rollout_params
        )
        task = _progress(task, info["letter"].astype(jnp.int32))
        done = done | _satisfied(task)
        return (obs, env_state, task, done), env_state

    done0 = jnp.zeros((n,), bool)
    (_, _, _, done), states = jax.lax.scan(
        body,
        (obs, env_state, task, done0),
        jax.random.split(key, setup.config.max_episode_steps),
    )
    return done, states


def evaluate(
    setup: TrainSetup,
    params,
    key: jax.Array,
    level: jax.Array,
    num_episodes: int,
    max_num_paths: int | None = None,
    epsilon: float | jax.Array = 0.0,
) -> jax.Array:
    """``float32[]`` success rate of ``num_episodes`` episodes on fresh layouts and tasks of
    ``level`` (``min_paths..max_num_paths`` paths; default the training range)."""
    config = setup.config
    max_num_paths = config.max_num_paths if max_num_paths is None else max_num_paths
    key_env, key_task, key_run = jax.random.split(key, 3)
    obs, env_state = reset_envs(setup, jax.random.split(key_env, num_episodes), setup.eval_params)
    level = jnp.asarray(level, jnp.int32)
    task = jax.vmap(lambda k: exact_level_task(setup, k, level, max_num_paths))(
        jax.random.split(key_task, num_episodes)
    )
    done, _ = rollout(setup, params, key_run, obs, env_state, task, setup.eval_params, epsilon)
    return done.mean(dtype=jnp.float32)


def evaluate_levels(
    trainer: Trainer,
    params: Any,
    key: jax.Array,
    levels: tuple[int, ...],
    episodes: int,
    max_num_paths: int | None = None,
    epsilon: float = 0.0,
) -> dict[int, float]:
    """Greedy (or epsilon-greedy) success rate per level on fresh layouts and fresh random tasks.

    Args:
        trainer: from ``make_train``.
        params: network parameters.
        key: PRNG key (each level gets ``fold_in(key, level)``).
        levels: levels to evaluate.
        episodes: episodes per level (static; one compile for all levels).
        max_num_paths: most paths per test task (default: the training range).
        epsilon: share of random actions; 0 (default) is greedy.

    Returns:
        ``{level: success_rate}``.
    """
    fn = jax.jit(trainer.evaluate, static_argnums=(3, 4))
    return {
        int(level): float(
            fn(params, jax.random.fold_in(key, level), jnp.int32(level), episodes, max_num_paths,
               jnp.float32(epsilon))  # fmt: skip
        )
        for level in levels
    }


def final_evaluation(
    trainer: Trainer, params: Any, episodes: int
) -> dict[str, dict[str, float]]:
    """A run's final evaluation: greedy held-out success at levels ``1..top_level``, on tasks of
    the training range of paths and on single-path tasks, with a fixed key derived from the seed
    (so every checkpoint of a seed is scored on the same episodes).

    Returns:
        ``{"success_per_level": {"1": rate, ...}, "success_per_level_single_path": {...}}``.
    """
    config = trainer.config
    levels = tuple(range(1, config.top_level + 1))
    key = jax.random.fold_in(jax.random.key(config.seed), FINAL_EVAL_KEY_SALT)
    success = evaluate_levels(trainer, params, key, levels, episodes)
    # Tasks of one path at most are the training range itself when it is one path wide: the
    # same program on the same key, so its scores are not computed twice.
    single = (
        success if config.max_num_paths == 1
        else evaluate_levels(trainer, params, key, levels, episodes, 1)
    )  # fmt: skip
    return {
        "success_per_level": {str(lv): round(s, 4) for lv, s in success.items()},
        "success_per_level_single_path": {str(lv): round(s, 4) for lv, s in single.items()},
    }
