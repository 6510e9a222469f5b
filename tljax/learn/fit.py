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
  depth reaches it, the most accurate one (the shallowest on ties).

  With noisy labels both learners minimise ONE objective, ``Σ|s| + error_cost * errors`` (the
  TLNN in trace units, ``errors + Σ|s| / error_cost``): prune (by cost), grow, swap (which may
  then also lengthen a path) and deepening's stop and choice all use it. ``error_cost``
  defaults to :func:`mdl_error_cost`, ``log((1 - noise) / noise) / log|Σ|`` (2.17 letters per
  wrong label at 2% noise and 6 letters). On an exact cost tie the TLNN takes the candidate
  with fewer errors. ``noisy_occam`` is then only the training penalty λ.
* ``method="ilp"``: the smallest consistent set of paths by total length (tljax.learn.ilp); hard
  constraints when ``noise == 0`` (falling back to the soft form if the labels are contradictory
  or no MTA within ``max_depth`` fits them), soft ones with a cost per misclassified trace
  otherwise.

Compiled functions are cached per shape: trace sets are padded to a bucketed number of rows
(a power of two, >= 256) and time steps (even up to 16, then multiples of 16), and the sparse
training form pads its count of ones to a power of two, so fits on different targets of the same
size reuse one compilation per depth (tljax.learn.compiled). The candidate search (prune, grow,
swap) is in tljax.learn.search, the input checks in tljax.learn.inputs.

Which learner where (paper section 5.1 data, 6 letters, 1024 traces, 40 targets, seed 0;
``make experiments-automata``, ``experiments/results/automata``; timings on a shared 2-core
CPU, noisy): both reach ~0.997-0.998 test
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
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from tljax.learn import compiled, search
from tljax.learn import ilp as ilp_lib
from tljax.learn.features import PrefixTable, prefix_table
from tljax.learn.inputs import validate_labels, validate_traces
from tljax.learn.tlnn import DEFAULT_INIT_LOGIT, DEFAULT_INNER_INIT_LOGIT
from tljax.logic.mta import MTA, validate_alphabet

__all__ = [
    "FitResult",
    "TLNNConfig",
    "fit_mta",
    "mdl_error_cost",
    "validate_labels",
    "validate_traces",
]

METHODS = ("tlnn", "ilp")
INNER_MODES = ("exact", "soft")
DEFAULT_MAX_TRACE_LEN = 64
MAX_PREFIX_NODES = 200_000  # |Σ|^1 + ... + |Σ|^depth; beyond this the dense layers do not fit
SPARSE_DENSITY = 0.05  # below this fraction of ones, train on the ones' coordinates
INIT_JITTER = 0.01  # scale of the key-dependent jitter on the initial logits (tie-breaking)
DEFAULT_ERROR_COST = 2.0  # letters per wrong label when none can be derived (ILP soft fallback)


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
            trade-off the penalty expresses (see ``search.grow``).
        lookahead: noisy labels: once a depth reaches the accuracy threshold, deepening goes
            on until this many further depths in a row failed to lower the description cost
            (see ``search.description_cost``); the cheapest depth from the threshold on is
            returned. 0: stop at the first depth that reaches the threshold. 2 by default: a
            missed path of length ``d + 2`` cannot show at depth ``d + 1``. With clean labels
            deepening goes on until the fit is consistent or ``max_depth`` is reached, like the
            exact learner's hard constraints (the result is still the cheapest depth from the
            threshold on: fewest errors, then shortest); extracted paths that cover a negative
            trace are dropped before the grow step (the labels prove them wrong), and the grow
            step adds any path that fixes a missed positive and covers no negative.
        inner: ``"exact"`` (default): inner nodes computed crisply once per trace set, only the
            output layer is trained (tljax.learn.features explains why). ``"soft"``: equation
            (4) with equation (1)'s soft conjunction and disjunction, two trainable weights per
            operator per node, trained with the output layer through the whole recurrence
            (tljax.learn.tlnn.train_soft_tlnn); the same extraction, prune, grow and
            deepening follow. Much slower (it backpropagates through ``T`` steps of ``N x P``
            soft values) and less accurate on the paper's data.
        inner_init_logit: ``inner="soft"`` only: initial logit of every inner weight.
        soft_learning_rate: ``inner="soft"`` only: Adam step size (used instead of
            ``learning_rate``; 0.2 is unstable through the soft recurrence).
        swap: after prune and grow, a local search (see ``search.swap``): replace one extracted path
            by the prefix node of no greater length that lowers the description cost most
            (noisy: ``errors + occam * Σ|s|``; clean: errors, then ``Σ|s|``), while one does.

        With noisy labels the selection steps (prune, grow, swap, deepening's stop and choice)
        minimise the ILP's soft objective, ``errors + Σ|s| / error_cost`` (``error_cost`` as
        given to :func:`fit_mta`), so both learners rank candidate MTAs alike; prune drops a path
        whose removal adds fewer errors than its cost; an exact tie goes to the candidate with
        fewer training errors (with labels wrong at rate ``noise < 0.5`` the likelier one); and
        swap may also replace a path by a longer one (``dfe`` -> ``dffe``) when that pays.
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
    inner: str = "exact"
    inner_init_logit: float = DEFAULT_INNER_INIT_LOGIT
    soft_learning_rate: float = 0.05
    swap: bool = True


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


