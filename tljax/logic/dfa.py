"""Deterministic finite automata: the minimal DFA of an MTA, Graphviz export, equivalence checks."""

from __future__ import annotations

import dataclasses
from collections import deque

import numpy as np

from tljax.logic.mta import MTA, is_subsequence, validate_alphabet

DEFAULT_MAX_STATES = 200_000


@dataclasses.dataclass(frozen=True, eq=False)
class DFA:
    """A complete DFA over ``alphabet``; acceptance is judged at the end of a finite trace.

    Attributes:
        transitions: int[num_states, len(alphabet)], the next state per letter.
        accepting: bool[num_states].
        alphabet: letters; column ``i`` of ``transitions`` is ``alphabet[i]``.
        initial: the start state.
    """

    transitions: np.ndarray
    accepting: np.ndarray
    alphabet: str
    initial: int = 0

    def __post_init__(self):
        validate_alphabet(self.alphabet)
        transitions = np.asarray(self.transitions)
        accepting = np.asarray(self.accepting, bool)
        if transitions.ndim != 2 or transitions.shape[1] != len(self.alphabet):
            raise ValueError(
                f"transitions must have shape [num_states, {len(self.alphabet)}], "
                f"got {transitions.shape}"
            )
        if accepting.shape != (transitions.shape[0],):
            raise ValueError(
                f"accepting must have shape [{transitions.shape[0]}], got {accepting.shape}"
            )
        if transitions.size and (transitions.min() < 0 or transitions.max() >= len(accepting)):
            raise ValueError("transitions point outside 0..num_states-1")
        if not 0 <= self.initial < len(accepting):
            raise ValueError(f"initial state {self.initial} outside 0..{len(accepting) - 1}")
        object.__setattr__(self, "transitions", transitions)
        object.__setattr__(self, "accepting", accepting)

    @property
    def num_states(self) -> int:
        return int(self.accepting.shape[0])

    def accepts(self, trace: str) -> bool:
        """Runs the DFA on ``trace``.

        Raises:
            ValueError: a letter outside the alphabet.
        """
        state = self.initial
        for position, letter in enumerate(trace):
            if letter not in self.alphabet:
                raise ValueError(f"unknown letter {letter!r} at position {position} of {trace!r}")
            state = self.transitions[state, self.alphabet.index(letter)]
        return bool(self.accepting[state])

    def to_dot(self, name: str = "mta") -> str:
        """Graphviz text; self-loops are drawn as one edge labelled with all their letters."""
        lines = [f"digraph {name} {{", "  rankdir=LR;", '  __start [shape=point, label=""];']
        for state in range(self.num_states):
            shape = "doublecircle" if self.accepting[state] else "circle"
            lines.append(f'  q{state} [shape={shape}, label="q{state}"];')
        lines.append(f"  __start -> q{self.initial};")
        for state in range(self.num_states):
            targets: dict[int, list[str]] = {}
            for column, letter in enumerate(self.alphabet):
                targets.setdefault(int(self.transitions[state, column]), []).append(letter)
            for target, letters in sorted(targets.items()):
                lines.append(f'  q{state} -> q{target} [label="{",".join(letters)}"];')
        lines.append("}")
        return "\n".join(lines) + "\n"


def minimize(dfa: DFA) -> DFA:
    """Removes unreachable states and merges equivalent ones (Moore refinement), state 0 initial.

    States are renumbered in breadth-first order from the initial state, so equal languages give
    identical arrays.
    """
    order = _bfs_order(dfa.transitions, dfa.initial)
    index = {state: rank for rank, state in enumerate(order)}
    transitions = (
        np.vectorize(index.__getitem__)(dfa.transitions[order]) if order else dfa.transitions
    )
    accepting = dfa.accepting[order]
    blocks = accepting.astype(np.int64)
    while True:
        signature = np.concatenate([blocks[:, None], blocks[transitions]], axis=1)
        _, refined = np.unique(signature, axis=0, return_inverse=True)
        refined = refined.reshape(-1)
        if refined.max() == blocks.max():
            break
        blocks = refined
    num_blocks = int(blocks.max()) + 1
    representative = np.zeros(num_blocks, np.int64)
    representative[blocks[::-1]] = np.arange(len(blocks))[::-1]
    merged = DFA(
        transitions=blocks[transitions[representative]],
        accepting=accepting[representative],
        alphabet=dfa.alphabet,
        initial=int(blocks[0]),
    )
    order = _bfs_order(merged.transitions, merged.initial)
    rank = np.empty(num_blocks, np.int64)
    rank[order] = np.arange(num_blocks)
    return DFA(
        transitions=rank[merged.transitions[order]],
        accepting=merged.accepting[order],
        alphabet=dfa.alphabet,
        initial=0,
    )


