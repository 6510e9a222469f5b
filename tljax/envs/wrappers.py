"""Wrappers: auto-reset (keeping the final observation) and a temporal-logic task carrier.

Typical stacks::

    env, params = tljax.envs.make("Letter-7x7")
    env = TaskWrapper(env, mode="pretrain")          # task state carried in env state
    params = env.default_params()
    params = env.make_layout_pool(key, params, 4096)  # optional: cheap resets
    env = AutoResetWrapper(env)                       # same params
"""

from __future__ import annotations

from typing import Any, Literal

import jax
import jax.numpy as jnp
from flax import struct

from tljax.envs.masked_reset import masked_reset
from tljax.envs.types import Environment, Wrapper
from tljax.logic import MTA, PAD, TaskState, encode, progress, sample_task, satisfied


def _select(pred: jax.Array, on_true: Any, on_false: Any) -> Any:
    return jax.tree.map(lambda a, b: jnp.where(pred, a, b), on_true, on_false)


class AutoResetWrapper(Wrapper):
    """Resets an episode as soon as it ends; the returned observation starts the next episode.

    ``info["final_observation"]`` holds the observation of the state the step reached (before the
    reset), for bootstrapping a truncated step. ``reward``, ``terminated`` and ``truncated`` are
    those of the finished step.

    Cost of the reset under ``vmap``, by ``reset``:

    * ``"masked"`` (default): only the envs that are done are reset (:mod:`masked_reset`), so
      sampling fresh layouts costs in proportion to the episodes that end. Unbatched it is a
      ``lax.cond``.
    * ``"select"``: the reset is computed for every env and selected, the plain reading; cheap
      only when the reset is (a layout pool from ``make_layout_pool`` makes it a gather).
    * ``"cond"``: ``lax.cond``; under ``vmap`` this is a select again.

    All three give the same states for the same keys.

    Args:
        env: the env to wrap.
        reset: ``"masked"``, ``"select"`` or ``"cond"``.
        use_cond: shorthand for ``reset="cond"``.

    Raises:
        ValueError: an unknown ``reset``.
    """

    RESETS = ("masked", "select", "cond")

    def __init__(self, env: Environment, reset: str = "masked", use_cond: bool = False):
        if reset not in self.RESETS:
            raise ValueError(f"reset must be one of {self.RESETS}, got {reset!r}")
        super().__init__(env)
        self.reset_mode = "cond" if use_cond else reset
        self._masked_reset = masked_reset(env.reset_state)

    def step_state(self, key, state, action, params):
        if self.env.step_uses_key:
            key_step, key_reset = jax.random.split(key)
        else:  # a deterministic step ignores its key, so the reset may have it all
            key_step = key_reset = key
        stepped, reward, terminated, truncated, info = self.env.step_state(
            key_step, state, action, params
        )
        done = terminated | truncated
        if self.reset_mode == "masked":
            state = self._masked_reset(done, key_reset, params, stepped)
        elif self.reset_mode == "cond":
            state = jax.lax.cond(
                done, lambda: self.env.reset_state(key_reset, params), lambda: stepped
            )
        else:
            state = _select(done, self.env.reset_state(key_reset, params), stepped)
        # Unused final observations are removed by XLA's dead-code elimination.
        info = dict(info, final_observation=self.env.get_obs(stepped, params))
        return state, reward, terminated, truncated, info


def task_step(
    task: TaskState,
    letter: jax.Array,
    env_reward: jax.Array,
    env_terminated: jax.Array,
    env_truncated: jax.Array,
    mode: Literal["pretrain", "online"] = "pretrain",
) -> tuple[TaskState, jax.Array, jax.Array, jax.Array, jax.Array]:
    """The episode rules of a task over one env step (unbatched; ``jax.vmap`` it for [N]).

    The task advances on the entered ``letter`` (int[], -1: none). ``"pretrain"``: reward 1.0 on
    satisfying the task, which terminates the episode (and only it does); an env termination or
    truncation with the task unsatisfied is a truncation, since the task's value does not end
    there. ``"online"``: the env's reward, termination and truncation.

    Returns:
        ``(task, satisfied bool[], reward float32[] (online: the env's as it is), terminated
        bool[], truncated bool[])``.

    Raises:
        ValueError: an unknown ``mode``.
    """
    if mode not in ("pretrain", "online"):
        raise ValueError(f"mode must be 'pretrain' or 'online', got {mode!r}")
    task = progress(task, letter)
    done_task = satisfied(task)
    if mode == "pretrain":
        return (task, done_task, done_task.astype(jnp.float32), done_task,
                (env_truncated | env_terminated) & ~done_task)  # fmt: skip
    return task, done_task, env_reward, env_terminated, env_truncated


