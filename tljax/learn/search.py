"""The TLNN learner's candidate search over prefix nodes: prune, grow, swap, and their costs.

A candidate MTA is a set of prefix-node columns (one column per skeleton path). The steps work
on the crisp node values of the training traces (``bool[N, P]``): :func:`prune` drops paths that
do not pay for themselves, :func:`grow` adds paths while one does, :func:`swap` replaces one path
by a better one while that lowers the cost (:func:`description_cost`).
"""

from __future__ import annotations

import functools

import numpy as np

from tljax.learn.features import prefix_table
from tljax.logic.mta import MTA

TIE = 1e-6  # costs closer than this are a tie


@functools.lru_cache(maxsize=16)
def prefix_strings(alphabet: str, depth: int) -> list[str]:
    return prefix_table(len(alphabet), depth).strings(alphabet)


def accuracy(values: np.ndarray, labels: np.ndarray, columns: np.ndarray) -> float:
    predicted = values[:, columns].any(axis=1) if columns.size else np.zeros_like(labels)
    return float(np.mean(predicted == labels))


def description_cost(
    accuracy: float,
    columns: np.ndarray,
    lengths: np.ndarray,
    num_traces: int,
    occam: float,
    *,
    clean: bool,
    ties: bool = False,
    rounded: bool = False,
) -> float | tuple[float, ...]:
    """What deepening minimises past the threshold: training errors against total path length.

    Noisy labels: ``errors + occam * Σ|s|`` in trace units (the ILP's objective divided by its
    error cost with noisy labels); with ``ties``, the tuple ``(cost, errors)``:
    on equal cost, fewer errors. Clean labels: errors first, then ``Σ|s|`` (a tuple, compared
    lexicographically), as the exact learner's hard constraints do: with trusted labels a
    deeper path that fixes even one trace is worth its length. ``rounded``: the noisy cost is
    rounded to 6 decimals, so float noise cannot break a tie (for ``min`` keys; compare
    unrounded costs with :func:`cost_less`).
    """
    errors = round((1.0 - accuracy) * num_traces)
    total = float(lengths[columns].sum()) if columns.size else 0.0
    if clean:
        return (float(errors), total)
    cost = errors + occam * total
    if rounded:
        cost = round(cost, 6)
    return (cost, float(errors)) if ties else cost


def cost_less(a: float | tuple[float, ...], b: float | tuple[float, ...]) -> bool:
    """``a < b`` for costs (floats or lexicographic tuples); first entries within TIE tie."""
    if not isinstance(a, tuple):
        return a < b - TIE
    if abs(a[0] - b[0]) > TIE:
        return a[0] < b[0]
    return a[1:] < b[1:]


def prune(
    values: np.ndarray,
    labels: np.ndarray,
    columns: np.ndarray,
    lengths: np.ndarray,
    *,
    occam: float | None = None,
    keep_ties: bool = False,
) -> np.ndarray:
    """Drops columns, longest first, whose removal does not lower the training accuracy.

    With ``occam`` (noisy labels), a column is dropped whenever its removal adds fewer errors
    than ``occam * |s|`` (the selection cost falls); on an exact tie it is dropped unless
    ``keep_ties`` (fewer errors win ties). Keeps a per-trace count of chosen columns covering
    it, so each candidate costs O(N).
    """
    order = columns[np.argsort(-lengths[columns], kind="stable")]
    cover = values[:, order].sum(axis=1).astype(np.int64)  # [N]
    sign = np.where(labels, -1, 1)  # uncovering a positive costs one, a negative gains one
    kept = []
    for column in order:
        holds = values[:, column]
        gain = int(np.sum(sign[holds & (cover == 1)]))  # minus the errors its removal adds
        if occam is not None:
            saving = gain + occam * float(lengths[column])  # fall of the cost on removal
            drop = saving > TIE or (saving > -TIE and not keep_ties)
        else:
            drop = gain >= 0
        if drop:
            cover -= holds
        else:
            kept.append(column)
    return np.sort(np.asarray(kept, np.int64))


def grow(
    values: np.ndarray,
    labels: np.ndarray,
    columns: np.ndarray,
    lengths: np.ndarray,
    occam: float,
    *,
    trust_labels: bool,
    consistent: bool = False,
    add_ties: bool = False,
    max_rounds: int = 64,
) -> np.ndarray:
    """Adds columns greedily while the best one has ``gain > occam * |s|`` (or ``gain > 0``).

    ``gain`` is the net number of training traces a column would fix: misclassified positives it
    covers minus the uncovered negatives it would cover. With ``trust_labels`` (noise 0) a
    column that would cover any uncovered negative is never added. The threshold is the TLNN's
    own Occam penalty in trace units (λ N |s|). Thresholding a trained TLNN can miss a path
    whose positives are few: their push is shared by the many long subsequences that only those
    traces hold, so no single weight crosses 0.5. Ties go to the shorter, then the lower, column.
    With ``consistent`` (clean labels only), any column with ``gain > 0`` that covers no
    uncovered negative is added, best score first, even below the Occam threshold. With
    ``add_ties``, a column whose gain exactly equals its Occam cost is added too (it lowers
    the errors at equal cost).
    """
    kept = list(columns)
    cover = values[:, columns].any(axis=1) if columns.size else np.zeros(labels.shape, bool)
    for _ in range(max_rounds):
        missed = labels & ~cover
        if not missed.any():
            break
        free_negatives = ~labels & ~cover
        broken = values[free_negatives].sum(axis=0, dtype=np.int64)
        gain = values[missed].sum(axis=0, dtype=np.int64) - broken
        score = gain - occam * lengths[: values.shape[1]]
        if trust_labels:
            score = np.where(broken > 0, -np.inf, score)
        if consistent:
            score = np.where(gain > 0, score, -np.inf)
        best = int(np.argmax(score))  # argmax takes the first maximum: the shorter column
        threshold = -TIE if add_ties else TIE
        if score[best] == -np.inf or (score[best] < threshold and not consistent):
            break
        kept.append(best)
        cover |= values[:, best]
    return np.sort(np.asarray(kept, np.int64))


