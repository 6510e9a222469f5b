"""Who labels each finished episode of the online phase: the oracle, the query rule, or nobody.

:func:`parse_oracle` and :func:`make_oracle` turn ``--oracle`` into an oracle;
:class:`Labeller` holds the answers so far (the learner's data) and asks, settles (``--query
uncertain``: the :class:`~tljax.feedback.VersionSpace` of the answers already implies the label;
``--query occam``: also the cheapest consistent MTA does, by a cost ratio; ``--query
committee``: also fewer than a quorum of a committee of cheap consistent MTAs dissent from it,
and ``phi_hat`` does not) or skips each episode, appending every record to the labels file.
The learner trains on the answers; with ``learn_implied`` (clean labels) also on the labels the
exact tests settle, which every hypothesis consistent with the answers gives, but never on
those occam or the committee settle.

Occam and committee settling trust the learner's bias and can be wrong while the answers are
few; with nothing to show it, a wrong ``phi_hat`` would stay for good. So a share ``audit`` of
the episodes they settle is asked anyway (drawn from the seed and the episode, so a resumed run
audits the same ones), and an audited answer that contradicts the settled label turns that
settling off for the next ``refit_every`` open episodes: they are asked, and the refit they
make due sees them. Under ``audit_schedule="harmonic"`` the share falls as ``audit / (1 + k)``
after ``k`` audits in a row that agreed, and is whole again after a contradiction.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import numpy as np

from tljax.agents.online_config import BIASED_MODES, OnlineConfig
from tljax.feedback import (
    SETTLED,
    Episode,
    FileOracle,
    LabelRecord,
    LabelsWriter,
    SimulatedOracle,
    TerminalOracle,
    VersionSpace,
)
from tljax.logic import MTA

if TYPE_CHECKING:
    from tljax.agents.online_loop import HostState

PERSON_ORACLES = ("terminal", "web")  # a resumed run may change one for the other
AUDIT_STREAM = 0xA0D17  # keeps the audit draws apart from the oracle's noise stream


def parse_oracle(spec: str) -> tuple[str, str | None]:
    """``"simulated"``, ``"terminal"``, ``"web"`` or ``"file:PATH"`` as ``(kind, path)``.

    Raises:
        ValueError: any other text.
    """
    if spec in ("simulated", *PERSON_ORACLES):
        return spec, None
    if spec.startswith("file:") and len(spec) > len("file:"):
        return "file", spec[len("file:") :]
    raise ValueError(f"--oracle must be simulated, terminal, web or file:PATH, got {spec!r}")


def make_oracle(kind: str, path: str | None, truth: MTA, config: OnlineConfig, alphabet: str,
                 input_fn: Callable[[str], str] | None):
    """The oracle of ``kind``, except ``web`` (its server starts later, see run_online)."""
    if kind == "simulated":
        return SimulatedOracle(truth, noise=config.label_noise, seed=config.seed)
    if kind == "file":
        return FileOracle(path, alphabet)
    return TerminalOracle(input_fn=input_fn or input)


def audit_draw(seed: int, episode: int) -> float:
    """A uniform number in ``[0, 1)`` fixed by the run's seed and the episode, so that a resumed
    run audits the same episodes."""
    return float(np.random.default_rng((seed, episode, AUDIT_STREAM)).random())


def audit_share(config: OnlineConfig, host: HostState) -> float:
    """The chance that an episode occam or the committee settles is asked anyway: ``audit``, or
    under the ``harmonic`` schedule ``audit / (1 + k)`` after ``k`` audits in a row that
    agreed."""
    if config.audit_schedule == "harmonic":
        return config.audit / (1 + host.audits_agreed)
    return config.audit


class Labeller:
    """Decides, episode by episode, who labels it: the oracle, the query rule, or nobody.

    Holds the answers so far (the learner's data, in episode order), the episodes answered
    before a crash that are reused instead of asked again, and with a selective ``query`` the
    :class:`~tljax.feedback.VersionSpace` of the answers.

    Args:
        config: the run's config (query, audit, budget, cap).
        oracle: the oracle (``label(Episode)`` and ``source``).
        records: the labels file's records (the last record of an episode counts).
        episodes: episodes already processed (the checkpoint's count).
        alphabet: the letters.
        writer: where new records are appended.
    """

    def __init__(self, config: OnlineConfig, oracle: Any, records: list[LabelRecord],
                 episodes: int, alphabet: str, writer: LabelsWriter):
        self.config, self.oracle, self.alphabet, self.writer = config, oracle, alphabet, writer
        latest = {r.episode: r for r in records if r.episode >= 0}
        done = [latest[e] for e in sorted(latest) if e < episodes and latest[e].label is not None]
        self.pending = {e: r for e, r in latest.items() if e >= episodes}
        self.traces: list[str] = []  # the learner's data: the answers (and implied labels)
        self.labels: list[bool] = []
        self.space = None
        if config.query != "all":
            noisy = config.label_noise > 0
            self.space = VersionSpace(
                len(alphabet), config.learner_max_depth, margin=2 if noisy else 1,
                committee=config.committee_size, noise=config.committee_noise,
                quorum=config.committee_quorum, seed=config.seed,
            )  # fmt: skip
        for record in done:  # in episode order, as they were decided
            if record.source != SETTLED:
                self._learn(record.trace, bool(record.label), answer=True)
            elif config.learn_implied and self.space.settled(
                self._indices(record.trace)
            ) == bool(record.label):  # implied then, by the answers before it
                self._learn(record.trace, bool(record.label), answer=False)

    def _learn(self, trace: str, label: bool, answer: bool) -> None:
        """Adds a label to the learner's data, and an answer to the version space."""
        self.traces.append(trace)
        self.labels.append(label)
        if answer and self.space is not None:
            self.space.add(self._indices(trace), label)

    def _indices(self, trace: str) -> np.ndarray:
        return np.array([self.alphabet.index(c) for c in trace], np.int64)

    def _record(self, record: LabelRecord) -> LabelRecord:
        """``record``, appended unless the file already holds it from before a crash."""
        before = self.pending.pop(record.episode, None)
        if before is not None and before.trace == record.trace and (
            (before.source == SETTLED) == (record.source == SETTLED)
        ):
            return before
        self.writer.append(record)
        return record

    def _biased(self, episode: Episode, letters: np.ndarray, host: HostState,
                phi_hat: MTA | None) -> tuple[bool | None, bool | None]:
        """``(settled, audit)`` for an episode the exact tests leave open, under occam or the
        committee: the label they settle it with (None: ask), and the label they would have
        given an episode audited instead (None: not audited)."""
        config = self.config
        if host.distrust > 0:
            host.distrust -= 1
            return None, None
        biased = {"occam": self.space.occam_settled,
                  "committee": self.space.committee_settled}[config.query]  # fmt: skip
        settled = biased(letters)
        if settled is None or (config.query == "committee" and phi_hat is not None
                               and phi_hat.paths
                               and phi_hat.satisfied_by(episode.trace) != settled):  # fmt: skip
            return None, None
        if audit_draw(config.seed, episode.episode) < audit_share(config, host):
            return None, settled
        return settled, None

    def label(self, episode: Episode, host: HostState, may_ask: bool,
              phi_hat: MTA | None = None) -> tuple[bool, str]:
        """Labels one finished episode; returns ``(asked, label text)`` for the log, where the
        text is ``"1"`` / ``"0"`` for an answer or a settled label, ``""`` for none or a skip.

        ``phi_hat`` is the hypothesis the agent follows: under ``--query committee`` it is a
        member too, and its dissent alone makes the episode asked, since the learner never
        trains on what the vote settles and nothing else would correct it."""
        config = self.config
        if not may_ask:
            return False, ""
        if config.label_budget is not None and host.answers >= config.label_budget:
            return False, ""
        audit = None  # the label occam or the committee would have given an audited episode
        if self.space is not None:
            letters = self._indices(episode.trace)
            settled = self.space.settled(letters)
            implied = settled is not None
            if settled is None and config.query in BIASED_MODES:
                settled, audit = self._biased(episode, letters, host, phi_hat)
            if settled is not None:
                self._record(LabelRecord(episode.episode, episode.trace, settled, SETTLED))
                host.settled += 1
                if implied and config.learn_implied:
                    self._learn(episode.trace, settled, answer=False)
                return False, str(int(settled))
        before = self.pending.get(episode.episode)
        if before is not None and before.trace == episode.trace and before.source != SETTLED:
            record = self._record(before)  # answered before a crash: not asked again
        else:
            answer = self.oracle.label(episode)
            record = self._record(
                LabelRecord(episode.episode, episode.trace, answer, self.oracle.source)
            )
            self.oracle.recorded(record)  # on disk: the web page may show the next episode
        host.asked += 1
        host.asked_in_window += 1
        if record.label is None:
            return True, ""
        if audit is not None:
            host.audited += 1
            if bool(record.label) != audit:  # the learner's bias was wrong here: ask on a while
                host.contradicted += 1
                host.distrust = config.refit_every
                host.audits_agreed = 0
            else:
                host.audits_agreed += 1
        self._learn(episode.trace, bool(record.label), answer=True)
        host.answers += 1
        return True, str(int(record.label))
