"""The functions a host loop runs, built once per process and config and shared by its runs.

Tracing and lowering a training chunk takes seconds (the tests' tiny pre-training chunk about
5 s, an online chunk about 2 s, on 2 cores), and JAX's persistent compilation cache saves only
the compile after them. ``jax.jit`` skips all three when it is handed a function object it has
already traced for the same shapes, so ``pretrain`` and ``run_online`` take their functions from
the caches here: a run whose config equals an earlier run's in the same process (a resume after
a stop; an online run that differs only in its outer loop's fields, its seed, its layout family
or its true constraint, which are arguments of the online program) gets the same objects and
does not trace its programs again. Everything cached is a pure function or an immutable array, so
sharing it changes no result; a cache holds the few configs used last (``maxsize``).

Call these from host code, never under a trace (they build the layout pools concretely).
"""

from __future__ import annotations

import functools
from typing import Any, NamedTuple

import jax

from tljax.agents.config import PretrainConfig
from tljax.agents.online import OnlineAgent, make_online, online_env
from tljax.agents.online_config import OnlineConfig
from tljax.agents.online_types import OnlineWorld
from tljax.agents.policy import build_network
from tljax.agents.pretrain import Trainer, make_train
from tljax.logic import MTA, encode


def trainer(config: PretrainConfig, ensemble: int = 1) -> Trainer:
    """``make_train(config, ensemble=ensemble)`` (default env), built once per config and
    ensemble size.

    Its ``make_chunk`` returns the same function object for the same arguments, and its
    ``evaluate`` is one function object, so a second ``jax.jit`` of either reuses the first
    one's trace and lowering (a resumed run; ``evaluate-shield`` scoring shields of one config
    at several levels, seeds or epsilons).
    """
    return _trainer(config, ensemble)


@functools.lru_cache(maxsize=4)
def _trainer(config: PretrainConfig, ensemble: int) -> Trainer:
    return make_train(config, ensemble=ensemble)


def online_world(config: OnlineConfig, shield_config: PretrainConfig) -> tuple[Any, Any]:
    """``online_env(config, shield_config)`` (the env and its layout family), built once per
    shield config and ``config.inner_loop()``."""
    return _online_world(config.inner_loop(), shield_config)


@functools.lru_cache(maxsize=8)
def _online_world(config: OnlineConfig, shield_config: PretrainConfig) -> tuple[Any, Any]:
    return online_env(config, shield_config)


def world(config: OnlineConfig, shield_config: PretrainConfig, truth: MTA) -> OnlineWorld:
    """The world of an online run: :func:`online_world`'s params and the true constraint,
    encoded at the shield's depth."""
    _, env_params = online_world(config, shield_config)
    truth_task = encode(truth, max_paths=len(truth.paths), max_depth=shield_config.max_depth)
    return OnlineWorld(env_params=env_params, truth=truth_task)


class OnlineProgram(NamedTuple):
    """What :func:`tljax.agents.online_loop.run_online` runs, jitted; each function takes the
    run's :func:`world` as its last argument.

    Attributes:
        agent: the inner loop's functions (:func:`tljax.agents.online.make_online`).
        chunk: ``jax.jit(agent.make_chunk(config.chunk_iterations), donate_argnums=0)``.
        init: ``jax.jit(agent.init)``.
        set_constraint: ``jax.jit(agent.set_constraint)``.
    """

    agent: OnlineAgent
    chunk: Any
    init: Any
    set_constraint: Any


def online_program(config: OnlineConfig, shield_config: PretrainConfig) -> OnlineProgram:
    """The inner loop of online runs under a shield trained with ``shield_config``; built once
    per shield config and ``config.inner_program()`` (the outer loop's fields, the seed and the
    layout family take no part). ``jax.jit`` compiles its functions once per shape of the
    world (the number of paths of the truth, whether there is a layout pool)."""
    return _online_program(config.inner_program(), shield_config)


@functools.lru_cache(maxsize=8)
def _online_program(config: OnlineConfig, shield_config: PretrainConfig) -> OnlineProgram:
    env, _ = online_env(config.replace(layouts=0), shield_config)  # the env only: no pool drawn
    network = build_network(shield_config, int(env.num_actions), int(env.num_letters))
    agent = make_online(config, network, shield_config, env)
    return OnlineProgram(
        agent=agent,
        chunk=jax.jit(agent.make_chunk(config.chunk_iterations), donate_argnums=0),
        init=jax.jit(agent.init), set_constraint=jax.jit(agent.set_constraint),
    )  # fmt: skip


def clear() -> None:
    """Drops every cached function (and with them JAX's compiled programs for them)."""
    _trainer.cache_clear()
    _online_world.cache_clear()
    _online_program.cache_clear()