class TaskParams(struct.PyTreeNode):
    """Parameters of :class:`TaskWrapper`.

    Attributes:
        env: the wrapped env's params.
        min_length: int32[], shortest sampled path (a curriculum level sets min = max = level).
        max_length: int32[], longest sampled path.
        min_paths: int32[], fewest sampled paths.
        max_num_paths: int32[], most sampled paths.
        task: a given :class:`TaskState` (``paths`` int8[max_paths, max_depth]).
        use_given_task: bool[], reset to ``task`` instead of sampling one.
    """

    env: Any
    min_length: jax.Array
    max_length: jax.Array
    min_paths: jax.Array
    max_num_paths: jax.Array
    task: TaskState
    use_given_task: jax.Array


class TaskEnvState(struct.PyTreeNode):
    """State of :class:`TaskWrapper`: the env's state and the task's progress.

    Attributes:
        env: the wrapped env's state.
        task: the :class:`TaskState` (pointers advanced by every entered letter).
    """

    env: Any
    task: TaskState


class TaskWrapper(Wrapper):
    """Carries a skeleton-path task through the episode, advancing it on each entered letter.

    ``mode="pretrain"`` (shield pre-training): reward is 1.0 on the step the task becomes
    satisfied, and ``terminated`` is True then (only then). The env's reward is ignored; an env
    termination that is not task satisfaction (the Maze target letter) is reported as a
    truncation, since the task's value does not end there. ``default_params`` turns the Maze's
    ``terminate_on_target`` off in this mode.

    ``mode="online"``: reward, ``terminated`` and ``truncated`` are the env's; the episode goes on
    after the task is satisfied. ``info["violation"]`` is True on the step an episode ends
    (terminated or truncated) with the task unsatisfied, i.e. the trace violated the constraint.

    Both modes add ``info["satisfied"]`` (bool[], after this step's letter) and ``info["task"]``
    (the task state after this step, before any auto-reset). The observation is the env's; the
    task is read from ``state.task`` (e.g. ``tljax.logic.remaining_suffixes(state.task)``).

    Args:
        env: the env to wrap.
        mode: ``"pretrain"`` or ``"online"``.
        max_paths: rows of the task encoding.
        max_depth: longest path.

    Raises:
        ValueError: unknown ``mode`` or sizes below 1.
    """

    def __init__(
        self,
        env: Environment,
        mode: Literal["pretrain", "online"] = "pretrain",
        max_paths: int = 16,
        max_depth: int = 5,
    ):
        if mode not in ("pretrain", "online"):
            raise ValueError(f"mode must be 'pretrain' or 'online', got {mode!r}")
        if max_paths < 1 or max_depth < 1:
            raise ValueError(f"max_paths and max_depth must be >= 1, got {max_paths}, {max_depth}")
        super().__init__(env)
        self.mode = mode
        self.max_paths = max_paths
        self.max_depth = max_depth

    def default_params(self) -> TaskParams:
        env_params = self.env.default_params()
        if self.mode == "pretrain" and hasattr(env_params, "terminate_on_target"):
            env_params = env_params.replace(terminate_on_target=jnp.bool_(False))
        empty = TaskState(
            paths=jnp.full((self.max_paths, self.max_depth), PAD, jnp.int8),
            pointers=jnp.zeros((self.max_paths,), jnp.int8),
        )
        return TaskParams(
            env=env_params,
            min_length=jnp.int32(1),
            max_length=jnp.int32(self.max_depth),
            min_paths=jnp.int32(1),
            max_num_paths=jnp.int32(self.max_paths),
            task=empty,
            use_given_task=jnp.bool_(False),
        )

    def with_level(self, params: TaskParams, level: int | jax.Array) -> TaskParams:
        """``params`` sampling paths of exactly ``level`` letters (a curriculum level).

        Raises:
            ValueError: a concrete ``level`` outside ``1..max_depth``.
        """
        if isinstance(level, int) and not 1 <= level <= self.max_depth:
            raise ValueError(f"level must be in 1..{self.max_depth}, got {level}")
        level = jnp.asarray(level, jnp.int32)
        return params.replace(min_length=level, max_length=level)

    def with_task(self, params: TaskParams, task: TaskState | MTA | str) -> TaskParams:
        """``params`` that reset every episode to the given task (an MTA, its text, or a state).

        Raises:
            ValueError: the task's letters are not ``num_letters`` long alphabet indices, or it
                does not fit the encoding.
        """
        if isinstance(task, str):
            task = MTA.parse(task, "abcdefghijklmnopqrstuvwxyz"[: self.num_letters])
        if isinstance(task, MTA):
            if len(task.alphabet) != self.num_letters:
                raise ValueError(
                    f"task alphabet {task.alphabet!r} must have num_letters={self.num_letters} "
                    "letters"
                )
            task = encode(task, max_paths=self.max_paths, max_depth=self.max_depth)
        if task.paths.shape != (self.max_paths, self.max_depth):
            raise ValueError(
                f"task.paths shape {task.paths.shape} != ({self.max_paths}, {self.max_depth})"
            )
        return params.replace(task=task, use_given_task=jnp.bool_(True))

    def make_layout_pool(self, key: jax.Array, params: TaskParams, size: int) -> TaskParams:
        """``params`` whose env params hold a pool of ``size`` layouts."""
        return params.replace(env=self.env.make_layout_pool(key, params.env, size))

    def observation_shape(self, params: TaskParams | None = None) -> tuple[int, int, int]:
        return self.env.observation_shape(None if params is None else params.env)

    def reset_state(self, key: jax.Array, params: TaskParams) -> TaskEnvState:
        key_env, key_task = jax.random.split(key)
        env_state = self.env.reset_state(key_env, params.env)
        sampled = sample_task(
            key_task,
            num_letters=self.num_letters,
            max_paths=self.max_paths,
            max_depth=self.max_depth,
            min_length=params.min_length,
            max_length=params.max_length,
            min_paths=params.min_paths,
            max_num_paths=params.max_num_paths,
        )
        given = params.task.replace(pointers=jnp.zeros_like(params.task.pointers))
        task = _select(params.use_given_task, given, sampled)
        return TaskEnvState(env=env_state, task=task)

    def step_state(self, key, state: TaskEnvState, action, params: TaskParams):
        env_state, env_reward, env_terminated, env_truncated, info = self.env.step_state(
            key, state.env, action, params.env
        )
        task, done_task, reward, terminated, truncated = task_step(
            state.task, info["letter"], env_reward, env_terminated, env_truncated, self.mode
        )
        if self.mode == "online":
            info = dict(info, violation=(terminated | truncated) & ~done_task)
        info = dict(info, satisfied=done_task, task=task)
        return TaskEnvState(env=env_state, task=task), reward, terminated, truncated, info

    def get_obs(self, state: TaskEnvState, params: TaskParams) -> jax.Array:
        return self.env.get_obs(state.env, params.env)

    def action_mask(self, obs: jax.Array, params: TaskParams) -> jax.Array:
        return self.env.action_mask(obs, params.env)

    def render(self, state: TaskEnvState, params: TaskParams) -> jax.Array:
        return self.env.render(state.env, params.env)

    def render_ascii(self, state: TaskEnvState, params: TaskParams) -> str:
        import numpy as np

        alphabet = "abcdefghijklmnopqrstuvwxyz"[: self.num_letters]
        rows = []
        for path, pointer in zip(
            np.asarray(state.task.paths), np.asarray(state.task.pointers), strict=True
        ):
            if path[0] < 0:
                continue
            text = "".join(alphabet[i] for i in path if i >= 0)
            rows.append(f"{text[:pointer]}^{text[pointer:]}")
        return self.env.render_ascii(state.env, params.env) + "\ntask: " + " | ".join(rows)
