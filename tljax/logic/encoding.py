"""Fixed-size, jittable task states: padded skeleton paths plus one progress pointer per path."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from tljax.logic.mta import MTA

PAD = -1  # letter index that marks padding in paths and "no letter" in traces


class TaskState(struct.PyTreeNode):
    """The state of a temporal-logic task: a padded MTA and how far each path is matched.

    A row of ``paths`` whose first entry is ``PAD`` is an unused slot. Letters are indices into
    the alphabet the task was encoded with.

    Attributes:
        paths: int8[max_paths, max_depth], letter indices, padded with -1 at the end of each row.
        pointers: int8[max_paths], how many leading letters of each path have been matched.
    """

    paths: jax.Array
    pointers: jax.Array


def encode(mta: MTA, *, max_paths: int | None = None, max_depth: int | None = None) -> TaskState:
    """Encodes ``mta`` as a fresh :class:`TaskState` (all pointers 0), on the host.

    Args:
        mta: the task.
        max_paths: rows of the encoding; defaults to ``mta.max_paths``.
        max_depth: columns of the encoding; defaults to ``mta.max_depth``.

    Raises:
        ValueError: the MTA has more paths or a longer path than the encoding holds.
    """
    max_paths = mta.max_paths if max_paths is None else max_paths
    max_depth = mta.max_depth if max_depth is None else max_depth
    if len(mta.paths) > max_paths:
        raise ValueError(f"MTA has {len(mta.paths)} paths > max_paths={max_paths}")
    if mta.depth > max_depth:
        raise ValueError(f"MTA has a path of length {mta.depth} > max_depth={max_depth}")
    paths = np.full((max_paths, max_depth), PAD, np.int8)
    for row, path in enumerate(mta.paths):
        paths[row, : len(path)] = [mta.alphabet.index(letter) for letter in path]
    return TaskState(paths=jnp.asarray(paths), pointers=jnp.zeros((max_paths,), jnp.int8))


def _check_unbatched(paths, caller: str) -> None:
    """Raises a ValueError (at trace time, before compiling) unless ``paths`` is rank 2."""
    if paths.ndim != 2:
        raise ValueError(
            f"{caller} takes one task: paths must have shape [max_paths, max_depth], got "
            f"{tuple(paths.shape)} (jax.vmap it for a batch)"
        )


def decode(task: TaskState, alphabet: str, **mta_kwargs) -> MTA:
    """The MTA of a single (unbatched) task state's paths, ignoring pointers, on the host."""
    paths = np.asarray(task.paths)
    _check_unbatched(paths, "decode")
    max_paths, max_depth = paths.shape
    mta_kwargs = {"max_paths": max_paths, "max_depth": max_depth, **mta_kwargs}
    texts = ["".join(alphabet[i] for i in row if i >= 0) for row in paths if row[0] >= 0]
    return MTA.from_paths(texts, alphabet, **mta_kwargs)


def path_lengths(task: TaskState) -> jax.Array:
    """int32[max_paths]: the length of each path (0 for an unused slot)."""
    return jnp.sum(task.paths >= 0, axis=-1, dtype=jnp.int32)


def valid_mask(task: TaskState) -> jax.Array:
    """bool[max_paths]: which rows hold a path."""
    return task.paths[..., 0] >= 0


def progress(task: TaskState, letter: jax.Array) -> TaskState:
    """Advances every path's pointer on one entered letter (``-1``: no letter, a no-op).

    Args:
        task: a single task (unbatched; vmap for batches).
        letter: int scalar, a letter index or -1.
    """
    _check_unbatched(task.paths, "progress")
    max_depth = task.paths.shape[-1]
    pointers = task.pointers.astype(jnp.int32)
    expected = jnp.take_along_axis(
        task.paths, jnp.minimum(pointers, max_depth - 1)[:, None], axis=1
    )[:, 0]
    # A finished path has pointer == length; its "expected" letter is then PAD or the last one,
    # so also require pointer < length.
    advance = (pointers < path_lengths(task)) & (expected == letter) & (letter >= 0)
    return task.replace(pointers=(pointers + advance).astype(task.pointers.dtype))


def progress_trace(task: TaskState, letters: jax.Array) -> TaskState:
    """Applies :func:`progress` for each entry of ``letters`` (int[T], ``-1`` entries skipped)."""

    def body(state: TaskState, letter: jax.Array) -> tuple[TaskState, None]:
        return progress(state, letter), None

    final, _ = jax.lax.scan(body, task, letters.astype(jnp.int32))
    return final


def satisfied(task: TaskState) -> jax.Array:
    """bool[]: some valid path is fully matched."""
    done = valid_mask(task) & (task.pointers.astype(jnp.int32) >= path_lengths(task))
    return jnp.any(done, axis=-1)


def remaining_suffixes(task: TaskState) -> jax.Array:
    """int8[max_paths, max_depth]: each path's unmatched suffix, left-aligned, padded with -1.

    A finished path and an unused slot are all -1.
    """
    _check_unbatched(task.paths, "remaining_suffixes")
    max_depth = task.paths.shape[-1]
    index = (
        jnp.arange(max_depth, dtype=jnp.int32)[None, :] + task.pointers.astype(jnp.int32)[:, None]
    )
    shifted = jnp.take_along_axis(task.paths, jnp.minimum(index, max_depth - 1), axis=1)
    return jnp.where(index < max_depth, shifted, jnp.int8(PAD)).astype(task.paths.dtype)
