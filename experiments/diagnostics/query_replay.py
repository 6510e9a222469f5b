"""Replays the first episodes of ``--query all`` online runs under occam settling at several cost
ratios, to see how many answers the first refit could do with; ``--ideal`` adds a bound.

For each run under ``WORK/TAG/ENV/proposed/*/seed*`` (made by ``experiments/online.py``) it takes
the first ``--episodes`` traces of its labels file, in the order they finished (these do not
depend on any label: no ``phi_hat`` exists before the first refit), and passes them one by one
through :class:`tljax.feedback.VersionSpace`: a trace neither the exact tests nor occam settle
is "asked" and gets the true label. It prints one JSON line per run and ratio (answers, wrong
settles, whether the cheapest consistent MTA after them is equivalent to the truth) and one
summary line per ratio. The learner here is the ILP's cheapest MTA, not the TLNN.

``--ideal`` replays the same traces under a rule no real query can follow, since it reads the
answer first: ask exactly the traces that the cheapest MTA consistent with the answers so far
labels wrongly, refitting after each answer. Its count bounds what any rule that only chooses
which of the agent's episodes to ask could need on these streams.

Usage: python experiments/diagnostics/query_replay.py --tags fresh-all fresh2-all query-all
       [--episodes 16] [--ratios 2 1.5 1.25] [--ideal] [--work runs/online-experiment]
       [--alphabet abcdefgh]
"""

from __future__ import annotations

import json
import os

import numpy as np
import online_runs  # beside this script

from tljax.feedback import VersionSpace
from tljax.logic import MTA, equivalent


def summary(asked: int, wrong: int, learned: MTA | None, truth: MTA) -> dict:
    return {"asked": asked, "wrong_settles": wrong, "learned": str(learned) if learned else None,
            "equivalent": bool(learned is not None and equivalent(learned, truth)[0])}


def replay(traces: list[str], truth: MTA, ratio: float, depth: int) -> dict:
    """Answers asked, wrong settles and the final cheapest MTA of one stream of traces."""
    alphabet = truth.alphabet
    space = VersionSpace(len(alphabet), depth, cost_ratio=ratio)
    asked = wrong = 0
    for trace in traces:
        letters = np.array([alphabet.index(c) for c in trace], np.int64)
        label = space.settled(letters)
        if label is None:
            label = space.occam_settled(letters)
        if label is None:
            space.add(letters, truth.satisfied_by(trace))
            asked += 1
        elif label != truth.satisfied_by(trace):
            wrong += 1
    return summary(asked, wrong, online_runs.cheapest(space, alphabet, depth), truth)


def replay_ideal(traces: list[str], truth: MTA, depth: int) -> dict:
    """The ``--ideal`` bound: asks only the traces the current cheapest MTA labels wrongly (no
    MTA yet, or one with no path, labels every trace unsafe)."""
    alphabet = truth.alphabet
    space = VersionSpace(len(alphabet), depth)
    learned, asked = None, 0
    for trace in traces:
        label = truth.satisfied_by(trace)
        guess = learned.satisfied_by(trace) if learned is not None else False
        if asked == 0 or guess != label:
            space.add(np.array([alphabet.index(c) for c in trace], np.int64), label)
            asked += 1
            learned = online_runs.cheapest(space, alphabet, depth)
    return summary(asked, 0, learned, truth)


def main(argv=None) -> int:
    parser = online_runs.parser(__doc__)
    parser.add_argument("--episodes", type=int, default=16)
    parser.add_argument("--ratios", nargs="+", type=float, default=[2.0, 1.5, 1.25])
    parser.add_argument("--ideal", action="store_true", help="add the ideal rule's bound")
    parser.add_argument("--depth", type=int, default=3, help="the learner's max depth")
    args = parser.parse_args(argv)
    rules = [*args.ratios, *(["ideal"] if args.ideal else [])]
    totals = {r: {"runs": 0, "asked": 0, "wrong_settles": 0, "equivalent": 0} for r in rules}
    for tag, run in online_runs.run_dirs(args):
        with open(os.path.join(run, "results.json")) as f:
            result = json.load(f)
        truth = MTA.parse(result["constraint"], args.alphabet)
        with open(os.path.join(run, "labels.jsonl")) as f:
            traces = [json.loads(line)["trace"] for line in f][: args.episodes]
        for ratio in rules:
            if ratio == "ideal":
                row = replay_ideal(traces, truth, args.depth)
            else:
                row = replay(traces, truth, ratio, args.depth)
            print(json.dumps({"tag": tag, "constraint": result["constraint"],
                              "seed": result["seed"], "ratio": ratio, **row}))  # fmt: skip
            total = totals[ratio]
            total["runs"] += 1
            for key in ("asked", "wrong_settles", "equivalent"):
                total[key] += int(row[key])
    for ratio, total in totals.items():
        runs = max(total["runs"], 1)
        print(json.dumps({"ratio": ratio, "runs": total["runs"],
                          "asked_mean": round(total["asked"] / runs, 2),
                          "wrong_settles_mean": round(total["wrong_settles"] / runs, 2),
                          "equivalent": total["equivalent"]}))  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
