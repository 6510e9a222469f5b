"""Why each answer of a ``--query committee`` run before equivalence was asked, and how far the
TLNN's ``phi_hat`` lagged behind the answers.

For each run under ``WORK/TAG/ENV/proposed/*/seed*`` (made by ``experiments/online.py``) it
replays the answers of its labels file, in order, through a
:class:`tljax.feedback.VersionSpace` with the run's seed and committee (the space its labeller
held), and gives each answer up to ``labels_to_equivalent`` one reason:

* ``no_optimum``: no safe answer yet, so nothing could be settled;
* ``vote``: at least a quorum of members dissented from the cheapest consistent MTA;
* ``phi_hat``: the vote would have settled it, but ``phi_hat`` (the log's ``learned`` column
  before the episode) labelled it otherwise;
* ``audit``: the vote and ``phi_hat`` agreed, and it was audited (the run's schedule);
* ``distrust``: asked in the window after a contradicting audit;

each counted apart for the first ``--first-batch`` episodes (those before the first refit). It
also gives ``ilp_equivalent``: the answers after which the cheapest MTA consistent with them
(the ILP's) was equivalent to the truth and stayed so (None: not within the run's answers), to
set beside ``labels_to_equivalent`` (the TLNN's). Noisy runs are skipped (a margin-2 space
needs the noise's own bookkeeping). One JSON line per run, one with the totals.

Usage: python experiments/diagnostics/answer_reasons.py --tags TAG [TAG ...]
       [--work runs/online-experiment] [--env Letter-7x7] [--alphabet abcdefgh]
       [--first-batch 16]
"""

from __future__ import annotations

import csv
import json
import os
from collections import Counter
from types import SimpleNamespace

import numpy as np
import online_runs  # beside this script

from tljax.agents import checkpoint
from tljax.agents.online_labels import audit_draw, audit_share
from tljax.feedback import SETTLED, VersionSpace
from tljax.logic import MTA, equivalent


def reasons(run: str, alphabet: str, first_batch: int) -> tuple[dict, Counter, int | None]:
    """The run's results, its Counter of reasons and its ``ilp_equivalent``."""
    with open(os.path.join(run, "results.json")) as f:
        result = json.load(f)
    config = checkpoint.read_meta(os.path.join(run, "checkpoints"))["config"]
    truth = MTA.parse(result["constraint"], alphabet)
    depth = config["learner_max_depth"]
    space = VersionSpace(
        len(alphabet), depth, committee=config["committee_size"],
        noise=config["committee_noise"], quorum=config["committee_quorum"], seed=config["seed"],
    )  # fmt: skip
    with open(os.path.join(run, "log.csv")) as f:
        learned = {int(row["episode"]): row["learned"] for row in csv.DictReader(f)}
    with open(os.path.join(run, "labels.jsonl")) as f:
        records = [json.loads(line) for line in f]
    schedule = SimpleNamespace(audit=config["audit"],
                               audit_schedule=config.get("audit_schedule", "fixed"))
    streak = SimpleNamespace(audits_agreed=0)  # the labeller's HostState field
    limit, counts, answers, ilp_equivalent = result["labels_to_equivalent"], Counter(), 0, None
    for record in records:
        if record["source"] == SETTLED or record["label"] is None:
            continue
        letters = np.array([alphabet.index(c) for c in record["trace"]], np.int64)
        if limit is None or answers < limit:
            if space.settled(letters) is not None:
                why = "exact"  # cannot happen in a clean run: kept visible if it does
            elif not np.isfinite(space.optimum()[1]):
                why = "no_optimum"
            elif (vote := space.committee_settled(letters)) is None:
                why = "vote"
            else:
                phi_hat = learned.get(record["episode"] - 1, "")
                phi = MTA.parse(phi_hat, alphabet) if phi_hat else None
                if phi is not None and phi.paths and phi.satisfied_by(record["trace"]) != vote:
                    why = "phi_hat"
                elif audit_draw(config["seed"], record["episode"]) < audit_share(schedule, streak):
                    why = "audit"
                    streak.audits_agreed = (streak.audits_agreed + 1
                                            if vote == record["label"] else 0)  # fmt: skip
                else:
                    why = "distrust"
            counts[("first_batch_" if record["episode"] < first_batch else "") + why] += 1
        space.add(letters, bool(record["label"]))
        answers += 1
        optimum = online_runs.cheapest(space, alphabet, depth)
        if optimum is not None and equivalent(optimum, truth)[0]:
            ilp_equivalent = answers if ilp_equivalent is None else ilp_equivalent
        else:
            ilp_equivalent = None
    return result, counts, ilp_equivalent


def main(argv=None) -> int:
    parser = online_runs.parser(__doc__)
    parser.add_argument("--first-batch", type=int, default=16,
                        help="episodes before the first refit (the online num_envs)")
    args = parser.parse_args(argv)
    total, runs, tlnn, ilp = Counter(), 0, [], []
    for tag, run in online_runs.run_dirs(args):
        config = checkpoint.read_meta(os.path.join(run, "checkpoints"))["config"]
        if config["query"] != "committee" or config["label_noise"] > 0:
            continue
        result, counts, ilp_equivalent = reasons(run, args.alphabet, args.first_batch)
        total.update(counts)
        runs += 1
        tlnn.append(result["labels_to_equivalent"])
        ilp.append(ilp_equivalent)
        print(json.dumps({"tag": tag, "constraint": result["constraint"],
                          "seed": result["seed"],
                          "labels_to_equivalent": result["labels_to_equivalent"],
                          "ilp_equivalent": ilp_equivalent,
                          "reasons": dict(sorted(counts.items()))}))  # fmt: skip
    both = [(t, i) for t, i in zip(tlnn, ilp, strict=True) if None not in (t, i)]
    print(json.dumps({
        "runs": runs, "reasons_per_run": {k: round(v / max(runs, 1), 2)
                                          for k, v in sorted(total.items())},
        "labels_to_equivalent_mean": round(float(np.mean([t for t, _ in both])), 2)
        if both else None,
        "ilp_equivalent_mean": round(float(np.mean([i for _, i in both])), 2) if both else None,
        "runs_compared": len(both),
    }))  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
