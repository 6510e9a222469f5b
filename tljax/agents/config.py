"""Configuration of shield pre-training: a frozen dataclass built from defaults, JSON or flags."""

from __future__ import annotations

import dataclasses
import importlib.resources
import json
from typing import Any

from tljax.agents.dqn import LOSSES
from tljax.networks.shield import PATH_ENCODER_ALIASES, PATH_ENCODERS

ABLATIONS = ("none", "gcn", "lstm", "noher")
PROMOTE_ON = ("online", "ema")  # whose in-loop score promotes the curriculum


@dataclasses.dataclass(frozen=True)
class PretrainConfig:
    """Everything that fixes a pre-training run (shapes, counts and hyperparameters).

    Iterations: one iteration steps every env once, stores the transitions (and HER episodes)
    and does ``updates_per_iteration`` gradient steps. ``env_steps = iteration * num_envs``.
    """

    env: str = "Letter-7x7"
    seed: int = 0
    # Environment loop.
    num_envs: int = 32
    max_episode_steps: int = 64  # time limit: a truncation (bootstrapped), never a termination
    layout_pool_size: int = 8192  # training resets draw from this many pre-sampled layouts
    # Tasks.
    max_paths: int = 2  # the net is per path, so any max_paths works at inference
    max_depth: int = 5
    min_paths: int = 1
    max_num_paths: int = 2
    # Curriculum: level k samples paths of length k; level top_level + 1 is the mixed phase.
    start_level: int = 1
    top_level: int = 5
    promote_threshold: float = 0.8
    mixed_phase: bool = True
    holdout: bool = True  # train without, test only on, held-out paths (tljax.agents.curriculum)
    lower_level_fraction: float = 0.2  # share of level-k training tasks with lengths 1..k
    mixed_lower_fraction: float = 0.5  # mixed phase: this share has lengths 1..top, rest top
    # Replay and DQN.
    buffer_capacity: int = 32768
    batch_size: int = 128
    updates_per_iteration: int = 1
    learning_starts: int = 2048  # env steps (num_envs per iteration) before the first update
    learning_rate: float = 5e-4
    # The learning rate once the curriculum is in the mixed phase (level top_level + 1), or from
    # mixed_learning_rate_from_level on; None: learning_rate throughout. Applied by scaling
    # Adam's step, so the state keeps its shapes.
    mixed_learning_rate: float | None = None
    # The first curriculum level at which mixed_learning_rate applies; None: top_level + 1.
    mixed_learning_rate_from_level: int | None = None
    # A step schedule of the mixed rate: (iteration, rate) pairs, iterations rising; from each
    # iteration on (absolute, not counted from the level's start) the rate applied where
    # mixed_learning_rate does is that rate. So a branch (runner init_from) at iteration i under
    # mixed_learning_rate r equals the source's config with (i, r) appended, bit for bit.
    mixed_learning_rate_steps: tuple[tuple[int, float], ...] = ()
    max_grad_norm: float = 10.0
    gamma: float = 0.95
    n_step: int = 1  # n-step returns (tljax.agents.dqn); 1 = one-step Q-learning
    # n_step > 1: target max(one-step target, n-step return), a lower bound on Q* in these
    # deterministic envs (He et al. 2017, "optimality tightening"); False: the n-step return.
    n_step_bound: bool = True
    target_tau: float = 0.01  # Polyak step of the target network per update
    # Polyak step per update of a weight average of the online params (an EMA, horizon about
    # 1 / ema_tau updates) that is exported as the shield: the checkpoints' params item, the
    # final evaluation and evaluate-shield use it, and the in-loop evaluation scores it beside
    # the online params (on the same episodes). Training itself is unchanged. None: no average,
    # the online params are the shield.
    ema_tau: float | None = None
    # Whose in-loop score promotes the curriculum: "online" (the params being trained) or
    # "ema" (the average, which needs ema_tau; then the exported shield is what is promoted).
    promote_on: str = "online"
    loss: str = "bce"  # one of dqn.LOSSES: "mse", "huber", "bce", "log" (see dqn.td_loss)
    huber_delta: float = 1.0
    double_dqn: bool = False  # True costs one more forward pass per update
    # True: an action that cannot move the agent (env.action_mask: into a wall or a locked door)
    # is never taken, in training, targets and evaluation. No optimal value changes: in these
    # deterministic worlds such an action has Q* = gamma V*(s) < V*(s) wherever V*(s) > 0. But the
    # learned greedy policy can no longer stand still, so an online user of the shield must mask
    # the same way (Trainer.act does). False: all actions, as in the paper.
    mask_blocked_actions: bool = False
    epsilon_start: float = 1.0
    epsilon_end: float = 0.05
    epsilon_decay_iterations: int = 20000
    # Temporal-logic HER.
    her: bool = True
    her_episodes_per_iteration: int = 4
    # Network.
    path_encoder: str = "gnn"
    features: int = 32
    obs_features: int = 128
    hidden: int = 128
    gnn_rounds: int = 2
    task_planes: int = 0  # > 0: early fusion, see tljax.networks.ShieldQNetwork
    conv_strides: tuple[int, ...] = (2, 2)  # of the CNN's two 3x3 conv layers
    # Evaluation inside jit.
    eval_every: int = 500  # iterations
    eval_episodes: int = 128
    # Host loop (does not change the result of an iteration).
    total_iterations: int = 200_000
    chunk_iterations: int = 250
    # Chunks between orbax checkpoints; the run's last chunk is always saved. A Letter
    # checkpoint takes about 0.4 s to write on 2 cores, a tenth of a 250-iteration chunk.
    checkpoint_every: int = 1
    minutes: float | None = 27.0  # + compile and final evaluation: about 30 min in all
    # Early stop: once the mean of the last target_window logged in-loop evaluations at the top
    # level in the mixed phase reaches target_success, training ends (the final evaluation then
    # confirms it or not). The evaluations are of the exported shield: the weight average's when
    # ema_tau is set. None: train for the whole budget.
    target_success: float | None = None
    target_window: int = 4

    def __post_init__(self):
        # mixed_learning_rate_from_level has its own check (type and range) below
        check_field_types(self, skip=("mixed_learning_rate_from_level",))
        object.__setattr__(self, "conv_strides", checked_strides(self.conv_strides))
        positive = (
            "num_envs", "max_episode_steps", "max_paths", "max_depth", "buffer_capacity",
            "batch_size", "updates_per_iteration", "n_step", "eval_every", "eval_episodes",
            "chunk_iterations", "checkpoint_every", "top_level", "features", "obs_features",
            "hidden", "gnn_rounds",
        )  # fmt: skip
        for name in positive:
            if int(getattr(self, name)) <= 0:
                value = getattr(self, name)
                raise ValueError(f"config field {name!r} must be positive, got {value}")
        if not 1 <= self.top_level <= self.max_depth:
            raise ValueError(
                f"config field 'top_level' must be in 1..max_depth, got {self.top_level}"
            )
        if not 1 <= self.start_level <= self.top_level + 1:
            raise ValueError(f"config field 'start_level' out of range: {self.start_level}")
        if not 1 <= self.min_paths <= self.max_num_paths <= self.max_paths:
            raise ValueError(
                "config fields need 1 <= min_paths <= max_num_paths <= max_paths, got "
                f"{self.min_paths}, {self.max_num_paths}, {self.max_paths}"
            )
        if self.loss not in LOSSES:
            raise ValueError(f"config field 'loss' must be one of {LOSSES}, got {self.loss!r}")
        if self.path_encoder in PATH_ENCODER_ALIASES:
            object.__setattr__(self, "path_encoder", PATH_ENCODER_ALIASES[self.path_encoder])
        if self.path_encoder not in PATH_ENCODERS:
            raise ValueError(
                f"config field 'path_encoder' must be one of {PATH_ENCODERS}, "
                f"got {self.path_encoder!r}"
            )
        if self.task_planes < 0:
            raise ValueError(f"config field 'task_planes' must be >= 0, got {self.task_planes}")
        if self.her_episodes_per_iteration > self.num_envs:
            raise ValueError("config field 'her_episodes_per_iteration' must be <= num_envs")
        if self.n_step > self.max_episode_steps:
            raise ValueError(
                f"config field 'n_step' ({self.n_step}) exceeds max_episode_steps "
                f"({self.max_episode_steps})"
            )
        inserts = (
            self.num_envs * self.n_step + self.her_episodes_per_iteration * self.max_episode_steps
        )
        if inserts > self.buffer_capacity:
            raise ValueError(
                f"config field 'buffer_capacity' ({self.buffer_capacity}) is smaller than one "
                f"iteration's inserts ({inserts})"
            )
        for name in ("learning_rate", "mixed_learning_rate"):
            value = getattr(self, name)
            if value is not None and not value > 0:
                raise ValueError(f"config field {name!r} must be positive, got {value}")
        start = self.mixed_learning_rate_from_level
        if start is not None:
            if self.mixed_learning_rate is None:
                raise ValueError(
                    "config field 'mixed_learning_rate_from_level' needs mixed_learning_rate"
                )
            if (
                not isinstance(start, int)
                or isinstance(start, bool)
                or not 1 <= start <= self.top_level + 1
            ):
                raise ValueError(
                    "config field 'mixed_learning_rate_from_level' must be in 1..top_level + 1, "
                    f"got {start!r}"
                )
        if (
            self.mixed_learning_rate is not None
            and not self.mixed_phase
            and (start is None or start > self.top_level)
        ):
            raise ValueError(
                "config field 'mixed_learning_rate' needs mixed_phase=True or "
                "mixed_learning_rate_from_level <= top_level (the curriculum never reaches the "
                "mixed phase without it)"
            )
        object.__setattr__(
            self, "mixed_learning_rate_steps", self._checked_steps(self.mixed_learning_rate_steps)
        )
        if self.ema_tau is not None and not 0.0 < self.ema_tau <= 1.0:
            raise ValueError(
                f"config field 'ema_tau' must be in (0, 1] or None, got {self.ema_tau}"
            )
        if self.promote_on not in PROMOTE_ON:
            raise ValueError(
                f"config field 'promote_on' must be one of {PROMOTE_ON}, got {self.promote_on!r}"
            )
        if self.promote_on == "ema" and self.ema_tau is None:
            raise ValueError(
                "config field 'promote_on' is 'ema' but 'ema_tau' is None (no average)"
            )
        if not 0.0 <= self.gamma <= 1.0:
            raise ValueError(f"config field 'gamma' must be in [0, 1], got {self.gamma}")
        self._check_ranges()

    def _check_ranges(self) -> None:
        """The ranges the fields above the structural checks do not cover."""
        unit = ("epsilon_start", "epsilon_end", "promote_threshold", "lower_level_fraction",
                "mixed_lower_fraction")  # fmt: skip
        for name in unit:
            value = getattr(self, name)
            if not 0.0 <= value <= 1.0:
                raise ValueError(f"config field {name!r} must be in [0, 1], got {value}")
        if not 0.0 < self.target_tau <= 1.0:
            raise ValueError(f"config field 'target_tau' must be in (0, 1], got {self.target_tau}")
        positive = ("epsilon_decay_iterations", "total_iterations", "huber_delta", "max_grad_norm")
        for name in positive:
            value = getattr(self, name)
            if not value > 0:
                raise ValueError(f"config field {name!r} must be positive, got {value}")
        if self.target_success is not None and not 0.0 < self.target_success <= 1.0:
            raise ValueError(
                "config field 'target_success' must be in (0, 1] or null, got "
                f"{self.target_success}"
            )
        if self.target_window < 1:
            raise ValueError(f"config field 'target_window' must be >= 1, got {self.target_window}")
        if self.minutes is not None and not self.minutes > 0:
            raise ValueError(f"config field 'minutes' must be positive or null, got {self.minutes}")
        for name in ("seed", "learning_starts", "layout_pool_size", "her_episodes_per_iteration"):
            value = getattr(self, name)
            if value < 0:
                raise ValueError(f"config field {name!r} must be >= 0, got {value}")
        from tljax.envs.registry import TOY_FORM, is_env_name, registered_envs

        if not is_env_name(self.env):
            raise ValueError(
                f"config field 'env' must be one of {', '.join(registered_envs())} or "
                f"{TOY_FORM}, got {self.env!r}"
            )

    def _checked_steps(self, steps: Any) -> tuple[tuple[int, float], ...]:
        """``mixed_learning_rate_steps`` as a tuple of ``(int, float)`` (JSON gives lists).

        Raises:
            ValueError: not a sequence of (iteration >= 0, rate > 0) pairs with rising
                iterations, or steps without mixed_learning_rate.
        """
        name = "config field 'mixed_learning_rate_steps'"
        if not isinstance(steps, (tuple, list)):
            raise ValueError(f"{name} must be a list of [iteration, rate] pairs, got {steps!r}")
        if steps and self.mixed_learning_rate is None:
            raise ValueError(f"{name} needs mixed_learning_rate")
        checked, last = [], -1
        for pair in steps:
            ok = isinstance(pair, (tuple, list)) and len(pair) == 2
            iteration, rate = pair if ok else (None, None)
            ok = ok and isinstance(iteration, int) and not isinstance(iteration, bool)
            ok = ok and isinstance(rate, (int, float)) and not isinstance(rate, bool) and rate > 0
            if not ok or iteration <= last:
                raise ValueError(
                    f"{name} needs [iteration, rate] pairs with iterations >= 0 rising and "
                    f"rates > 0, got {pair!r}"
                )
            checked.append((iteration, float(rate)))
            last = iteration
        return tuple(checked)

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> PretrainConfig:
        """A config from a dict of field values (unknown names raise ValueError)."""
        return from_fields(cls, values, "config")

    @staticmethod
    def read_json(path: str) -> dict[str, Any]:
        """The field values in a JSON file holding an object (not yet checked against fields)."""
        with open(path) as f:
            try:
                values = json.load(f)
            except json.JSONDecodeError as error:
                raise ValueError(f"config file {path} is not JSON: {error}") from None
        if not isinstance(values, dict):
            raise ValueError(f"config file {path} must hold a JSON object")
        return values

    @classmethod
    def from_json(cls, path: str) -> PretrainConfig:
        """A config from a JSON file holding an object of field values (the rest: defaults)."""
        return cls.from_dict(cls.read_json(path))

    def to_dict(self) -> dict[str, Any]:
        """Field values as a JSON-ready dict (tuples as lists, as they come back from JSON)."""

        def listed(v):
            return [listed(x) for x in v] if isinstance(v, tuple) else v

        return {k: listed(v) for k, v in dataclasses.asdict(self).items()}

    def replace(self, **changes: Any) -> PretrainConfig:
        """A copy with some fields changed (the original is never mutated)."""
        return dataclasses.replace(self, **changes)


