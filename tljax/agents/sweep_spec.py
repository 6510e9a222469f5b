"""A hyperparameter sweep's spec: the base config and the axes that make its members.

A spec is one JSON object::

    {"env": "Letter-7x7", "preset": "letter", "base": {"minutes": 10},
     "grid": {"learning_rate": [1e-4, 3e-4], "seed": [0, 1]},
     "zip": {"gamma": [0.9, 0.95], "target_tau": [0.01, 0.02]}}

``preset`` (optional; default the env's default config) and ``base`` (config fields, as
``pretrain --config`` takes them) make the base config. ``grid`` is a cartesian product of value
lists (the first field varies slowest), ``zip`` paired lists of one length (one more axis, the
innermost); both optional. Every member shares the base config's shapes, so all of them train
in one compiled program (:mod:`tljax.agents.sweep`): only the fields in :data:`SWEEPABLE`, whose
values enter the computation as numbers, can be swept.
"""

from __future__ import annotations

import dataclasses
import itertools
import json
from typing import Any, NamedTuple

from tljax.agents.config import PretrainConfig, default_config, read_preset

# Fields whose values are numbers inside the traced step (or, for the seed, the host's keys and
# layout pool): a member's value is a traced scalar, the program is the same for all.
SWEEPABLE = (
    "seed", "learning_rate", "mixed_learning_rate", "max_grad_norm", "gamma", "target_tau",
    "ema_tau", "huber_delta", "epsilon_start", "epsilon_end", "epsilon_decay_iterations",
    "promote_threshold", "lower_level_fraction", "mixed_lower_fraction",
)  # fmt: skip
# Fields that change an array's shape in the train state or the step.
SHAPE_FIELDS = (
    "env", "num_envs", "max_episode_steps", "layout_pool_size", "max_paths", "max_depth",
    "min_paths", "max_num_paths", "top_level", "buffer_capacity", "batch_size",
    "updates_per_iteration", "n_step", "her_episodes_per_iteration", "path_encoder", "features",
    "obs_features", "hidden", "gnn_rounds", "task_planes", "conv_strides", "eval_episodes",
)  # fmt: skip
# Fields every member must share because the loop's schedule is one for all (the update and
# evaluation conditionals stay conditionals only with a shared iteration and predicate).
SCHEDULE_FIELDS = (
    "learning_starts", "eval_every", "chunk_iterations", "checkpoint_every", "total_iterations",
    "minutes",
)  # fmt: skip
SPEC_KEYS = ("env", "preset", "base", "grid", "zip")


class SweepSpec(NamedTuple):
    """A parsed spec.

    Attributes:
        base: the base config (preset or env default, then ``base``).
        axes: the swept field names, in member-value order.
        members: one tuple of values per member (aligned with ``axes``).
        configs: each member's full config (validated).
    """

    base: PretrainConfig
    axes: tuple[str, ...]
    members: tuple[tuple[Any, ...], ...]
    configs: tuple[PretrainConfig, ...]

    def member_values(self, index: int) -> dict[str, Any]:
        """``{field: value}`` of member ``index``."""
        return dict(zip(self.axes, self.members[index], strict=True))


def _why_not_sweepable(name: str) -> str:
    if name in SHAPE_FIELDS:
        return "changes the train state's shapes"
    if name in SCHEDULE_FIELDS:
        return "is the schedule all members share (set it in 'base' or with a flag)"
    return "fixes the compiled program's structure, not a number in it"