def _bfs_order(transitions: np.ndarray, initial: int) -> list[int]:
    seen = {initial}
    order = [initial]
    queue = deque([initial])
    while queue:
        state = queue.popleft()
        for target in transitions[state]:
            target = int(target)
            if target not in seen:
                seen.add(target)
                order.append(target)
                queue.append(target)
    return order


def to_dfa(mta: MTA, *, alphabet: str | None = None, max_states: int = DEFAULT_MAX_STATES) -> DFA:
    """The minimal DFA of ``mta``: states are tuples of per-path pointers, then minimised.

    Args:
        mta: the task.
        alphabet: letters of the DFA, a superset of ``mta.alphabet``'s letters used by its paths;
            defaults to ``mta.alphabet``. Letters no path uses are self-loops everywhere.
        max_states: refuse to build more pointer tuples than this.

    Raises:
        ValueError: a path letter missing from ``alphabet``, or more than ``max_states`` states.
    """
    alphabet = mta.alphabet if alphabet is None else validate_alphabet(alphabet)
    for path in mta.paths:
        for letter in path:
            if letter not in alphabet:
                raise ValueError(f"path letter {letter!r} of {path!r} not in alphabet {alphabet!r}")
    accept = "accept"
    start = tuple(0 for _ in mta.paths)

    def step(state, letter):
        if state == accept:
            return accept
        moved = tuple(
            pointer + (pointer < len(path) and path[pointer] == letter)
            for pointer, path in zip(state, mta.paths, strict=True)
        )
        return (
            accept
            if any(p == len(path) for p, path in zip(moved, mta.paths, strict=True))
            else moved
        )

    ids = {start: 0}
    rows: list[list[int]] = []
    queue = deque([start])
    states = [start]
    while queue:
        state = queue.popleft()
        row = []
        for letter in alphabet:
            target = step(state, letter)
            if target not in ids:
                if len(ids) >= max_states:
                    raise ValueError(
                        f"the DFA of {mta} has more than max_states={max_states} states"
                    )
                ids[target] = len(ids)
                states.append(target)
                queue.append(target)
            row.append(ids[target])
        rows.append(row)
    accepting = np.array([state == accept for state in states], bool)
    return minimize(
        DFA(transitions=np.array(rows, np.int64), accepting=accepting, alphabet=alphabet)
    )


def equivalent(a: MTA | DFA, b: MTA | DFA) -> tuple[bool, str | None]:
    """Whether ``a`` and ``b`` accept the same finite traces, with a shortest trace that differs.

    Two MTAs are compared by their canonical paths, which is exact: the canonical paths are the
    minimal words of the language, and a shortest distinguishing trace is always one of the
    canonical paths of one side that the other side rejects. Otherwise the product DFA is searched
    breadth first. Alphabets are united; a letter an MTA does not know is a self-loop for it, but
    a DFA must know every letter of the union.

    Returns:
        ``(True, None)`` if equivalent, else ``(False, trace)`` with a shortest trace accepted by
        exactly one of them.

    Raises:
        ValueError: a DFA lacks a letter of the other side's alphabet.
    """
    if isinstance(a, MTA) and isinstance(b, MTA):
        if a.paths == b.paths:
            return True, None
        candidates = [p for p in a.paths if not b.satisfied_by(p)]
        candidates += [p for p in b.paths if not a.satisfied_by(p)]
        return False, min(candidates, key=lambda p: (len(p), p))
    alphabet = a.alphabet + "".join(letter for letter in b.alphabet if letter not in a.alphabet)
    dfa_a, dfa_b = (_as_dfa(x, alphabet) for x in (a, b))
    start = (dfa_a.initial, dfa_b.initial)
    parent: dict[tuple[int, int], tuple[tuple[int, int], str] | None] = {start: None}
    queue = deque([start])
    while queue:
        pair = queue.popleft()
        if dfa_a.accepting[pair[0]] != dfa_b.accepting[pair[1]]:
            letters = []
            while parent[pair] is not None:
                pair, letter = parent[pair]
                letters.append(letter)
            return False, "".join(reversed(letters))
        for letter in alphabet:
            target = (
                int(dfa_a.transitions[pair[0], dfa_a.alphabet.index(letter)]),
                int(dfa_b.transitions[pair[1], dfa_b.alphabet.index(letter)]),
            )
            if target not in parent:
                parent[target] = (pair, letter)
                queue.append(target)
    return True, None


def _as_dfa(x: MTA | DFA, alphabet: str) -> DFA:
    if isinstance(x, MTA):
        return to_dfa(x, alphabet=alphabet)
    missing = [letter for letter in alphabet if letter not in x.alphabet]
    if missing:
        raise ValueError(f"DFA over {x.alphabet!r} lacks letters {''.join(missing)!r}")
    return x


__all__ = ["DFA", "equivalent", "is_subsequence", "minimize", "to_dfa"]
