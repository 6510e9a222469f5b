"""Tests of ``fit_mta``: known answers (TLNN and ILP), deepening, noise, determinism, bad input."""

from __future__ import annotations

import numpy as np
import pytest

from tljax.learn import FitResult, TLNNConfig, fit_mta
from tljax.learn.ilp import solve_occam_ilp
from tljax.logic import MTA, is_subsequence, strings_to_array

ALPHABET = "abcdef"
NUM_TRACES = 512  # one padded shape for every test here, so compilations are shared


def make_data(target: str, *, seed: int = 0, num: int = NUM_TRACES, max_len: int = 8):
    mta = MTA.parse(target, ALPHABET)
    rng = np.random.default_rng(seed)
    traces = ["".join(rng.choice(list(ALPHABET), rng.integers(1, max_len + 1)))
              for _ in range(num)]
    return mta, traces, np.asarray([mta.satisfied_by(t) for t in traces])


@pytest.mark.parametrize("method", ["tlnn", "ilp"])
@pytest.mark.parametrize("target", ["cab", "adc | ade | bdc | bde"])
def test_recovers_known_targets(method, target):
    mta, traces, labels = make_data(target)
    result = fit_mta(traces, labels, ALPHABET, method=method, max_depth=4)
    assert isinstance(result, FitResult)
    assert result.mta == mta, str(result.mta)
    assert result.train_accuracy == 1.0
    assert result.depth == 3 and result.method == method
    assert result.fit_s > 0.0


def test_deepening_goes_past_depth_two():
    mta, traces, labels = make_data("bfa | ee")
    result = fit_mta(traces, labels, ALPHABET, max_depth=4)
    assert result.mta == mta
    assert result.depth == 3
    assert len(result.depth_accuracies) == 3  # stopped at the first depth that fits
    assert result.depth_accuracies[1] < 1.0 and result.depth_accuracies[2] == 1.0


def test_noise_robustness_small_case():
    mta, traces, labels = make_data("adc | ade | bdc | bde", seed=3)
    noisy = labels.copy()
    flipped = np.random.default_rng(4).choice(NUM_TRACES, 10, replace=False)  # ~2%
    noisy[flipped] = ~noisy[flipped]
    for method in ("tlnn", "ilp"):
        result = fit_mta(traces, noisy, ALPHABET, method=method, noise=0.02, max_depth=4)
        assert result.mta == mta, (method, str(result.mta))
        assert result.train_accuracy == pytest.approx(1 - 10 / NUM_TRACES)


def test_deterministic_for_a_key_and_array_input_agrees():
    _, traces, labels = make_data("ab | ccd", seed=5)
    config = TLNNConfig(num_steps=60)  # too few steps to converge, so the key can matter
    first = fit_mta(traces, labels, ALPHABET, key=7, max_depth=3, config=config)
    again = fit_mta(traces, labels, ALPHABET, key=7, max_depth=3, config=config)
    assert first.mta == again.mta and first.depth_accuracies == again.depth_accuracies
    array = strings_to_array(traces, ALPHABET)
    from_array = fit_mta(array, labels, ALPHABET, key=7, max_depth=3, config=config)
    assert from_array.mta == first.mta and from_array.depth_accuracies == first.depth_accuracies


def test_second_fit_of_the_same_shape_does_not_compile():
    _, traces, labels = make_data("ab", seed=6)
    fit_mta(traces, labels, ALPHABET, max_depth=3)
    _, traces, labels = make_data("fe | dd", seed=7)
    result = fit_mta(traces, labels, ALPHABET, max_depth=3)
    assert result.compile_s == 0.0


def test_contradictory_labels_are_noise_not_errors():
    # "ab" is labelled positive twice and negative once in each block of seven.
    traces = ["ab", "ab", "ab", "ba", "b", "a", "aab"] * 8
    labels = np.asarray([True, True, False, False, False, False, True] * 8)
    for method in ("tlnn", "ilp"):
        result = fit_mta(traces, labels, "ab", method=method, max_depth=3)
        assert result.mta == MTA.parse("ab", "ab"), (method, str(result.mta))
        assert result.train_accuracy == pytest.approx(6 / 7)


def test_ilp_is_minimal_by_total_length():
    # Positives "ab" and "ba", negatives "a", "b": shortest consistent answer is {ab, ba}.
    _, traces, labels = make_data("ab | ba", seed=8, max_len=4)
    result = fit_mta(traces, labels, ALPHABET, method="ilp", max_depth=4)
    assert result.mta == MTA.parse("ab | ba", ALPHABET) and result.optimal


