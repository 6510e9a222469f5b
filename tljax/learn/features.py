"""The TLNN's node layers: every prefix up to a depth and its value under equation (4).

Layer ``l`` of the TLNN holds all ``|Σ|^l`` prefixes of length ``l``. Prefixes are numbered
layer by layer (all length-1 prefixes, then all length-2 ones, ...) and lexicographically inside
a layer, so the prefixes of length ``<= d`` are exactly the first ``sum_{l<=d} |Σ|^l`` columns.
That is what lets iterative deepening slice one feature matrix instead of recomputing it.

The node value of equation (4) is ``V(e, t, s) = V(e, t-1, s) ∨ (V(e, t-1, s[:-1]) ∧ e[s[-1], t])``
with ``V(e, -1, s) = 0`` and the empty prefix always true (see DESIGN.md).

Reading fixed here: the inner operators are evaluated crisply (boolean or/and), i.e. equation
(1)'s operators with their weights fixed at 1 in the limit ε → 0. Crisp values keep each node
exactly "s is a subsequence of e[:t+1]", which is what makes the thresholded output weights
readable as skeleton paths. Taken literally, the soft operators with the activation
``P(v) = -1/(-1 + log v)`` do not keep a false node at 0: ``Conj(1, 0) = 1/(1 - log ε) ≈ 0.042``,
and through the disjunction with the node's previous value a node that is never matched climbs
0.041, 0.078, 0.110, ..., 0.220 over ten steps, so "false" would depend on the trace's length.
Since the node layers then hold no trainable parameters, their values are computed once per
trace set and only the output disjunction, equation (1) with trainable weights, is trained
(tljax.learn.tlnn). The literal reading is available as ``TLNNConfig(inner="soft")``
(tljax.learn.tlnn.soft_node_values / train_soft_tlnn): trainable soft inner operators, trained
through the recurrence; it is far slower and, on the data measured, no better (issue note).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct


class PrefixTable(struct.PyTreeNode):
    """Static description of the TLNN's prefix nodes up to a depth (host numpy arrays).

    Attributes:
        parents: int32[P], column of ``s[:-1]`` (``-1`` for the empty prefix, i.e. layer 1).
        last_letters: int32[P], the letter index ``s[-1]``.
        lengths: int32[P], ``|s|``, non-decreasing along the columns.
        letters: int8[P, depth], the prefix's letters, padded with -1.
    """

    # WARN: pytree_node=False on every field: the table fixes shapes, it is never traced.
    parents: np.ndarray = struct.field(pytree_node=False)
    last_letters: np.ndarray = struct.field(pytree_node=False)
    lengths: np.ndarray = struct.field(pytree_node=False)
    letters: np.ndarray = struct.field(pytree_node=False)

    @property
    def num_prefixes(self) -> int:
        return int(self.parents.shape[0])

    def columns_up_to(self, depth: int) -> int:
        """How many leading columns hold the prefixes of length ``<= depth``."""
        return int(np.searchsorted(self.lengths, depth, side="right"))

    def strings(self, alphabet: str, columns: np.ndarray | None = None) -> list[str]:
        """The prefixes (all, or the given column indices) as strings over ``alphabet``."""
        rows = self.letters if columns is None else self.letters[np.asarray(columns)]
        return ["".join(alphabet[i] for i in row if i >= 0) for row in rows]


@functools.lru_cache(maxsize=32)
def prefix_table(num_letters: int, depth: int) -> PrefixTable:
    """Builds the prefix nodes of a TLNN with ``num_letters`` letters and ``depth`` layers.

    Args:
        num_letters: alphabet size ``|Σ| >= 1``.
        depth: number of layers ``L >= 1``.

    Returns:
        A :class:`PrefixTable` with ``P = sum_{l=1..L} |Σ|^l`` columns.
    """
    if num_letters < 1 or depth < 1:
        raise ValueError(f"num_letters and depth must be >= 1, got {num_letters}, {depth}")
    parents, last, lengths, letters = [], [], [], []
    previous = [(-1, ())]  # (column, letters) of the layer above; the root is the empty prefix
    column = 0
    for length in range(1, depth + 1):
        layer = []
        for parent_column, parent_letters in previous:
            for letter in range(num_letters):
                parents.append(parent_column)
                last.append(letter)
                lengths.append(length)
                word = (*parent_letters, letter)
                letters.append(list(word) + [-1] * (depth - length))
                layer.append((column, word))
                column += 1
        previous = layer
    return PrefixTable(
        parents=np.asarray(parents, np.int32),
        last_letters=np.asarray(last, np.int32),
        lengths=np.asarray(lengths, np.int32),
        letters=np.asarray(letters, np.int8).reshape(len(parents), depth),
    )


@functools.partial(jax.jit, static_argnames=("num_letters", "depth"))
def node_values(traces: jax.Array, *, num_letters: int, depth: int) -> jax.Array:
    """Final node values ``V(e, T-1, s)`` of equation (4) for every trace and prefix.

    Runs the recurrence as a ``lax.scan`` over time; the carry holds all layers at once and each
    step reads only the previous step's values, so one letter never matches two prefix positions.
    Compiles once per (N, T, num_letters, depth).

    Args:
        traces: int[N, T] letter indices, ``-1`` = no letter (padding, skipped).
        num_letters: alphabet size.
        depth: number of layers.

    Returns:
        bool[N, P]: whether each prefix (column order of :func:`prefix_table`) is a subsequence of
        each trace.
    """
    num_traces = traces.shape[0]
    # One carry entry per layer, [N, K^l]. Within a layer, the children of parent column p are
    # columns p*K .. p*K+K-1 (see prefix_table), so "V(parent) ∧ e[last]" is an outer product
    # reshaped; no gather is needed.
    initial = tuple(
        jnp.zeros((num_traces, num_letters**length), jnp.bool_) for length in range(1, depth + 1)
    )
    letter_ids = jnp.arange(num_letters, dtype=jnp.int32)

    def step(layers: tuple, letters: jax.Array) -> tuple[tuple, None]:
        entered = letters.astype(jnp.int32)[:, None] == letter_ids[None, :]  # [N, K]
        updated = [layers[0] | entered]
        for length in range(1, depth):
            parent = layers[length - 1]  # V(e, t-1, s[:-1]), the previous step's values
            extended = (parent[:, :, None] & entered[:, None, :]).reshape(num_traces, -1)
            updated.append(layers[length] | extended)
        return tuple(updated), None

    final, _ = jax.lax.scan(step, initial, jnp.swapaxes(traces, 0, 1))
    return jnp.concatenate(final, axis=1)
