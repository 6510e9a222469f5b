"""Configuration of the online phase: the inner loop's DQN on the env reward and the outer loop."""

from __future__ import annotations

import dataclasses
from typing import Any

from tljax.agents.config import check_field_types, checked_strides, from_fields

METHODS = ("proposed", "reward-shaping", "naive-shield", "known")
LEARNERS = ("tlnn", "ilp")
QUERY_MODES = ("all", "uncertain", "occam", "committee")  # see tljax.feedback.query
BIASED_MODES = ("occam", "committee")  # settle by the learner's bias, so they audit
AUDIT_SCHEDULES = ("fixed", "harmonic")
# Episodes per refit when ``refit_every`` is not given: Figure 6's 50 when every episode is
# asked; 10 for a selective --query, whose answers come rarely and whose distrust windows last
# ``refit_every`` open episodes (at 50 the committee lost equivalence that asking all kept,
# experiments/results/online/README.md).
REFIT_EVERY = {mode: 50 if mode == "all" else 10 for mode in QUERY_MODES}

# Fields that only steer the host loop or the labelling: a resumed run may change them freely.
ONLINE_HOST_FIELDS = ("episodes", "checkpoint_every", "max_labels_per_refit")
# The outer loop's fields (labelling, refits, checkpoints): the inner loop never reads them.
OUTER_LOOP_FIELDS = (
    "episodes", "refit_every", "learner", "learner_max_depth", "label_noise",
    "max_labels_per_refit", "query", "audit", "audit_schedule", "committee_size",
    "committee_noise", "committee_quorum", "learn_implied", "label_budget", "checkpoint_every",
)  # fmt: skip
# The fields that draw the world (the layout family) and the keys: the inner loop's functions
# take the world and the key as arguments (``OnlineWorld``), so they never read these.
WORLD_FIELDS = ("seed", "layouts")


