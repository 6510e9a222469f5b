"""DQN pieces for the shield: per-path reachability targets and the TD loss.

Each skeleton path of a task is its own reachability problem: its reward is 1 on the step that
completes it, and only that completion is a termination. A time-limit truncation, or the episode
ending because *another* path of the task was completed, is not a termination for this path, so
its target bootstraps from the next state's value (the next observation is the pre-reset final
one). Targets are in [0, 1] like the sigmoid Q-values.
"""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp
import optax

from tljax.logic import TaskState, path_lengths

LOSSES = ("mse", "huber", "bce")


def reach_target(
    completed: jax.Array, next_q: jax.Array, gamma: float | jax.Array
) -> jax.Array:
    """One path's Q-learning target: ``r + gamma * (1 - completed) * max_a' Q(s', a')``.

    ``r = completed``: the reward is 1 exactly on the completing step. Truncation does not enter
    (it never zeroes the bootstrap).

    Args:
        completed: ``bool[]``, this transition finished the path (termination).
        next_q: ``float[num_actions]``, target-network Q of the path's next suffix at ``s'``.
        gamma: discount.

    Returns:
        ``float32[]`` target.
    """
    chex.assert_rank([completed, next_q], [0, 1])
    done = completed.astype(jnp.float32)
    return done + gamma * (1.0 - done) * jnp.max(next_q).astype(jnp.float32)


def td_loss(
    q: jax.Array, target: jax.Array, kind: str = "mse", huber_delta: float = 1.0
) -> jax.Array:
    """Elementwise TD loss between ``q`` and a (stopped) ``target``, both in [0, 1].

    Args:
        q: ``float[...]`` predictions.
        target: ``float[...]`` targets.
        kind: ``"mse"`` (0.5 * squared error), ``"huber"`` or ``"bce"`` (cross-entropy with soft
            targets; sharper gradients where the sigmoid saturates).
        huber_delta: Huber threshold.

    Returns:
        ``float32[...]`` losses.
    """
    target = jax.lax.stop_gradient(target)
    if kind == "mse":
        return 0.5 * jnp.square(q - target)
    if kind == "huber":
        return optax.huber_loss(q, target, delta=huber_delta)
    if kind == "bce":
        q = jnp.clip(q, 1e-6, 1.0 - 1e-6)
        return -(target * jnp.log(q) + (1.0 - target) * jnp.log1p(-q))
    raise ValueError(f"loss must be one of {LOSSES}, got {kind!r}")


def path_status(paths: jax.Array, pointers: jax.Array, next_pointers: jax.Array):
    """Which paths are alive before a step and which the step completed.

    Args:
        paths: ``int8[num_paths, max_depth]``.
        pointers: ``int8[num_paths]`` before the step.
        next_pointers: ``int8[num_paths]`` after the step.

    Returns:
        ``(alive, completed)``, both ``bool[num_paths]``: ``alive`` = a real path not yet finished
        before the step (only those carry a loss); ``completed`` = alive and finished by the step.
    """
    lengths = path_lengths(TaskState(paths=paths, pointers=pointers))
    alive = (lengths > 0) & (pointers.astype(jnp.int32) < lengths)
    completed = alive & (next_pointers.astype(jnp.int32) >= lengths)
    return alive, completed
