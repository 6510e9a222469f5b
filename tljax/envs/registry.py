"""Named envs: ``make("Letter-7x7")`` and ``make("Maze-11x11")`` return ``(env, params)``.

Besides the fixed names, ``Toy-<size>x<size>-<letters>`` (e.g. ``Toy-4x4-3``) names the tiny
letter grid of :mod:`tljax.envs.toy`, whose sizes are in its name.
"""

from __future__ import annotations

import re
from collections.abc import Callable
from typing import Any

import jax.numpy as jnp

from tljax.envs.letter import LetterEnv
from tljax.envs.maze import MazeEnv
from tljax.envs.toy import ToyLetterEnv
from tljax.envs.types import Environment

_REGISTRY: dict[str, Callable[[], Environment]] = {
    "Letter-7x7": LetterEnv,
    "Maze-9x9": lambda: MazeEnv(room_size=3),  # 3x3 rooms: smaller, faster observation
    "Maze-11x11": lambda: MazeEnv(room_size=4),  # the default Maze: 4x4 rooms
    "Maze-13x13": lambda: MazeEnv(room_size=5),
    # The same world seen on a 21x21 canvas, beyond the map as wall (rooms never wrap).
    "Maze-11x11-padded": lambda: MazeEnv(room_size=4, view="padded"),
}


TOY_NAME = re.compile(r"Toy-(\d+)x(\d+)-(\d+)")
TOY_FORM = "Toy-<size>x<size>-<letters>"


def registered_envs() -> tuple[str, ...]:
    """The fixed names :func:`make` accepts (and any ``Toy-<size>x<size>-<letters>``)."""
    return tuple(_REGISTRY)


def is_env_name(name: str) -> bool:
    """Whether :func:`make` accepts ``name`` (a fixed name or a well-formed toy name)."""
    match = TOY_NAME.fullmatch(name)
    return name in _REGISTRY or (match is not None and match[1] == match[2])


def _make_toy(name: str) -> ToyLetterEnv:
    match = TOY_NAME.fullmatch(name)
    if match is None or match[1] != match[2]:
        raise ValueError(f"env name {name!r}: expected {TOY_FORM}")
    return ToyLetterEnv(size=int(match[1]), num_letters=int(match[3]))


def make(name: str, **param_overrides: Any) -> tuple[Environment, Any]:
    """Builds a named env and its default params.

    Args:
        name: one of :func:`registered_envs` (``"Letter-7x7"``, ``"Maze-11x11"``, ...) or
            ``Toy-<size>x<size>-<letters>``.
        **param_overrides: params fields to replace, e.g. ``max_steps=100`` or
            ``target_letter=2``; each keeps the field's dtype.

    Returns:
        ``(env, params)``.

    Raises:
        ValueError: unknown ``name`` or params field.
    """
    if name.startswith("Toy-"):
        env = _make_toy(name)
        if param_overrides:
            field = sorted(param_overrides)[0]
            raise ValueError(f"{name} params have no field {field!r} to override")
        return env, env.default_params()
    if name not in _REGISTRY:
        raise ValueError(
            f"unknown env name {name!r}; known: {', '.join(_REGISTRY)}, or {TOY_FORM}"
        )
    env = _REGISTRY[name]()
    params = env.default_params()
    for field, value in param_overrides.items():
        current = getattr(params, field, None)
        if current is None or field == "layout_pool":
            raise ValueError(f"{name} params have no field {field!r} to override")
        params = params.replace(**{field: jnp.asarray(value, current.dtype)})
    return env, params
