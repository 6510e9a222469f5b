"""Contracts of the temporal-logic core: semantics, encodings, DFAs, traces, errors."""

import itertools

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tljax import logic
from tljax.logic import MTA

FIG2 = "adc | ade | bdc | bde"


# --- The paper's Figure 2 example -----------------------------------------------------------


def test_figure2_example():
    target = MTA.parse(FIG2, "abcdefg")
    assert target.paths == ("adc", "ade", "bdc", "bde")
    assert target.satisfied_by("agfbde")
    assert not target.satisfied_by("dae")
    assert MTA.from_paths(["ab", "acb"], "abc").paths == ("ab",)
    assert str(target) == FIG2
    assert target.total_length == 12 and target.depth == 3


def test_ltl_form_round_trip():
    target = MTA.parse("F(a & F(d & F(c))) | F(b & F(d & F(e)))", "abcdef")
    assert target.paths == ("adc", "bde")
    assert target.to_ltl() == "F(a & F(d & F(c))) | F(b & F(d & F(e)))"
    assert MTA.parse(target.to_ltl(), "abcdef") == target
    assert MTA.parse("F(a) | bc", "abc").paths == ("a", "bc")
    assert MTA.parse(" a d c ", "acd").paths == ("adc",)


def test_empty_mta():
    empty = MTA.from_paths([], "ab")
    assert str(empty) == "false" and MTA.parse("false", "ab") == empty
    assert not empty.satisfied_by("abab")
    task = logic.encode(empty, max_paths=2, max_depth=3)
    assert not bool(logic.satisfied(logic.progress(task, jnp.int32(0))))
    assert logic.to_dfa(empty).num_states == 1


def test_equality_ignores_order_duplicates_and_capacity():
    a = MTA.from_paths(["bde", "adc", "adc", "abdc"], "abcde", max_paths=4)
    b = MTA.from_paths(["adc", "bde"], "abcde", max_paths=16, max_depth=5)
    assert a == b and hash(a) == hash(b)
    assert a != MTA.from_paths(["adc", "bde"], "abcdef")


# --- Errors ---------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "make, match",
    [
        (
            lambda: MTA.from_paths(["ab", "az"], "abc"),
            r"unknown letter 'z' at position 1 of path 1",
        ),
        (lambda: MTA.from_paths(["ab", ""], "abc"), r"path 1 is empty"),
        (lambda: MTA.from_paths(["abcabc"], "abc", max_depth=5), r"length 6 > max_depth=5"),
        (lambda: MTA.from_paths(["a", "b", "c"], "abc", max_paths=2), r"too many paths: 3"),
        (
            lambda: MTA.from_paths(["a"], "aba"),
            r"duplicate alphabet letter 'a' at positions 0 and 2",
        ),
        (lambda: MTA.from_paths(["a"], ""), r"alphabet must be a non-empty"),
        (lambda: MTA.parse("ab | | c", "abc"), r"empty term at position 4"),
        (lambda: MTA.parse("F(a & F(b)", "abc"), r"expected '\)'"),
        (lambda: MTA.parse("F(a & b)", "abc"), r"position 6: expected 'F\('"),
        (lambda: MTA.parse("F(ab)", "abc"), r"position 3: expected '\)', got 'b'"),
        (lambda: MTA.parse("F(a)) ", "abc"), r"position 4: unexpected '\)'"),
        (lambda: MTA.parse("F(x)", "abc"), r"unknown letter 'x'"),
        (lambda: MTA.parse("a & | b", "abc"), r"position 4: the '&' at position 2 has nothing"),
        (lambda: MTA.parse("a & b", "abc"), r"position 2: '&' belongs inside F\(x & F\(y\)\)"),
        (lambda: logic.strings_to_array(["ab", "aq"], "abc"), r"'q' at position 1 of trace 1"),
        (lambda: logic.strings_to_array(["abc"], "abc", max_len=2), r"trace 0 has length 3"),
        (lambda: logic.encode(MTA.parse("abc", "abc"), max_depth=2), r"length 3 > max_depth=2"),
        (lambda: logic.encode(MTA.parse("a|b", "abc"), max_paths=1), r"2 paths > max_paths=1"),
        (
            lambda: logic.progress(
                logic.TaskState(paths=jnp.zeros((3, 2, 4), jnp.int8), pointers=jnp.zeros((3, 2))),
                jnp.int32(0),
            ),
            r"progress takes one task: paths must have shape .*, got \(3, 2, 4\)",
        ),
        (lambda: logic.flip_labels(jax.random.key(0), jnp.zeros(4, bool), 1.5), r"fraction"),
        (
            lambda: logic.DFA(np.zeros((2, 3), int), np.zeros(2, bool), "ab"),
            r"shape \[num_states, 2\]",
        ),
    ],
)
def test_value_errors(make, match):
    with pytest.raises(ValueError, match=match):
        make()


