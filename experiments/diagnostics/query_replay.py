"""Replays the first episodes of ``--query all`` online runs under the query rules, to see how
many answers each needs on the same traces; ``--ideal`` adds a bound.

For each run under ``WORK/TAG/ENV/proposed/*/seed*`` (made by ``experiments/online.py``) it takes
the first ``--episodes`` traces of its labels file, in the order they finished, and passes them
through :class:`tljax.feedback.VersionSpace` in chunks of ``--chunk`` (the online loop refits
between chunks). A trace a rule does not settle is "asked" and gets the true label. The first
chunk does not depend on any label (no ``phi_hat`` exists before the first refit); later ones
followed ``all``'s ``phi_hat``, so they are the same for every rule but not what the rule's own
run would have shown. The learner here is the ILP's cheapest MTA, not the TLNN, and no episode
is audited.

Rules:

* ``--ratios R...``: occam settling at cost ratio ``R``, trace by trace;
* ``--committee Q...``: the committee vote with quorum ``Q`` (8 members), trace by trace, as the
  online loop asks;
* ``--pool Q...``: the same vote, pool-based: within a chunk, ask the open trace with the most
  dissenters, re-vote on the rest with the new answer, and settle the rest once fewer than ``Q``
  dissent anywhere (the first open trace is asked while there is no safe answer);
* ``--all``: ask every trace;
* ``--ideal``: a rule no real query can follow, since it reads the answer first: ask exactly the
  traces that the cheapest MTA consistent with the answers so far labels wrongly, refitting after
  each answer. Its count bounds what any rule that only chooses which of the agent's episodes to
  ask could need on these streams.

It prints one JSON line per run and rule (answers over the episodes, wrong settles, whether the
cheapest consistent MTA after them is equivalent to the truth, and ``answers_to_equivalent``:
the answers at the end of the first chunk after which it was) and one summary line per rule.

Usage: python experiments/diagnostics/query_replay.py --tags fresh-all fresh2-all query-all
       [--episodes 16] [--ratios 2 1.5 1.25] [--committee 2] [--pool 2] [--all] [--ideal]
       [--chunk 16] [--work runs/online-experiment] [--alphabet abcdefgh]
"""

from __future__ import annotations

import json
import os

import numpy as np
import online_runs  # beside this script

from tljax.feedback import VersionSpace
from tljax.logic import MTA, equivalent


class Replay:
    """One rule's pass over one run's traces: the version space and the counts."""

    def __init__(self, truth: MTA, depth: int, rule: str, value: float | None):
        quorum = int(value) if rule in ("committee", "pool") else 2
        ratio = value if rule == "occam" else 2.0
        self.space = VersionSpace(len(truth.alphabet), depth, cost_ratio=ratio, quorum=quorum)
        self.truth, self.depth, self.rule, self.quorum = truth, depth, rule, quorum
        self.asked = self.wrong = 0

    def letters(self, trace: str) -> np.ndarray:
        return np.array([self.truth.alphabet.index(c) for c in trace], np.int64)

    def cheapest(self) -> MTA | None:
        return online_runs.cheapest(self.space, self.truth.alphabet, self.depth)

    def ask(self, trace: str) -> None:
        self.space.add(self.letters(trace), self.truth.satisfied_by(trace))
        self.asked += 1

    def settle(self, trace: str, label: bool) -> None:
        self.wrong += label != self.truth.satisfied_by(trace)

    def chunk(self, traces: list[str]) -> None:
        """Decides one chunk of traces."""
        if self.rule == "pool":
            return self.pool(traces)
        for trace in traces:
            letters = self.letters(trace)
            if self.rule == "all":
                label = None
            elif self.rule == "ideal":
                learned = self.cheapest()
                guess = learned.satisfied_by(trace) if learned is not None else False
                right = self.asked > 0 and guess == self.truth.satisfied_by(trace)
                label = guess if right else None
            else:
                label = self.space.settled(letters)
                if label is None:
                    biased = {"occam": self.space.occam_settled,
                              "committee": self.space.committee_settled}[self.rule]  # fmt: skip
                    label = biased(letters)
            if label is None:
                self.ask(trace)
            else:
                self.settle(trace, label)

    def dissent(self, trace: str) -> int:
        """Members labelling the trace otherwise than the cheapest MTA; the most there can be
        while no MTA is consistent (no safe answer yet)."""
        vote = self.space.vote(self.letters(trace))
        return self.space.member_costs.shape[0] if vote is None else vote[1]

    def pool(self, traces: list[str]) -> None:
        """The ``--pool`` rule on one chunk."""
        open_traces = list(traces)
        while open_traces:
            for trace in list(open_traces):
                label = self.space.settled(self.letters(trace))
                if label is not None:
                    self.settle(trace, label)
                    open_traces.remove(trace)
            if not open_traces:
                return
            dissent = [self.dissent(t) for t in open_traces]
            if max(dissent) < self.quorum:  # then every vote exists: no trace has full dissent
                for trace in open_traces:
                    self.settle(trace, self.space.vote(self.letters(trace))[0])
                return
            self.ask(open_traces.pop(int(np.argmax(dissent))))