class _FitData(NamedTuple):
    """One fit's data, as both learners see it.

    Attributes:
        values: ``bool[rows, nodes]`` node values of the padded trace set (device).
        padded_traces: ``int[rows, T]`` the padded traces (the soft inner mode's input).
        host_values: ``bool[N, nodes]`` node values of the real traces (numpy).
        labels: ``bool[N]``.
        table: the prefix nodes up to ``max_depth``.
        strings: each prefix node as text.
        alphabet: the letters.
        max_depth: the longest path allowed.
    """

    values: jax.Array
    padded_traces: jax.Array
    host_values: np.ndarray
    labels: np.ndarray
    table: PrefixTable
    strings: list[str]
    alphabet: str
    max_depth: int


class _Objective(NamedTuple):
    """How the TLNN's selection steps rank path sets (see :class:`TLNNConfig`).

    Attributes:
        noise: the stated label noise (0: the labels are trusted).
        per_trace_occam: the cost of one letter of path, in misclassified traces.
        ties: an exact cost tie goes to fewer errors (noisy labels).
    """

    noise: float
    per_trace_occam: float
    ties: bool


def _checked_error_cost(method: str, alphabet: str, max_depth: int, noise: float,
                        max_trace_len: int, error_cost: float | None) -> float:
    """Checks :func:`fit_mta`'s scalar arguments; returns the error cost in force."""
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
    return error_cost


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
            TLNN's selection steps). ``None``: derived from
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
    error_cost = _checked_error_cost(method, alphabet, max_depth, noise, max_trace_len, error_cost)
    trace_array = validate_traces(traces, alphabet, max_trace_len)
    label_array = validate_labels(labels, trace_array.shape[0])
    config = TLNNConfig() if config is None else config
    if config.inner not in INNER_MODES:
        raise ValueError(f"config.inner must be one of {INNER_MODES}, got {config.inner!r}")
    if not isinstance(config.lookahead, int) or config.lookahead < 0:
        raise ValueError(f"config.lookahead must be an int >= 0, got {config.lookahead!r}")

    num_letters = len(alphabet)
    values, padded_traces, compile_s = compiled.padded_node_values(
        trace_array, num_letters, max_depth
    )
    data = _FitData(
        values=values, padded_traces=padded_traces,
        host_values=np.asarray(values)[: trace_array.shape[0]], labels=label_array,
        table=prefix_table(num_letters, max_depth),
        strings=search.prefix_strings(alphabet, max_depth), alphabet=alphabet,
        max_depth=max_depth,
    )  # fmt: skip
    if method == "ilp":
        columns, optimal = _fit_ilp(data, noise, error_cost, time_limit_s)
        mta = search.columns_to_mta(columns, data.strings, alphabet, max_depth)
        return FitResult(
            mta=mta, depth=mta.depth,
            train_accuracy=search.accuracy(data.host_values, label_array, columns),
            method="ilp", fit_s=time.perf_counter() - start - compile_s, compile_s=compile_s,
            optimal=optimal,
        )  # fmt: skip
    key = jax.random.key(key) if isinstance(key, int) else key
    (accuracy, depth, columns), tried, seconds = _fit_tlnn(data, config, noise, error_cost, key)
    compile_s += seconds
    return FitResult(
        mta=search.columns_to_mta(columns, data.strings, alphabet, max_depth),
        depth=depth, train_accuracy=accuracy, method="tlnn",
        fit_s=time.perf_counter() - start - compile_s, compile_s=compile_s,
        depth_accuracies=tuple(item[0] for item in tried),
    )  # fmt: skip


