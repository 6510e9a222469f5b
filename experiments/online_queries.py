"""Ask the person less: ``--query all`` against the selective modes on the same constraints.

Reads the runs that ``experiments/online.py`` made under ``--work`` for its tags (by default
``query-all``, ``query-uncertain``, ``query-occam`` and ``query-committee``, each with and
without label noise, those present) and writes
under ``--results``:

* ``queries.csv``: per run, the answers given, the answers when ``phi_hat`` first became
  equivalent to the truth, the final equivalence, the violations;
* ``queries.png``: answers against episodes, and the share of runs whose ``phi_hat`` is
  equivalent against the answers given, per mode;
* ``summary_queries.md``: the means per mode and the ratios the issue's targets name.

Make the runs first, e.g.::

    python experiments/online.py --methods proposed --refit-every 10 --tag query-all
    python experiments/online.py --methods proposed --refit-every 10 --query uncertain \\
        --tag query-uncertain
    python experiments/online.py --methods proposed --refit-every 10 --query occam \\
        --tag query-occam
    python experiments/online.py --methods proposed --refit-every 10 --query committee \\
        --tag query-committee
    python experiments/online_queries.py
"""

from __future__ import annotations

import argparse
import csv
import glob
import json
import os

import numpy as np


def run_set(tag: str, runs: list[dict]) -> tuple:
    """What a mode is compared within: the set (the tag's first word), the noise, the learner."""
    return tag.split("-")[0], runs[0]["label_noise"], runs[0].get("learner", "tlnn")


def load(work: str, tag: str, env: str) -> list[dict]:
    runs = []
    for path in sorted(glob.glob(os.path.join(work, tag, env, "proposed", "*", "seed*"))):
        results = os.path.join(path, "results.json")
        if not os.path.exists(results):
            continue
        with open(results) as f:
            result = json.load(f)
        with open(os.path.join(path, "log.csv"), newline="") as f:
            rows = list(csv.DictReader(f))
        result["answers_curve"] = np.array([int(r["labels"]) for r in rows])
        result["equivalent_curve"] = np.array([int(r["equivalent"]) for r in rows])
        result["tag"] = tag
        runs.append(result)
    return runs


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="Letter-7x7")
    parser.add_argument("--work", default="runs/online-experiment")
    modes = ("all", "uncertain", "occam", "committee")
    parser.add_argument("--tags", nargs="+",
                        default=[f"query-{mode}{noise}" for noise in ("", "-noisy")
                                 for mode in modes])  # fmt: skip
    parser.add_argument("--results", default="experiments/results/online")
    args = parser.parse_args(argv)
    groups = {tag: load(args.work, tag, args.env) for tag in args.tags}
    groups = {tag: runs for tag, runs in groups.items() if runs}
    os.makedirs(args.results, exist_ok=True)
    fields = ["tag", "constraint", "seed", "label_noise", "episodes", "labels", "settled",
              "audited", "contradicted", "labels_to_equivalent", "first_equivalent_episode",
              "learned", "learned_equivalent", "violations"]  # fmt: skip
    with open(os.path.join(args.results, "queries.csv"), "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=fields, extrasaction="ignore")
        writer.writeheader()
        for runs in groups.values():
            writer.writerows(runs)

    lines = ["# Asking less: --query all vs the selective modes (proposed, simulated oracle)", "",
             "| runs | count | answers (mean) | of them audits (contradicted) | answers to "
             "equivalence (mean over runs that got there) | equivalent at the end | violations "
             "(mean) |",
             "|---|---|---|---|---|---|---|"]  # fmt: skip
    stats = {}
    for tag, runs in groups.items():
        reached = [r["labels_to_equivalent"] for r in runs if r["labels_to_equivalent"] is not None]
        stats[tag] = {
            "answers": float(np.mean([r["labels"] for r in runs])),
            "to_equivalent": float(np.mean(reached)) if reached else float("nan"),
            "equivalent": sum(bool(r["learned_equivalent"]) for r in runs) / len(runs),
            "violations": float(np.mean([r["violations"] for r in runs])),
            "audited": float(np.mean([r.get("audited", 0) for r in runs])),
            "contradicted": float(np.mean([r.get("contradicted", 0) for r in runs])),
        }
        st = stats[tag]
        lines.append(
            f"| {tag} | {len(runs)} | {st['answers']:.0f} | {st['audited']:.0f} "
            f"({st['contradicted']:.1f}) | {st['to_equivalent']:.1f} ({len(reached)} runs) | "
            f"{st['equivalent']:.2f} | {st['violations']:.1f} |"
        )
    for tag, runs in groups.items():
        # Each selective mode against the `all` runs of its set, noise and learner.
        key = run_set(tag, runs)
        base = next((t for t, rs in groups.items()
                     if rs[0]["query"] == "all" and run_set(t, rs) == key), None)  # fmt: skip
        if runs[0]["query"] == "all" or base is None:
            continue
        a, u = stats[base], stats[tag]
        lines += ["", f"Ratios {base} / {tag}: answers {a['answers'] / u['answers']:.1f}x, "
                  f"answers to equivalence {a['to_equivalent'] / u['to_equivalent']:.2f}x; "
                  f"violations {tag} / {base} "
                  f"{u['violations'] / max(a['violations'], 1e-9):.2f}"]
    lines += ["", "Per run: answers when phi_hat first became equivalent (- never), final "
              "phi_hat", "", "| constraint | seed | " + " | ".join(groups) + " |",
              "|---|---|" + "---|" * len(groups)]  # fmt: skip
    keys = sorted({(r["constraint"], r["seed"]) for runs in groups.values() for r in runs})
    for constraint, seed in keys:
        cells = []
        for runs in groups.values():
            run = next((r for r in runs if (r["constraint"], r["seed"]) == (constraint, seed)),
                       None)  # fmt: skip
            if run is None:
                cells.append("")
                continue
            reached = run["labels_to_equivalent"]
            cells.append(f"{'-' if reached is None else reached} (`{run['learned']}`)")
        lines.append(f"| `{constraint}` | {seed} | " + " | ".join(cells) + " |")
    with open(os.path.join(args.results, "summary_queries.md"), "w") as f:
        f.write("\n".join(lines) + "\n")
    print("\n".join(lines))

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6))
    for tag, runs in groups.items():
        answers = np.stack([r["answers_curve"] for r in runs])
        (line,) = axes[0].plot(answers.mean(0), label=tag)
        # phi_hat equivalent against answers given: per run, equivalence at each answer count.
        grid = np.arange(0, int(answers.max()) + 1)
        share = np.zeros(len(grid))
        for r in runs:  # the phi_hat in force at the first episode after a answers (a run
            # that stopped asking keeps its last phi_hat)
            curve = r["answers_curve"]
            idx = np.searchsorted(curve, grid, side="left").clip(0, len(curve) - 1)
            share += r["equivalent_curve"][idx]
        axes[1].plot(grid, share / len(runs), color=line.get_color(), label=tag)
    axes[0].set_xlabel("episode")
    axes[0].set_ylabel("answers given")
    axes[0].set_yscale("symlog", linthresh=10)
    axes[1].set_xlabel("answers given")
    axes[1].set_ylabel("share of runs with phi_hat equivalent")
    axes[1].set_xscale("symlog", linthresh=10)
    axes[0].legend()
    fig.suptitle(f"{args.env}: asking about every episode or only the unsettled ones")
    fig.tight_layout()
    fig.savefig(os.path.join(args.results, "queries.png"), dpi=110)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
