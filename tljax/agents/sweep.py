"""A sweep's members trained together: one compiled chunk, members under ``vmap``, sharded over
devices with ``shard_map``.

Every member shares the base config's shapes (:mod:`tljax.agents.sweep_spec`); its swept values
are arrays in the :class:`SweepState` (``values[field]``, one entry per member), read inside the
trace as the fields of a member's config (:func:`traced_config`), the learning rate and the clip
norm included (the optimiser is built from them inside the trace, so its state has one structure
for all values, as with ``optax.inject_hyperparams``). The members share the iteration counter,
so the update and evaluation conditionals of :func:`~tljax.agents.train_step.step_at` stay
conditionals under ``vmap``; each keeps its own curriculum level, epsilon, evaluation scores,
keys and (when the seed is swept) layout pool.

A member computes what its own single run computes, up to float rounding: a swept value is an
``f32`` array where the single run folds a Python float into the program.
"""

from __future__ import annotations

import copy
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from tljax.agents.checkpoint import keys_to_data, wrap_keys
from tljax.agents.config import PretrainConfig
from tljax.agents.distributed import first_devices
from tljax.agents.evaluation import FINAL_EVAL_KEY_SALT, evaluate
from tljax.agents.records import Metrics, TrainState
from tljax.agents.sweep_spec import SweepSpec
from tljax.agents.train_setup import (
    TrainSetup,
    build_setup,
    make_optimizer,
    training_env_params,
)
from tljax.agents.train_step import init_state, scan_chunk, step_at

MEMBER_AXIS = "member"


class SweepState(struct.PyTreeNode):
    """The carry of a sweep.

    Attributes:
        train: the members' train states, every leaf ``[M, ...]``.
        values: ``{field: [M]}``, each member's swept values (``float32``, or ``int32`` for
            integer fields).
    """

    train: TrainState
    values: dict[str, jax.Array]


def member_values(spec: SweepSpec) -> dict[str, np.ndarray]:
    """``{field: [M]}`` of the swept values, typed as the config fields are."""
    out = {}
    for i, name in enumerate(spec.axes):
        column = [member[i] for member in spec.members]
        integer = str(PretrainConfig.__dataclass_fields__[name].type).startswith("int")
        out[name] = np.asarray(column, np.int32 if integer else np.float32)
    return out


def traced_config(config: PretrainConfig, values: dict[str, jax.Array]) -> PretrainConfig:
    """``config`` with the swept fields set to a member's (traced) values.

    The copy skips the config's checks, which cannot read traced values: every member's config
    was built, and checked, from concrete values first
    (:func:`~tljax.agents.sweep_spec.parse_spec`).
    """
    traced = copy.copy(config)
    for name, value in values.items():
        object.__setattr__(traced, name, value)
    return traced


def member_setup(setup: TrainSetup, values: dict[str, jax.Array], train_params: Any) -> TrainSetup:
    """The setup one member traces: its config values, its optimiser and its layout pool."""
    config = traced_config(setup.config, values)
    return setup._replace(
        config=config, optimizer=make_optimizer(config), train_params=train_params
    )


def member_pools(setup: TrainSetup, seeds: list[int]) -> tuple[Any, Any]:
    """``(pools, axes)``: the members' training env params, one copy of each leaf that all
    members share and a ``[M, ...]`` stack of each leaf that differs (the layout pool, when the
    seeds differ); ``axes`` is the matching ``vmap`` ``in_axes`` tree (0 or None per leaf)."""
    config = setup.config
    trees = [
        setup.train_params if seed == config.seed
        else training_env_params(setup.env, setup.eval_params, config.layout_pool_size, seed)
        for seed in dict.fromkeys(seeds)
    ]  # fmt: skip
    by_seed = dict(zip(dict.fromkeys(seeds), trees, strict=True))
    members = [by_seed[seed] for seed in seeds]
    leaves = [jax.tree.leaves(tree) for tree in members]
    treedef = jax.tree.structure(members[0])
    shared = [all(leaf is column[0] for leaf in column) for column in zip(*leaves, strict=True)]
    pools = [
        column[0] if same else jnp.stack(column)
        for column, same in zip(zip(*leaves, strict=True), shared, strict=True)
    ]
    axes = [None if same else 0 for same in shared]
    return jax.tree.unflatten(treedef, pools), jax.tree.unflatten(treedef, axes)


def init_members(
    setup: TrainSetup, values: dict[str, jax.Array], pools: Any, pool_axes: Any, seeds: list[int]
) -> SweepState:
    """The members' fresh states (member ``i`` starts as its single run from
    ``jax.random.key(seeds[i])`` does)."""
    keys = jnp.stack([jax.random.key(seed) for seed in seeds])

    def one(key, member, pool):
        return init_state(member_setup(setup, member, pool), key)

    train = jax.vmap(one, in_axes=(0, 0, pool_axes))(keys, values, pools)
    return SweepState(train=train, values=values)


class SweepSetup(NamedTuple):
    """What a sweep fixes before tracing (:func:`prepare`).

    Attributes:
        setup: the base config's setup (every member shares its shapes and program).
        seeds: each member's seed.
        values: ``{field: [M]}``, the swept values as arrays.
        pools: the members' training env params (:func:`member_pools`).
        pool_axes: their ``vmap`` axes.
    """

    setup: TrainSetup
    seeds: list[int]
    values: dict[str, jax.Array]
    pools: Any
    pool_axes: Any

    def init_fn(self):
        """``(values, pools) -> SweepState``, jitted: the members' fresh states."""
        return jax.jit(
            lambda v, p: init_members(self.setup, v, p, self.pool_axes, self.seeds)
        )

    def init(self) -> SweepState:
        """The members' fresh states."""
        return self.init_fn()(self.values, self.pools)

    def template(self) -> SweepState:
        """The shapes of the members' states (``jax.ShapeDtypeStruct`` leaves), what
        :func:`tljax.agents.checkpoint.restore_state` takes; nothing is computed."""
        return jax.eval_shape(self.init_fn(), self.values, self.pools)


