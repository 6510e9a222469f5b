"""``fit_mta``: learn a constraint's MTA from labelled traces, with the TLNN or the exact ILP.

Both learners see the same node values (tljax.learn.features): for every trace and every prefix
up to ``max_depth``, whether the prefix is a subsequence of the trace.

* ``method="tlnn"`` (paper section 4.1.1): iterative deepening over depth ``1..max_depth``. At
  each depth the TLNN output layer is trained (tljax.learn.tlnn) and the MTA is read off as the
  prefixes whose weight exceeds 0.5. It is then pruned (a path is dropped, longest first, when
  that does not lower the training accuracy) and grown (a path is added while one fixes more
  traces than its Occam cost; with noise 0, never one that covers a negative, and any path
  that fixes a positive without covering a negative), then improved by a local search
  (``TLNNConfig.swap``, on by default): one path at a time is replaced by the prefix node of
  no greater length that lowers the description cost most. Deepening reaches the first depth whose
  training accuracy is ``>= 1 - noise - tolerance``, then looks further: with noise, until
  ``lookahead`` (2) depths in a row fail to lower the noisy cost (below); with clean labels,
  until the fit is consistent or ``max_depth`` is reached. The cheapest depth from the first
  one that reached the threshold on is returned (clean: fewest errors, then shortest); if no
  depth reaches it, the most accurate one (the shallowest on ties). ``TLNNConfig(lookahead=0,
  clean_until_consistent=False, consistent_grow=False)`` restores the earlier rule "stop at
  the first depth that reaches the threshold".

  With noisy labels both learners minimise ONE objective, ``Σ|s| + error_cost * errors`` (the
  TLNN in trace units, ``errors + Σ|s| / error_cost``): prune (by cost), grow, swap (which may
  then also lengthen a path) and deepening's stop and choice all use it. ``error_cost``
  defaults to :func:`mdl_error_cost`, ``log((1 - noise) / noise) / log|Σ|`` (2.17 letters per
  wrong label at 2% noise and 6 letters). On an exact cost tie the TLNN takes the candidate
  with fewer errors. ``noisy_occam`` is then only the training penalty λ.
  ``TLNNConfig(shared_cost=False, noisy_cost_prune=False, tie_fewer_errors=False,
  swap_any_length=False)`` with ``error_cost=2.0`` restores the earlier noisy rules.
* ``method="ilp"``: the smallest consistent set of paths by total length (tljax.learn.ilp); hard
  constraints when ``noise == 0`` (falling back to the soft form if the labels are contradictory
  or no MTA within ``max_depth`` fits them), soft ones with a cost per misclassified trace
  otherwise.

Compiled functions are cached per shape: trace sets are padded to a bucketed number of rows
(a power of two, >= 256) and time steps (even up to 16, then multiples of 16), and the sparse
training form pads its count of ones to a power of two, so fits on different targets of the same
size reuse one compilation per depth.

Which learner where (paper section 5.1 data, 6 letters, 1024 traces, 40 targets, seed 0;
numbers in the issue note; timings on a shared 2-core CPU, noisy): both reach ~0.997-0.998 test
accuracy on clean labels and with 2% noise. Recovery: clean, TLNN 12/40 vs ILP 11/40; noisy
(shared MDL objective), TLNN 9/40 vs ILP 9/40, the same nine targets. The ILP is faster on clean
labels (hard set cover, ~0.2 s vs ~0.4 s) and a little slower on noisy ones (soft form, ~0.7 s
vs ~0.6 s). The ILP's worst case is exponential: on 1 of 160 development targets it hit the
60 s HiGHS limit and returned a far worse set than the TLNN's. The TLNN's cost is fixed per
shape and grows with |Σ|^max_depth.
"""

from __future__ import annotations

import dataclasses
import functools
import time
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from tljax.learn import ilp as ilp_lib
from tljax.learn.features import node_values, prefix_table
from tljax.learn.tlnn import (
    DEFAULT_INIT_LOGIT,
    DEFAULT_INNER_INIT_LOGIT,
    SparseNodeValues,
    train_soft_tlnn,
    train_tlnn,
)
from tljax.logic.mta import MTA, validate_alphabet
from tljax.logic.traces import strings_to_array

