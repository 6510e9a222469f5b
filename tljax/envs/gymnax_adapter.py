"""A gymnax-compatible face for tljax envs, so PureJaxRL-style code can use them unchanged.

gymnax's ``Environment.step(key, state, action, params)`` returns ``(obs, state, reward, done,
info)`` and resets automatically on ``done``; ``reset(key, params)`` returns ``(obs, state)``.
:class:`GymnaxAdapter` offers exactly that, plus ``step_env``/``reset_env``/``get_obs``,
``default_params``, ``num_actions``, ``action_space(params)`` and
``observation_space(params)``. ``done = terminated | truncated``; the two are kept apart in
``info["terminated"]`` and ``info["truncated"]``, ``info["discount"]`` is ``1 - terminated``
(a time limit keeps the bootstrap), and ``info["final_observation"]`` is the observation before
the reset. When gymnax is installed the adapter subclasses its ``Environment`` and uses its
spaces; otherwise it uses the small stand-ins below, which have the same fields.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp

from tljax.envs.types import Environment

try:  # pragma: no cover - depends on the optional gymnax install
    from gymnax.environments import spaces as _gymnax_spaces
    from gymnax.environments.environment import Environment as _GymnaxBase
except ImportError:  # gymnax is optional
    _gymnax_spaces = None
    _GymnaxBase = object


class Discrete:
    """gymnax-style discrete space ``{0, ..., num_categories - 1}``."""

    def __init__(self, num_categories: int):
        self.n = num_categories
        self.shape = ()
        self.dtype = jnp.int32

    def sample(self, key: jax.Array) -> jax.Array:
        """A uniform int32[] action."""
        return jax.random.randint(key, (), 0, self.n, dtype=jnp.int32)

    def contains(self, x: jax.Array) -> jax.Array:
        """bool[]: ``x`` is a valid action."""
        return (x >= 0) & (x < self.n)


class Box:
    """gymnax-style box space with bounds ``low``/``high``, ``shape`` and ``dtype``."""

    def __init__(self, low: float, high: float, shape: tuple[int, ...], dtype: Any):
        self.low, self.high, self.shape, self.dtype = low, high, shape, dtype

    def sample(self, key: jax.Array) -> jax.Array:
        """A uniform random element."""
        values = jax.random.randint(key, self.shape, int(self.low), int(self.high) + 1)
        return values.astype(self.dtype)

    def contains(self, x: jax.Array) -> jax.Array:
        """bool[]: ``x`` lies within the bounds."""
        return jnp.all((x >= self.low) & (x <= self.high))


class GymnaxAdapter(_GymnaxBase):
    """Wraps a tljax :class:`Environment` in gymnax's API (auto-reset inside ``step``).

    Args:
        env: a tljax env (optionally wrapped, e.g. by ``TaskWrapper``).
    """

    def __init__(self, env: Environment):
        self.env = env

    @property
    def default_params(self) -> Any:
        return self.env.default_params()

    @property
    def num_actions(self) -> int:
        return self.env.num_actions

    @property
    def name(self) -> str:
        return self.env.name

    def action_space(self, params: Any = None) -> Any:
        if _gymnax_spaces is not None:  # pragma: no cover
            return _gymnax_spaces.Discrete(self.env.num_actions)
        return Discrete(self.env.num_actions)

    def observation_space(self, params: Any = None) -> Any:
        shape = self.env.observation_shape(self.default_params if params is None else params)
        if _gymnax_spaces is not None:  # pragma: no cover
            return _gymnax_spaces.Box(0, 1, shape, jnp.uint8)
        return Box(0, 1, shape, jnp.uint8)

    def reset_env(self, key: jax.Array, params: Any) -> tuple[jax.Array, Any]:
        """The env's own reset: ``(obs, state)``."""
        return self.env.reset(key, params)

    def step_env(self, key: jax.Array, state: Any, action: jax.Array, params: Any):
        """One step without auto-reset: ``(obs, state, reward, done, info)``."""
        state, reward, terminated, truncated, info = self.env.step_state(
            key, state, action, params
        )
        info = dict(
            info,
            terminated=terminated,
            truncated=truncated,
            discount=1.0 - terminated.astype(jnp.float32),
        )
        return self.env.get_obs(state, params), state, reward, terminated | truncated, info

    def get_obs(self, state: Any, params: Any = None) -> jax.Array:
        return self.env.get_obs(state, self.default_params if params is None else params)

    def reset(self, key: jax.Array, params: Any = None) -> tuple[jax.Array, Any]:
        """gymnax ``reset``: ``(obs, state)``."""
        return self.reset_env(key, self.default_params if params is None else params)

    def step(self, key: jax.Array, state: Any, action: jax.Array, params: Any = None):
        """gymnax ``step`` with auto-reset: ``(obs, state, reward, done, info)``."""
        params = self.default_params if params is None else params
        key_step, key_reset = jax.random.split(key)
        obs_step, state_step, reward, done, info = self.step_env(key_step, state, action, params)
        state_reset = self.env.reset_state(key_reset, params)
        state = jax.tree.map(lambda a, b: jnp.where(done, a, b), state_reset, state_step)
        info = dict(info, final_observation=obs_step)
        return self.env.get_obs(state, params), state, reward, done, info