def check_field_types(config: Any, skip: tuple[str, ...] = ()) -> None:
    """Raises ValueError naming the first field of a config dataclass whose value has the wrong
    type (JSON and flags give strings, floats for ints, bools for numbers); tuple fields are
    checked with their meaning by the config itself."""
    for field in dataclasses.fields(config):
        value, kind = getattr(config, field.name), str(field.type)
        optional = "None" in kind
        if (value is None and optional) or field.name in skip:
            continue
        if kind.startswith("int"):
            ok = isinstance(value, int) and not isinstance(value, bool)
            want = "an integer"
        elif kind.startswith("float"):
            ok = isinstance(value, (int, float)) and not isinstance(value, bool)
            want = "a number"
        elif kind == "bool":
            ok, want = isinstance(value, bool), "true or false"
        elif kind == "str":
            ok, want = isinstance(value, str), "a string"
        else:
            continue
        if not ok:
            none = " or null" if optional else ""
            raise ValueError(f"config field {field.name!r} must be {want}{none}, got {value!r}")


def checked_strides(strides: Any) -> tuple[int, int]:
    """``conv_strides`` as a tuple (JSON gives a list).

    Raises:
        ValueError: not two positive ints.
    """
    if (
        not isinstance(strides, (tuple, list))
        or len(strides) != 2
        or not all(isinstance(s, int) and not isinstance(s, bool) and s >= 1 for s in strides)
    ):
        raise ValueError(f"config field 'conv_strides' must be two positive ints, got {strides!r}")
    return tuple(strides)


