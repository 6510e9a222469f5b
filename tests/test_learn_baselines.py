"""Tests of Figure 4's comparison: the RPNI/SAT converters and learners, the majority vote,
the scores and their summary (``tljax.learn.baselines``, ``tljax.learn.comparison``).

Tiny hand-built cases with known answers.
"""

from __future__ import annotations

import numpy as np
import pytest

from tljax.learn import baselines, comparison
from tljax.logic import DFA, MTA, equivalent

ALPHABET = comparison.ALPHABET


def _all_words(alphabet: str, max_len: int) -> list[str]:
    words, layer = [""], [""]
    for _ in range(max_len):
        layer = [w + a for w in layer for a in alphabet]
        words += layer
    return words


def test_aalpy_to_dfa_completes_missing_moves_with_a_rejecting_sink():
    from aalpy.automata import Dfa, DfaState

    # q0 --a--> q1 (accepting), q1 --b--> q1; every other move is missing (reject).
    q0, q1 = DfaState("q0"), DfaState("q1", is_accepting=True)
    q0.transitions["a"] = q1
    q1.transitions["b"] = q1
    dfa = baselines.aalpy_to_dfa(Dfa(q0, [q0, q1]), ALPHABET)
    assert dfa.num_states == 3  # two states and the sink
    for word in _all_words("abc", 4):
        expected = len(word) >= 1 and word[0] == "a" and set(word[1:]) <= {"b"}
        assert dfa.accepts(word) == expected, word
    assert not dfa.accepts("f") and not dfa.accepts("af")


def test_aalpy_to_dfa_of_an_eventually_a_automaton_is_equivalent_to_the_mta():
    from aalpy.automata import Dfa, DfaState

    # Initial state listed second, so the converter must take it from initial_state.
    waiting, done = DfaState(0), DfaState(1, is_accepting=True)
    for letter in ALPHABET:
        waiting.transitions[letter] = done if letter == "a" else waiting
        done.transitions[letter] = done
    dfa = baselines.aalpy_to_dfa(Dfa(waiting, [done, waiting]), ALPHABET)
    same, witness = equivalent(dfa, MTA.parse("a", ALPHABET))
    assert same, witness
    same, witness = equivalent(dfa, MTA.parse("b", ALPHABET))
    assert not same and witness in ("a", "b")


def test_fit_rpni_output_agrees_with_aalpy_on_every_short_word():
    from aalpy.learning_algs import run_RPNI

    traces = ["", "a", "b", "ab", "ba", "bb", "aa", "cab", "ccb", "bca"]
    labels = np.asarray(["a" in t and "b" in t[t.index("a"):] for t in traces])
    dfa, seconds = baselines.fit_rpni(traces, labels, ALPHABET)
    assert seconds >= 0.0
    data = [(tuple(t), bool(y)) for t, y in zip(traces, labels, strict=True)]
    automaton = run_RPNI(data, automaton_type="dfa", algorithm="gsm", print_info=False)
    for word in _all_words("abc", 4):
        automaton.reset_to_initial()
        state, defined = automaton.initial_state, True
        for letter in word:
            if letter not in state.transitions:
                defined = False
                break
            state = state.transitions[letter]
        assert dfa.accepts(word) == (defined and state.is_accepting), word
    for trace, label in zip(traces, labels, strict=True):  # RPNI is consistent with its sample
        assert dfa.accepts(trace) == label, trace


def test_sat_to_dfa_reads_the_child_output_with_int_names_and_a_nonzero_start():
    # dfa2dict-style: state 7 is the start; "accepts traces with an odd number of a's".
    found = {
        "start": 7,
        "states": [
            [3, True, {letter: (7 if letter == "a" else 3) for letter in ALPHABET}],
            [7, False, {letter: (3 if letter == "a" else 7) for letter in ALPHABET}],
        ],
    }
    dfa = baselines.sat_to_dfa(found, ALPHABET)
    assert isinstance(dfa, DFA) and dfa.num_states == 2
    for word in _all_words("abf", 4):
        assert dfa.accepts(word) == (word.count("a") % 2 == 1), word


