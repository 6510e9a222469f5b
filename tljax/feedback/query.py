"""Which finished episodes to ask about: only those whose label the answers so far do not settle.

The learner's hypotheses are MTAs whose paths have at most ``depth`` letters. With clean labels a
hypothesis is consistent with the answers iff (i) none of its paths is a subsequence of an
unsafe trace (such a path is *forbidden*), and (ii) every safe trace contains one of its paths.
So, for a new trace ``t`` with subsequence set ``sub(t)`` (paths up to ``depth``):

* every consistent hypothesis rejects ``t`` iff every path in ``t`` is forbidden: a consistent
  hypothesis may hold only allowed paths, and none of them is in ``t``;
* every consistent hypothesis accepts ``t`` iff some safe trace ``p`` has all its allowed paths
  in ``sub(t)``: a hypothesis must cover ``p`` with one of them, and that one is then in ``t``.
  (If no such ``p`` exists, the hypothesis made of, for each safe trace, an allowed path that
  ``t`` lacks is consistent and rejects ``t``.) Before any safe answer: iff every allowed path is
  in ``sub(t)``, since the constraint is not ``false`` (it holds at least one path).

Both tests are exact for the hypothesis class, so skipping a settled trace loses no information:
its answer would not remove a single consistent hypothesis. A trace that settles neither way is
asked. The empty trace is always settled unsafe (an MTA needs a path).

With noisy labels one wrong answer must not freeze the hypothesis (a flipped "unsafe" would
forbid the true path for good), so with ``margin = m > 1`` a path is forbidden only once ``m``
unsafe traces contain it, and a trace is settled safe only by ``m`` safe traces. Where the truth
has a path longer than ``depth`` the tests are relative to the class, as the learner is.

``--query occam`` settles more, with the learner's own bias: after the exact tests above, a trace
the answers leave open is settled when the cheapest MTA (total path length, the ILP learner's
objective, :func:`tljax.learn.ilp.solve_occam_ilp`) consistent with the answers gives it a label,
and every MTA consistent with the answers and the opposite label costs more than ``cost_ratio``
(2) times as much, or none exists. A fixed margin instead (say 2 letters) freezes on a missing
disjunct: for ``ab | cd`` learned as ``ab`` (2 letters), a trace that only ``cd`` makes safe
would cost exactly 2 letters more to call safe, so it is settled unsafe and never asked. The
ratio keeps every hypothesis up to twice the current size in play, so a constraint with one
more disjunct than learned so far is still asked about. One ILP per answer (the current
optimum) and one per open trace (the opposite label), both the hard set cover: with
``margin = m`` a path is forbidden once ``m`` unsafe answers hold it, as above. Unlike the
exact tests this can settle a trace wrongly while the answers are few; such a trace is never
asked and never trained on.

``--query committee`` settles by a vote instead of a cost ratio: ``committee`` members, each
the cheapest consistent MTA under its own path costs, ``|s| * exp(noise * z_s)`` with ``z_s``
standard normal, drawn once per run from its seed (perturb-and-MAP: a sample of hypotheses that
favours short ones without ruling out the longer ones the ratio test would), together with the
cheapest MTA under the true lengths. A trace the exact tests leave open is asked when at least
``quorum`` members (2 of 8 by default) label it otherwise than the cheapest MTA, and settled
with the cheapest MTA's label otherwise. One dissenter of 8 is a weak signal: in the runs this
default was chosen on (the second fresh set of ``experiments/results/online``, before
equivalence), the cheapest MTA was wrong on 9% of the open traces with one dissenter and on 25%
of those with two or more (the asked ones). The members change only with the answers (one
ILP per member per answer, cached), so the vote on a trace costs ``committee`` lookups in its
subsequence vector, and a resumed run, which replays the answers, votes as before. Like occam
it can settle a trace wrongly while the answers are few; the audit of
:class:`tljax.agents.online_labels.Labeller` applies to both, and there ``phi_hat`` votes too.

Cost: one subsequence vector per trace, ``sum_l |letters|^l`` booleans (584 for 8 letters at
depth 3), built in ``O(len(t) * |letters|^depth)`` numpy operations, and one pass over the safe
traces' vectors per question.
"""