def prepare(spec: SweepSpec) -> SweepSetup:
    """The :class:`SweepSetup` of a parsed spec."""
    setup = build_setup(spec.base)
    seeds = [config.seed for config in spec.configs]
    values = {k: jnp.asarray(v) for k, v in member_values(spec).items()}
    pools, pool_axes = member_pools(setup, seeds)
    return SweepSetup(setup=setup, seeds=seeds, values=values, pools=pools, pool_axes=pool_axes)


def make_sweep_chunk(setup: TrainSetup, size: int, pool_axes: Any, mesh: Mesh | None = None):
    """``chunk(state, pools, n) -> (state, Metrics[size, M])``: ``n <= size`` iterations of
    every member (see :func:`~tljax.agents.train_step.make_chunk`).

    With ``mesh`` (one axis, :data:`MEMBER_AXIS`), the members are split over its devices with
    ``shard_map``: each device steps its own members, no collective runs.
    """
    member_step = jax.vmap(
        lambda s, member, pool, iteration: step_at(member_setup(setup, member, pool), s, iteration),
        in_axes=(0, 0, pool_axes, None),
    )

    def chunk(
        state: SweepState, pools: Any, num_iterations: jax.Array
    ) -> tuple[SweepState, Metrics]:
        def one_step(train: TrainState) -> tuple[TrainState, Metrics]:
            return member_step(train, state.values, pools, train.iteration[0])

        train, metrics = scan_chunk(one_step, state.train, num_iterations, size)
        return state.replace(train=train), metrics

    if mesh is None:
        return chunk
    member, replicated = PartitionSpec(MEMBER_AXIS), PartitionSpec()
    pool_specs = jax.tree.map(
        lambda axis: replicated if axis is None else member, pool_axes,
        is_leaf=lambda x: x is None,
    )  # fmt: skip
    return jax.shard_map(
        chunk,
        mesh=mesh,
        in_specs=(member, pool_specs, replicated),
        out_specs=(member, PartitionSpec(None, MEMBER_AXIS)),
        check_vma=False,  # members are independent: nothing crosses devices
    )


def member_mesh(num_members: int, devices: int | None = None) -> Mesh | None:
    """A one-axis mesh over the first ``devices`` devices (default: all), or None for one.

    Raises:
        ValueError: more devices than JAX sees, fewer than one, or a member count they do not
            divide.
    """
    devices = jax.device_count() if devices is None else devices
    chosen = first_devices(devices)
    if num_members % devices:
        raise ValueError(
            f"the sweep's {num_members} members do not split evenly over {devices} devices"
        )
    if devices == 1:
        return None
    return Mesh(np.asarray(chosen), (MEMBER_AXIS,))


def member_sharding(mesh: Mesh) -> NamedSharding:
    """Leaves split over the member axis of ``mesh`` (their leading axis)."""
    return NamedSharding(mesh, PartitionSpec(MEMBER_AXIS))


def place(tree: Any, mesh: Mesh | None, axes: Any = 0) -> Any:
    """``tree`` (the same values on every process) on ``mesh``: leaves whose ``axes`` entry is 0
    split over the member axis, the rest replicated; ``mesh`` None: left where they are. The
    data goes through the host, so the mesh may span processes."""
    if mesh is None:
        return tree
    member, replicated = member_sharding(mesh), NamedSharding(mesh, PartitionSpec())
    shardings = (
        member
        if axes == 0
        else jax.tree.map(
            lambda a: replicated if a is None else member, axes, is_leaf=lambda x: x is None
        )
    )
    data = jax.device_get(keys_to_data(tree))
    return wrap_keys(jax.device_put(data, shardings), tree)


def final_eval_keys(seeds: list[int]) -> jax.Array:
    """Each member's final-evaluation key, the one its single run's final evaluation uses."""
    return jnp.stack(
        [jax.random.fold_in(jax.random.key(seed), FINAL_EVAL_KEY_SALT) for seed in seeds]
    )


def evaluate_members(
    setup: TrainSetup, params: Any, seeds: list[int], episodes: int
) -> list[dict[str, dict[str, float]]]:
    """Each member's final evaluation (as :func:`~tljax.agents.evaluation.final_evaluation`
    reports it), all members under one ``vmap`` per test range.

    Args:
        setup: the base setup (evaluation reads no swept field).
        params: the members' shield params, leaves ``[M, ...]``.
        seeds: the members' seeds.
        episodes: episodes per level.
    """
    keys = final_eval_keys(seeds)
    levels = range(1, setup.config.top_level + 1)

    def score(max_num_paths: int | None):
        fn = jax.jit(
            jax.vmap(
                lambda p, k, level: evaluate(setup, p, k, level, episodes, max_num_paths),
                in_axes=(0, 0, None),
            )
        )
        return {
            str(level): np.asarray(
                fn(params, jax.vmap(jax.random.fold_in, (0, None))(keys, level), jnp.int32(level))
            )
            for level in levels
        }

    success, single = score(None), score(1)

    def member(rates: dict[str, np.ndarray], i: int) -> dict[str, float]:
        return {level: round(float(rate[i]), 4) for level, rate in rates.items()}

    return [
        {
            "success_per_level": member(success, i),
            "success_per_level_single_path": member(single, i),
        }
        for i in range(len(seeds))
    ]
