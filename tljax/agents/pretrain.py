"""Offline shield pre-training: DQN with temporal-logic HER and a curriculum, as one lax.scan.

``make_train(config)`` returns a :class:`Trainer` of pure functions. One *iteration* (``step``):

1. act in all ``num_envs`` envs, epsilon-greedy on the task value ``max_paths Q_s``;
2. step the envs, progress each task on the entered letter; an episode ends on success (a
   termination) or at ``max_episode_steps`` (a truncation); store every transition as an
   ``n_step`` transition once its ``n_step`` steps are known (the last steps of an episode are
   stored shorter, when it ends);
3. relabel up to ``her_episodes_per_iteration`` of the episodes that just ended unsuccessfully
   (:mod:`tljax.agents.her`) and store their valid prefix;
4. reset finished envs with a fresh layout and a task of the current level;
5. one or more DQN updates on uniform replay samples (per-path targets, :mod:`tljax.agents.dqn`),
   Polyak target update (and, with ``ema_tau``, a Polyak average of the online params);
6. every ``eval_every`` iterations, evaluate greedily on fresh layouts and fresh random tasks of
   the current level, and promote the level when success exceeds ``promote_threshold`` (the
   average, when kept, is scored on the same episodes but does not steer the curriculum).

With ``config.holdout`` (default) training tasks and HER relabels never contain a held-out path
and test tasks consist of held-out paths only (:mod:`tljax.agents.curriculum`), so evaluation is
on tasks the shield never trained on (for levels >= 2).

Everything, keys included, lives in :class:`TrainState`, so running ``n`` iterations in chunks of
any size gives the same state, and a checkpointed state resumes bit-exactly.

The stages are top-level functions of a :class:`~tljax.agents.train_setup.TrainSetup` (the
config, env, network and optimiser, fixed before tracing): :mod:`tljax.agents.records` (the
pytrees), :mod:`tljax.agents.losses`, :mod:`tljax.agents.storage` (n-step rows and HER),
:mod:`tljax.agents.evaluation` and :mod:`tljax.agents.train_step` (init, iteration, chunk).
This module binds them into a :class:`Trainer`.
"""

from __future__ import annotations

from collections.abc import Callable
from functools import cache, partial
from typing import Any, NamedTuple

import jax

from tljax.agents import evaluation, train_step
from tljax.agents.config import PretrainConfig
from tljax.agents.records import EnvSlots, Metrics, TrainState, Transition, shield_params
from tljax.agents.train_setup import (
    TrainSetup,
    act,
    build_setup,
    epsilon_at,
    make_env,
    sample_level_task,
    task_q,
    training_env_params,
)
from tljax.logic import TaskState
from tljax.networks.shield import ShieldEnsemble, ShieldQNetwork

__all__ = [  # the records and helpers are re-exported: callers import them from here
    "EnvSlots",
    "Metrics",
    "TrainSetup",
    "TrainState",
    "Trainer",
    "Transition",
    "epsilon_at",
    "make_env",
    "make_train",
    "shield_params",
    "training_env_params",
]