def _fit_ilp(data: _FitData, noise: float, error_cost: float,
             time_limit_s: float) -> tuple[np.ndarray, bool]:
    """``(columns, optimal)``: the ILP's cheapest path set, hard with clean labels (soft if
    no consistent set within ``max_depth`` exists or the labels contradict each other), soft
    with noisy ones."""
    solve = functools.partial(
        ilp_lib.solve_occam_ilp, data.host_values, data.labels, data.table.lengths,
        error_cost=error_cost, time_limit_s=time_limit_s,
    )  # fmt: skip
    solution = solve(soft=noise > 0)
    if not solution.soft and solution.columns.size == 0 and not solution.optimal:
        solution = solve(soft=True)
    return solution.columns, solution.optimal


# (train accuracy, depth, columns) of one depth of the TLNN's deepening.
_Tried = tuple[float, int, np.ndarray]


def _fit_tlnn(data: _FitData, config: TLNNConfig, noise: float, error_cost: float,
              key: jax.Array) -> tuple[_Tried, list[_Tried], float]:
    """Iterative deepening (module docstring): ``(chosen, every depth tried, compile
    seconds)``."""
    num_traces = data.host_values.shape[0]
    if noise > 0:  # the ILP's objective, divided by error_cost
        objective = _Objective(noise, 1.0 / float(error_cost), ties=True)
    else:
        objective = _Objective(noise, config.occam, ties=False)
    occam = (config.noisy_occam if noise > 0 else config.occam) / num_traces
    needed = 1.0 - noise - config.tolerance
    train_depth = _depth_trainer(data, config, occam)
    values_f = data.host_values.astype(np.float32) if config.swap else None
    depth_keys = jax.random.split(key, data.max_depth)
    compile_s = 0.0
    tried: list[_Tried] = []
    reached = None  # index in ``tried`` of the first depth that reached ``needed``
    best_cost, stale = None, 0
    for depth in range(1, data.max_depth + 1):
        columns, seconds = train_depth(depth, depth_keys[depth - 1])
        compile_s += seconds
        columns = _search(data, config, objective, columns, depth, values_f)
        accuracy = search.accuracy(data.host_values, data.labels, columns)
        tried.append((accuracy, depth, columns))
        if accuracy >= 1.0:
            break
        if reached is None and accuracy >= needed:
            reached = len(tried) - 1
        if reached is not None:
            cost = _cost(data, objective, accuracy, columns)
            if best_cost is None or search.cost_less(cost, best_cost):
                best_cost, stale = cost, 0
            else:
                stale += 1
            patience = data.max_depth if noise == 0 else config.lookahead
            if stale >= max(patience, 1) or (len(tried) - 1 == reached and patience == 0):
                break
    if reached is None or tried[-1][0] >= 1.0:
        chosen = max(tried, key=lambda item: (item[0], -item[1]))
    else:
        chosen = min(
            tried[reached:],
            key=lambda item: (_cost(data, objective, item[0], item[2], rounded=True), item[1]),
        )
    return chosen, tried, compile_s


def _cost(data: _FitData, objective: _Objective, accuracy: float, columns: np.ndarray,
          rounded: bool = False) -> float | tuple[float, ...]:
    """The description cost that deepening's stop and choice compare."""
    return search.description_cost(
        accuracy, columns, data.table.lengths, data.host_values.shape[0],
        objective.per_trace_occam, clean=objective.noise == 0, ties=objective.ties,
        rounded=rounded,
    )  # fmt: skip