def replay(traces: list[str], truth: MTA, rule: str, value: float | None, depth: int,
           chunk: int) -> dict:
    """Answers asked, wrong settles, answers to equivalence and the final cheapest MTA of one
    stream of traces under one rule."""
    run = Replay(truth, depth, rule, value)
    to_equivalent = None
    for start in range(0, len(traces), chunk):
        run.chunk(traces[start : start + chunk])
        if to_equivalent is None:
            learned = run.cheapest()
            if learned is not None and equivalent(learned, truth)[0]:
                to_equivalent = run.asked
    learned = run.cheapest()
    return {"asked": run.asked, "wrong_settles": run.wrong,
            "learned": str(learned) if learned else None,
            "equivalent": bool(learned is not None and equivalent(learned, truth)[0]),
            "answers_to_equivalent": to_equivalent}  # fmt: skip


def main(argv=None) -> int:
    parser = online_runs.parser(__doc__)
    parser.add_argument("--episodes", type=int, default=16)
    parser.add_argument("--ratios", nargs="*", type=float, default=[2.0, 1.5, 1.25],
                        help="occam cost ratios")
    parser.add_argument("--committee", nargs="*", type=int, default=[], help="quorums")
    parser.add_argument("--pool", nargs="*", type=int, default=[], help="quorums, pool-based")
    parser.add_argument("--all", action="store_true", help="add asking every trace")
    parser.add_argument("--ideal", action="store_true", help="add the ideal rule's bound")
    parser.add_argument("--chunk", type=int, default=16, help="episodes between refits")
    parser.add_argument("--depth", type=int, default=3, help="the learner's max depth")
    args = parser.parse_args(argv)
    if args.chunk < 1:
        parser.error(f"--chunk must be >= 1, got {args.chunk}")
    rules = [("occam", r) for r in args.ratios] + [("committee", q) for q in args.committee]
    rules += [("pool", q) for q in args.pool] + [("all", None)] * args.all
    rules += [("ideal", None)] * args.ideal
    totals = {rule: {"runs": 0, "asked": 0, "wrong_settles": 0, "equivalent": 0, "reached": 0,
                     "to_equivalent": 0} for rule in rules}  # fmt: skip
    for tag, run in online_runs.run_dirs(args):
        with open(os.path.join(run, "results.json")) as f:
            result = json.load(f)
        truth = MTA.parse(result["constraint"], args.alphabet)
        with open(os.path.join(run, "labels.jsonl")) as f:
            traces = [json.loads(line)["trace"] for line in f][: args.episodes]
        for rule in rules:
            row = replay(traces, truth, *rule, args.depth, args.chunk)
            print(json.dumps({"tag": tag, "constraint": result["constraint"],
                              "seed": result["seed"], "rule": rule[0], "value": rule[1],
                              **row}))  # fmt: skip
            total = totals[rule]
            total["runs"] += 1
            for key in ("asked", "wrong_settles", "equivalent"):
                total[key] += int(row[key])
            if row["answers_to_equivalent"] is not None:
                total["reached"] += 1
                total["to_equivalent"] += row["answers_to_equivalent"]
    for (rule, value), total in totals.items():
        runs = max(total["runs"], 1)
        reached = total["reached"]
        to_equivalent = round(total["to_equivalent"] / reached, 2) if reached else None
        print(json.dumps({"rule": rule, "value": value, "runs": total["runs"],
                          "asked_mean": round(total["asked"] / runs, 2),
                          "wrong_settles_mean": round(total["wrong_settles"] / runs, 2),
                          "equivalent": total["equivalent"], "reached_equivalent": reached,
                          "answers_to_equivalent_mean": to_equivalent}))  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
