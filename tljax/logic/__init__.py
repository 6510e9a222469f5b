"""The temporal-logic core: skeleton paths, MTAs, jittable task states, DFAs and traces.

Every other part of tljax (envs, TLNN, shield, HER) takes its semantics from here.
"""

from tljax.logic.dfa import DFA, equivalent, minimize, to_dfa
from tljax.logic.encoding import (
    PAD,
    TaskState,
    decode,
    encode,
    path_lengths,
    progress,
    progress_trace,
    remaining_suffixes,
    satisfied,
    valid_mask,
)
from tljax.logic.mta import MTA, canonical_paths, is_subsequence
from tljax.logic.sampling import sample_task
from tljax.logic.traces import (
    array_to_strings,
    flip_labels,
    label_traces,
    random_traces,
    strings_to_array,
)

__all__ = [
    "DFA",
    "MTA",
    "PAD",
    "TaskState",
    "array_to_strings",
    "canonical_paths",
    "decode",
    "encode",
    "equivalent",
    "flip_labels",
    "is_subsequence",
    "label_traces",
    "minimize",
    "path_lengths",
    "progress",
    "progress_trace",
    "random_traces",
    "remaining_suffixes",
    "sample_task",
    "satisfied",
    "strings_to_array",
    "to_dfa",
    "valid_mask",
]