# --- Jittable encoding agrees with the reference --------------------------------------------

ALPHABET = "abcd"
path_st = st.text(alphabet=ALPHABET, min_size=1, max_size=4)
mta_st = st.lists(path_st, min_size=0, max_size=5).map(
    lambda paths: MTA.from_paths(paths, ALPHABET, max_depth=4, max_paths=5)
)
trace_st = st.text(alphabet=ALPHABET, max_size=10)


def _jitted_verdicts(mta, traces):
    task = logic.encode(mta, max_paths=5, max_depth=4)
    array = jnp.asarray(logic.strings_to_array(traces, ALPHABET, max_len=10))
    return np.asarray(jax.jit(logic.label_traces)(task, array))


@settings(max_examples=60, deadline=None)
@given(mta_st, st.lists(trace_st, min_size=1, max_size=8))
def test_jitted_progress_matches_reference(mta, traces):
    expected = [mta.satisfied_by(trace) for trace in traces]
    assert list(_jitted_verdicts(mta, traces)) == expected


@settings(max_examples=40, deadline=None)
@given(mta_st, trace_st)
def test_pointers_and_suffixes_match_reference(mta, trace):
    task = logic.encode(mta, max_paths=5, max_depth=4)
    step = jax.jit(logic.progress)
    for letter in trace:
        task = step(task, jnp.int32(ALPHABET.index(letter)))
    suffixes = logic.array_to_strings(logic.remaining_suffixes(task), ALPHABET)
    for row, path in enumerate(mta.paths):
        pointer = 0
        for letter in trace:
            if pointer < len(path) and path[pointer] == letter:
                pointer += 1
        assert int(task.pointers[row]) == pointer
        assert suffixes[row] == path[pointer:]
    assert all(s == "" for s in suffixes[len(mta.paths) :])
    assert bool(logic.satisfied(task)) == mta.satisfied_by(trace)


def test_vmapped_progress_over_tasks_and_letters():
    mtas = [MTA.parse(text, ALPHABET, max_depth=4, max_paths=5) for text in ("ab", "c|da", "dd")]
    tasks = jax.tree_util.tree_map(
        lambda *leaves: jnp.stack(leaves),
        *[logic.encode(m, max_paths=5, max_depth=4) for m in mtas],
    )
    traces = ["cab", "dca", "dad"]
    letters = jnp.asarray(logic.strings_to_array(traces, ALPHABET))
    final = jax.jit(jax.vmap(logic.progress_trace))(tasks, letters)
    expected = [m.satisfied_by(t) for m, t in zip(mtas, traces, strict=True)]
    assert list(np.asarray(jax.vmap(logic.satisfied)(final))) == expected == [True, True, True]
    crossed = jax.vmap(logic.progress_trace)(tasks, letters[::-1])
    assert list(np.asarray(jax.vmap(logic.satisfied)(crossed))) == [
        m.satisfied_by(t) for m, t in zip(mtas, traces[::-1], strict=True)
    ]