METHODS = ("tlnn", "ilp")
INNER_MODES = ("exact", "soft")
DEFAULT_MAX_TRACE_LEN = 64
MAX_PREFIX_NODES = 200_000  # |Σ|^1 + ... + |Σ|^depth; beyond this the dense layers do not fit
SPARSE_DENSITY = 0.05  # below this fraction of ones, train on the ones' coordinates
INIT_JITTER = 0.01  # scale of the key-dependent jitter on the initial logits (tie-breaking)
DEFAULT_ERROR_COST = 2.0  # letters per wrong label when none can be derived (ILP soft fallback)
TIE = 1e-6  # costs closer than this are a tie


def mdl_error_cost(noise: float, num_letters: int) -> float:
    """Cost of one wrong label in path letters, from the stated noise rate (two-part MDL).

    A misclassified trace costs ``log((1 - noise) / noise)`` nats more to transmit than a
    correctly classified one when labels are wrong at rate ``noise``; one path letter costs
    ``log(num_letters)`` nats. Their ratio, e.g. 2.17 for ``noise=0.02`` and 6 letters.

    Args:
        noise: label-noise rate in (0, 0.5).
        num_letters: alphabet size >= 2.

    Returns:
        The error cost in path letters.

    Raises:
        ValueError: ``noise`` not in (0, 0.5) or ``num_letters < 2``.
    """
    if not 0.0 < noise < 0.5:
        raise ValueError(f"noise must be in (0, 0.5) to derive an error cost, got {noise!r}")
    if num_letters < 2:
        raise ValueError(f"num_letters must be >= 2 to derive an error cost, got {num_letters}")
    return float(np.log((1.0 - noise) / noise) / np.log(num_letters))


@dataclasses.dataclass(frozen=True)
class TLNNConfig:
    """Hyperparameters of the TLNN learner (defaults tuned on the paper's section 5.1 data).

    Attributes:
        num_steps: Adam steps per depth.
        learning_rate: Adam step size.
        occam: Occam pressure on clean labels, in traces per unit of path length: the penalty
            ``λ Σ w_s |s|`` added to the mean cross-entropy uses ``λ = occam / N``, so that a
            path is worth about the same number of explained traces whatever N is (0.3 is
            λ ≈ 3e-4 at the paper's N = 1024).
        noisy_occam: the same, used instead when ``noise > 0``: stronger, so that a long path
            is not spent on explaining one or two flipped labels.
        init_logit: initial output logit (sigmoid(-6) ~ 0.0025, DESIGN.md).
        tolerance: deepening stops once train accuracy >= ``1 - noise - tolerance``.
        prune: drop extracted paths that do not help the training accuracy.
        grow: after pruning, add paths greedily while one pays for itself under the same Occam
            trade-off the penalty expresses (see ``_grow``).
        lookahead: once a depth reaches the accuracy threshold, deepening goes on until this
            many further depths in a row failed to lower the description cost (see
            ``_description_cost``); the cheapest depth from the threshold on is returned.
            0 restores "stop at the first depth that reaches the threshold". 2 by default: a
            missed path of length ``d + 2`` cannot show at depth ``d + 1``.
        clean_until_consistent: with clean labels (``noise == 0``), ignore ``lookahead`` and
            deepen until the training accuracy is 1 or ``max_depth`` is reached, like the exact
            learner's hard constraints; the result is still the cheapest depth from the
            threshold on (fewest errors, then shortest).
        consistent_grow: with clean labels (``noise == 0``) extracted paths that cover a
            negative trace are dropped before the grow step (the labels prove them wrong), and
            the grow step adds any path that fixes a missed positive and covers no negative,
            however few traces it fixes: a positive left uncovered is an error the data proves.
        inner: ``"exact"`` (default): inner nodes computed crisply once per trace set, only the
            output layer is trained (tljax.learn.features explains why). ``"soft"``: equation
            (4) with equation (1)'s soft conjunction and disjunction, two trainable weights per
            operator per node, trained with the output layer through the whole recurrence
            (tljax.learn.tlnn.train_soft_tlnn); the same extraction, prune, grow and
            deepening follow. Much slower (it backpropagates through ``T`` steps of ``N x P``
            soft values) and less accurate on the paper's data; see the issue note.
        inner_init_logit: ``inner="soft"`` only: initial logit of every inner weight.
        soft_learning_rate: ``inner="soft"`` only: Adam step size (used instead of
            ``learning_rate``; 0.2 is unstable through the soft recurrence).
        swap: after prune and grow, a local search (see ``_swap``): replace one extracted path
            by the prefix node of no greater length that lowers the description cost most
            (noisy: ``errors + occam * Σ|s|``; clean: errors, then ``Σ|s|``), while one does.
        shared_cost: noisy labels only: the selection steps (prune, grow, swap, deepening's
            stop and choice) minimise the ILP's soft objective, ``errors + Σ|s| / error_cost``
            (``error_cost`` as given to :func:`fit_mta`), so both learners rank candidate MTAs
            alike. ``False``: they use ``noisy_occam`` per letter, the training penalty.
            ``noisy_occam`` always sets the training penalty λ.
        noisy_cost_prune: noisy labels only: prune by the selection cost (drop a path whose
            removal adds fewer errors than its Occam cost), not only when it adds none.
        tie_fewer_errors: on an exact tie of the noisy selection cost, prefer the candidate
            with fewer training errors (grow adds such a path, swap makes such a swap, prune
            keeps such a path, deepening picks such a depth): with labels that are wrong at
            rate ``noise < 0.5``, a hypothesis agreeing with more of them is the likelier one.
        swap_any_length: noisy labels only: the swap step may also replace a path by a longer
            one (the cost charges for the extra letters), e.g. ``dfe`` -> ``dffe``; with clean
            labels (errors first) it stays at "no longer".
    """

    num_steps: int = 200
    learning_rate: float = 0.2
    occam: float = 0.3
    noisy_occam: float = 0.7
    init_logit: float = DEFAULT_INIT_LOGIT
    tolerance: float = 0.002
    prune: bool = True
    grow: bool = True
    lookahead: int = 2
    clean_until_consistent: bool = True
    consistent_grow: bool = True
    inner: str = "exact"
    inner_init_logit: float = DEFAULT_INNER_INIT_LOGIT
    soft_learning_rate: float = 0.05
    swap: bool = True
    shared_cost: bool = True
    noisy_cost_prune: bool = True
    tie_fewer_errors: bool = True
    swap_any_length: bool = True