def test_ilp_hard_form_reports_infeasible():
    values = np.asarray([[True, False], [True, False]])
    solution = solve_occam_ilp(values, np.asarray([True, False]), np.asarray([1, 2]), soft=False)
    assert solution.columns.size == 0 and not solution.optimal
    assert "infeasible" in solution.message
    soft = solve_occam_ilp(values, np.asarray([True, False]), np.asarray([1, 2]), soft=True)
    assert soft.optimal and soft.columns.size == 0  # one error (cost 1) beats nothing cheaper


@pytest.mark.parametrize(
    ("traces", "labels", "kwargs", "message"),
    [
        (["abz"], [True], {}, "unknown letter 'z' at position 2 of trace 0"),
        ([], [], {}, "empty trace set"),
        (["a" * 11], [True], {"max_trace_len": 10}, "trace 0 has length 11 > max_trace_len=10"),
        (["ab", "b"], [True, 1], {}, "label 1 must be a boolean"),
        (["ab", "b"], np.asarray([1, 0]), {}, "labels must be booleans"),
        (["ab", "b"], [True], {}, "got 1 labels for 2 traces"),
        (["ab"], [True], {"method": "sat"}, "method must be one of"),
        (["ab"], [True], {"noise": 0.5}, "noise must be in"),
        (["ab"], [True], {"max_depth": 0}, "max_depth must be"),
        (np.asarray([[0, 9]]), [True], {}, "unknown letter index 9 at position 1 of trace 0"),
        (np.zeros((0, 3), np.int8), [], {}, "empty trace set"),
        (np.asarray([[0.0, 1.0]]), [True], {}, "traces array must be int"),
    ],
)
def test_bad_input_raises_value_error(traces, labels, kwargs, message):
    with pytest.raises(ValueError, match=message.replace("(", r"\(").replace(")", r"\)")):
        fit_mta(traces, labels, ALPHABET, **kwargs)


def test_bad_alphabet_raises():
    with pytest.raises(ValueError, match="duplicate alphabet letter"):
        fit_mta(["ab"], [True], "aba")


def test_eight_letters_and_long_traces():
    alphabet = "abcdefgh"
    mta = MTA.parse("hg | dcb", alphabet)
    rng = np.random.default_rng(9)
    traces = ["".join(rng.choice(list(alphabet), rng.integers(1, 7))) for _ in range(256)]
    traces += ["".join(rng.choice(list("abcdef"), 64)) for _ in range(8)]  # RL-length, negative
    labels = np.asarray([mta.satisfied_by(t) for t in traces])
    result = fit_mta(traces, labels, alphabet, max_depth=3)
    assert result.mta == mta, str(result.mta)


def test_dense_and_sparse_training_agree(monkeypatch):
    from tljax.learn import fit as fit_module

    _, traces, labels = make_data("adc | ade | bdc | bde", seed=10)
    results = []
    for density in (0.0, 1.1):  # 0.0: always dense; 1.1: always sparse
        monkeypatch.setattr(fit_module, "SPARSE_DENSITY", density)
        results.append(fit_mta(traces, labels, ALPHABET, max_depth=3))
    assert results[0].mta == results[1].mta == MTA.parse("adc | ade | bdc | bde", ALPHABET)
    assert results[0].depth_accuracies == results[1].depth_accuracies


def test_grow_adds_a_missed_path_and_respects_trusted_labels():
    from tljax.learn.search import grow as _grow

    # Columns: 0 = "a" (held by negatives too), 1 = "bc" (positives 1 and 2 only).
    values = np.asarray([[1, 0], [1, 1], [0, 1], [1, 0]], bool)
    labels = np.asarray([False, True, True, False])
    lengths = np.asarray([1, 2])
    grown = _grow(values, labels, np.zeros((0,), np.int64), lengths, 0.3, trust_labels=True)
    np.testing.assert_array_equal(grown, [1])
    # A path worth fewer traces than its Occam cost is not added.
    grown = _grow(values, labels, np.zeros((0,), np.int64), lengths, 1.5, trust_labels=True)
    assert grown.size == 0


