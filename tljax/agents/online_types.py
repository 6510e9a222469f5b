"""The online phase's pytrees: the stored transition, the running episodes, the inner loop's
carry, what an iteration reports, the world a run acts in, and the functions
:func:`tljax.agents.online.make_online` builds."""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
from flax import struct

from tljax.agents.online_config import OnlineConfig
from tljax.agents.replay import ReplayState
from tljax.logic import TaskState
from tljax.networks.reward import RewardQNetwork


class RewardTransition(struct.PyTreeNode):
    """One stored transition of ``Q_R``.

    Attributes:
        obs, next_obs: ``[H, W, C]`` observations (``next_obs`` before any reset).
        extra, next_extra: ``float32[E]`` the network's extra inputs (:func:`extra_inputs`).
        action: ``int32[]``.
        reward: ``float32[]`` the env reward (reward-shaping: plus the shaping term).
        terminated: ``bool[]`` the env terminated (a truncation bootstraps).
    """

    obs: jax.Array
    extra: jax.Array
    action: jax.Array
    reward: jax.Array
    next_obs: jax.Array
    next_extra: jax.Array
    terminated: jax.Array


class OnlineEnvs(struct.PyTreeNode):
    """The running episodes (every leaf batched over ``num_envs``).

    Attributes:
        env_state: env states.
        obs: ``[N, H, W, C]``.
        t: ``int32[N]`` steps taken in the episode.
        collected: ``bool[N]`` this episode's env reward has been paid.
        ep_return: ``float32[N]`` env reward so far.
        ep_discounted: ``float32[N]`` env reward so far discounted by ``gamma`` per step (how
            soon the reward came: the cost of following a constraint shows here, where the
            undiscounted return of a once-paid reward saturates).
        learned: TaskState ``[N, P, D]``: ``phi_hat`` (or the probe) progressed by the
            episode's letters.
        probing: ``bool[N]`` the episode follows a probe path (no ``phi_hat`` at its start).
        truth: TaskState ``[N, Pt, D]``: the true constraint, progressed likewise.
        letters: ``int8[N, T]`` letter entered at each step, -1 for none.
        actions: ``int8[N, T]`` action at each step.
        start: env states at the episode's start (to replay it for a person).
    """

    env_state: Any
    obs: jax.Array
    t: jax.Array
    collected: jax.Array
    ep_return: jax.Array
    ep_discounted: jax.Array
    learned: TaskState
    probing: jax.Array
    truth: TaskState
    letters: jax.Array
    actions: jax.Array
    start: Any


class OnlineState(struct.PyTreeNode):
    """The inner loop's whole carry (a checkpoint saves exactly this).

    Attributes:
        params, target_params, opt_state: ``Q_R``'s online and target parameters, optimiser.
        replay: ``Q_R``'s replay of :class:`RewardTransition`.
        envs: the running episodes.
        constraint: TaskState ``paths [P, D]`` (pointers 0): ``phi_hat`` as last set.
        active: ``bool[]`` whether there is a ``phi_hat`` to follow (False before the first
            refit and while it is the empty MTA).
        key: PRNG key of the next iteration.
        iteration, updates: ``int32[]`` counters.
    """

    params: Any
    target_params: Any
    opt_state: Any
    replay: ReplayState
    envs: OnlineEnvs
    constraint: TaskState
    active: jax.Array
    key: jax.Array
    iteration: jax.Array
    updates: jax.Array


class EpisodeEnd(struct.PyTreeNode):
    """What one iteration reports (stacked ``[K, N]`` by a chunk); rows where ``done`` is False
    are padding.

    Attributes:
        done: ``bool[N]`` an episode ended this iteration.
        ep_return: ``float32[N]`` its env return.
        ep_discounted: ``float32[N]`` its discounted env return.
        length: ``int32[N]`` its steps.
        letters: ``int8[N, T]`` its letters (-1 for none).
        actions: ``int8[N, T]``.
        start: env states at its start.
        violated: ``bool[N]`` its trace does not satisfy the TRUE constraint.
        satisfied_learned: ``bool[N]`` its trace satisfies ``phi_hat`` (False while inactive).
        loss: ``float32[]`` this iteration's TD loss (0 before learning starts).
        epsilon: ``float32[]``.
    """

    done: jax.Array
    ep_return: jax.Array
    ep_discounted: jax.Array
    length: jax.Array
    letters: jax.Array
    actions: jax.Array
    start: Any
    violated: jax.Array
    satisfied_learned: jax.Array
    loss: jax.Array
    epsilon: jax.Array


class OnlineWorld(struct.PyTreeNode):
    """What one online run acts in, an argument of the inner loop's functions (not closed over,
    so one compiled program serves every seed, layout family and true constraint of a shape).

    Attributes:
        env_params: the env's params (the layout family drawn from the seed,
            :func:`tljax.agents.online.online_env`).
        truth: the true constraint, ``paths int8[Pt, D]`` (pointers 0), for judging violations
            only (the agent never reads it).
    """

    env_params: Any
    truth: TaskState


class OnlineAgent(NamedTuple):
    """Pure functions built by :func:`make_online`.

    Attributes:
        config: the config.
        network: ``Q_R``'s flax module.
        env: the online env (its params are in the :class:`OnlineWorld`).
        init: ``(key, world) -> OnlineState`` (no ``phi_hat``; ``known`` starts with the truth).
        step: ``(OnlineState, shield_params, world) -> (OnlineState, EpisodeEnd)``.
        make_chunk: ``size -> chunk``, ``chunk(state, shield_params, world) -> (state,
            EpisodeEnd[size])``, a scan of ``step``.
        set_constraint: ``(state, paths int8[P, D], active bool[]) -> state``.
    """

    config: OnlineConfig
    network: RewardQNetwork
    env: Any
    init: Any
    step: Any
    make_chunk: Any
    set_constraint: Any