@dataclasses.dataclass(frozen=True)
class FitResult:
    """What :func:`fit_mta` returns.

    Attributes:
        mta: the learned MTA (canonical), over the given alphabet.
        depth: TLNN: the depth at which deepening stopped; ILP: the longest learned path.
        train_accuracy: accuracy of ``mta`` on the training labels as given.
        method: ``"tlnn"`` or ``"ilp"``.
        fit_s: wall-clock seconds of the whole call, compilation excluded.
        compile_s: seconds spent compiling in this call (0.0 when everything was cached).
        depth_accuracies: TLNN: training accuracy at each depth tried, in order; ILP: ``()``.
        optimal: ILP: whether HiGHS proved optimality; TLNN: None.
    """

    mta: MTA
    depth: int
    train_accuracy: float
    method: str
    fit_s: float
    compile_s: float
    depth_accuracies: tuple[float, ...] = ()
    optimal: bool | None = None


def fit_mta(
    traces: Sequence[str] | np.ndarray | jax.Array,
    labels: Sequence[bool] | np.ndarray | jax.Array,
    alphabet: str,
    *,
    max_depth: int = 5,
    method: str = "tlnn",
    noise: float = 0.0,
    key: int | jax.Array = 0,
    max_trace_len: int = DEFAULT_MAX_TRACE_LEN,
    config: TLNNConfig | None = None,
    error_cost: float | None = None,
    time_limit_s: float = ilp_lib.DEFAULT_TIME_LIMIT_S,
) -> FitResult:
    """Learns the MTA of a constraint from labelled traces.

    Args:
        traces: N traces, either strings over ``alphabet`` or an int[N, T] array of letter
            indices padded with -1. An empty trace is allowed (it contains no path, so a
            positive empty trace is always misclassified). The same trace may appear with both
            labels: that is treated as label noise and both copies
            count as training examples.
        labels: N booleans (``True`` = the trace satisfies the constraint). Ints are refused.
        alphabet: the letters; index = position.
        max_depth: the longest path the learner may use (the TLNN's number of layers).
        method: ``"tlnn"`` or ``"ilp"``.
        noise: expected fraction of wrong labels, in [0, 0.5). TLNN: lowers the accuracy needed
            to stop deepening. ILP: ``> 0`` selects the soft form.
        key: int seed or ``jax.random.key``; TLNN only (jitter on the initial logits), so the
            result is a deterministic function of the key.
        max_trace_len: longest trace accepted (the model's length).
        config: TLNN hyperparameters; defaults to :class:`TLNNConfig()`.
        error_cost: noisy labels (``noise > 0``): cost of one misclassified trace, in units of
            path length, in the objective both learners minimise (the ILP's soft form; the
            TLNN's selection steps when ``config.shared_cost``). ``None``: derived from
            ``noise`` and the alphabet size by :func:`mdl_error_cost`. Unused when
            ``noise == 0`` except by the ILP's soft fallback (then ``None`` means the default).
        time_limit_s: ILP: HiGHS time limit.

    Returns:
        A :class:`FitResult`.

    Raises:
        ValueError: unknown ``method``; bad ``alphabet``; ``max_depth``, ``noise`` or
            ``max_trace_len`` out of range; ``error_cost <= 0``; an empty trace set; a letter
            outside the alphabet (naming trace and position); a trace longer than
            ``max_trace_len``; a label that is not a boolean; different numbers of traces and
            labels.
    """
    start = time.perf_counter()
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    validate_alphabet(alphabet)
    num_letters = len(alphabet)
    if not isinstance(max_depth, int) or max_depth < 1:
        raise ValueError(f"max_depth must be an int >= 1, got {max_depth!r}")
    num_prefixes = sum(num_letters**length for length in range(1, max_depth + 1))
    if num_prefixes > MAX_PREFIX_NODES:
        raise ValueError(
            f"max_depth={max_depth} with {num_letters} letters needs {num_prefixes} prefix nodes "
            f"> {MAX_PREFIX_NODES}"
        )
    if not 0.0 <= noise < 0.5:
        raise ValueError(f"noise must be in [0, 0.5), got {noise!r}")
    if not isinstance(max_trace_len, int) or max_trace_len < 1:
        raise ValueError(f"max_trace_len must be an int >= 1, got {max_trace_len!r}")
    if error_cost is None:
        error_cost = (
            mdl_error_cost(noise, num_letters) if noise > 0 and num_letters >= 2
            else DEFAULT_ERROR_COST
        )
    if not isinstance(error_cost, (int, float)) or not error_cost > 0:
        raise ValueError(f"error_cost must be a number > 0, got {error_cost!r}")
    trace_array = validate_traces(traces, alphabet, max_trace_len)
    label_array = validate_labels(labels, trace_array.shape[0])
    config = TLNNConfig() if config is None else config
    if config.inner not in INNER_MODES:
        raise ValueError(f"config.inner must be one of {INNER_MODES}, got {config.inner!r}")
    if not isinstance(config.lookahead, int) or config.lookahead < 0:
        raise ValueError(f"config.lookahead must be an int >= 0, got {config.lookahead!r}")

    compile_s = 0.0
    values, padded_traces, seconds = _node_values(trace_array, num_letters, max_depth)
    compile_s += seconds
    num_traces = trace_array.shape[0]
    table = prefix_table(num_letters, max_depth)
    strings = _prefix_strings(alphabet, max_depth)
    host_values = np.asarray(values)[:num_traces]

    if method == "ilp":
        solution = ilp_lib.solve_occam_ilp(
            host_values, label_array, table.lengths, soft=noise > 0,
            error_cost=error_cost, time_limit_s=time_limit_s,
        )
        if not solution.soft and solution.columns.size == 0 and not solution.optimal:
            solution = ilp_lib.solve_occam_ilp(
                host_values, label_array, table.lengths, soft=True,
                error_cost=error_cost, time_limit_s=time_limit_s,
            )
        columns = solution.columns
        accuracy = _accuracy(host_values, label_array, columns)
        mta = _columns_to_mta(columns, strings, alphabet, max_depth)
        return FitResult(
            mta=mta, depth=mta.depth, train_accuracy=accuracy, method="ilp",
            fit_s=time.perf_counter() - start - compile_s, compile_s=compile_s,
            optimal=solution.optimal,
        )

    key = jax.random.key(key) if isinstance(key, int) else key
    padded_rows = values.shape[0]
    labels_f = np.zeros((padded_rows,), np.float32)
    labels_f[:num_traces] = label_array
    mask = np.zeros((padded_rows,), np.float32)
    mask[:num_traces] = 1.0
    labels_f, mask = jnp.asarray(labels_f), jnp.asarray(mask)
    sparse = host_values.mean() < SPARSE_DENSITY
    if sparse:
        one_rows, one_columns = np.nonzero(host_values)
    else:
        dense_values = values.astype(jnp.float32)
    needed = 1.0 - noise - config.tolerance
    occam = (config.noisy_occam if noise > 0 else config.occam) / num_traces
    depth_keys = jax.random.split(key, max_depth)
    per_trace_occam = config.noisy_occam if noise > 0 else config.occam
    if noise > 0 and config.shared_cost:
        per_trace_occam = 1.0 / float(error_cost)  # the ILP's objective, divided by error_cost
    ties = config.tie_fewer_errors and noise > 0
    tried: list[tuple[float, int, np.ndarray]] = []
    reached = None  # index in ``tried`` of the first depth that reached ``needed``
    best_cost, stale = None, 0
    values_f = None  # float32 copy of host_values for the swap step's products, made once
    for depth in range(1, max_depth + 1):
        columns_here = table.columns_up_to(depth)
        jitter = INIT_JITTER * jax.random.normal(depth_keys[depth - 1], (columns_here,))
        lengths_here = jnp.asarray(table.lengths[:columns_here], jnp.float32)
        if config.inner == "soft":
            train, seconds = _compile_once(
                _compiled_soft_train_cached,
                tuple(padded_traces.shape), num_letters, depth, config.num_steps,
            )
            compile_s += seconds
            result = train(
                padded_traces, labels_f, mask, lengths_here,
                jnp.float32(config.soft_learning_rate), jnp.float32(occam),
                jnp.float32(config.init_logit) + jitter, jnp.float32(config.inner_init_logit),
            )
        else:
            if sparse:
                inside = one_columns < columns_here
                node_input, nnz = _pad_sparse(one_rows[inside], one_columns[inside], padded_rows)
            else:
                node_input, nnz = dense_values[:, :columns_here], 0
            train, seconds = _compile_once(
                _compiled_train_cached, padded_rows, columns_here, nnz, config.num_steps
            )
            compile_s += seconds
            result = train(
                node_input, labels_f, mask, lengths_here,
                jnp.float32(config.learning_rate), jnp.float32(occam),
                jnp.float32(config.init_logit) + jitter,
            )
        columns = np.flatnonzero(np.asarray(result.logits) > 0.0)  # w > 0.5
        if config.prune:
            columns = _prune(
                host_values, label_array, columns, table.lengths,
                occam=per_trace_occam if noise > 0 and config.noisy_cost_prune else None,
                keep_ties=ties,
            )
        candidates = [columns]
        if config.consistent_grow and config.grow and noise == 0 and columns.size:
            # Trusted labels prove a path that covers a negative wrong: also try without such
            # paths, letting grow refill their positives with paths that cover no negative
            # (e.g. ``dff`` -> ``edff``); the better of the two (errors, then length) is kept,
            # so contradictory labels (the same trace both ways) cannot make it worse.
            covers_negative = host_values[~label_array][:, columns].any(axis=0)
            if covers_negative.any():
                candidates.append(columns[~covers_negative])
        if config.grow:
            candidates = [
                _grow(
                    host_values[:, :columns_here], label_array, chosen, table.lengths,
                    per_trace_occam, trust_labels=noise == 0,
                    consistent=config.consistent_grow and noise == 0, add_ties=ties,
                )
                for chosen in candidates
            ]
        if config.swap:
            if values_f is None:
                values_f = host_values.astype(np.float32)
            candidates = [
                _swap(
                    host_values[:, :columns_here], values_f[:, :columns_here], label_array,
                    chosen, table.lengths, per_trace_occam, clean=noise == 0,
                    fewer_errors_on_ties=ties,
                    any_length=noise > 0 and config.swap_any_length,
                )
                for chosen in candidates
            ]
        columns = min(
            candidates,
            key=lambda chosen: (
                -_accuracy(host_values, label_array, chosen), int(table.lengths[chosen].sum())
            ),
        )
        accuracy = _accuracy(host_values, label_array, columns)
        tried.append((accuracy, depth, columns))
        if accuracy >= 1.0:
            break
        if reached is None and accuracy >= needed:
            reached = len(tried) - 1
        if reached is not None:
            cost = _description_cost(
                accuracy, columns, table.lengths, num_traces, per_trace_occam, clean=noise == 0,
                ties=ties,
            )
            if best_cost is None or _less(cost, best_cost):
                best_cost, stale = cost, 0
            else:
                stale += 1
            patience = (
                max_depth if noise == 0 and config.clean_until_consistent else config.lookahead
            )
            if stale >= max(patience, 1) or (len(tried) - 1 == reached and patience == 0):
                break
    if reached is None or tried[-1][0] >= 1.0:
        best_accuracy, best_depth, best_columns = max(tried, key=lambda item: (item[0], -item[1]))
    else:
        best_accuracy, best_depth, best_columns = min(
            tried[reached:],
            key=lambda item: (
                _description_cost(
                    item[0], item[2], table.lengths, num_traces, per_trace_occam,
                    clean=noise == 0, ties=ties, rounded=True,
                ),
                item[1],
            ),
        )
    return FitResult(
        mta=_columns_to_mta(best_columns, strings, alphabet, max_depth),
        depth=best_depth, train_accuracy=best_accuracy, method="tlnn",
        fit_s=time.perf_counter() - start - compile_s, compile_s=compile_s,
        depth_accuracies=tuple(item[0] for item in tried),
    )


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