@pytest.mark.parametrize("clean", [True, False])
def test_swap_replaces_a_near_miss_path(clean):
    from tljax.learn.search import swap as _swap

    # Columns: 0 = "a" (every negative holds it), 1 = "dbce" (a near miss: two positives and a
    # negative), 2 = "bcbe" (the target's: positives 0-3), 3 = "bcbef" (also positive 4, but
    # longer than the path it would replace, so out of the swap's reach).
    values = np.asarray([
        [0, 1, 1, 1], [0, 1, 1, 1], [0, 0, 1, 1], [0, 0, 1, 1], [0, 0, 0, 1],
        [1, 1, 0, 0], [1, 0, 0, 0], [1, 0, 0, 0],
    ], bool)
    labels = np.asarray([True] * 5 + [False] * 3)
    lengths = np.asarray([1, 4, 4, 5])
    swapped = _swap(values, values.astype(np.float32), labels, np.asarray([1]), lengths, 0.7,
                    clean=clean)
    np.testing.assert_array_equal(swapped, [2])  # 3 errors -> 1, same length
    # A set no swap improves is returned as it is.
    kept = _swap(values, values.astype(np.float32), labels, np.asarray([2]), lengths, 0.7,
                 clean=clean)
    np.testing.assert_array_equal(kept, [2])


def test_clean_deepening_goes_past_the_threshold_to_fit_a_rare_path():
    # One positive trace needs "cdef"; the rest is "ab". 511/512 reaches the 0.998 threshold at
    # depth 2, where a stop at the threshold would end; trusted labels keep deepening until
    # consistent.
    rng = np.random.default_rng(11)
    traces = ["".join(rng.choice(list(ALPHABET), rng.integers(1, 5)))
              for _ in range(NUM_TRACES - 1)]
    traces = [t for t in traces if t != "cdef"] + ["cdef"]
    traces += ["ab"] * (NUM_TRACES - len(traces))
    mta = MTA.parse("ab | cdef", ALPHABET)
    labels = np.asarray([mta.satisfied_by(t) for t in traces])
    new = fit_mta(traces, labels, ALPHABET, max_depth=4)
    assert 1.0 - 0.002 <= new.depth_accuracies[1] < 1.0  # depth 2 reached the threshold
    assert new.train_accuracy == 1.0 and new.depth > 2
    assert "ab" in new.mta.paths
    deep = [p for p in new.mta.paths if p != "ab"]
    # It must cover the trace "cdef" (so it is a subsequence of it) and no negative.
    assert len(deep) == 1 and len(deep[0]) >= 3 and is_subsequence(deep[0], "cdef")


def test_mdl_error_cost_and_error_cost_validation():
    from tljax.learn.fit import mdl_error_cost

    assert mdl_error_cost(0.02, 6) == pytest.approx(np.log(49) / np.log(6))  # ~2.17 letters
    assert mdl_error_cost(0.1, 2) == pytest.approx(np.log(9) / np.log(2))
    with pytest.raises(ValueError, match="noise must be in"):
        mdl_error_cost(0.0, 6)
    with pytest.raises(ValueError, match="num_letters must be >= 2"):
        mdl_error_cost(0.02, 1)
    with pytest.raises(ValueError, match="error_cost must be a number > 0"):
        fit_mta(["ab"], [True], ALPHABET, noise=0.02, error_cost=0.0)


def test_grow_adds_a_path_on_an_exact_cost_tie_only_with_the_tie_rule():
    from tljax.learn.search import grow as _grow

    # Column 1 (length 4) fixes exactly 2 missed positives: gain 2 = 0.5 * 4, a tie.
    values = np.asarray([[1, 0], [0, 1], [0, 1], [0, 0], [1, 0]], bool)
    labels = np.asarray([True, True, True, False, False])
    lengths = np.asarray([1, 4])
    start = np.asarray([0], np.int64)
    grown = _grow(values, labels, start, lengths, 0.5, trust_labels=False, add_ties=True)
    np.testing.assert_array_equal(grown, [0, 1])
    grown = _grow(values, labels, start, lengths, 0.5, trust_labels=False, add_ties=False)
    np.testing.assert_array_equal(grown, [0])


def test_noisy_prune_by_cost_and_its_tie_rule():
    from tljax.learn.search import prune as _prune

    # Column 0 = "a" covers positives 0-3; column 1 (length 4) alone covers positive 4;
    # column 2 (length 4) alone covers positives 5 and 6; trace 7 is a negative.
    values = np.zeros((8, 3), bool)
    values[:4, 0] = True
    values[4, 1] = True
    values[5:7, 2] = True
    labels = np.asarray([True] * 7 + [False])
    lengths = np.asarray([1, 4, 4])
    columns = np.asarray([0, 1, 2])
    # Accuracy-only prune keeps everything (each column fixes some positive).
    np.testing.assert_array_equal(_prune(values, labels, columns, lengths), [0, 1, 2])
    # Cost prune at 0.5 per letter: column 1 saves 2 letters' cost for 1 error, dropped;
    # column 2 ties (2 errors for 2), kept only when fewer errors win ties.
    np.testing.assert_array_equal(
        _prune(values, labels, columns, lengths, occam=0.5, keep_ties=True), [0, 2])
    np.testing.assert_array_equal(
        _prune(values, labels, columns, lengths, occam=0.5, keep_ties=False), [0])