def test_no_letter_is_a_no_op_and_dtypes_are_stable():
    task = logic.encode(MTA.parse("ab", "ab", max_paths=2, max_depth=3))
    after = logic.progress(task, jnp.int32(-1))
    chex.assert_trees_all_equal(after, task)
    chex.assert_trees_all_equal_dtypes(logic.progress(task, jnp.int32(0)), task)
    assert task.paths.dtype == jnp.int8 and task.pointers.dtype == jnp.int8


def test_no_retrace_across_mtas_of_same_size():
    @jax.jit
    @chex.assert_max_traces(n=1)
    def verdicts(task, traces):
        return logic.label_traces(task, traces)

    traces = jnp.asarray(logic.strings_to_array(["abcd", "dcba", "aabb"], ALPHABET))
    for text in ("ab", "c | ddd", "bad | cc | a"):
        task = logic.encode(MTA.parse(text, ALPHABET, max_depth=4, max_paths=5))
        assert list(np.asarray(verdicts(task, traces))) == [
            MTA.parse(text, ALPHABET).satisfied_by(t) for t in ("abcd", "dcba", "aabb")
        ]


def test_decode_inverts_encode():
    target = MTA.parse(FIG2, "abcdefg")
    assert logic.decode(logic.encode(target), "abcdefg") == target


# --- Canonical form and text --------------------------------------------------------------


@settings(max_examples=80, deadline=None)
@given(st.lists(path_st, max_size=6), st.randoms(use_true_random=False))
def test_canonical_is_idempotent_order_independent_and_round_trips(paths, rng):
    mta = MTA.from_paths(paths, ALPHABET, max_depth=4, max_paths=6)
    shuffled = list(paths)
    rng.shuffle(shuffled)
    assert MTA.from_paths(shuffled, ALPHABET, max_depth=4, max_paths=6) == mta
    assert MTA.from_paths(mta.paths, ALPHABET, max_depth=4, max_paths=6).paths == mta.paths
    assert MTA.parse(str(mta), ALPHABET, max_depth=4, max_paths=6) == mta
    assert MTA.parse(mta.to_ltl(), ALPHABET, max_depth=4, max_paths=6) == mta
    for trace in ["", "abcd", "dcba", "abab", "ddcc"]:
        assert mta.satisfied_by(trace) == any(logic.is_subsequence(p, trace) for p in paths)


# --- DFA ------------------------------------------------------------------------------------


def _all_traces(alphabet, max_len):
    for length in range(max_len + 1):
        for letters in itertools.product(alphabet, repeat=length):
            yield "".join(letters)


def test_minimal_dfa_of_figure2():
    target = MTA.parse(FIG2, "abcde")
    dfa = logic.to_dfa(target)
    assert dfa.num_states == 4  # start, after a|b, after d, accepting sink
    for trace in _all_traces("abcde", 5):
        assert dfa.accepts(trace) == target.satisfied_by(trace)
    dot = dfa.to_dot()
    assert dot.startswith("digraph") and "doublecircle" in dot and "q3" in dot


small_alphabet = "abc"
small_mta = st.lists(st.text(alphabet=small_alphabet, min_size=1, max_size=3), max_size=3).map(
    lambda paths: MTA.from_paths(paths, small_alphabet, max_depth=3, max_paths=3)
)


@settings(max_examples=60, deadline=None)
@given(small_mta, small_mta)
def test_equivalent_agrees_with_exhaustive_check(a, b):
    traces = list(_all_traces(small_alphabet, 6))
    differ = [t for t in traces if a.satisfied_by(t) != b.satisfied_by(t)]
    same, witness = logic.equivalent(a, b)
    assert same == (not differ)
    if differ:
        assert a.satisfied_by(witness) != b.satisfied_by(witness)
        assert len(witness) == min(len(t) for t in differ)
    # The product-DFA search agrees with the canonical shortcut.
    same_dfa, witness_dfa = logic.equivalent(logic.to_dfa(a), b)
    assert same_dfa == same
    if not same:
        assert len(witness_dfa) == len(witness)
        assert a.satisfied_by(witness_dfa) != b.satisfied_by(witness_dfa)


