"""The env API shared by every tljax grid world: actions, positions and the ``Environment`` base.

Conventions (fixed for all of ``tljax.envs``):

* A position is ``int32[2]`` holding ``(row, col)``; row 0 is the top of the picture.
* Actions are ``0 = up, 1 = down, 2 = left, 3 = right`` (:data:`ACTION_NAMES`).
* ``reset(key, params) -> (obs, state)`` and
  ``step(key, state, action, params) -> (obs, state, reward, terminated, truncated, info)`` are
  pure functions (gymnax style, with ``terminated`` and ``truncated`` kept apart). The env object
  holds only static sizes; every layout lives in ``params`` or ``state``, so
  ``jax.vmap(env.reset, in_axes=(0, None))`` gives one layout per key with no retracing.
* ``info["letter"]`` is the int32 index of the letter the agent *entered* this step, ``-1`` if
  none (staying on a cell, e.g. bumping a wall, adds no event).

Each env implements three pieces, ``reset_state``, ``step_state`` and ``get_obs``; ``reset`` and
``step`` compose them. Wrappers use the pieces so that, e.g., the auto-reset wrapper computes one
observation per step, not one for the stepped state and one for the reset state.
"""

from __future__ import annotations

import abc
from typing import Any, Generic, TypeVar

import jax
import jax.numpy as jnp

ParamsT = TypeVar("ParamsT")
StateT = TypeVar("StateT")

UP, DOWN, LEFT, RIGHT = 0, 1, 2, 3
ACTION_NAMES: tuple[str, ...] = ("up", "down", "left", "right")
NUM_ACTIONS = 4
NO_LETTER = -1  # info["letter"] when no letter was entered this step

# (row, col) offset of each action, indexed by action id.
MOVES = ((-1, 0), (1, 0), (0, -1), (0, 1))


def move_offsets() -> jax.Array:
    """int32[4, 2]: the ``(row, col)`` offset of each action."""
    return jnp.asarray(MOVES, jnp.int32)


def check_action(action: Any) -> None:
    """Raises ValueError for a concrete action outside ``0..3`` (traced actions pass unchecked).

    Raises:
        ValueError: naming the field ``action``.
    """
    if isinstance(action, jax.core.Tracer):
        return
    try:
        values = jnp.asarray(action)
    except TypeError as error:  # pragma: no cover - odd inputs
        raise ValueError(f"action must be an integer in 0..3, got {action!r}") from error
    if not jnp.issubdtype(values.dtype, jnp.integer):
        raise ValueError(f"action must be an integer in 0..3, got dtype {values.dtype}")
    if values.size and (int(values.min()) < 0 or int(values.max()) >= NUM_ACTIONS):
        raise ValueError(f"action must be in 0..{NUM_ACTIONS - 1}, got {action!r}")


