"""Throughput of the online phase's whole loop and the time of a refit.

Prints JSON lines: (1) one ``python -m tljax online`` run (proposed, simulated oracle, the
committed shield) with its env steps/s over the whole loop (acting, learning ``Q_R``,
labelling, refits; compile excluded), inside the jitted chunks alone, and its refit times;
(2) the median of ``--repeats`` refits on the run's first 1000, 2000 and all labelled traces
(the TLNN at the online default depth 3, and at ``--depths``), each after one untimed call
that compiles.

Usage: python benchmarks/online.py [--env Letter-7x7] [--episodes 3000] [--repeats 5]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import tempfile
import time

from tljax.agents.online_config import OnlineConfig
from tljax.agents.online_loop import run_online
from tljax.agents.online_refit import refit
from tljax.feedback import read_labels

SHIELDS = {"Letter-7x7": "pretrained/letter-shield", "Maze-11x11": "pretrained/maze-shield"}
HORIZON = {"Letter-7x7": 64, "Maze-11x11": 128}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="Letter-7x7", choices=sorted(SHIELDS))
    parser.add_argument("--episodes", type=int, default=3000)
    parser.add_argument("--constraint", default="ab | cd")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--depths", type=int, nargs="+", default=[3, 5])
    args = parser.parse_args()
    config = OnlineConfig(env=args.env, episodes=args.episodes, max_episode_steps=HORIZON[args.env])
    with tempfile.TemporaryDirectory() as out:
        result = run_online(config, SHIELDS[args.env], args.constraint, out, progress=False)
        keys = (
            "env",
            "episodes",
            "env_steps",
            "env_steps_per_s",
            "env_steps_per_s_inner",
            "refits",
            "refit_s_total",
            "refit_s_median",
            "compile_s",
            "wall_s",
        )
        print(json.dumps({"bench": "online_loop", **{k: result[k] for k in keys}}), flush=True)
        records = [r for r in read_labels(os.path.join(out, "labels.jsonl")) if r.label is not None]
    traces, labels = [r.trace for r in records], [bool(r.label) for r in records]
    alphabet = "abcdefghijklmnopqrstuvwxyz"[: 8 if args.env.startswith("Letter") else 6]
    for depth in args.depths:
        depth_config = config.replace(learner_max_depth=depth)
        for size in sorted({1000, 2000, len(traces)}):
            if size > len(traces):
                continue
            part = (
                traces[:size],
                labels[:size],
                alphabet,
                depth_config,
                0,
                config.max_episode_steps,
                5,
            )
            refit(*part)  # compiles
            times = []
            for _ in range(args.repeats):
                t0 = time.perf_counter()
                learned, _ = refit(*part)
                times.append(time.perf_counter() - t0)
            print(
                json.dumps(
                    {
                        "bench": "refit",
                        "learner": config.learner,
                        "learner_max_depth": depth,
                        "traces": size,
                        "median_s": round(statistics.median(times), 4),
                        "learned": str(learned),
                    }
                ),
                flush=True,
            )


if __name__ == "__main__":
    main()
