"""Writing experience into the replay: n-step transitions of the running envs, and HER relabels.

Each running env keeps its episode so far (:class:`tljax.agents.records.EnvSlots`). Every
iteration stores, per env, the transition that began ``n_step`` steps ago and, when the episode
has just ended, its last (shorter) ones; episodes that ended unsuccessfully are also relabelled
with a task they did satisfy (:func:`tljax.agents.her.relabel_episode`).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from tljax.agents.curriculum import held_out
from tljax.agents.dqn import n_step_window
from tljax.agents.her import relabel_episode
from tljax.agents.records import EnvSlots, Transition
from tljax.agents.replay import ReplayState, replay_add
from tljax.agents.train_setup import TrainSetup
from tljax.logic import TaskState, path_lengths

_take_rows = jax.vmap(lambda x, i: x[i])  # x [B, T, ...], i [B, ...] -> x[b, i[b]]
_windows = jax.vmap(n_step_window, in_axes=(None, None, 0, None, None))  # many starts


def store_ready(
    setup: TrainSetup,
    replay: ReplayState,
    envs: EnvSlots,
    next_obs: jax.Array,
    done: jax.Array,
    t_next: jax.Array,
) -> ReplayState:
    """Stores, per env, the transition that began ``n_step`` steps ago and, where the episode
    just ended, its last ``n_step - 1`` (shorter) ones; ``[N, n_step]`` masked rows.

    Args:
        setup: the run's setup.
        replay: the buffer.
        envs: the running envs, their episode records already holding this step.
        next_obs: ``[N, H, W, C]`` observations after this step (before any reset).
        done: ``bool[N]`` episodes that ended this step.
        t_next: ``int32[N]`` steps taken in each episode, this one included.
    """
    n_envs, n = setup.config.num_envs, setup.config.n_step
    multi_step_returns = n > 1
    lag = jnp.arange(n, dtype=jnp.int32)
    starts = t_next[:, None] - n + lag[None]  # [N, n]; all of them stop at t_next
    valid = (starts >= 0) & ((lag == 0)[None] | done[:, None])
    starts = jnp.maximum(starts, 0)
    lengths = path_lengths(envs.task)  # [N, P]
    _, reach = jax.vmap(_windows, in_axes=(0, 0, 0, 0, None))(
        envs.ep_pointers, lengths, starts, t_next, n
    )

    def lagged(x):  # the same value for every lag
        return jnp.broadcast_to(x[:, None], (n_envs, n, *x.shape[1:]))

    batch = Transition(
        obs=_take_rows(envs.ep_obs, starts),
        action=_take_rows(envs.ep_actions, starts),
        next_obs=_take_rows(envs.ep_obs, starts + 1),
        paths=lagged(envs.task.paths),
        pointers=_take_rows(envs.ep_pointers, starts),
        next_pointers=_take_rows(envs.ep_pointers, starts + 1),
        steps=(t_next[:, None] - starts).astype(jnp.int8),
        reach_steps=reach,
        far_obs=lagged(next_obs) if multi_step_returns else None,
        far_pointers=lagged(envs.task.pointers) if multi_step_returns else None,
    )
    flat = jax.tree.map(lambda x: x.reshape(n_envs * n, *x.shape[2:]), batch)
    return replay_add(replay, flat, valid.reshape(-1))


def store_her(
    setup: TrainSetup,
    replay: ReplayState,
    key: jax.Array,
    envs: EnvSlots,
    failed: jax.Array,
    length: jax.Array,
) -> ReplayState:
    """Relabels up to ``her_episodes_per_iteration`` of the failed episodes and stores their
    valid prefixes as n-step transitions.

    Args:
        setup: the run's setup.
        replay: the buffer.
        key: picks the episodes and the relabels.
        envs: the running envs, their episode records complete.
        failed: ``bool[N]`` episodes that ended this step without satisfying their task.
        length: ``int32[N]`` steps of each episode.
    """
    config = setup.config
    n_envs, horizon = config.num_envs, config.max_episode_steps
    k = config.her_episodes_per_iteration
    multi_step_returns = config.n_step > 1
    key_pick, key_relabel = jax.random.split(key)
    scores = jnp.where(failed, jax.random.uniform(key_pick, (n_envs,)), -1.0)
    top_scores, picked = jax.lax.top_k(scores, k)
    picked_ok = top_scores >= 0.0
    rel = jax.vmap(relabel_episode)(
        jax.random.split(key_relabel, k),
        envs.task.paths[picked],
        envs.ep_letters[picked],
        length[picked],
    )
    ep_obs = envs.ep_obs[picked]  # [k, T + 1, ...]
    starts = jnp.arange(horizon, dtype=jnp.int32)
    ends = rel.keep.sum(axis=1, dtype=jnp.int32)  # [k] steps of the relabelled episodes
    lengths = path_lengths(TaskState(paths=rel.paths, pointers=rel.pointers[:, 0]))  # [k, P]
    stop, reach = jax.vmap(_windows, in_axes=(0, 0, None, 0, None))(
        rel.pointers, lengths, starts, ends, config.n_step
    )  # [k, T] each
    stop = jnp.maximum(stop, starts + 1)  # rows past the end are dropped below
    batch = Transition(
        obs=ep_obs[:, :-1],
        action=envs.ep_actions[picked],
        next_obs=ep_obs[:, 1:],
        paths=jnp.broadcast_to(rel.paths[:, None], (k, horizon, *rel.paths.shape[1:])),
        pointers=rel.pointers[:, :-1],
        next_pointers=rel.pointers[:, 1:],
        steps=(stop - starts).astype(jnp.int8),
        reach_steps=reach,
        far_obs=_take_rows(ep_obs, stop) if multi_step_returns else None,
        far_pointers=_take_rows(rel.pointers, stop) if multi_step_returns else None,
    )
    valid = rel.keep & picked_ok[:, None]
    if config.holdout:  # a relabelled path must not leak a held-out test path into training
        new_paths = jnp.take_along_axis(rel.paths, rel.replaced[:, None, None], axis=1)[:, 0]
        valid = valid & ~held_out(new_paths, setup.num_letters)[:, None]
    flat = jax.tree.map(lambda x: x.reshape(k * horizon, *x.shape[2:]), batch)
    return replay_add(replay, flat, valid.reshape(-1))