def test_swap_prefers_fewer_errors_among_equal_cost_swaps():
    from tljax.learn.search import swap as _swap

    # Positives 0-4, negatives 5-7. Chosen column 0 (length 4) covers positives 0, 1 and
    # negative 5: 4 errors, cost 4 + 0.5 * 4 = 6. Column 1 (length 2) covers positives 0, 1:
    # 3 errors, cost 4. Column 2 (length 4) covers positives 0-2: 2 errors, cost 4, a tie.
    labels = np.asarray([True] * 5 + [False] * 3)
    values = np.zeros((8, 3), bool)
    values[[0, 1, 5], 0] = True
    values[[0, 1], 1] = True
    values[[0, 1, 2], 2] = True
    lengths = np.asarray([4, 2, 4])
    chosen = np.asarray([0])
    f32 = values.astype(np.float32)
    tie_rule = _swap(values, f32, labels, chosen, lengths, 0.5, clean=False,
                     fewer_errors_on_ties=True)
    np.testing.assert_array_equal(tie_rule, [2])
    first_minimum = _swap(values, f32, labels, chosen, lengths, 0.5, clean=False)
    np.testing.assert_array_equal(first_minimum, [1])  # the first (shorter) minimum


def _tie_data():
    # Target "ab" on short random traces, plus two positives "cdef" whose only path free of
    # negatives is "cdef" itself (every shorter subsequence of it is a negative trace): adding
    # "cdef" fixes 2 errors for 4 letters.
    rng = np.random.default_rng(12)
    traces = ["".join(rng.choice(list(ALPHABET), rng.integers(1, 4))) for _ in range(480)]
    traces = [t for t in traces if "cdef" not in t]
    negatives = ["cd", "ce", "cf", "de", "df", "ef", "cde", "cdf", "cef", "def"]
    mta = MTA.parse("ab", ALPHABET)
    labels = [mta.satisfied_by(t) for t in traces] + [False] * 10 + [True, True]
    return traces + negatives + ["cdef", "cdef"], np.asarray(labels)


@pytest.mark.parametrize(("error_cost", "expected"), [(1.5, "ab"), (2.5, "ab | cdef")])
def test_both_learners_share_the_noisy_objective(error_cost, expected):
    traces, labels = _tie_data()
    for method in ("tlnn", "ilp"):
        result = fit_mta(traces, labels, ALPHABET, method=method, noise=0.02, max_depth=4,
                         error_cost=error_cost)
        assert str(result.mta) == expected, (method, error_cost, str(result.mta))


def test_tlnn_breaks_an_exact_noisy_cost_tie_towards_fewer_errors():
    traces, labels = _tie_data()
    # At error_cost 2 the two candidates cost the same: "ab" misses the 2 "cdef" positives
    # (2 + 2 * 2 = 6 letters), "ab | cdef" misses none (6 letters).
    def misses(text: str) -> int:
        mta = MTA.parse(text, ALPHABET)
        return sum(mta.satisfied_by(t) != y for t, y in zip(traces, labels, strict=True))

    assert (misses("ab"), misses("ab | cdef")) == (2, 0)
    result = fit_mta(traces, labels, ALPHABET, noise=0.02, max_depth=4, error_cost=2.0)
    assert str(result.mta) == "ab | cdef" and result.train_accuracy == 1.0


def test_noisy_swap_may_lengthen_a_path_when_that_pays():
    from tljax.learn.search import swap as _swap

    # Positives 0-4, negatives 5-7. Chosen column 0 (length 3, like "dfe") covers positives
    # 0-2 and negative 5: 3 errors, cost 3 + 0.5 * 3 = 4.5. Column 1 (length 4, like "dffe")
    # covers positives 0-3 only: 1 error, cost 3.
    labels = np.asarray([True] * 5 + [False] * 3)
    values = np.zeros((8, 2), bool)
    values[[0, 1, 2, 5], 0] = True
    values[[0, 1, 2, 3], 1] = True
    lengths = np.asarray([3, 4])
    f32 = values.astype(np.float32)
    chosen = np.asarray([0])
    longer = _swap(values, f32, labels, chosen, lengths, 0.5, clean=False, any_length=True)
    np.testing.assert_array_equal(longer, [1])
    same = _swap(values, f32, labels, chosen, lengths, 0.5, clean=False)
    np.testing.assert_array_equal(same, [0])