def test_fit_sat_learns_a_dfa_consistent_with_its_sample():
    traces = ["", "a", "b", "ba", "bb", "ab", "ca", "c"]
    labels = np.asarray(["a" in t for t in traces])
    dfa, seconds = baselines.fit_sat(traces, labels, ALPHABET, timeout_s=60.0)
    assert dfa is not None and seconds > 0.0
    for trace, label in zip(traces, labels, strict=True):
        assert dfa.accepts(trace) == label, trace


def test_fit_sat_timeout_returns_none():
    traces = ["a", "b"]
    dfa, seconds = baselines.fit_sat(traces, np.asarray([True, False]), ALPHABET, timeout_s=1e-3)
    assert dfa is None and seconds >= 1e-3


def test_majority_labels_votes_and_drops_ties():
    traces = ["ab", "ab", "ab", "b", "b", "c", "", ""]
    labels = np.asarray([True, True, False, True, False, False, True, True])
    assert baselines.majority_labels(traces, labels) == {"ab": True, "c": False, "": True}


def _instance(target: str, train: list[str], test: list[str], flip: int = 0) -> dict:
    mta = MTA.parse(target, "abcdef")
    clean = np.asarray([mta.satisfied_by(t) for t in train])
    noisy = clean.copy()
    noisy[:flip] = ~noisy[:flip]
    return {
        "target": mta, "train": train, "test": test,
        "labels": {"clean": clean, "noisy": noisy},
        "test_labels": np.asarray([mta.satisfied_by(t) for t in test]),
    }


def test_evaluate_accuracy_of_a_known_dfa_and_the_timeout_convention(monkeypatch):
    # 3 of 4 test traces and 2 of 3 training traces are negative.
    instance = _instance("ab", ["ab", "ba", "b"], ["ab", "a", "b", "bbb"])
    accept_all = DFA(transitions=np.zeros((1, 6), np.int64), accepting=np.asarray([True]),
                     alphabet="abcdef", initial=0)
    monkeypatch.setattr(comparison, "fit_rpni", lambda traces, labels, alphabet: (accept_all, 0.25))
    row = comparison.evaluate(instance, "clean", "rpni", sat_timeout_s=1.0)
    assert row["test_accuracy"] == pytest.approx(1 / 4)
    assert row["train_accuracy"] == pytest.approx(1 / 3)
    assert row["recovered"] is False and row["fit_s"] == 0.25 and not row["timed_out"]
    exact = DFA(
        transitions=np.asarray([[1, 0, 0, 0, 0, 0], [1, 2, 1, 1, 1, 1], [2] * 6], np.int64),
        accepting=np.asarray([False, False, True]), alphabet="abcdef", initial=0,
    )  # F(a & F(b))
    monkeypatch.setattr(comparison, "fit_rpni", lambda traces, labels, alphabet: (exact, 0.5))
    row = comparison.evaluate(instance, "clean", "rpni", sat_timeout_s=1.0)
    assert row["test_accuracy"] == 1.0 and row["train_accuracy"] == 1.0 and row["recovered"]
    monkeypatch.setattr(comparison, "fit_sat", lambda *args: (None, 2.0))
    row = comparison.evaluate(instance, "clean", "sat", sat_timeout_s=1.0)
    assert row["timed_out"] and row["test_accuracy"] == 0.5 and not row["recovered"]


def test_evaluate_train_accuracy_is_against_the_noisy_labels():
    train = ["ab", "ba", "b", "aab", "bba", "a"] * 40
    instance = _instance("ab", train, ["ab", "ba"], flip=1)  # one wrong label out of 240
    row = comparison.evaluate(instance, "noisy", "ilp", sat_timeout_s=1.0, max_depth=2)
    assert row["recovered"] and row["learned"] == "ab"
    assert row["test_accuracy"] == 1.0
    assert row["train_accuracy"] == pytest.approx(239 / 240)


def test_summarise_means_medians_and_timeouts():
    rows = [
        {"setting": "noisy", "learner": "sat", "test_accuracy": acc, "recovered": rec,
         "fit_s": fit, "timed_out": out}
        for acc, rec, fit, out in [(0.5, False, 60.0, True), (1.0, True, 1.0, False),
                                   (0.9, False, 3.0, False)]
    ]
    (line,) = comparison.summarise(rows)
    assert line["targets"] == 3 and line["timeouts"] == 1
    assert line["mean_test_accuracy"] == pytest.approx(0.8)
    assert line["recovery_rate"] == pytest.approx(1 / 3) and line["median_fit_s"] == 3.0
