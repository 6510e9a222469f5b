"""The shield as a reusable policy: load a saved shield, its task values and its action choice.

One definition serves pre-training (:func:`tljax.agents.pretrain.make_train`), ``evaluate-shield``,
the experiments and the online phase (:mod:`tljax.agents.online`):

* :func:`load_shield` restores ``(network, params, config)`` from a checkpoint dir;
* :func:`task_q` gives ``Q_s(s, a; task)`` for batched observations and tasks: the max over each
  task's remaining paths of the per-path reachability;
* :func:`allowed_actions`, :func:`greedy`, :func:`uniform_action` and :func:`act` are the masked
  greedy / epsilon-greedy choice. Keys are passed in; the same keys give the same actions.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp

from tljax.agents.config import PretrainConfig
from tljax.logic import TaskState, remaining_suffixes
from tljax.networks.shield import ShieldQNetwork, task_value


def build_network(config: PretrainConfig, num_actions: int, num_letters: int) -> ShieldQNetwork:
    """The shield network that ``config`` describes, for an env of these sizes."""
    return ShieldQNetwork(
        num_actions=num_actions,
        num_letters=num_letters,
        path_encoder=config.path_encoder,
        features=config.features,
        obs_features=config.obs_features,
        hidden=config.hidden,
        gnn_rounds=config.gnn_rounds,
        task_planes=config.task_planes,
        conv_strides=config.conv_strides,
    )


def load_shield(directory: str) -> tuple[ShieldQNetwork, Any, PretrainConfig]:
    """A saved shield: ``(network, params, config)``.

    Args:
        directory: a ``pretrain --out`` dir, its ``checkpoints/``, or a params-only shield such
            as ``pretrained/letter-shield``.

    Returns:
        The network (for the env the shield was trained on), its parameters (the exported ones:
        the weight average where the run kept one) and the run's config.

    Raises:
        ValueError: no checkpoint there, or it is damaged.
    """
    from tljax.agents import checkpoint
    from tljax.agents.pretrain import make_env

    params, meta = checkpoint.restore_params(checkpoint.checkpoints_in(directory))
    config = PretrainConfig.from_dict(meta["config"])
    env, _ = make_env(config.env, config.max_episode_steps)
    return build_network(config, int(env.num_actions), int(env.num_letters)), params, config


def task_q(network: Any, params: Any, obs: jax.Array, task: TaskState) -> jax.Array:
    """Task values ``Q_s(s, a; task)`` of a batch.

    Args:
        network: a :class:`ShieldQNetwork` (or an ensemble with the same ``apply``).
        params: its parameters.
        obs: ``[N, H, W, C]`` observations.
        task: task states with ``paths [N, P, D]`` and ``pointers [N, P]``.

    Returns:
        ``float32[N, A]``: the max over each task's remaining (unfinished) paths of the per-path
        reachability; 0 where a task has no remaining path.
    """
    suffixes = jax.vmap(remaining_suffixes)(task)
    path_q = network.apply(params, obs, suffixes)
    return task_value(path_q, suffixes[..., 0] >= 0)


def allowed_actions(env: Any, env_params: Any, obs: jax.Array, enabled: bool) -> jax.Array | None:
    """``bool[..., A]`` the actions a policy may take at ``obs``; None (all) unless ``enabled``.

    With ``enabled`` (a shield trained with ``mask_blocked_actions``), the moves that change the
    agent's cell (``env.action_mask``); a state with no such move keeps them all.
    """
    if not enabled:
        return None
    mask = env.action_mask(obs, env_params)
    return mask | ~mask.any(axis=-1, keepdims=True)


def linear_epsilon(
    iteration: jax.Array, start: float, end: float, decay_iterations: int
) -> jax.Array:
    """``float32[]`` epsilon falling linearly from ``start`` to ``end`` over ``decay_iterations``
    iterations, then ``end``."""
    frac = jnp.clip(iteration.astype(jnp.float32) / decay_iterations, 0.0, 1.0)
    return jnp.float32(start) + frac * jnp.float32(end - start)


def masked(q: jax.Array, mask: jax.Array | None, fill: float) -> jax.Array:
    """``q`` with the disallowed actions set to ``fill``."""
    return q if mask is None else jnp.where(mask, q, fill)


def greedy(key: jax.Array, q: jax.Array, mask: jax.Array | None = None) -> jax.Array:
    """``int32[...]`` argmax of ``q [..., A]`` over the allowed actions, ties broken at random."""
    # Tiny noise breaks ties at random (an untrained net is nearly flat).
    noise = 1e-6 * jax.random.uniform(key, q.shape)
    return jnp.argmax(masked(q + noise, mask, -jnp.inf), axis=-1).astype(jnp.int32)


def uniform_action(
    key: jax.Array, mask: jax.Array | None, count: int, num_actions: int
) -> jax.Array:
    """``int32[count]`` random actions, uniform over the allowed ones (``mask [count, A]``)."""
    if mask is None:
        return jax.random.randint(key, (count,), 0, num_actions, jnp.int32)
    logits = jnp.where(mask, 0.0, -jnp.inf)
    return jax.random.categorical(key, logits, axis=-1).astype(jnp.int32)


def act(
    key: jax.Array, q: jax.Array, mask: jax.Array | None, epsilon: float | jax.Array = 0.0
) -> jax.Array:
    """``int32[N]`` greedy actions on ``q [N, A]``, uniform random with probability ``epsilon``.

    The exploration draws use keys folded from ``key``, so ``epsilon = 0`` takes exactly the
    actions of ``greedy(key, q, mask)``.
    """
    action = greedy(key, q, mask)
    key_eps, key_rand = jax.random.split(jax.random.fold_in(key, 1))
    explore = jax.random.uniform(key_eps, action.shape) < epsilon
    random_action = uniform_action(key_rand, mask, action.shape[0], q.shape[-1])
    return jnp.where(explore, random_action, action)