def swap(
    values: np.ndarray,
    values_f: np.ndarray,
    labels: np.ndarray,
    columns: np.ndarray,
    lengths: np.ndarray,
    occam: float,
    *,
    clean: bool,
    fewer_errors_on_ties: bool = False,
    any_length: bool = False,
    max_rounds: int = 16,
) -> np.ndarray:
    """Local search: swaps one chosen column for another no longer one while that pays.

    Each round, for every chosen column ``i`` and every column ``c`` with ``|c| <= |i|`` not
    already chosen, the cost of the set with ``c`` in place of ``i`` is computed at once for all
    ``c``: with ``free`` the traces the other chosen columns leave uncovered, the errors are
    ``#(covered negatives) + #(free positives) - (free_pos - free_neg) · values[:, c]``, one
    float32 matrix-vector product per chosen column. The best swap over all ``(i, c)`` is made if
    it strictly lowers the cost (noisy: ``errors + occam * Σ|s|``; ``clean``: errors first, then
    ``Σ|s|``); otherwise the search stops. With ``fewer_errors_on_ties`` a swap of equal cost
    and fewer errors is made too (the pair ``(cost, errors)`` falls). It fixes a thresholded
    path that is a near miss of the target's (e.g. ``dbce`` for ``bcbe``), which neither prune
    nor grow can.

    Args:
        values: bool[N, P] node values (the columns the current depth may use).
        values_f: the same as float32[N, P].
        labels: bool[N] training labels.
        columns: int[C] chosen column indices (< P).
        lengths: int[>= P] path length of each column.
        occam: Occam cost per unit of path length, in traces (noisy labels only).
        clean: compare errors first, then total length.
        fewer_errors_on_ties: on equal cost, prefer fewer errors.
        any_length: let ``c`` be longer than ``i`` too (noisy labels, where the cost charges
            for the length; e.g. ``dfe`` -> ``dffe``).
        max_rounds: most swaps made.

    Returns:
        int64[C] the chosen columns after the swaps, sorted.
    """
    kept = np.asarray(columns, np.int64).copy()
    if kept.size == 0:
        return kept
    lengths = np.asarray(lengths[: values.shape[1]], np.float64)
    error_weight, length_weight = (1e4, 1.0) if clean else (1.0, occam)
    positives, negatives = labels, ~labels
    for _ in range(max_rounds):
        count = values[:, kept].sum(axis=1, dtype=np.int64)  # [N]
        total = float(lengths[kept].sum())
        errors = int(np.sum((count > 0) != labels))
        best_cost, best_slot, best_column = error_weight * errors + length_weight * total, -1, -1
        best_errors = float(errors)
        for slot, column in enumerate(kept):
            free = (count - values[:, column]) == 0  # [N] uncovered by the other columns
            base = int(np.sum(~free & negatives) + np.sum(free & positives))
            weight = (free & negatives).astype(np.float32) - (free & positives).astype(np.float32)
            swapped_errors = base + weight @ values_f  # [P]
            cost = error_weight * swapped_errors + length_weight * (
                total - lengths[column] + lengths
            )
            if not any_length:
                cost = np.where(lengths <= lengths[column], cost, np.inf)
            cost[kept] = np.inf
            candidate = int(np.argmin(cost))  # first minimum: the shorter, then lower, column
            if fewer_errors_on_ties:
                near = cost <= cost[candidate] + TIE
                candidate = int(np.argmin(np.where(near, swapped_errors, np.inf)))
            better = cost[candidate] < best_cost - TIE
            if fewer_errors_on_ties and not better:
                better = (
                    cost[candidate] <= best_cost + TIE and swapped_errors[candidate] < best_errors
                )
            if better:
                best_cost, best_slot, best_column = float(cost[candidate]), slot, candidate
                best_errors = float(swapped_errors[candidate])
        if best_slot < 0:
            break
        kept[best_slot] = best_column
    return np.sort(kept)


def columns_to_mta(columns: np.ndarray, strings: list[str], alphabet: str, max_depth: int) -> MTA:
    paths = [strings[c] for c in columns]
    # max_paths is a capacity of the fixed encoding; a learned set may exceed the default 16.
    return MTA.from_paths(paths, alphabet, max_depth=max_depth, max_paths=max(16, len(paths)))