def _value_lists(axes: Any, where: str) -> dict[str, list]:
    if axes is None:
        return {}
    if not isinstance(axes, dict):
        raise ValueError(f"sweep spec '{where}' must be an object of field: [values], got {axes!r}")
    known = {f.name for f in dataclasses.fields(PretrainConfig)}
    for name, values in axes.items():
        if name not in known:
            raise ValueError(f"sweep spec '{where}': unknown config field {name!r}")
        if name not in SWEEPABLE:
            raise ValueError(
                f"sweep spec '{where}': field {name!r} cannot be swept: it "
                f"{_why_not_sweepable(name)}; sweepable: {', '.join(SWEEPABLE)}"
            )
        if not isinstance(values, list) or not values:
            raise ValueError(
                f"sweep spec '{where}': field {name!r} needs a non-empty list of values, "
                f"got {values!r}"
            )
        for value in values:
            if not isinstance(value, (int, float)) or isinstance(value, bool):
                raise ValueError(
                    f"sweep spec '{where}': field {name!r} values must be numbers, got {value!r}"
                )
    return dict(axes)


def parse_spec(spec: dict[str, Any], overrides: dict[str, Any] | None = None) -> SweepSpec:
    """The members of a spec (see the module docstring).

    Args:
        spec: the spec object.
        overrides: config fields set over ``base`` for every member (the budget flags).

    Raises:
        ValueError: an unknown key or field; a field that cannot be swept (named, with why); a
            field in both ``grid`` and ``zip``, or in an axis and ``overrides``; ``zip`` lists of
            different lengths; a member value its config rejects (the member named).
    """
    if not isinstance(spec, dict):
        raise ValueError("a sweep spec must be a JSON object")
    unknown = sorted(set(spec) - set(SPEC_KEYS))
    if unknown:
        raise ValueError(f"unknown sweep spec key(s) {', '.join(unknown)}; known: {SPEC_KEYS}")
    env, preset, values = spec.get("env"), spec.get("preset"), spec.get("base", {})
    for key, value in (("env", env), ("preset", preset)):
        if value is not None and not isinstance(value, str):
            raise ValueError(f"sweep spec {key!r} must be a string, got {value!r}")
    if not isinstance(values, dict):
        raise ValueError(f"sweep spec 'base' must be an object of config fields, got {values!r}")
    if preset is not None:
        base = read_preset(preset)[0]
        if env is not None and env != base.env:
            raise ValueError(
                f"sweep spec 'env' {env!r} differs from preset {preset!r}'s {base.env!r}"
            )
    else:
        base = default_config(env or "Letter-7x7")
    base = PretrainConfig.from_dict({**base.to_dict(), **values, **(overrides or {})})
    grid, zipped = _value_lists(spec.get("grid"), "grid"), _value_lists(spec.get("zip"), "zip")
    swept = set(grid) | set(zipped)
    both = sorted(set(grid) & set(zipped)) + sorted(swept & set(overrides or {}))
    if both:
        raise ValueError(f"sweep field {both[0]!r} is set twice (grid, zip or a flag)")
    lengths = {len(v) for v in zipped.values()}
    if len(lengths) > 1:
        raise ValueError(f"sweep spec 'zip' lists must have one length, got {sorted(lengths)}")
    axes = (*grid, *zipped)
    zip_rows = list(zip(*zipped.values(), strict=True)) if zipped else [()]
    members = tuple(
        (*row, *paired) for row in itertools.product(*grid.values()) for paired in zip_rows
    )
    for name in axes:
        if getattr(base, name) is None:  # the program has no place for the value
            raise ValueError(
                f"sweep field {name!r} is None in the base config, so it has no role to "
                "sweep: set a value in 'base' first"
            )
    configs = []
    for index, member in enumerate(members):
        changes = dict(zip(axes, member, strict=True))
        try:
            configs.append(base.replace(**changes))
        except ValueError as error:
            raise ValueError(f"sweep member {index} ({changes}): {error}") from None
    return SweepSpec(base=base, axes=axes, members=members, configs=tuple(configs))


def read_spec(path: str, overrides: dict[str, Any] | None = None) -> SweepSpec:
    """:func:`parse_spec` of a JSON file.

    Raises:
        ValueError: the file is not JSON, or see :func:`parse_spec`.
    """
    with open(path) as f:
        try:
            spec = json.load(f)
        except json.JSONDecodeError as error:
            raise ValueError(f"sweep spec {path} is not JSON: {error}") from None
    return parse_spec(spec, overrides)
