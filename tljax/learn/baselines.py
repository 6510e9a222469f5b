"""The passive DFA learners of the paper's Figure 4, on the same labelled traces as ``fit_mta``.

RPNI (aalpy's ``run_RPNI``, the gsm variant) and SAT (dfa-identify's ``find_dfa``, run in a child
process so that a timeout can kill it; it has no time limit of its own). Both need consistent
samples, so each gets one label per distinct trace (:func:`majority_labels`). Their results are
:class:`tljax.logic.DFA` over the caller's alphabet, comparable with an MTA by
:func:`tljax.logic.equivalent`. aalpy and dfa-identify are optional (the ``dev`` and
``experiments`` extras); they are imported only when a learner runs.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from collections.abc import Sequence

import numpy as np

from tljax.logic import DFA

# The child imports only dfa-identify and prints the DFA as ``dfa2dict`` gives it, or null.
_SAT_CHILD = r"""
import json, sys
from dfa import dfa2dict
from dfa_identify import find_dfa
job = json.load(sys.stdin)
found = find_dfa(accepting=[list(t) for t in job["accepting"]],
                 rejecting=[list(t) for t in job["rejecting"]],
                 alphabet=frozenset(job["alphabet"]))
if found is None:
    print(json.dumps(None))
else:
    states, start = dfa2dict(found)
    print(json.dumps({"start": start,
                      "states": [[s, bool(acc), moves] for s, (acc, moves) in states.items()]}))
"""


def majority_labels(traces: Sequence[str], labels: np.ndarray) -> dict[str, bool]:
    """One label per distinct trace, by majority; ties are dropped.

    Args:
        traces: N traces as strings.
        labels: bool[N].

    Returns:
        ``{trace: label}``. With label noise the same short trace can carry both labels, and
        RPNI (aalpy refuses contradictory data) and SAT (unsatisfiable on it) need one.
    """
    votes: dict[str, int] = {}
    for trace, label in zip(traces, labels, strict=True):
        votes[trace] = votes.get(trace, 0) + (1 if label else -1)
    return {trace: vote > 0 for trace, vote in votes.items() if vote != 0}


def aalpy_to_dfa(automaton, alphabet: str) -> DFA:
    """An aalpy ``Dfa`` over ``alphabet`` as a complete ``DFA``: missing moves go to a rejecting
    sink, and the initial state is aalpy's ``initial_state`` wherever it is listed."""
    states = list(automaton.states)
    index = {state.state_id: i for i, state in enumerate(states)}
    sink = len(states)
    transitions = np.full((len(states) + 1, len(alphabet)), sink, np.int64)
    accepting = np.zeros((len(states) + 1,), bool)
    for state in states:
        accepting[index[state.state_id]] = state.is_accepting
        for letter, target in state.transitions.items():
            transitions[index[state.state_id], alphabet.index(letter)] = index[target.state_id]
    return DFA(
        transitions=transitions, accepting=accepting, alphabet=alphabet,
        initial=index[automaton.initial_state.state_id],
    )


def sat_to_dfa(found: dict, alphabet: str) -> DFA:
    """The SAT child's output (``{"start": name, "states": [[name, accepting, {letter: name}]]}``,
    names int or str) as a ``DFA`` over ``alphabet``."""
    names = [str(name) for name, _, _ in found["states"]]
    index = {name: i for i, name in enumerate(names)}
    transitions = np.zeros((len(names), len(alphabet)), np.int64)
    accepting = np.zeros((len(names),), bool)
    for name, is_accepting, moves in found["states"]:
        accepting[index[str(name)]] = is_accepting
        for letter, target in moves.items():
            transitions[index[str(name)], alphabet.index(letter)] = index[str(target)]
    return DFA(
        transitions=transitions, accepting=accepting, alphabet=alphabet,
        initial=index[str(found["start"])],
    )


def fit_rpni(traces: Sequence[str], labels: np.ndarray, alphabet: str) -> tuple[DFA, float]:
    """RPNI on the majority labels of ``traces``; returns ``(dfa, seconds)``."""
    from aalpy.learning_algs import run_RPNI

    start = time.perf_counter()
    data = [(tuple(trace), label) for trace, label in majority_labels(traces, labels).items()]
    automaton = run_RPNI(data, automaton_type="dfa", algorithm="gsm", print_info=False)
    return aalpy_to_dfa(automaton, alphabet), time.perf_counter() - start


def fit_sat(
    traces: Sequence[str], labels: np.ndarray, alphabet: str, timeout_s: float
) -> tuple[DFA | None, float]:
    """The smallest DFA consistent with the majority labels (dfa-identify), or None when it took
    longer than ``timeout_s`` (or found none); returns ``(dfa, seconds)``."""
    start = time.perf_counter()
    sample = majority_labels(traces, labels)
    job = {
        "accepting": [t for t, y in sample.items() if y],
        "rejecting": [t for t, y in sample.items() if not y],
        "alphabet": alphabet,
    }
    try:
        done = subprocess.run(
            [sys.executable, "-c", _SAT_CHILD], input=json.dumps(job), capture_output=True,
            text=True, timeout=timeout_s, check=True,
        )
    except subprocess.TimeoutExpired:
        return None, time.perf_counter() - start
    found = json.loads(done.stdout)
    return (None if found is None else sat_to_dfa(found, alphabet)), time.perf_counter() - start
