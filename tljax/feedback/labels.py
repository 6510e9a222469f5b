"""The labels file: one JSON object a line, appended with an fsync per answer, read back validated.

A line reads ``{"episode": 12, "trace": "abca", "label": true, "source": "person"}``: ``label`` is
``true`` (safe: the trace satisfies the constraint), ``false`` (unsafe) or ``null`` (skipped).
A file written by hand for replay may hold only ``{"trace": "ab", "label": true}``; the
missing ``episode`` reads as -1 (no episode id) and the missing ``source`` as ``"file"``. Keys
other than these four are ignored.
"""

from __future__ import annotations

import dataclasses
import json
import os
import tempfile
from collections.abc import Callable
from typing import Any

SETTLED = "settled"  # the source of a record the query rule inferred (tljax.feedback.query)
SOURCES = ("simulated", "person", "file", SETTLED)
NO_EPISODE = -1  # episode id of a record that names none (a hand-written line)


@dataclasses.dataclass(frozen=True)
class LabelRecord:
    """One answer about one finished episode.

    Attributes:
        episode: 0-based id of the finished episode in the run; -1 when the record names none.
        trace: the letters the agent entered, in order (e.g. ``"abca"``).
        label: True = safe (the trace satisfies the constraint), False = unsafe, None = skipped.
        source: who answered: one of :data:`SOURCES`; ``"settled"`` marks an episode that was not
            asked because the answers before it settled its label (``label`` is that label), which
            is no answer: the learner never trains on it.
    """

    episode: int
    trace: str
    label: bool | None
    source: str


def _check_record(record: LabelRecord) -> None:
    """Raises ValueError for a record that :func:`read_labels` would not read back."""
    if isinstance(record.episode, bool) or not isinstance(record.episode, int):
        raise ValueError(f"episode must be an int, got {record.episode!r}")
    if record.episode < NO_EPISODE:
        raise ValueError(f"episode must be >= 0 (or {NO_EPISODE} for none), got {record.episode}")
    if not isinstance(record.trace, str):
        raise ValueError(f"trace must be a string, got {record.trace!r}")
    if record.label is not None and not isinstance(record.label, bool):
        raise ValueError(f"label must be True, False or None, got {record.label!r}")
    if record.source not in SOURCES:
        raise ValueError(f"source must be one of {SOURCES}, got {record.source!r}")


def _to_line(record: LabelRecord) -> str:
    """The JSON line of ``record``, newline included; a record with no episode id omits it."""
    fields: dict[str, Any] = {}
    if record.episode != NO_EPISODE:  # read_labels rejects a negative episode written out
        fields["episode"] = record.episode
    fields.update(trace=record.trace, label=record.label, source=record.source)
    return json.dumps(fields) + "\n"


class LabelsWriter:
    """Appends records to a labels file; each :meth:`append` is on disk when it returns.

    Args:
        path: the labels file; it and its folders are created if missing.
    """

    def __init__(self, path: str | os.PathLike):
        self.path = os.fspath(path)
        parent = os.path.dirname(self.path)
        if parent:
            os.makedirs(parent, exist_ok=True)
        self._file = open(self.path, "a+b")  # closed by close() or __exit__
        # A file whose last line has no newline (edited by hand) would glue the next record onto
        # it, so end that line first.
        if self._file.seek(0, os.SEEK_END) > 0:
            self._file.seek(-1, os.SEEK_END)
            if self._file.read(1) != b"\n":
                self._write(b"\n")

    def _write(self, data: bytes) -> None:
        self._file.write(data)
        self._file.flush()
        os.fsync(self._file.fileno())

    def append(self, record: LabelRecord) -> None:
        """Writes ``record`` as one JSON line, then flushes and fsyncs the file.

        One ``write`` of the whole line, then ``fsync``: a crash or Ctrl-C after this returns
        loses no answer.

        Args:
            record: the answer to store.

        Raises:
            ValueError: a field :func:`read_labels` would reject (other than alphabet letters).
        """
        _check_record(record)
        self._write(_to_line(record).encode("utf-8"))

    def close(self) -> None:
        """Closes the file (idempotent)."""
        self._file.close()

    def __enter__(self) -> LabelsWriter:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()