class Environment(abc.ABC, Generic[ParamsT, StateT]):
    """A stateless grid world: every method is a pure function of its arguments.

    Subclasses implement :meth:`reset_state`, :meth:`step_state`, :meth:`get_obs`,
    :meth:`default_params`, :meth:`observation_shape` and set ``num_letters``.
    """

    num_actions: int = NUM_ACTIONS
    num_letters: int
    name: str = "Environment"
    # Whether step_state draws from its key. The Letter and Maze dynamics are deterministic, so
    # AutoResetWrapper then gives the whole key to the reset instead of splitting it.
    step_uses_key: bool = False

    @abc.abstractmethod
    def default_params(self) -> ParamsT:
        """The default (traceable) parameters."""

    @abc.abstractmethod
    def observation_shape(self, params: ParamsT) -> tuple[int, int, int]:
        """``(height, width, channels)`` of one observation."""

    @abc.abstractmethod
    def reset_state(self, key: jax.Array, params: ParamsT) -> StateT:
        """A fresh initial state (layout included) drawn from ``key``."""

    @abc.abstractmethod
    def step_state(
        self, key: jax.Array, state: StateT, action: jax.Array, params: ParamsT
    ) -> tuple[StateT, jax.Array, jax.Array, jax.Array, dict[str, jax.Array]]:
        """One transition without the observation.

        Returns:
            ``(state, reward float32[], terminated bool[], truncated bool[], info)``.
        """

    @abc.abstractmethod
    def get_obs(self, state: StateT, params: ParamsT) -> jax.Array:
        """The egocentric observation ``uint8[H, W, C]`` of ``state``."""

    def reset(self, key: jax.Array, params: ParamsT) -> tuple[jax.Array, StateT]:
        """Samples an initial state.

        Args:
            key: a PRNG key (``jax.random.key``).
            params: env parameters (``default_params()`` or from ``tljax.envs.make``).

        Returns:
            ``(obs uint8[H, W, C], state)``.
        """
        state = self.reset_state(key, params)
        return self.get_obs(state, params), state

    def step(
        self, key: jax.Array, state: StateT, action: jax.Array, params: ParamsT
    ) -> tuple[jax.Array, StateT, jax.Array, jax.Array, jax.Array, dict[str, jax.Array]]:
        """Takes one action.

        Args:
            key: a PRNG key (unused by the base envs, used by wrappers that reset).
            state: the current state.
            action: int scalar in ``0..3`` (up, down, left, right).
            params: env parameters.

        Returns:
            ``(obs uint8[H, W, C], state, reward float32[], terminated bool[], truncated bool[],
            info)`` where ``info["letter"]`` is int32[] (entered letter or -1).
        """
        check_action(action)
        state, reward, terminated, truncated, info = self.step_state(key, state, action, params)
        return self.get_obs(state, params), state, reward, terminated, truncated, info

    def action_mask(self, obs: jax.Array, params: ParamsT) -> jax.Array:
        """Which actions move the agent, read off observations.

        An action that does not move the agent (into a wall, or a locked door) changes nothing
        but the clock. The base envs have no such action (all True); the Maze overrides this.

        Args:
            obs: ``uint8[..., H, W, C]`` observations (any leading batch axes).
            params: env parameters.

        Returns:
            ``bool[..., num_actions]``.
        """
        del params
        return jnp.ones((*obs.shape[:-3], self.num_actions), jnp.bool_)

    def render(self, state: StateT, params: ParamsT) -> jax.Array:
        """A jittable top-down picture ``uint8[H * cell, W * cell, 3]`` (see ``rendering``)."""
        raise NotImplementedError

    def render_ascii(self, state: StateT, params: ParamsT) -> str:
        """A text picture for terminals (host only)."""
        raise NotImplementedError


class Wrapper(Environment[ParamsT, StateT]):
    """Base for wrappers: forwards everything it does not override to ``self.env``."""

    def __init__(self, env: Environment):
        self.env = env
        self.num_letters = env.num_letters
        self.num_actions = env.num_actions
        self.name = env.name
        self.step_uses_key = env.step_uses_key

    def default_params(self) -> ParamsT:
        return self.env.default_params()

    def observation_shape(self, params: ParamsT) -> tuple[int, int, int]:
        return self.env.observation_shape(params)

    def reset_state(self, key: jax.Array, params: ParamsT) -> StateT:
        return self.env.reset_state(key, params)

    def step_state(self, key, state, action, params):
        return self.env.step_state(key, state, action, params)

    def get_obs(self, state: StateT, params: ParamsT) -> jax.Array:
        return self.env.get_obs(state, params)

    def action_mask(self, obs: jax.Array, params: ParamsT) -> jax.Array:
        return self.env.action_mask(obs, params)

    def render(self, state: StateT, params: ParamsT) -> jax.Array:
        return self.env.render(state, params)

    def render_ascii(self, state: StateT, params: ParamsT) -> str:
        return self.env.render_ascii(state, params)

    def make_layout_pool(self, key: jax.Array, params: ParamsT, size: int) -> ParamsT:
        """``params`` with a pool of ``size`` pre-sampled layouts (see the wrapped env)."""
        return self.env.make_layout_pool(key, params, size)
