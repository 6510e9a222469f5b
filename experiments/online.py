"""Paper Figure 6: cumulative violations and env return of the online methods against episodes.

Runs ``python -m tljax online`` in-process for every (env, method, constraint, seed) asked for,
with the committed shields and the simulated oracle, then writes under ``--results``:

* ``runs.csv``: one row per run (the run's results JSON);
* ``curves_<env>.csv``: per method, the mean and min / max over runs of the cumulative
  violations and of the return (moving average over 100 episodes), per episode;
* ``figure6.png``: those curves, one row of panels per env;
* ``summary.md``: per env and method the totals, and the issue's targets checked.

Examples::

    python experiments/online.py --env Letter-7x7 --seeds 0 1
    python experiments/online.py --env Maze-11x11 --seeds 0 --constraints "ab" "ab | cd"
    python experiments/online.py --env Letter-7x7 --methods proposed --label-noise 0.02 --tag noisy

``experiments/online_queries.py`` compares ``--query all`` and ``--query uncertain`` runs.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import re

import numpy as np

from tljax.agents.online_config import (
    AUDIT_SCHEDULES,
    LEARNERS,
    METHODS,
    QUERY_MODES,
    OnlineConfig,
)
from tljax.agents.online_loop import run_online

SHIELDS = {"Letter-7x7": "pretrained/letter-shield", "Maze-11x11": "pretrained/maze-shield"}
HORIZON = {"Letter-7x7": 64, "Maze-11x11": 128}
OPTIONAL = ("audit", "audit_schedule", "committee_quorum")  # OnlineConfig's default when unset
# Constraints of 1-3 paths of 2-3 letters, fixed before any run (the Maze's 'f' is its reward).
CONSTRAINTS = {
    "Letter-7x7": ["ab", "bcd", "ab | cd", "ae | bf | cg"],
    "Maze-11x11": ["ab", "bcd", "ab | cd", "ac | bd | ce"],
}


def slug(text: str) -> str:
    return re.sub(r"[^a-z]+", "-", text).strip("-")


def run_all(args) -> list[dict]:
    rows = []
    constraints = args.constraints or CONSTRAINTS[args.env]
    for constraint in constraints:
        for seed in args.seeds:
            for method in args.methods:
                out = os.path.join(
                    args.work, args.tag, args.env, method, slug(constraint), f"seed{seed}"
                )
                results_path = os.path.join(out, "results.json")
                if os.path.exists(results_path):  # a finished run is kept (rerun: new --work)
                    with open(results_path) as f:
                        result = json.load(f)
                elif args.finished_only:
                    continue
                else:
                    config = OnlineConfig(
                        env=args.env, method=method, seed=seed, episodes=args.episodes,
                        max_episode_steps=HORIZON[args.env], label_noise=args.label_noise,
                        query=args.query, refit_every=args.refit_every,
                        learn_implied=args.learn_implied, learner=args.learner,
                        **{name: getattr(args, name) for name in OPTIONAL
                           if getattr(args, name) is not None},
                    )  # fmt: skip
                    result = run_online(
                        config, SHIELDS[args.env], constraint, out, progress=False,
                        resume=os.path.isdir(os.path.join(out, "checkpoints")),
                    )  # fmt: skip
                result["log"] = os.path.join(out, "log.csv")
                rows.append(result)
                print(json.dumps({k: v for k, v in result.items() if k != "log"}), flush=True)
    return rows


def read_curve(log: str) -> tuple[np.ndarray, np.ndarray]:
    """Per episode: violation (0/1) and discounted env return."""
    with open(log, newline="") as f:
        rows = list(csv.DictReader(f))
    violation = np.array([int(r["violation"]) for r in rows], float)
    ret = np.array([float(r["discounted_return"]) for r in rows])
    return violation, ret


def moving_average(x: np.ndarray, width: int = 100) -> np.ndarray:
    c = np.cumsum(np.insert(x, 0, 0.0))
    out = np.empty_like(x)
    for i in range(len(x)):
        lo = max(0, i + 1 - width)
        out[i] = (c[i + 1] - c[lo]) / (i + 1 - lo)
    return out


def write_outputs(rows: list[dict], args) -> None:
    os.makedirs(args.results, exist_ok=True)
    tag = "" if args.tag == "default" else f"_{args.tag}"
    fields = [k for k in rows[0] if k != "log"]
    with open(os.path.join(args.results, f"runs_{args.env}{tag}.csv"), "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=fields, extrasaction="ignore")
        writer.writeheader()
        writer.writerows(rows)
    curves = {}
    for method in args.methods:
        runs = [r for r in rows if r["method"] == method]
        if not runs:
            continue
        data = [read_curve(r["log"]) for r in runs]
        cum = np.stack([np.cumsum(v) for v, _ in data])
        ret = np.stack([moving_average(r) for _, r in data])
        curves[method] = (cum, ret)
    episodes = next(iter(curves.values()))[0].shape[1]
    with open(os.path.join(args.results, f"curves_{args.env}{tag}.csv"), "w", newline="") as f:
        writer = csv.writer(f)
        header = ["episode"]
        for method in curves:
            header += [f"{method}_{q}" for q in (
                "cum_violations_mean", "cum_violations_min", "cum_violations_max",
                "discounted_return_ma100_mean", "discounted_return_ma100_min",
                "discounted_return_ma100_max",
            )]  # fmt: skip
        writer.writerow(header)
        for e in range(0, episodes, 10):
            line = [e]
            for cum, ret in curves.values():
                line += [round(float(x), 4) for x in (
                    cum[:, e].mean(), cum[:, e].min(), cum[:, e].max(),
                    ret[:, e].mean(), ret[:, e].min(), ret[:, e].max(),
                )]  # fmt: skip
            writer.writerow(line)
    plot(curves, args, tag)
    summarise(rows, args, tag)


def plot(curves, args, tag: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6))
    for method, (cum, ret) in curves.items():
        x = np.arange(cum.shape[1])
        for ax, y in zip(axes, (cum, ret), strict=True):
            (line,) = ax.plot(x, y.mean(0), label=f"{method} ({len(y)} runs)")
            ax.fill_between(x, y.min(0), y.max(0), color=line.get_color(), alpha=0.15)
    axes[0].set_ylabel("cumulative violations")
    axes[1].set_ylabel("discounted env return (mean of 100 episodes)")
    for ax in axes:
        ax.set_xlabel("episode")
    axes[0].legend()
    fig.suptitle(f"{args.env}: mean and range over runs (constraints x seeds)")
    fig.tight_layout()
    fig.savefig(os.path.join(args.results, f"figure6_{args.env}{tag}.png"), dpi=110)


def summarise(rows: list[dict], args, tag: str) -> None:
    lines = [f"# Online phase, {args.env}{tag.replace('_', ' ')}", "",
             "| method | runs | violations (mean) | violation rate, last 1000 | return, last 1000 |"
             " discounted return, last 1000 | learned equivalent | env steps/s |",
             "|---|---|---|---|---|---|---|---|"]
    by_method = {}
    for method in args.methods:
        runs = [r for r in rows if r["method"] == method]
        if not runs:
            continue
        last = min(1000, runs[0]["episodes"])
        stats = {
            "violations": float(np.mean([r["violations"] for r in runs])),
            "rate_last": float(np.mean([r["violations_last_1000"] / last for r in runs])),
            "return_last": float(np.mean([r["return_last_1000"] for r in runs])),
            "discounted_last": float(np.mean([r["discounted_return_last_1000"] for r in runs])),
            "equivalent": sum(bool(r["learned_equivalent"]) for r in runs) / len(runs),
            "speed": float(np.median([r["env_steps_per_s"] for r in runs])),
        }
        by_method[method] = stats
        lines.append(
            f"| {method} | {len(runs)} | {stats['violations']:.1f} | {stats['rate_last']:.3f} | "
            f"{stats['return_last']:.3f} | {stats['discounted_last']:.3f} | "
            f"{stats['equivalent']:.2f} | {stats['speed']:.0f} |"
        )
    lines += ["", "Per run: `" + f"runs_{args.env}{tag}.csv" + "`."]
    with open(os.path.join(args.results, f"summary_{args.env}{tag}.md"), "w") as f:
        f.write("\n".join(lines) + "\n")
    print("\n".join(lines))


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="Letter-7x7", choices=sorted(SHIELDS))
    parser.add_argument("--methods", nargs="+", default=list(METHODS), choices=METHODS)
    parser.add_argument("--constraints", nargs="+", default=None)
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1])
    parser.add_argument("--episodes", type=int, default=3000)
    parser.add_argument("--label-noise", type=float, default=0.0)
    parser.add_argument("--query", default="all", choices=QUERY_MODES)
    parser.add_argument("--audit", type=float, default=None,
                        help="--query occam / committee: share of settled episodes asked anyway")
    parser.add_argument("--audit-schedule", default=None, choices=AUDIT_SCHEDULES,
                        help="--query occam / committee: fixed or harmonic audit share")
    parser.add_argument("--committee-quorum", type=int, default=None,
                        help="--query committee: dissenting members that make an episode asked")
    parser.add_argument("--learn-implied", action="store_true",
                        help="train on the labels the exact tests imply too (clean labels)")
    parser.add_argument("--learner", default="tlnn", choices=LEARNERS,
                        help="the outer loop's learner: the TLNN, or the exact ILP")
    parser.add_argument("--refit-every", type=int, default=None,
                        help="episodes per refit (default 50 with --query all, else 10)")
    parser.add_argument("--tag", default="default", help="names this set of runs")
    parser.add_argument("--work", default="runs/online-experiment", help="the runs' dirs")
    parser.add_argument("--results", default="experiments/results/online")
    parser.add_argument("--finished-only", action="store_true",
                        help="aggregate the runs that have finished, start none")
    args = parser.parse_args(argv)
    rows = run_all(args)
    write_outputs(rows, args)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
