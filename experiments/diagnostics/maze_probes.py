"""Compares Maze pre-training runs by env steps: mean in-loop evaluation success per bin.

Reads ``log.csv`` files written by ``python -m tljax pretrain`` and prints one JSON line per run
and bin: the mean of the in-loop evaluations (128 episodes each) whose env-step count falls in
the bin, at the level that was being trained then, and the env steps at which each level was
passed. Runs are compared by env steps, not wall time (the CPU was shared). ``--offset
NAME=STEPS`` adds STEPS to that run's env steps, for a run warm-started (``--init-params``) from
a shield trained for STEPS, whose own count starts at 0; ``--from-steps`` drops rows before it.

Usage: python experiments/diagnostics/maze_probes.py NAME=LOG.csv [NAME=LOG.csv ...] [--bin 250000]
       [--offset NAME=STEPS ...] [--from-steps 0]
"""

from __future__ import annotations

import argparse
import csv
import json
from collections import defaultdict


def summarise(path: str, bin_steps: int, offset: int = 0, from_steps: int = 0) -> tuple[dict, dict]:
    """``({(bin start, level): mean eval success}, {level: env steps when passed})``, env steps
    counted from ``-offset`` and rows before ``from_steps`` (so counted) left out."""
    sums, counts, passed = defaultdict(float), defaultdict(int), {}
    previous = None
    with open(path) as f:
        for row in csv.DictReader(f):
            steps, level = int(row["env_steps"]) + offset, int(row["level"])
            if steps < from_steps:
                continue
            if previous is not None and level > previous:
                passed[previous] = steps
            previous = level
            if float(row["eval_success"]) < 0:
                continue
            key = (steps // bin_steps * bin_steps, int(row["eval_level"]))
            sums[key] += float(row["eval_success"])
            counts[key] += 1
    return {k: sums[k] / counts[k] for k in sorted(sums)}, passed


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+", metavar="NAME=LOG.csv")
    parser.add_argument("--bin", type=int, default=250_000, help="env steps per bin")
    parser.add_argument("--offset", action="append", default=[], metavar="NAME=STEPS",
                        help="env steps to add to run NAME's count")  # fmt: skip
    parser.add_argument("--from-steps", type=int, default=0, help="leave out earlier rows")
    args = parser.parse_args()
    offsets = {}
    for spec in args.offset:
        name, _, steps = spec.partition("=")
        if not steps.isdigit():
            raise SystemExit(f"expected --offset NAME=STEPS, got {spec!r}")
        offsets[name] = int(steps)
    for spec in args.runs:
        name, _, path = spec.partition("=")
        if not path:
            raise SystemExit(f"expected NAME=LOG.csv, got {spec!r}")
        means, passed = summarise(path, args.bin, offsets.get(name, 0), args.from_steps)
        for (start, level), mean in means.items():
            print(json.dumps({"run": name, "env_steps_from": start, "level": level,
                              "mean_eval_success": round(mean, 3)}))  # fmt: skip
        print(json.dumps({"run": name, "passed_level_at_env_steps": passed}))


if __name__ == "__main__":
    main()