def _bucket_rows(num_traces: int) -> int:
    return max(256, 1 << (num_traces - 1).bit_length())


def _node_values(
    traces: np.ndarray, num_letters: int, depth: int
) -> tuple[jax.Array, jax.Array, float]:
    """bool[N_pad, P] node values, the int8[N_pad, T_pad] padded traces, compile seconds."""
    num_traces, length = traces.shape
    # Even lengths up to 16 (the paper's traces are <= 10), then multiples of 16 (RL traces):
    # few shapes, so few compilations, and little scan time wasted on padding.
    step = 2 if length <= 16 else 16
    rows, columns = _bucket_rows(num_traces), max(2, -(-length // step) * step)
    padded = np.full((rows, columns), -1, np.int8)
    padded[:num_traces, :length] = traces
    compute, seconds = _compile_once(
        _compiled_node_values_cached, rows, columns, num_letters, depth
    )
    padded = jnp.asarray(padded)
    return compute(padded), padded, seconds


@functools.lru_cache(maxsize=64)
def _compiled_node_values_cached(rows: int, columns: int, num_letters: int, depth: int):
    fn = jax.jit(lambda t: node_values(t, num_letters=num_letters, depth=depth))
    start = time.perf_counter()
    compiled = fn.lower(jax.ShapeDtypeStruct((rows, columns), jnp.int8)).compile()
    return compiled, time.perf_counter() - start


def _compile_once(cached, *args):
    """``(compiled, seconds)`` from an lru-cached compiler; seconds is 0.0 on a cache hit."""
    hits = cached.cache_info().hits
    compiled, seconds = cached(*args)
    fresh = cached.cache_info().hits == hits
    return compiled, (seconds if fresh else 0.0)


def _pad_sparse(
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
def _compiled_train_cached(rows: int, columns: int, nnz: int, num_steps: int):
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
def _compiled_soft_train_cached(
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


@functools.lru_cache(maxsize=16)
def _prefix_strings(alphabet: str, depth: int) -> list[str]:
    return prefix_table(len(alphabet), depth).strings(alphabet)


def _accuracy(values: np.ndarray, labels: np.ndarray, columns: np.ndarray) -> float:
    predicted = values[:, columns].any(axis=1) if columns.size else np.zeros_like(labels)
    return float(np.mean(predicted == labels))


def _description_cost(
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
    error cost with ``TLNNConfig.shared_cost``); with ``ties``, the tuple ``(cost, errors)``:
    on equal cost, fewer errors. Clean labels: errors first, then ``Σ|s|`` (a tuple, compared
    lexicographically), as the exact learner's hard constraints do: with trusted labels a
    deeper path that fixes even one trace is worth its length. ``rounded``: the noisy cost is
    rounded to 6 decimals, so float noise cannot break a tie (for ``min`` keys; compare
    unrounded costs with :func:`_less`).
    """
    errors = round((1.0 - accuracy) * num_traces)
    total = float(lengths[columns].sum()) if columns.size else 0.0
    if clean:
        return (float(errors), total)
    cost = errors + occam * total
    if rounded:
        cost = round(cost, 6)
    return (cost, float(errors)) if ties else cost


def _less(a: float | tuple[float, ...], b: float | tuple[float, ...]) -> bool:
    """``a < b`` for costs (floats or lexicographic tuples); first entries within TIE tie."""
    if not isinstance(a, tuple):
        return a < b - TIE
    if abs(a[0] - b[0]) > TIE:
        return a[0] < b[0]
    return a[1:] < b[1:]


def _prune(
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


def _grow(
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


def _swap(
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


def _columns_to_mta(columns: np.ndarray, strings: list[str], alphabet: str, max_depth: int) -> MTA:
    paths = [strings[c] for c in columns]
    # max_paths is a capacity of the fixed encoding; a learned set may exceed the default 16.
    return MTA.from_paths(paths, alphabet, max_depth=max_depth, max_paths=max(16, len(paths)))
