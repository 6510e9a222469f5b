"""The shield's DQN loss on a replay batch and one gradient update of the train state.

Per-path targets (:mod:`tljax.agents.dqn`): every path of a stored task has its own
reachability value, bootstrapped from the target network at the next (or the n-th next)
observation; the loss is averaged over the paths still alive.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import optax

from tljax.agents.dqn import bootstrap_q, n_step_target, path_status, td_loss
from tljax.agents.env_sharding import split_batch
from tljax.agents.records import TrainState, Transition
from tljax.agents.replay import replay_sample
from tljax.agents.train_setup import TrainSetup, allowed
from tljax.logic import TaskState, remaining_suffixes

_suffixes = jax.vmap(remaining_suffixes)
# targets_of(reach_steps [B, P], steps [B], next_q [B, P, A], gamma) -> [B, P]
_targets_of = jax.vmap(
    jax.vmap(n_step_target, in_axes=(0, None, 0, None)), in_axes=(0, 0, 0, None)
)


def shield_loss(setup: TrainSetup, params, target_params, batch: Transition) -> jax.Array:
    """``float32[]``: the mean TD loss over the alive paths of a ``[B]`` batch.

    Args:
        setup: the run's setup (network and config).
        params: online parameters (differentiated).
        target_params: target parameters (bootstrap values).
        batch: a :class:`Transition` batch.
    """
    config, net = setup.config, setup.network
    multi_step_returns = config.n_step > 1
    task = TaskState(paths=batch.paths, pointers=batch.pointers)
    q = net.apply(params, batch.obs, _suffixes(task))  # [B, P, A]
    q_taken = jnp.take_along_axis(q, batch.action[:, None, None], axis=-1)[..., 0]  # [B, P]

    def next_q_at(obs, pointers):  # [B, P, A] target net (double DQN: [B, P, 1])
        next_suffixes = _suffixes(TaskState(paths=batch.paths, pointers=pointers))
        mask = allowed(setup, obs)
        mask = None if mask is None else mask[:, None]  # [B, 1, A]
        online = net.apply(params, obs, next_suffixes) if config.double_dqn else None
        return bootstrap_q(net.apply(target_params, obs, next_suffixes), mask, online)

    targets = None
    if not multi_step_returns or config.n_step_bound:
        completed_now = (batch.reach_steps == 1).astype(jnp.int8)
        next_q = next_q_at(batch.next_obs, batch.next_pointers)
        targets = _targets_of(completed_now, jnp.ones_like(batch.steps), next_q, config.gamma)
    if multi_step_returns:
        far_q = next_q_at(batch.far_obs, batch.far_pointers)
        far = _targets_of(batch.reach_steps, batch.steps, far_q, config.gamma)
        targets = far if targets is None else jnp.maximum(targets, far)
    alive, _ = jax.vmap(path_status)(batch.paths, batch.pointers, batch.next_pointers)
    losses = td_loss(q_taken, targets, config.loss, config.huber_delta)
    weight = alive.astype(jnp.float32)
    return (losses * weight).sum() / jnp.maximum(weight.sum(), 1.0)


def apply_update(
    setup: TrainSetup, state: TrainState, key: jax.Array
) -> tuple[TrainState, jax.Array]:
    """One gradient step on a uniform replay sample: ``(state, loss float32[])``.

    The Adam step is scaled to the mixed-phase learning rate (and its steps) once the level
    reaches ``mixed_learning_rate_from_level``; then the Polyak target update and, with
    ``ema_tau``, the Polyak average of the online parameters.
    """
    config = setup.config
    batch = split_batch(replay_sample(state.replay, key, config.batch_size))
    loss, grads = jax.value_and_grad(
        lambda params: shield_loss(setup, params, state.target_params, batch)
    )(state.params)
    updates, opt_state = setup.optimizer.update(grads, state.opt_state, state.params)
    if config.mixed_learning_rate is not None:  # Adam's step is linear in its learning rate
        start = config.mixed_learning_rate_from_level or config.top_level + 1
        mixed = config.mixed_learning_rate / config.learning_rate
        for from_iteration, rate in config.mixed_learning_rate_steps:
            later = state.iteration >= from_iteration
            mixed = jnp.where(later, rate / config.learning_rate, mixed)
        ratio = jnp.where(state.level >= start, mixed, 1.0)
        updates = jax.tree.map(lambda u: u * ratio.astype(u.dtype), updates)
    params = optax.apply_updates(state.params, updates)
    target = optax.incremental_update(params, state.target_params, config.target_tau)
    ema = state.ema_params
    if config.ema_tau is not None:
        ema = optax.incremental_update(params, ema, config.ema_tau)
    return (
        state.replace(
            params=params, target_params=target, opt_state=opt_state,
            updates=state.updates + 1, ema_params=ema,
        ),  # fmt: skip
        loss,
    )