def _parse_line(text: str, alphabet: str | None) -> LabelRecord:
    """The record of one non-blank line; ValueError (without the location) if it is bad."""
    try:
        fields = json.loads(text)
    except json.JSONDecodeError as error:
        raise ValueError(f"not JSON ({error.msg})") from None
    if not isinstance(fields, dict):
        raise ValueError(f"not a JSON object: {text.strip()[:40]!r}")
    for name in ("trace", "label"):
        if name not in fields:
            raise ValueError(f"missing field {name!r}")
    trace, label = fields["trace"], fields["label"]
    episode = fields.get("episode", NO_EPISODE)
    source = fields.get("source", "file")
    if not isinstance(trace, str):
        raise ValueError(f"trace must be a string, got {trace!r}")
    if label is not None and not isinstance(label, bool):
        raise ValueError(f"label must be true, false or null, got {label!r}")
    if "episode" in fields:
        if isinstance(episode, bool) or not isinstance(episode, int):
            raise ValueError(f"episode must be an integer, got {episode!r}")
        if episode < 0:
            raise ValueError(f"episode must be >= 0, got {episode}")
    if not isinstance(source, str) or source not in SOURCES:
        raise ValueError(f"source must be one of {', '.join(SOURCES)}, got {source!r}")
    if alphabet is not None:
        for position, letter in enumerate(trace):
            if letter not in alphabet:
                raise ValueError(
                    f"letter {letter!r} at position {position} of trace {trace!r} is not in "
                    f"the alphabet {alphabet!r}"
                )
    return LabelRecord(episode=episode, trace=trace, label=label, source=source)


def read_labels(path: str | os.PathLike, alphabet: str | None = None) -> list[LabelRecord]:
    """Reads every record of a labels file, in file order.

    Args:
        path: the labels file; a missing file holds no records.
        alphabet: when given, every trace letter must be one of these.

    Returns:
        The records; blank lines are skipped.

    Raises:
        ValueError: ``"<path>:<line>: <problem>"`` for the first bad line (1-based): not JSON,
            not an object, a missing or wrong-typed field, a label other than true/false/null, a
            negative episode, an unknown source, or a letter outside ``alphabet``.
    """
    path = os.fspath(path)
    try:
        with open(path, encoding="utf-8") as file:
            lines = file.readlines()
    except FileNotFoundError:
        return []
    records = []
    for number, text in enumerate(lines, start=1):
        if not text.strip():
            continue
        try:
            records.append(_parse_line(text, alphabet))
        except ValueError as error:
            raise ValueError(f"{path}:{number}: {error}") from None
    return records


def truncate_labels(path: str | os.PathLike, keep: Callable[[LabelRecord], bool]) -> int:
    """Rewrites a labels file keeping only the records ``keep`` accepts (used on resume).

    The new file is written beside the old one, fsynced, then moved over it with ``os.replace``,
    so a crash leaves either the old file or the new one, never a mix.

    Args:
        path: the labels file; a missing file is left missing.
        keep: ``keep(record)`` is True for the records to keep.

    Returns:
        How many records were kept.

    Raises:
        ValueError: a bad line in the file (see :func:`read_labels`); the file is then unchanged.
    """
    path = os.fspath(path)
    if not os.path.exists(path):
        return 0
    kept = [record for record in read_labels(path) if keep(record)]
    folder = os.path.dirname(os.path.abspath(path))
    handle, temp_path = tempfile.mkstemp(dir=folder, prefix=".labels-", suffix=".tmp")
    try:
        with os.fdopen(handle, "wb") as file:
            file.write("".join(_to_line(record) for record in kept).encode("utf-8"))
            file.flush()
            os.fsync(file.fileno())
        os.replace(temp_path, path)
    except BaseException:
        if os.path.exists(temp_path):
            os.remove(temp_path)
        raise
    _fsync_folder(folder)
    return len(kept)


def _fsync_folder(folder: str) -> None:
    """Makes a rename in ``folder`` durable where the OS allows it (POSIX; a no-op elsewhere)."""
    try:
        handle = os.open(folder, os.O_RDONLY)
    except OSError:  # pragma: no cover - e.g. Windows cannot open a folder
        return
    try:
        os.fsync(handle)
    except OSError:  # pragma: no cover - some file systems refuse
        pass
    finally:
        os.close(handle)