@dataclasses.dataclass(frozen=True)
class OnlineConfig:
    """Everything that fixes an online run but the shield, the true constraint and the oracle.

    One *iteration* steps all ``num_envs`` envs once and takes ``updates_per_iteration``
    gradient steps of ``Q_R``; the host sees finished episodes every ``chunk_iterations``.

    Methods (paper section 5.3; only the inner loop differs, the outer loop is shared):

    * ``proposed``: ``argmax_a max(Q_R(s, a), Q_s(s, a; phi_hat))`` (paper equation (5));
    * ``known``: the same with the true constraint given from the first episode (no labels);
    * ``naive-shield``: actions with ``Q_s < naive_threshold`` are removed (if all are, the
      shield's best is kept), then ``argmax Q_R``;
    * ``reward-shaping``: no shield; ``Q_R`` learns the env reward plus the potential-based term
      ``shaping_scale * (gamma * Phi(q') - Phi(q))``, ``Phi(q) = -`` (letters still needed to
      satisfy ``phi_hat`` from its state ``q``), and sees ``q`` in its input.
    """

    env: str = "Letter-7x7"
    method: str = "proposed"
    seed: int = 0
    # The online world: one family of layouts, each episode drawn from it.
    num_envs: int = 16
    layouts: int = 1  # layouts in the family, drawn from the seed; 0: a fresh layout each reset
    max_episode_steps: int = 64  # the time limit (a truncation); default the shield's horizon
    max_paths: int = 4  # rows of the learned constraint's encoding
    # Q_R: DQN on the env reward (paid once per episode, so Q_R is in [0, 1] like Q_s).
    buffer_capacity: int = 16384
    batch_size: int = 64
    learning_rate: float = 5e-4
    gamma: float = 0.95  # the shield's discount by default, so that Q_R and Q_s share a scale
    target_tau: float = 0.01
    learning_starts: int = 1024  # env steps before the first update
    updates_per_iteration: int = 1
    max_grad_norm: float = 10.0
    epsilon_start: float = 1.0
    epsilon_end: float = 0.02
    epsilon_decay_iterations: int = 4000
    obs_features: int = 64
    hidden: int = 64
    conv_strides: tuple[int, ...] = (2, 2)
    # Letters of the random path each episode follows while there is no phi_hat (0: none; see
    # tljax.agents.online).
    probe_length: int = 3
    naive_threshold: float = 0.1
    shaping_scale: float = 1.0
    chunk_iterations: int = 64
    # Outer loop.
    episodes: int = 3000
    # Episodes answered (or settled, by a selective --query) per refit; None (the default):
    # REFIT_EVERY[query], resolved here, so a replace(query=...) keeps the resolved value.
    refit_every: int | None = None
    learner: str = "tlnn"
    # The longest path the learner may use; a refit costs ~ |letters|^depth (3000 Letter traces:
    # 0.17 s at depth 3, 9.3 s at depth 5, benchmarks/online.py).
    learner_max_depth: int = 3
    label_noise: float = 0.0  # the simulated oracle's flip rate, also declared to the learner
    max_labels_per_refit: int | None = None  # questions asked per refit window; None: all
    # "all": ask about every episode; "uncertain": only about those whose label the answers so
    # far do not settle (tljax.feedback.query; margin 2 when label_noise > 0); "occam": also
    # not about those the cheapest consistent MTA labels by a cost ratio of 2; "committee": also
    # not about those on which a committee of cheap consistent MTAs agrees.
    query: str = "all"
    # --query occam and committee: the share of the episodes they settle (and the exact tests
    # leave open) asked anyway; an answer that contradicts the settled label turns that settling
    # off for the next refit_every open episodes (tljax.agents.online_labels.Labeller).
    audit: float = 0.1
    # "fixed": audit that share throughout; "harmonic": audit a share audit / (1 + k), k the
    # audits in a row whose answer agreed, so audits thin out while they keep agreeing (about
    # sqrt(2 * audit * n) of n such episodes instead of audit * n) and return to the full share
    # at a contradiction.
    audit_schedule: str = "fixed"
    # --query committee: its members besides the cheapest MTA, the spread of their log path
    # costs, and how many of them must dissent for an episode to be asked (tljax.feedback.query).
    committee_size: int = 8
    committee_noise: float = 1.0
    committee_quorum: int = 2
    # Train the learner on the labels the exact tests imply as well as on the answers (a
    # selective --query, clean labels only: with label noise the implication is not certain).
    learn_implied: bool = False
    label_budget: int | None = None  # most answers in the whole run; None: no limit
    checkpoint_every: int = 20  # chunks

    def __post_init__(self):
        check_field_types(self)
        if self.method not in METHODS:
            raise ValueError(f"config field 'method' must be one of {METHODS}, got {self.method!r}")
        if self.learner not in LEARNERS:
            raise ValueError(
                f"config field 'learner' must be one of {LEARNERS}, got {self.learner!r}"
            )
        object.__setattr__(self, "conv_strides", checked_strides(self.conv_strides))
        if self.query not in QUERY_MODES:
            raise ValueError(
                f"config field 'query' must be one of {QUERY_MODES}, got {self.query!r}"
            )
        if self.refit_every is None:
            object.__setattr__(self, "refit_every", REFIT_EVERY[self.query])
        positive = (
            "num_envs", "max_episode_steps", "max_paths", "buffer_capacity", "batch_size",
            "updates_per_iteration", "epsilon_decay_iterations", "obs_features", "hidden",
            "chunk_iterations", "episodes", "refit_every", "learner_max_depth",
            "checkpoint_every", "committee_size", "committee_quorum",
        )  # fmt: skip
        for name in positive:
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value <= 0:
                raise ValueError(f"config field {name!r} must be a positive int, got {value!r}")
        for name in ("layouts", "learning_starts", "probe_length"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 0:
                raise ValueError(f"config field {name!r} must be an int >= 0, got {value!r}")
        for name in ("max_labels_per_refit", "label_budget"):
            cap = getattr(self, name)
            if cap is not None and (isinstance(cap, bool) or not isinstance(cap, int) or cap <= 0):
                raise ValueError(
                    f"config field {name!r} must be a positive int or None, got {cap!r}"
                )
        for name in ("learning_rate", "max_grad_norm", "shaping_scale", "committee_noise"):
            if not getattr(self, name) > 0:
                value = getattr(self, name)
                raise ValueError(f"config field {name!r} must be positive, got {value}")
        unit = ("gamma", "target_tau", "epsilon_start", "epsilon_end", "naive_threshold",
                "audit")  # fmt: skip
        for name in unit:
            if not 0.0 <= getattr(self, name) <= 1.0:
                value = getattr(self, name)
                raise ValueError(f"config field {name!r} must be in [0, 1], got {value}")
        if not 0.0 <= self.label_noise < 0.5:
            raise ValueError(
                f"config field 'label_noise' must be in [0, 0.5), got {self.label_noise}"
            )
        if self.audit_schedule not in AUDIT_SCHEDULES:
            raise ValueError(
                f"config field 'audit_schedule' must be one of {AUDIT_SCHEDULES}, "
                f"got {self.audit_schedule!r}"
            )
        if self.learn_implied and (self.query == "all" or self.label_noise > 0):
            raise ValueError(
                "config field 'learn_implied' needs a selective 'query' and 'label_noise' 0, "
                f"got query {self.query!r}, label_noise {self.label_noise}"
            )
        if self.committee_quorum > self.committee_size:
            raise ValueError(
                f"config field 'committee_quorum' ({self.committee_quorum}) must be at most "
                f"'committee_size' ({self.committee_size})"
            )
        if self.buffer_capacity < self.num_envs:
            raise ValueError("config field 'buffer_capacity' must be >= num_envs")

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> OnlineConfig:
        """A config from field values (unknown names raise ValueError)."""
        return from_fields(cls, values, "online config")

    def to_dict(self) -> dict[str, Any]:
        """Field values as a JSON-ready dict."""
        values = dataclasses.asdict(self)
        values["conv_strides"] = list(self.conv_strides)
        return values

    def replace(self, **changes: Any) -> OnlineConfig:
        """A copy with some fields changed."""
        return dataclasses.replace(self, **changes)

    def inner_loop(self) -> OnlineConfig:
        """This config with the fields of :data:`OUTER_LOOP_FIELDS` at their defaults: what the
        inner loop (:func:`tljax.agents.online.make_online`, ``online_env``) is built from."""
        return self._at_defaults(OUTER_LOOP_FIELDS)

    def inner_program(self) -> OnlineConfig:
        """:meth:`inner_loop` with the fields of :data:`WORLD_FIELDS` at their defaults too:
        what the inner loop's functions are built from (the world and the key are their
        arguments, so one program serves every seed and layout family)."""
        return self._at_defaults(OUTER_LOOP_FIELDS + WORLD_FIELDS)

    def _at_defaults(self, names: tuple[str, ...]) -> OnlineConfig:
        defaults = {f.name: f.default for f in dataclasses.fields(self)}
        return self.replace(**{name: defaults[name] for name in names})
