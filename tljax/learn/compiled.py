"""The learners' compiled functions, cached per shape so that fits of one size compile once.

Trace sets are padded to a bucketed number of rows (a power of two, >= 256) and time steps (even
up to 16, then multiples of 16), and the sparse training form pads its count of ones to a power
of two. Each ``compiled_*`` function is an ``lru_cache`` of ``(compiled, compile seconds)``;
:func:`compile_once` reports the seconds only on a miss.
"""

from __future__ import annotations

import functools
import time

import jax
import jax.numpy as jnp
import numpy as np

from tljax.learn.features import node_values
from tljax.learn.tlnn import SparseNodeValues, train_soft_tlnn, train_tlnn


def bucket_rows(num_traces: int) -> int:
    return max(256, 1 << (num_traces - 1).bit_length())


def padded_node_values(
    traces: np.ndarray, num_letters: int, depth: int
) -> tuple[jax.Array, jax.Array, float]:
    """bool[N_pad, P] node values, the int8[N_pad, T_pad] padded traces, compile seconds."""
    num_traces, length = traces.shape
    # Even lengths up to 16 (the paper's traces are <= 10), then multiples of 16 (RL traces):
    # few shapes, so few compilations, and little scan time wasted on padding.
    step = 2 if length <= 16 else 16
    rows, columns = bucket_rows(num_traces), max(2, -(-length // step) * step)
    padded = np.full((rows, columns), -1, np.int8)
    padded[:num_traces, :length] = traces
    compute, seconds = compile_once(
        compiled_node_values, rows, columns, num_letters, depth
    )
    padded = jnp.asarray(padded)
    return compute(padded), padded, seconds


@functools.lru_cache(maxsize=64)
def compiled_node_values(rows: int, columns: int, num_letters: int, depth: int):
    fn = jax.jit(lambda t: node_values(t, num_letters=num_letters, depth=depth))
    start = time.perf_counter()
    compiled = fn.lower(jax.ShapeDtypeStruct((rows, columns), jnp.int8)).compile()
    return compiled, time.perf_counter() - start


def compile_once(cached, *args):
    """``(compiled, seconds)`` from an lru-cached compiler; seconds is 0.0 on a cache hit."""
    hits = cached.cache_info().hits
    compiled, seconds = cached(*args)
    fresh = cached.cache_info().hits == hits
    return compiled, (seconds if fresh else 0.0)


def pad_sparse(
    rows: np.ndarray, columns: np.ndarray, num_traces: int
) -> tuple[SparseNodeValues, int]:
    """Pads the ones' coordinates to a power-of-two count (>= 4096), so shapes repeat."""
    nnz = max(4096, 1 << max(int(rows.size) - 1, 0).bit_length())
    padded_rows = np.full((nnz,), num_traces, np.int32)  # out of range: dropped by segment_sum
    padded_columns = np.zeros((nnz,), np.int32)
    padded_rows[: rows.size] = rows
    padded_columns[: columns.size] = columns
    values = SparseNodeValues(
        rows=jnp.asarray(padded_rows), columns=jnp.asarray(padded_columns), num_traces=num_traces
    )
    return values, nnz


@functools.lru_cache(maxsize=64)
def compiled_train(rows: int, columns: int, nnz: int, num_steps: int):
    """Compiled TLNN training for one shape; ``nnz == 0`` means dense node values."""
    f32 = jnp.float32
    fn = jax.jit(
        lambda values, labels, mask, lengths, lr, occam, init: train_tlnn(
            values, labels, mask, lengths,
            num_steps=num_steps, learning_rate=lr, occam=occam, init_logit=init,
        )
    )
    if nnz:
        value_shape = SparseNodeValues(
            rows=jax.ShapeDtypeStruct((nnz,), jnp.int32),
            columns=jax.ShapeDtypeStruct((nnz,), jnp.int32),
            num_traces=rows,
        )
    else:
        value_shape = jax.ShapeDtypeStruct((rows, columns), f32)
    shapes = (
        value_shape, jax.ShapeDtypeStruct((rows,), f32),
        jax.ShapeDtypeStruct((rows,), f32), jax.ShapeDtypeStruct((columns,), f32),
        jax.ShapeDtypeStruct((), f32), jax.ShapeDtypeStruct((), f32),
        jax.ShapeDtypeStruct((columns,), f32),
    )
    start = time.perf_counter()
    compiled = fn.lower(*shapes).compile()
    return compiled, time.perf_counter() - start


@functools.lru_cache(maxsize=32)
def compiled_soft_train(
    trace_shape: tuple[int, int], num_letters: int, depth: int, num_steps: int
):
    """Compiled soft-inner TLNN training for one (padded trace shape, K, depth, steps)."""
    f32 = jnp.float32
    num_prefixes = sum(num_letters**length for length in range(1, depth + 1))
    fn = jax.jit(
        lambda traces, labels, mask, lengths, lr, occam, init, inner: train_soft_tlnn(
            traces, labels, mask, lengths, num_letters=num_letters, depth=depth,
            num_steps=num_steps, learning_rate=lr, occam=occam, init_logit=init,
            inner_init_logit=inner,
        )
    )
    rows = trace_shape[0]
    shapes = (
        jax.ShapeDtypeStruct(trace_shape, jnp.int8), jax.ShapeDtypeStruct((rows,), f32),
        jax.ShapeDtypeStruct((rows,), f32), jax.ShapeDtypeStruct((num_prefixes,), f32),
        jax.ShapeDtypeStruct((), f32), jax.ShapeDtypeStruct((), f32),
        jax.ShapeDtypeStruct((num_prefixes,), f32), jax.ShapeDtypeStruct((), f32),
    )
    start = time.perf_counter()
    compiled = fn.lower(*shapes).compile()
    return compiled, time.perf_counter() - start
