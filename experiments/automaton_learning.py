"""Paper Figure 4: learning the constraint's automaton from labelled traces, four learners.

Data as in section 5.1: P = {a..f}; a target MTA with 2..16 skeleton paths, each of uniform
length 2..5 and uniform letters (``tljax.logic.sample_task``, then canonicalised); 1024 training
traces with uniform letters and uniform length 1..10, labelled by the target; a separate test set
(4096 traces, same distribution, clean labels); the noisy setting swaps exactly 2% of the
training labels (``tljax.logic.flip_labels``). Both settings use the same targets and traces.

Learners on the same data: the TLNN (``fit_mta(method="tlnn")``), the exact Occam ILP
(``method="ilp"``), RPNI (aalpy ``run_RPNI``, gsm) and SAT (dfa-identify ``find_dfa``, run in a
subprocess with a per-instance timeout; a timeout counts as test accuracy 0.5, as in the paper).
RPNI and SAT get one label per distinct trace (majority vote, ties dropped): both need
consistent samples, and with noise a short trace can carry both labels.
With noisy labels the TLNN and the ILP minimise the same objective, ``Σ|s| + error_cost *
errors``, with ``error_cost`` derived from the 2% noise rate (``--error-cost mdl``, 2.17 path
letters per wrong label) unless given.
Metrics: test accuracy, recovery (the learned MTA/DFA is language-equivalent to the target,
``tljax.logic.equivalent``), fit time (compilation excluded and reported apart).

The data, the learners and the scores are :mod:`tljax.learn.comparison`'s (RPNI and SAT in
:mod:`tljax.learn.baselines`); this script runs them over the targets, writes and plots.
Writes ``results.csv`` (one row per target, setting and learner), ``figure4.png`` and
``summary.json`` into ``--out`` and prints one JSON line per (setting, learner) summary.

    python experiments/automaton_learning.py                  # >= 40 targets per setting
    python experiments/automaton_learning.py --quick          # 4 targets, short SAT timeout
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import statistics

import numpy as np

from tljax.learn import TLNNConfig, fit_mta
from tljax.learn.comparison import (
    ALPHABET,
    LEARNERS,
    SETTINGS,
    evaluate,
    make_instance,
    summarise,
)
from tljax.logic import MTA

FIELDS = (
    "setting", "target_id", "seed", "num_paths", "total_length", "target", "learner",
    "test_accuracy", "train_accuracy", "recovered", "fit_s", "compile_s", "depth", "learned",
    "timed_out",
)


def plot(rows: list[dict], path: str, bin_width: int = 10) -> None:
    """Figure 4 style: accuracy and recovery against binned total skeleton length."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, axes = plt.subplots(2, 2, figsize=(10, 7), sharex=True)
    edges = list(range(0, max(int(r["total_length"]) for r in rows) + bin_width, bin_width))
    for row_axes, setting in zip(axes, SETTINGS, strict=True):
        for axis, metric in zip(row_axes, ("test_accuracy", "recovered"), strict=True):
            for learner in LEARNERS:
                mine = [r for r in rows if r["setting"] == setting and r["learner"] == learner]
                centres, means = [], []
                for low in edges[:-1]:
                    chosen = [float(r[metric]) for r in mine
                              if low <= int(r["total_length"]) < low + bin_width]
                    if chosen:
                        centres.append(low + bin_width / 2)
                        means.append(statistics.fmean(chosen))
                axis.plot(centres, means, marker="o", label=learner)
            axis.set_title(f"{setting}: {'accuracy' if metric == 'test_accuracy' else 'recovery'}")
            axis.set_ylim(0.4 if metric == "test_accuracy" else -0.05, 1.02)
            axis.grid(alpha=0.3)
    for axis in axes[1]:
        axis.set_xlabel(f"total skeleton length (bins of {bin_width})")
    axes[0][0].legend()
    figure.tight_layout()
    figure.savefig(path, dpi=120)
    plt.close(figure)