def _depth_trainer(data: _FitData, config: TLNNConfig, occam: float):
    """``train(depth, key) -> (columns, compile seconds)``: the TLNN's output layer trained at
    one depth (``config.inner``), read off as the prefix nodes whose weight exceeds 0.5.
    ``occam`` is the penalty's ``λ``."""
    values, table = data.values, data.table
    num_traces, padded_rows = data.host_values.shape[0], values.shape[0]
    labels_f = np.zeros((padded_rows,), np.float32)
    labels_f[:num_traces] = data.labels
    mask = np.zeros((padded_rows,), np.float32)
    mask[:num_traces] = 1.0
    labels_f, mask = jnp.asarray(labels_f), jnp.asarray(mask)
    sparse = data.host_values.mean() < SPARSE_DENSITY
    if sparse:
        one_rows, one_columns = np.nonzero(data.host_values)
    else:
        dense_values = values.astype(jnp.float32)
    num_letters = len(data.alphabet)

    def train_depth(depth: int, key: jax.Array) -> tuple[np.ndarray, float]:
        columns_here = table.columns_up_to(depth)
        jitter = INIT_JITTER * jax.random.normal(key, (columns_here,))
        lengths_here = jnp.asarray(table.lengths[:columns_here], jnp.float32)
        if config.inner == "soft":
            train, seconds = compiled.compile_once(
                compiled.compiled_soft_train,
                tuple(data.padded_traces.shape), num_letters, depth, config.num_steps,
            )
            result = train(
                data.padded_traces, labels_f, mask, lengths_here,
                jnp.float32(config.soft_learning_rate), jnp.float32(occam),
                jnp.float32(config.init_logit) + jitter, jnp.float32(config.inner_init_logit),
            )
        else:
            if sparse:
                inside = one_columns < columns_here
                node_input, nnz = compiled.pad_sparse(
                    one_rows[inside], one_columns[inside], padded_rows
                )
            else:
                node_input, nnz = dense_values[:, :columns_here], 0
            train, seconds = compiled.compile_once(
                compiled.compiled_train, padded_rows, columns_here, nnz, config.num_steps
            )
            result = train(
                node_input, labels_f, mask, lengths_here,
                jnp.float32(config.learning_rate), jnp.float32(occam),
                jnp.float32(config.init_logit) + jitter,
            )
        return np.flatnonzero(np.asarray(result.logits) > 0.0), seconds  # w > 0.5

    return train_depth


def _search(data: _FitData, config: TLNNConfig, objective: _Objective, columns: np.ndarray,
            depth: int, values_f: np.ndarray | None) -> np.ndarray:
    """The extracted ``columns`` after the candidate search (prune, grow, swap): the most
    accurate candidate, then the shortest."""
    host_values, labels, lengths = data.host_values, data.labels, data.table.lengths
    columns_here = data.table.columns_up_to(depth)
    clean, ties = objective.noise == 0, objective.ties
    if config.prune:
        columns = search.prune(
            host_values, labels, columns, lengths,
            occam=None if clean else objective.per_trace_occam, keep_ties=ties,
        )  # fmt: skip
    candidates = [columns]
    if config.grow and clean and columns.size:
        # Trusted labels prove a path that covers a negative wrong: also try without such
        # paths, letting grow refill their positives with paths that cover no negative
        # (e.g. ``dff`` -> ``edff``); the better of the two (errors, then length) is kept,
        # so contradictory labels (the same trace both ways) cannot make it worse.
        covers_negative = host_values[~labels][:, columns].any(axis=0)
        if covers_negative.any():
            candidates.append(columns[~covers_negative])
    if config.grow:
        candidates = [
            search.grow(
                host_values[:, :columns_here], labels, chosen, lengths,
                objective.per_trace_occam, trust_labels=clean, consistent=clean, add_ties=ties,
            )
            for chosen in candidates
        ]
    if config.swap:
        candidates = [
            search.swap(
                host_values[:, :columns_here], values_f[:, :columns_here], labels, chosen,
                lengths, objective.per_trace_occam, clean=clean, fewer_errors_on_ties=ties,
                any_length=not clean,
            )
            for chosen in candidates
        ]
    return min(
        candidates,
        key=lambda chosen: (
            -search.accuracy(host_values, labels, chosen), int(lengths[chosen].sum())
        ),
    )
