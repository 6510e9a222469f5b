"""DQN pieces for the shield: per-path reachability targets and the TD loss.

Each skeleton path of a task is its own reachability problem: its reward is 1 on the step that
completes it, and only that completion is a termination. A time-limit truncation, or the episode
ending because *another* path of the task was completed, is not a termination for this path, so
its target bootstraps from the next state's value (the next observation is the pre-reset final
one). Targets are in [0, 1] like the sigmoid Q-values.

n-step returns (``PretrainConfig.n_step``): a stored transition spans ``k <= n`` steps of one
episode (fewer only where the episode ended first). A path completed at its ``m``-th step has
target ``gamma^(m - 1)``; any other live path bootstraps ``gamma^k max_a' Q(s_{t+k}, a')``. The
steps between are the behaviour policy's (no off-policy correction), as in Rainbow's n-step DQN.
"""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp
import optax

from tljax.logic import TaskState, path_lengths

LOSSES = ("mse", "huber", "bce", "log")
LOG_FLOOR = 1e-6  # "bce" and "log" losses clip values here before a log (gamma^270 at 0.95)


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
    return n_step_target(completed.astype(jnp.int32), jnp.int32(1), next_q, gamma)


def n_step_target(
    reach_steps: jax.Array, steps: jax.Array, next_q: jax.Array, gamma: float | jax.Array
) -> jax.Array:
    """One path's n-step target: ``gamma^(m - 1)`` if the path was completed on the transition's
    ``m``-th step, else ``gamma^steps * max_a' Q(s_{t+steps}, a')``.

    Args:
        reach_steps: ``int[]``, ``m`` in ``1..steps``, or 0 when the path was not completed.
        steps: ``int[]``, number of env steps the transition spans (>= 1).
        next_q: ``float[num_actions]``, target-network Q of the path's suffix at ``s_{t+steps}``.
        gamma: discount.

    Returns:
        ``float32[]`` target (``steps = 1`` gives :func:`reach_target`).
    """
    chex.assert_rank([reach_steps, steps, next_q], [0, 0, 1])
    gamma = jnp.asarray(gamma, jnp.float32)
    reached = reach_steps > 0
    reward = gamma ** (jnp.maximum(reach_steps, 1) - 1).astype(jnp.float32)
    bootstrap = gamma ** steps.astype(jnp.float32) * jnp.max(next_q).astype(jnp.float32)
    return jnp.where(reached, reward, bootstrap)


def bootstrap_q(
    target_q: jax.Array, allowed: jax.Array | None = None, online_q: jax.Array | None = None
) -> jax.Array:
    """The next-state action values a target's ``max_a'`` runs over.

    Args:
        target_q: ``float[..., A]`` target-network Q at ``s'``, in [0, 1].
        allowed: ``bool[..., A]`` (broadcastable) actions the policy may take at ``s'``; a blocked
            one gets 0, the least value in [0, 1], so it never wins the max. None: all allowed.
        online_q: ``float[..., A]`` online-network Q at ``s'`` for double DQN: the target network
            then values the online network's best allowed action. None: plain DQN.

    Returns:
        ``float[..., A]`` (plain) or ``float[..., 1]`` (double DQN), ready for ``max`` in
        :func:`n_step_target`.
    """
    if allowed is not None:
        target_q = jnp.where(allowed, target_q, 0.0)
    if online_q is None:
        return target_q
    if allowed is not None:
        online_q = jnp.where(allowed, online_q, -jnp.inf)
    best = jnp.argmax(online_q, axis=-1)
    return jnp.take_along_axis(target_q, best[..., None], axis=-1)


def n_step_window(
    pointer_history: jax.Array, lengths: jax.Array, start: jax.Array, end: jax.Array, n: int
) -> tuple[jax.Array, jax.Array]:
    """Where the n-step transition that begins at step ``start`` of an episode stops.

    Args:
        pointer_history: ``int[T + 1, P]``; row ``s`` holds the task's pointers before step ``s``
            (rows after ``end`` are ignored).
        lengths: ``int[P]`` path lengths (0 for padding rows).
        start: ``int32[]`` first step of the transition, ``< end``.
        end: ``int32[]`` number of steps the episode has (or has so far).
        n: static maximum number of steps.

    Returns:
        ``(stop, reach_steps)``: ``stop = min(start + n, end)``, the row of the bootstrap
        observation and pointers; ``reach_steps`` ``int8[P]``, ``m`` in ``1..stop - start`` when
        the path first reached its length at row ``start + m``, else 0.
    """
    chex.assert_rank([pointer_history, lengths, start, end], [2, 1, 0, 0])
    stop = jnp.minimum(start + n, end)
    rows = jnp.arange(pointer_history.shape[0], dtype=jnp.int32)[:, None]
    finished = pointer_history.astype(jnp.int32) >= lengths.astype(jnp.int32)[None]
    first = jnp.min(jnp.where(finished, rows, pointer_history.shape[0]), axis=0)  # [P]
    reached = (first > start) & (first <= stop)
    return stop, jnp.where(reached, first - start, 0).astype(jnp.int8)


def td_loss(
    q: jax.Array, target: jax.Array, kind: str = "mse", huber_delta: float = 1.0
) -> jax.Array:
    """Elementwise TD loss between ``q`` and a (stopped) ``target``, both in [0, 1].

    Args:
        q: ``float[...]`` predictions.
        target: ``float[...]`` targets.
        kind: ``"mse"`` (0.5 * squared error), ``"huber"``, ``"bce"`` (cross-entropy with soft
            targets; sharper gradients where the sigmoid saturates) or ``"log"`` (Huber between
            ``log q`` and ``log target``, both clipped to ``LOG_FLOOR``: TD error in units of
            moves, ``log gamma`` each, whatever the distance to the goal; cf. van Seijen et al.
            2019, "Using a logarithmic mapping to enable lower discount factors in RL").
        huber_delta: Huber threshold (for ``"log"``, in log units).

    Returns:
        ``float32[...]`` losses.
    """
    target = jax.lax.stop_gradient(target)
    if kind == "mse":
        return 0.5 * jnp.square(q - target)
    if kind == "huber":
        return optax.huber_loss(q, target, delta=huber_delta)
    if kind == "bce":
        q = jnp.clip(q, LOG_FLOOR, 1.0 - LOG_FLOOR)
        return -(target * jnp.log(q) + (1.0 - target) * jnp.log1p(-q))
    if kind == "log":
        log_q = jnp.log(jnp.clip(q, LOG_FLOOR, 1.0))
        return optax.huber_loss(log_q, jnp.log(jnp.clip(target, LOG_FLOOR, 1.0)), delta=huber_delta)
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
