"""Input checks of the outer loop's learners: traces and labels, refused with a clear error."""

from __future__ import annotations

from collections.abc import Sequence

import jax
import numpy as np

from tljax.logic.traces import strings_to_array


def validate_traces(
    traces: Sequence[str] | np.ndarray | jax.Array, alphabet: str, max_trace_len: int
) -> np.ndarray:
    """Checks and encodes traces as int8[N, T] letter indices padded with -1.

    Raises:
        ValueError: an empty trace set, a letter outside the alphabet (naming trace and
            position), a trace longer than ``max_trace_len``, or an array that is not int[N, T].
    """
    if isinstance(traces, (np.ndarray, jax.Array)):
        array = np.asarray(traces)
        if array.ndim != 2 or not np.issubdtype(array.dtype, np.integer):
            raise ValueError(
                f"traces array must be int[N, T], got {array.dtype}{list(array.shape)}"
            )
        if array.shape[0] == 0:
            raise ValueError("traces: empty trace set")
        bad = np.argwhere((array < -1) | (array >= len(alphabet)))
        if bad.size:
            row, position = bad[0]
            raise ValueError(
                f"unknown letter index {int(array[row, position])} at position {position} of "
                f"trace {row}; alphabet {alphabet!r} has {len(alphabet)} letters (-1 = padding)"
            )
        # A trace's length is one past its last letter (padding may sit anywhere after it).
        last = array.shape[1] - np.argmax(array[:, ::-1] >= 0, axis=1)
        lengths = np.where((array >= 0).any(axis=1), last, 0)
        too_long = np.flatnonzero(lengths > max_trace_len)
        if too_long.size:
            row = int(too_long[0])
            raise ValueError(
                f"trace {row} has length {int(lengths[row])} > max_trace_len={max_trace_len}"
            )
        return array[:, : max(int(lengths.max()), 1)].astype(np.int8)
    traces = list(traces)
    if not traces:
        raise ValueError("traces: empty trace set")
    for row, trace in enumerate(traces):
        if isinstance(trace, str) and len(trace) > max_trace_len:
            raise ValueError(f"trace {row} has length {len(trace)} > max_trace_len={max_trace_len}")
    return strings_to_array(traces, alphabet)


def validate_labels(labels: Sequence[bool] | np.ndarray | jax.Array, num_traces: int) -> np.ndarray:
    """Checks that there are ``num_traces`` boolean labels; returns bool[N].

    Raises:
        ValueError: a label that is not a bool (naming its index), or a count mismatch.
    """
    if isinstance(labels, (np.ndarray, jax.Array)):
        array = np.asarray(labels)
        if array.dtype != np.bool_:
            raise ValueError(f"labels must be booleans, got an array of dtype {array.dtype}")
        if array.ndim != 1:
            raise ValueError(f"labels must be bool[N], got shape {list(array.shape)}")
    else:
        labels = list(labels)
        for index, label in enumerate(labels):
            if not isinstance(label, (bool, np.bool_)):
                raise ValueError(f"label {index} must be a boolean, got {label!r}")
        array = np.asarray(labels, bool)
    if array.shape[0] != num_traces:
        raise ValueError(f"labels: got {array.shape[0]} labels for {num_traces} traces")
    return array
