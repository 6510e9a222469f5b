"""Traces: conversion between strings and padded arrays, random generation, labelling, noise."""

from __future__ import annotations

from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from tljax.logic.encoding import PAD, TaskState, progress_trace, satisfied
from tljax.logic.mta import validate_alphabet


def strings_to_array(
    traces: Sequence[str], alphabet: str, max_len: int | None = None
) -> np.ndarray:
    """Encodes traces as letter indices, padded with -1.

    Args:
        traces: N strings over ``alphabet``.
        alphabet: the letters; index = position.
        max_len: columns; defaults to the longest trace (at least 1).

    Returns:
        int8[N, max_len].

    Raises:
        ValueError: a letter outside the alphabet (naming trace and position), or a trace longer
            than ``max_len``.
    """
    validate_alphabet(alphabet)
    lookup = {letter: index for index, letter in enumerate(alphabet)}
    longest = max((len(trace) for trace in traces), default=0)
    max_len = max(longest, 1) if max_len is None else max_len
    out = np.full((len(traces), max_len), PAD, np.int8)
    for row, trace in enumerate(traces):
        if not isinstance(trace, str):
            raise ValueError(f"trace {row} must be a string, got {trace!r}")
        if len(trace) > max_len:
            raise ValueError(f"trace {row} has length {len(trace)} > max_len={max_len}")
        for position, letter in enumerate(trace):
            if letter not in lookup:
                raise ValueError(
                    f"unknown letter {letter!r} at position {position} of trace {row} "
                    f"({trace!r}); alphabet is {alphabet!r}"
                )
            out[row, position] = lookup[letter]
    return out


def array_to_strings(traces: np.ndarray | jax.Array, alphabet: str) -> list[str]:
    """Decodes int[N, T] letter indices (``-1`` skipped) into strings."""
    traces = np.asarray(traces)
    return ["".join(alphabet[i] for i in row if i >= 0) for row in traces]


def random_traces(
    key: jax.Array, num: int, *, num_letters: int, max_len: int, min_len: int = 1
) -> jax.Array:
    """Uniform random traces: length uniform in ``min_len..max_len``, letters uniform.

    Returns:
        int8[num, max_len], padded with -1 after each trace's length.
    """
    key_lengths, key_letters = jax.random.split(key)
    lengths = jax.random.randint(key_lengths, (num,), min_len, max_len + 1)
    letters = jax.random.randint(key_letters, (num, max_len), 0, num_letters)
    return jnp.where(jnp.arange(max_len)[None, :] < lengths[:, None], letters, PAD).astype(jnp.int8)


def label_traces(task: TaskState, traces: jax.Array) -> jax.Array:
    """Whether each trace satisfies ``task`` (from its current pointers). Jittable.

    Args:
        task: one task, unbatched.
        traces: int[N, T], padded with -1.

    Returns:
        bool[N].
    """
    return jax.vmap(lambda trace: satisfied(progress_trace(task, trace)))(traces)


def flip_labels(key: jax.Array, labels: jax.Array, fraction: float) -> jax.Array:
    """Flips exactly ``round(fraction * N)`` labels, chosen uniformly without replacement.

    The paper "swaps 2% of labels"; an exact count keeps the noise level what it says.
    """
    if not 0.0 <= fraction <= 1.0:
        raise ValueError(f"fraction must be in [0, 1], got {fraction}")
    num = labels.shape[0]
    count = int(round(fraction * num))
    chosen = jax.random.permutation(key, num)[:count]
    return labels.at[chosen].set(~labels[chosen])
