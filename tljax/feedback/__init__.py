"""The outer loop's feedback: who labels each finished episode, and the labels file.

An oracle (:class:`SimulatedOracle` from a true constraint, :class:`FileOracle` replaying a
labels file, :class:`TerminalOracle` asking a person at the terminal, shown :func:`ascii_episode`,
:class:`WebOracle` asking one at a local page, shown :func:`episode_frames`) labels each
finished :class:`Episode` safe, unsafe or skipped; the online loop appends every answer to the
crash-safe labels file with :class:`LabelsWriter` and reads it back with :func:`read_labels`.
With ``--query uncertain`` it asks only about episodes whose label the answers so far do not
settle (:class:`VersionSpace`).
"""

from tljax.feedback.labels import (
    NO_EPISODE,
    SETTLED,
    SOURCES,
    LabelRecord,
    LabelsWriter,
    read_labels,
    truncate_labels,
)
from tljax.feedback.oracles import Episode, FileOracle, Oracle, SimulatedOracle, TerminalOracle
from tljax.feedback.pictures import ascii_episode, episode_frames
from tljax.feedback.query import QUERY_MODES, VersionSpace, subsequence_vector
from tljax.feedback.web import WebOracle

__all__ = [
    "NO_EPISODE",
    "QUERY_MODES",
    "SETTLED",
    "SOURCES",
    "Episode",
    "FileOracle",
    "LabelRecord",
    "LabelsWriter",
    "Oracle",
    "SimulatedOracle",
    "TerminalOracle",
    "VersionSpace",
    "WebOracle",
    "ascii_episode",
    "episode_frames",
    "read_labels",
    "subsequence_vector",
    "truncate_labels",
]
