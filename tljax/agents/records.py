"""The records of shield pre-training: stored transitions, running envs, the train state, metrics.

All are immutable pytrees (``flax.struct``); :class:`TrainState` is the whole carry of the
training loop, so a checkpoint of it resumes a run exactly.
"""

from __future__ import annotations

from typing import Any

import jax
from flax import struct

from tljax.agents.replay import ReplayState
from tljax.logic import TaskState


class Transition(struct.PyTreeNode):
    """One stored transition of a task-conditioned episode: step ``t`` and, for n-step returns,
    the ``steps`` steps from ``t``.

    Attributes:
        obs: ``[H, W, C]`` observation before step ``t``.
        action: ``int32[]`` action at step ``t``.
        next_obs: ``[H, W, C]`` observation after step ``t`` (pre-reset at an episode's end).
        paths: ``int8[max_paths, max_depth]`` the task's paths.
        pointers: ``int8[max_paths]`` task progress before step ``t``.
        next_pointers: ``int8[max_paths]`` task progress after step ``t``.
        steps: ``int8[]`` steps spanned, ``1..n_step`` (fewer than ``n_step`` only where the
            episode ended first).
        reach_steps: ``int8[max_paths]`` ``m`` when the path was completed on the ``m``-th
            step, else 0 (:func:`tljax.agents.dqn.n_step_window`).
        far_obs: ``[H, W, C]`` observation after ``steps`` steps; None when ``n_step == 1``.
        far_pointers: ``int8[max_paths]`` task progress after ``steps`` steps; None when
            ``n_step == 1``.
    """

    obs: jax.Array
    action: jax.Array
    next_obs: jax.Array
    paths: jax.Array
    pointers: jax.Array
    next_pointers: jax.Array
    steps: jax.Array
    reach_steps: jax.Array
    far_obs: jax.Array | None = None
    far_pointers: jax.Array | None = None


class EnvSlots(struct.PyTreeNode):
    """The running envs (all leaves batched over ``num_envs``).

    Attributes:
        env_state: env states.
        obs: ``[N, H, W, C]`` current observations.
        task: TaskState with ``paths [N, P, D]``, ``pointers [N, P]``.
        t: ``int32[N]`` steps taken in the current episode.
        ep_obs: ``[N, T + 1, H, W, C]`` observations of the current episode (``ep_obs[t + 1]`` is
            the observation after step ``t``).
        ep_actions: ``int32[N, T]``.
        ep_letters: ``int8[N, T]`` letter entered at each step, -1 for none.
        ep_pointers: ``int8[N, T + 1, P]`` task pointers before each step (``ep_pointers[t + 1]``
            after step ``t``).
    """

    env_state: Any
    obs: jax.Array
    task: TaskState
    t: jax.Array
    ep_obs: jax.Array
    ep_actions: jax.Array
    ep_letters: jax.Array
    ep_pointers: jax.Array


class TrainState(struct.PyTreeNode):
    """The whole training carry (a checkpoint saves exactly this).

    Attributes:
        params, target_params: online and target network parameters.
        opt_state: optax state.
        replay: the replay buffer of :class:`Transition`.
        envs: the running envs.
        key: PRNG key for the next iteration.
        iteration, updates: ``int32[]`` counters.
        level: ``int32[]`` curriculum level (``top_level + 1`` = mixed phase).
        last_eval: ``float32[]`` latest in-loop evaluation success (-1 before the first).
        episodes, successes: ``int32[]`` finished and successful training episodes.
        ema_params: with ``config.ema_tau``, the running average of ``params`` (the exported
            shield, see :func:`shield_params`); None without.
    """

    params: Any
    target_params: Any
    opt_state: Any
    replay: ReplayState
    envs: EnvSlots
    key: jax.Array
    iteration: jax.Array
    updates: jax.Array
    level: jax.Array
    last_eval: jax.Array
    episodes: jax.Array
    successes: jax.Array
    ema_params: Any = None


def shield_params(state: TrainState) -> Any:
    """The parameters a run exports as its shield: the weight average when the run keeps one
    (``config.ema_tau``), else the online parameters."""
    return state.params if state.ema_params is None else state.ema_params


class Metrics(struct.PyTreeNode):
    """Per-iteration metrics (stacked by the scan).

    Attributes:
        loss: ``float32[]`` mean TD loss of this iteration's updates (0 before learning starts).
        level: ``int32[]`` level after this iteration.
        eval_success: ``float32[]`` evaluation success this iteration, -1 when none ran.
        eval_level: ``int32[]`` level that evaluation used (-1 when none ran).
        finished, succeeded: ``int32[]`` training episodes that ended / succeeded this iteration.
        epsilon: ``float32[]``.
        q_mean: ``float32[]`` mean acting task value (a sanity signal).
        ema_eval_success: ``float32[]`` the weight average's success on the evaluation's
            episodes, -1 when none ran or no average is kept.
    """

    loss: jax.Array
    level: jax.Array
    eval_success: jax.Array
    eval_level: jax.Array
    finished: jax.Array
    succeeded: jax.Array
    epsilon: jax.Array
    q_mean: jax.Array
    ema_eval_success: jax.Array