class Trainer(NamedTuple):
    """Pure functions built by :func:`make_train`.

    Attributes:
        config: the config they were built from.
        network: the flax module (a :class:`ShieldEnsemble` of them with ``ensemble > 1``).
        init: ``(key, level=None) -> TrainState``, a fresh state whose curriculum (and first
            tasks) start at ``level`` (``int32[]``; None: ``config.start_level``).
        step: ``TrainState -> (TrainState, Metrics)``, one iteration.
        run: ``(TrainState, num_iterations) -> (TrainState, Metrics[num_iterations])``, a scan of
            ``step`` (``num_iterations`` static).
        make_chunk: ``(size, *, seeds=False) -> chunk`` where ``chunk(state, n, updates_from=0)
            -> (TrainState, Metrics[size])`` runs the first ``n <= size`` iterations of a scan
            of static length ``size`` (``n`` is traced: one compile serves every ``n``; metrics
            of skipped iterations are zeros with ``level = -1``), taking no update in iterations
            before ``updates_from`` (traced too; the refill of a new replay, see
            :func:`tljax.agents.runner.pretrain`). With ``seeds=True`` the state is a stack of
            independent runs (``jax.vmap(init)(keys)``, leading axis ``[num_seeds]``) stepped
            together under ``vmap``; metrics get a ``[size, num_seeds]`` shape. All seeds share
            the iteration counter, so the update and evaluation conditionals stay conditionals;
            each seed equals its own single-seed run up to float rounding. The same arguments
            give the same function object, so jitting it again reuses its trace.
        train: ``key -> (TrainState, Metrics[total_iterations])``, pure and jittable end to end.
        evaluate: ``(params, key, level, num_episodes, max_num_paths=None, epsilon=0.0) ->
            float32[]`` greedy (with ``epsilon > 0``: epsilon-greedy) success rate within
            ``max_episode_steps`` on fresh layouts and fresh random tasks whose paths all have
            length ``level``, with ``min_paths..max_num_paths`` paths (default: the training
            range); ``num_episodes`` and ``max_num_paths`` static. The in-loop evaluation and
            the curriculum use greedy.
        act: ``(params, key, obs [N, ...], task, epsilon=0.0) -> int32[N]``, the shield's
            policy: greedy on the task value ``max_paths Q_s``, random with probability
            ``epsilon``; with ``mask_blocked_actions`` only among the env's ``action_mask``.
        rollout: ``(params, key, obs, env_state, task, env_params, epsilon=0.0) -> (done
            bool[N], env_states [T, N, ...])``, ``act`` for ``max_episode_steps`` steps.
        task_q: ``(params, obs [N, ...], task) -> float[N, A]``, the task values ``act`` is
            greedy on (max over the task's remaining paths of ``Q_s``).
        sample_level_task: ``(key, level) -> TaskState`` training task of a level.
    """

    config: PretrainConfig
    network: ShieldQNetwork | ShieldEnsemble
    init: Callable[..., TrainState]
    step: Callable[[TrainState], tuple[TrainState, Metrics]]
    run: Callable[[TrainState, int], tuple[TrainState, Metrics]]
    make_chunk: Callable[..., Callable[..., tuple[TrainState, Metrics]]]
    train: Callable[[jax.Array], tuple[TrainState, Metrics]]
    evaluate: Callable[..., jax.Array]
    act: Callable[..., jax.Array]
    rollout: Callable[..., tuple[jax.Array, Any]]
    sample_level_task: Callable[[jax.Array, jax.Array], TaskState]
    task_q: Callable[[Any, jax.Array, TaskState], jax.Array]


def state_template(config: PretrainConfig) -> TrainState:
    """The shapes of ``config``'s train state (``jax.ShapeDtypeStruct`` leaves), what
    :func:`tljax.agents.checkpoint.restore_state` takes. The whole set-up is traced abstractly,
    so the layout pool is not built (about 3 s of 8192 Maze layouts saved per call)."""
    return jax.eval_shape(lambda key: make_train(config).init(key), jax.random.key(config.seed))


def make_train(config: PretrainConfig, env=None, env_params=None, ensemble: int = 1) -> Trainer:
    """Builds the pre-training functions for ``config``.

    Args:
        config: the run's config (not mutated).
        env, env_params: an env obeying the tljax env contract; by default
            ``make_env(config.env, config.max_episode_steps)``. Training resets draw from a
            layout pool built from ``env_params`` (see :func:`training_env_params`); evaluation
            uses ``env_params`` itself.
        ensemble: ``k > 1``: the shield is the mean reachability of ``k`` networks of the
            config's shape, with parameters stacked on a leading ``[k]`` axis
            (:class:`tljax.networks.ShieldEnsemble`); ``evaluate-shield`` scores saved shields
            together this way.

    Returns:
        A :class:`Trainer`.

    Raises:
        ValueError: ``ensemble < 1``, or ``mask_blocked_actions`` on an env without
            ``action_mask``.
    """
    setup = build_setup(config, env, env_params, ensemble)

    def train(key):
        return train_step.run(setup, train_step.init_state(setup, key), config.total_iterations)

    return Trainer(
        config=config,
        network=setup.network,
        init=partial(train_step.init_state, setup),
        step=partial(train_step.step, setup),
        run=partial(train_step.run, setup),
        make_chunk=cache(partial(train_step.make_chunk, setup)),
        train=train,
        evaluate=partial(evaluation.evaluate, setup),
        act=partial(act, setup),
        rollout=partial(evaluation.rollout, setup),
        sample_level_task=partial(sample_level_task, setup),
        task_q=partial(task_q, setup),
    )