def warm_up(num_train: int, config: TLNNConfig | None = None, max_depth: int = 5) -> float:
    """Compiles the TLNN for every depth on this trace-set size; returns the compile seconds."""
    rng = np.random.default_rng(0)
    traces = ["".join(rng.choice(list(ALPHABET), rng.integers(1, 11))) for _ in range(num_train)]
    labels = rng.random(num_train) < 0.5  # random labels: no depth fits, so all depths compile
    return fit_mta(
        traces, labels, ALPHABET, method="tlnn", config=config, max_depth=max_depth
    ).compile_s


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="results/automata/", help="results folder")
    parser.add_argument("--targets", type=int, default=40, help="random targets per setting")
    parser.add_argument("--seed", type=int, default=0, help="first target's seed")
    parser.add_argument("--train", type=int, default=1024, help="training traces")
    parser.add_argument("--test", type=int, default=4096, help="test traces")
    parser.add_argument("--sat-timeout", type=float, default=60.0, help="seconds per SAT fit")
    parser.add_argument("--learners", default=",".join(LEARNERS), help="comma-separated")
    parser.add_argument("--quick", action="store_true", help="4 targets, SAT timeout 5 s")
    parser.add_argument(
        "--inner", choices=("exact", "soft"), default="exact",
        help="TLNN inner nodes: exact (default) or soft (equation (1), trainable; slow)",
    )
    parser.add_argument("--max-path-length", type=int, default=5,
                        help="longest target path (5 in the paper)")
    parser.add_argument("--max-depth", type=int, default=5, help="TLNN/ILP max_depth")
    parser.add_argument(
        "--error-cost", default="mdl",
        help="noisy labels: path letters per wrong label, for the TLNN and the ILP alike; "
        "'mdl' = derived from the noise rate (tljax.learn.fit.mdl_error_cost)",
    )
    parser.add_argument(
        "--baselines-from", default=None,
        help="results.csv of an earlier run with the same --seed/--train/--test: rows of the "
        "learners not named in --learners are copied from it (checked against the targets)",
    )
    args = parser.parse_args(argv)
    error_cost = None if args.error_cost == "mdl" else float(args.error_cost)
    if args.quick:
        args.targets, args.sat_timeout = 4, 5.0
    learners = [name for name in args.learners.split(",") if name]
    unknown = sorted(set(learners) - set(LEARNERS))
    if unknown:
        raise ValueError(f"--learners: unknown {unknown}; choose from {LEARNERS}")
    os.makedirs(args.out, exist_ok=True)
    earlier: dict[tuple[int, str, str], dict] = {}
    if args.baselines_from:
        with open(args.baselines_from, newline="") as handle:
            for old in csv.DictReader(handle):
                if old["learner"] not in learners:
                    for name in ("recovered", "timed_out"):
                        old[name] = old[name] == "True"
                    for name in ("test_accuracy", "train_accuracy", "fit_s", "compile_s"):
                        old[name] = float(old[name])
                    earlier[(int(old["seed"]), old["setting"], old["learner"])] = old
    config = TLNNConfig(inner=args.inner)
    compile_s = warm_up(args.train, config, args.max_depth)
    print(json.dumps({"event": "compiled", "tlnn_compile_s": round(compile_s, 3)}), flush=True)
    rows: list[dict] = []
    csv_path = os.path.join(args.out, "results.csv")
    with open(csv_path, "w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=FIELDS)
        writer.writeheader()
        for target_id in range(args.targets):
            seed = args.seed + target_id
            instance = make_instance(seed, num_train=args.train, num_test=args.test, noise=0.02,
                                     max_path_length=args.max_path_length)
            target: MTA = instance["target"]
            for setting in SETTINGS:
                for learner in LEARNERS:
                    if learner not in learners:
                        old = earlier.get((seed, setting, learner))
                        if old is None:
                            continue
                        if old["target"] != str(target):
                            raise ValueError(f"--baselines-from: seed {seed} has another target")
                        writer.writerow(old)
                        rows.append(old)
                        continue
                    metrics = evaluate(instance, setting, learner, args.sat_timeout,
                                       config, args.max_depth, error_cost)
                    row = {
                        "setting": setting, "target_id": target_id, "seed": seed,
                        "num_paths": len(target.paths), "total_length": target.total_length,
                        "target": str(target), "learner": learner, **metrics,
                    }
                    writer.writerow(row)
                    handle.flush()
                    rows.append(row)
                    print(json.dumps({k: row[k] for k in (
                        "setting", "target_id", "total_length", "learner", "test_accuracy",
                        "recovered", "fit_s")}), flush=True)
    summary = summarise(rows)
    for line in summary:
        print(json.dumps(line), flush=True)
    by = {(s["setting"], s["learner"]): s for s in summary}
    checks = {"tlnn_compile_s": compile_s}
    for setting in SETTINGS:
        tlnn, ilp_, sat = (by.get((setting, name)) for name in ("tlnn", "ilp", "sat"))
        if tlnn and ilp_:
            checks[f"{setting}_tlnn_recovery_minus_ilp"] = (
                tlnn["recovery_rate"] - ilp_["recovery_rate"])
        if tlnn and sat:
            checks[f"{setting}_sat_over_tlnn_median_time"] = (
                sat["median_fit_s"] / tlnn["median_fit_s"])
    print(json.dumps(checks), flush=True)
    with open(os.path.join(args.out, "summary.json"), "w") as handle:
        json.dump({"summary": summary, "checks": checks, "args": vars(args)}, handle, indent=1)
    plot(rows, os.path.join(args.out, "figure4.png"))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