@settings(max_examples=40, deadline=None)
@given(small_mta)
def test_dfa_is_minimal_and_exact(mta):
    dfa = logic.to_dfa(mta)
    for trace in _all_traces(small_alphabet, 5):
        assert dfa.accepts(trace) == mta.satisfied_by(trace)
    # Minimal: states are pairwise distinguishable, so re-minimising changes nothing.
    again = logic.minimize(dfa)
    assert again.num_states == dfa.num_states
    np.testing.assert_array_equal(again.transitions, dfa.transitions)


def test_minimize_merges_redundant_states():
    # Two copies of "accept after seeing b", reachable from a two-state start cycle.
    transitions = np.array([[1, 2], [0, 3], [2, 2], [3, 3]])
    redundant = logic.DFA(transitions, np.array([False, False, True, True]), "ab")
    small = logic.minimize(redundant)
    assert small.num_states == 2
    assert logic.equivalent(small, redundant) == (True, None)


def test_equivalent_across_alphabets_and_dfa_errors():
    assert logic.equivalent(MTA.parse("ab", "ab"), MTA.parse("ab", "abc")) == (True, None)
    dfa = logic.to_dfa(MTA.parse("ab", "ab"))
    with pytest.raises(ValueError, match="lacks letters 'c'"):
        logic.equivalent(dfa, MTA.parse("c", "abc"))


# --- Sampling and traces ------------------------------------------------------------------


def test_sample_task_respects_levels_without_retracing():
    @jax.jit
    @chex.assert_max_traces(n=1)
    def sample(keys, level):
        return jax.vmap(
            lambda k: logic.sample_task(
                k,
                num_letters=6,
                max_paths=4,
                max_depth=5,
                min_length=level,
                max_length=level,
                min_paths=2,
                max_num_paths=3,
            )
        )(keys)

    keys = jax.random.split(jax.random.key(0), 512)
    for level in (1, 3, 5):
        tasks = sample(keys, jnp.int32(level))
        lengths = np.asarray(jax.vmap(logic.path_lengths)(tasks))
        counts = np.asarray(jax.vmap(logic.valid_mask)(tasks)).sum(-1)
        assert set(np.unique(lengths[lengths > 0])) == {level}
        assert counts.min() == 2 and counts.max() == 3
        assert tasks.paths.dtype == jnp.int8
        assert tasks.paths.max() <= 5 and tasks.paths[tasks.paths >= 0].min() == 0
        assert not np.asarray(jax.vmap(logic.satisfied)(tasks)).any()
    # Distinct keys give distinct tasks.
    assert len({bytes(np.asarray(p)) for p in tasks.paths}) > 500


def test_random_traces_labels_and_flips():
    traces = logic.random_traces(jax.random.key(1), 1000, num_letters=6, max_len=10, min_len=2)
    lengths = np.asarray((traces >= 0).sum(-1))
    assert traces.shape == (1000, 10) and lengths.min() == 2 and lengths.max() == 10
    # Padding is only at the end.
    assert np.all(np.diff((np.asarray(traces) >= 0).astype(int), axis=1) <= 0)
    target = MTA.parse(FIG2, "abcdef")
    labels = jax.jit(logic.label_traces)(logic.encode(target), traces)
    strings = logic.array_to_strings(traces, "abcdef")
    assert list(np.asarray(labels)) == [target.satisfied_by(s) for s in strings]
    flipped = logic.flip_labels(jax.random.key(2), labels, 0.02)
    assert int((flipped != labels).sum()) == 20
    assert np.array_equal(logic.flip_labels(jax.random.key(2), labels, 0.02), flipped)