from __future__ import annotations

import numpy as np

from tljax.learn.features import prefix_table
from tljax.learn.ilp import solve_occam_ilp

QUERY_MODES = ("all", "uncertain", "occam", "committee")
COMMITTEE_STREAM = 0xC0117  # keeps the committee's cost draws apart from other streams


def subsequence_vector(letters: np.ndarray, num_letters: int, depth: int) -> np.ndarray:
    """``bool[P]``: which paths of length ``1..depth`` (the columns of
    :func:`tljax.learn.features.prefix_table`) are subsequences of a trace.

    Args:
        letters: ``int[T]`` letter indices; negative entries are skipped.
        num_letters: alphabet size.
        depth: longest path.
    """
    layers = [np.zeros(num_letters**length, bool) for length in range(1, depth + 1)]
    for letter in np.asarray(letters, np.int64):
        if letter < 0:
            continue
        entered = np.arange(num_letters) == letter
        # Longest layer first, so that one letter never extends a prefix it has just matched.
        for length in range(depth - 1, 0, -1):
            extended = (layers[length - 1][:, None] & entered[None, :]).reshape(-1)
            layers[length] |= extended
        layers[0] |= entered
    return np.concatenate(layers)


class VersionSpace:
    """The answers so far, as what they settle (see the module docstring).

    Args:
        num_letters: alphabet size.
        depth: longest path of the hypotheses (the learner's ``max_depth``).
        margin: answers needed to forbid a path or settle a trace safe: 1 for clean labels.
        cost_ratio: for :meth:`occam_settled`, how many times the current cost the opposite
            label must exceed.
        committee: for :meth:`committee_settled`, the members besides the cheapest MTA.
        noise: for :meth:`committee_settled`, the spread of the members' log path costs.
        quorum: for :meth:`committee_settled`, the dissenting members that make a trace asked.
        seed: for :meth:`committee_settled`, draws the members' path costs.

    Raises:
        ValueError: ``depth``, ``margin``, ``committee`` or ``quorum`` below 1, ``quorum`` above
            ``committee``, ``cost_ratio`` below 1, ``noise`` not positive, or a class too big to
            enumerate.
    """

    def __init__(self, num_letters: int, depth: int, margin: int = 1, cost_ratio: float = 2.0,
                 committee: int = 8, noise: float = 1.0, quorum: int = 2, seed: int = 0):
        if min(depth, margin, committee, quorum) < 1:
            raise ValueError(f"depth, margin, committee and quorum must be >= 1, got {depth}, "
                             f"{margin}, {committee}, {quorum}")  # fmt: skip
        if quorum > committee:
            raise ValueError(f"quorum {quorum} exceeds the committee's {committee} members")
        if cost_ratio < 1:
            raise ValueError(f"cost_ratio must be >= 1, got {cost_ratio}")
        if not noise > 0:
            raise ValueError(f"noise must be positive, got {noise}")
        table = prefix_table(num_letters, depth)
        size = table.num_prefixes
        if size > 200_000:
            raise ValueError(f"{size} paths of up to {depth} letters are too many to track")
        self.num_letters, self.depth, self.margin = num_letters, depth, margin
        self.cost_ratio, self.quorum = cost_ratio, quorum
        self.lengths = table.lengths
        draws = np.random.default_rng((seed, COMMITTEE_STREAM)).standard_normal((committee, size))
        self.member_costs = self.lengths * np.exp(noise * draws)  # [K, P]
        self.unsafe_count = np.zeros(size, np.int64)  # unsafe traces holding each path
        self.safe = np.zeros((0, size), bool)  # [S, P] subsequence vectors of the safe traces
        self._optimum: tuple[np.ndarray, float] | None = None  # (columns, cost), per answers
        self._members: list[np.ndarray] | None = None  # each member's columns, per answers

    def vector(self, letters: np.ndarray) -> np.ndarray:
        """The subsequence vector of a trace (``int[T]`` letter indices)."""
        return subsequence_vector(letters, self.num_letters, self.depth)

    def add(self, letters: np.ndarray, safe: bool) -> None:
        """Records one answer."""
        vector = self.vector(letters)
        if safe:
            self.safe = np.concatenate([self.safe, vector[None]])
        else:
            self.unsafe_count += vector
        self._optimum = self._members = None

    def settled(self, letters: np.ndarray) -> bool | None:
        """The label every hypothesis within the margin gives the trace, or None (ask)."""
        vector = self.vector(letters)
        allowed = self.unsafe_count < self.margin
        if not (vector & allowed).any():
            return False
        if not len(self.safe):  # the constraint is not false: some allowed path is in it
            return True if not (allowed & ~vector).any() else None
        own = self.safe & allowed  # each safe trace's allowed paths
        within = own.any(axis=1) & ~(own & ~vector).any(axis=1)
        return True if int(within.sum()) >= self.margin else None

    def _cost(self, extra: np.ndarray | None = None, extra_safe: bool = False,
              costs: np.ndarray | None = None) -> tuple[np.ndarray, float]:
        """The cheapest MTA's columns and cost on the answers (plus one extra trace), under
        ``costs`` per path (default: the path lengths); cost inf when no MTA of the class is
        consistent."""
        safe, unsafe_count = self.safe, self.unsafe_count
        if extra is not None and extra_safe:
            safe = np.concatenate([safe, extra[None]])
        elif extra is not None:
            unsafe_count = unsafe_count + extra
        forbidden = (unsafe_count >= self.margin)[None]  # one row standing for the unsafe ones
        values = np.concatenate([safe, forbidden])
        labels = np.arange(len(values)) < len(safe)
        costs = self.lengths if costs is None else costs
        solution = solve_occam_ilp(values, labels, costs, soft=False)
        return solution.columns, solution.objective

    def optimum(self) -> tuple[np.ndarray, float]:
        """The cheapest MTA consistent with the answers: its columns of
        :func:`tljax.learn.features.prefix_table` and its total path length; the cost is inf
        when none is consistent, and before any safe answer (an MTA holds at least one path, and
        nothing yet says which). Cached until the next answer."""
        if self._optimum is None:
            self._optimum = self._cost()
        return self._optimum

    def occam_settled(self, letters: np.ndarray) -> bool | None:
        """The cheapest consistent MTA's label for the trace, if the opposite label costs at
        more than ``cost_ratio`` times as much (or is infeasible); else None (ask). None before any
        safe answer (the cheapest MTA would be ``false``)."""
        if not len(self.safe):
            return None
        columns, cost = self.optimum()
        if not np.isfinite(cost):
            return None
        vector = self.vector(letters)
        label = bool(vector[columns].any())
        _, opposite = self._cost(vector, extra_safe=not label)
        return label if opposite > self.cost_ratio * cost + 1e-9 else None

    def members(self) -> list[np.ndarray]:
        """The committee: each member's columns, the cheapest consistent MTA under its path
        costs ``member_costs[k]``; empty while :meth:`optimum` is inf (no safe answer yet, or
        nothing consistent: then no costs help). Cached until the next answer."""
        if self._members is None:
            feasible = np.isfinite(self.optimum()[1])
            self._members = [self._cost(costs=c)[0] for c in self.member_costs] if feasible else []
        return self._members

    def vote(self, letters: np.ndarray) -> tuple[bool, int] | None:
        """``(label, dissent)``: the cheapest consistent MTA's label for the trace and how many
        committee members give the other label; None before any safe answer or when nothing is
        consistent."""
        columns, cost = self.optimum()
        if not np.isfinite(cost):
            return None
        vector = self.vector(letters)
        label = bool(vector[columns].any())
        return label, sum(bool(vector[member].any()) != label for member in self.members())

    def committee_settled(self, letters: np.ndarray) -> bool | None:
        """The cheapest consistent MTA's label for the trace, unless at least ``quorum``
        committee members give the other label: then None (ask). None before any safe answer or
        when nothing is consistent."""
        vote = self.vote(letters)
        if vote is None:
            return None
        label, dissent = vote
        return None if dissent >= self.quorum else label
