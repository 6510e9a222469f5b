"""How often the cheapest consistent MTA labels an asked episode wrongly, by the number of
committee members that dissented: the reading behind ``--query committee``'s quorum.

For each ``--query committee`` run under ``WORK/TAG/ENV/proposed/*/seed*`` (made by
``experiments/online.py``) it replays the answers of its labels file, in order, through a
:class:`tljax.feedback.VersionSpace` with the run's seed and committee (the space the run's
labeller held), and for each answered episode the exact tests leave open, up to the answer at
which ``phi_hat`` first became equivalent, counts (dissenting members, cheapest MTA wrong). It
prints one JSON line per run and one with the totals and the share wrong per dissent count.

Usage: python experiments/diagnostics/committee_dissent.py --tags TAG [TAG ...]
       [--work runs/online-experiment] [--env Letter-7x7] [--alphabet abcdefgh]
"""

from __future__ import annotations

import json
import os
from collections import Counter

import numpy as np
import online_runs  # beside this script

from tljax.agents import checkpoint
from tljax.feedback import SETTLED, VersionSpace
from tljax.logic import MTA


def dissent_counts(run: str, alphabet: str) -> tuple[dict, Counter]:
    """The run's results and its Counter of ``(dissenting members, cheapest MTA wrong)``."""
    with open(os.path.join(run, "results.json")) as f:
        result = json.load(f)
    config = checkpoint.read_meta(os.path.join(run, "checkpoints"))["config"]
    MTA.parse(result["constraint"], alphabet)  # the alphabet fits the run
    space = VersionSpace(
        len(alphabet), config["learner_max_depth"], margin=2 if config["label_noise"] else 1,
        committee=config["committee_size"], noise=config["committee_noise"], quorum=1,
        seed=config["seed"],
    )  # fmt: skip
    limit = result["labels_to_equivalent"]
    counts, answers = Counter(), 0
    with open(os.path.join(run, "labels.jsonl")) as f:
        records = [json.loads(line) for line in f]
    for record in records:
        if record["source"] == SETTLED or record["label"] is None:
            continue
        if limit is not None and answers >= limit:
            break
        letters = np.array([alphabet.index(c) for c in record["trace"]], np.int64)
        if space.settled(letters) is None and (vote := space.vote(letters)) is not None:
            label, dissent = vote
            counts[(dissent, label != record["label"])] += 1
        space.add(letters, bool(record["label"]))
        answers += 1
    return result, counts


def main(argv=None) -> int:
    args = online_runs.parser(__doc__).parse_args(argv)
    total = Counter()
    for tag, run in online_runs.run_dirs(args):
        result, counts = dissent_counts(run, args.alphabet)
        total.update(counts)
        print(json.dumps({"tag": tag, "constraint": result["constraint"],
                          "seed": result["seed"],
                          "counts": {f"{d} dissent, {'wrong' if w else 'right'}": n
                                     for (d, w), n in sorted(counts.items())}}))  # fmt: skip
    shares = {}
    for dissent in sorted({d for d, _ in total}):
        wrong, right = total[(dissent, True)], total[(dissent, False)]
        shares[str(dissent)] = {"asked": wrong + right, "wrong": wrong,
                                "share_wrong": round(wrong / (wrong + right), 3)}  # fmt: skip
    print(json.dumps({"by_dissent": shares}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
