"""Who labels a finished episode: a simulated oracle, a labels file (replay) or a person."""

from __future__ import annotations

import dataclasses
import os
import sys
from collections.abc import Callable
from typing import Any, TextIO

import numpy as np

from tljax.feedback.labels import SETTLED, LabelRecord, read_labels
from tljax.logic.mta import MTA

PROMPT = "safe (s) / unsafe (u) / skip (k)? "
HINT = "please answer s (safe), u (unsafe) or k (skip)"
_ANSWERS = {"s": True, "safe": True, "u": False, "unsafe": False, "k": None, "skip": None}


@dataclasses.dataclass(frozen=True)
class Episode:
    """A finished episode, as shown to an oracle.

    Attributes:
        episode: 0-based id of the episode in the run.
        trace: the letters the agent entered, in order.
        picture: builds an ASCII picture of the episode; the person oracles call it.
        env_return: the episode's undiscounted env return.
        frames: builds the episode's RGB frames (uint8[H, W, 3] each, the start state first)
            with the env's own renderer; only the web oracle calls it.
    """

    episode: int
    trace: str
    picture: Callable[[], str] | None = None
    env_return: float = 0.0
    frames: Callable[[], list[np.ndarray]] | None = None


class Oracle:
    """What the online loop asks: a label for each finished episode, and who gave it.

    Subclasses define ``source`` and :meth:`label`; the hooks below do nothing by default.
    """

    source: str = ""
    observes: bool = False  # whether the loop should call observe() with the run's progress

    def label(self, ep: Episode) -> bool | None:
        """True = safe, False = unsafe, None = no answer (the episode stays unlabelled)."""
        raise NotImplementedError

    def recorded(self, record: LabelRecord) -> None:
        """Called once the answer to the last :meth:`label` is on disk (flushed and fsync'd)."""

    def observe(self, progress: dict[str, Any]) -> None:
        """The run's progress (see ``online_loop.run_progress``), when ``observes`` is True."""

    def close(self) -> None:
        """Releases what the oracle holds (a server, a file); called once when the run stops."""


class SimulatedOracle(Oracle):
    """Labels by a ground-truth constraint, each label flipped with probability ``noise``.

    The flip of an episode is drawn from ``np.random.default_rng([seed, episode])``, so the label
    of an episode depends only on the seed and its id, not on how many were labelled before:
    a resumed run gets the same labels.

    Args:
        truth: the true constraint; a trace is safe iff it satisfies ``truth``.
        noise: probability of a flipped label, in ``[0, 0.5)``.
        seed: a non-negative seed.

    Raises:
        ValueError: ``noise`` outside ``[0, 0.5)`` or a negative ``seed``.
    """

    source = "simulated"

    def __init__(self, truth: MTA, noise: float = 0.0, seed: int = 0):
        if not 0.0 <= noise < 0.5:
            raise ValueError(f"noise must be in [0, 0.5), got {noise}")
        if seed < 0:
            raise ValueError(f"seed must be >= 0, got {seed}")
        self.truth = truth
        self.noise = noise
        self.seed = seed

    def label(self, ep: Episode) -> bool:
        """Whether ``ep.trace`` satisfies the truth, possibly flipped.

        Raises:
            ValueError: ``noise > 0`` and a negative episode id (it cannot seed the flip).
        """
        safe = self.truth.satisfied_by(ep.trace)
        if self.noise == 0.0:
            return safe
        if ep.episode < 0:
            raise ValueError(f"a noisy simulated label needs an episode id >= 0, got {ep.episode}")
        flip = np.random.default_rng([self.seed, ep.episode]).random() < self.noise
        return safe != bool(flip)


class FileOracle(Oracle):
    """Replays the answers of a labels file.

    Lookup for an episode: the record with the same episode id and the same trace (its label,
    None included: a skip replays as a skip); else the last non-skipped label of any record with
    the same trace (hand-written records without an episode id included); else None.

    Args:
        path: the labels file (see :mod:`tljax.feedback.labels`).
        alphabet: when given, every trace letter in the file must be one of these.

    Raises:
        ValueError: no such file, or a bad line in it (naming the file and line).
    """

    source = "file"

    def __init__(self, path: str | os.PathLike, alphabet: str | None):
        if not os.path.isfile(path):
            raise ValueError(f"labels file {os.fspath(path)!r} does not exist")
        self._by_episode: dict[tuple[int, str], bool | None] = {}
        self._by_trace: dict[str, bool] = {}
        for record in read_labels(path, alphabet):  # later records overwrite earlier ones
            if record.source == SETTLED:  # inferred by the query rule, not an answer
                continue
            if record.episode >= 0:
                self._by_episode[(record.episode, record.trace)] = record.label
            if record.label is not None:
                self._by_trace[record.trace] = record.label

    def label(self, ep: Episode) -> bool | None:
        """The recorded answer for ``ep`` (see the class docstring), None if there is none."""
        key = (ep.episode, ep.trace)
        if key in self._by_episode:
            return self._by_episode[key]
        return self._by_trace.get(ep.trace)


class TerminalOracle(Oracle):
    """Asks a person at the terminal.

    Args:
        input_fn: reads one answer after printing its prompt (``input`` by default).
        output: where the episode is shown.
    """

    source = "person"

    def __init__(self, input_fn: Callable[[str], str] = input, output: TextIO = sys.stdout):
        self.input_fn = input_fn
        self.output = output

    def label(self, ep: Episode) -> bool | None:
        """Shows ``ep`` and asks until the answer is safe, unsafe or skip.

        Returns:
            True (safe), False (unsafe) or None (skip).

        Raises:
            EOFError: the input ended (the caller stops the run cleanly).
        """
        letters = " ".join(ep.trace) if ep.trace else "(no letter entered)"
        print(f"episode {ep.episode}, return {ep.env_return:.2f}", file=self.output)
        print(f"trace: {letters}", file=self.output)
        if ep.picture is not None:
            print(ep.picture(), file=self.output)
        while True:
            self.output.flush()  # show the episode before the prompt, which input_fn prints
            answer = self.input_fn(PROMPT).strip().lower()
            if answer in _ANSWERS:
                return _ANSWERS[answer]
            print(HINT, file=self.output)