def with_ablation(config: PretrainConfig, ablation: str) -> PretrainConfig:
    """The config of an ablation: ``none``, ``gcn`` (GCN encoder), ``lstm``, ``noher``.

    Raises:
        ValueError: unknown ablation name.
    """
    if ablation == "none":
        return config
    if ablation in ("gcn", "lstm"):
        return config.replace(path_encoder=ablation)
    if ablation == "noher":
        return config.replace(her=False)
    raise ValueError(f"ablation must be one of {ABLATIONS}, got {ablation!r}")


def from_fields(cls: Any, values: dict[str, Any], what: str) -> Any:
    """``cls(**values)`` for a config dataclass; unknown names raise ValueError naming them."""
    unknown = sorted(set(values) - {f.name for f in dataclasses.fields(cls)})
    if unknown:
        raise ValueError(f"unknown {what} field(s): {', '.join(unknown)}")
    return cls(**values)


def preset_names() -> tuple[str, ...]:
    """The names of the config presets shipped in ``tljax/agents/presets`` (sorted)."""
    folder = importlib.resources.files("tljax.agents") / "presets"
    names = (entry.name for entry in folder.iterdir())
    return tuple(sorted(name[: -len(".json")] for name in names if name.endswith(".json")))


def read_preset(name: str) -> tuple[PretrainConfig, str]:
    """``(config, description)`` of a named preset: a complete config in a JSON file, so that a
    preset reruns the same way whatever the defaults become (``pretrain --preset NAME``).

    Raises:
        ValueError: an unknown name (listing the known ones).
    """
    if name not in preset_names():
        raise ValueError(f"unknown preset {name!r}; known: {', '.join(preset_names())}")
    text = (importlib.resources.files("tljax.agents") / "presets" / f"{name}.json").read_text()
    record = json.loads(text)
    return PretrainConfig.from_dict(record["config"]), record["description"]


def default_config(env: str = "Letter-7x7") -> PretrainConfig:
    """The embedded default config for an env name: the ``maze`` preset for Maze envs (its env
    set to ``env``), else the ``letter`` preset. Why each setting: docs/pretraining.md."""
    preset = "maze" if env.startswith("Maze") else "letter"
    return read_preset(preset)[0].replace(env=env)
