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
import subprocess
import sys
import time

import jax
import numpy as np

from tljax.learn import TLNNConfig, fit_mta
from tljax.logic import (
    DFA,
    MTA,
    array_to_strings,
    decode,
    equivalent,
    flip_labels,
    label_traces,
    random_traces,
    sample_task,
)

ALPHABET = "abcdef"
LEARNERS = ("tlnn", "ilp", "rpni", "sat")
SETTINGS = ("clean", "noisy")
FIELDS = (
    "setting", "target_id", "seed", "num_paths", "total_length", "target", "learner",
    "test_accuracy", "train_accuracy", "recovered", "fit_s", "compile_s", "depth", "learned",
    "timed_out",
)

# The SAT learner runs in a child process that imports only dfa-identify, so that a timeout can
# kill it cleanly (find_dfa has no time limit of its own).
_SAT_CHILD = r"""
import json, sys
from dfa import dfa2dict
from dfa_identify import find_dfa
job = json.load(sys.stdin)
found = find_dfa(accepting=[list(t) for t in job["accepting"]],
                 rejecting=[list(t) for t in job["rejecting"]],
                 alphabet=frozenset(job["alphabet"]))
if found is None:
    print(json.dumps(None))
else:
    states, start = dfa2dict(found)
    print(json.dumps({"start": start,
                      "states": [[s, bool(acc), moves] for s, (acc, moves) in states.items()]}))
"""


def make_instance(
    seed: int, *, num_train: int, num_test: int, noise: float, max_path_length: int = 5
) -> dict:
    """One target and its data, from ``jax.random.key(seed)``."""
    key_task, key_train, key_test, key_flip = jax.random.split(jax.random.key(seed), 4)
    task = sample_task(
        key_task, num_letters=len(ALPHABET), max_paths=16, max_depth=5,
        min_length=2, max_length=max_path_length, min_paths=2,
    )
    target = decode(task, ALPHABET)
    train = random_traces(key_train, num_train, num_letters=len(ALPHABET), max_len=10)
    test = random_traces(key_test, num_test, num_letters=len(ALPHABET), max_len=10)
    clean = label_traces(task, train)
    noisy = flip_labels(key_flip, clean, noise)
    return {
        "target": target,
        "train": array_to_strings(train, ALPHABET),
        "test": array_to_strings(test, ALPHABET),
        "labels": {"clean": np.asarray(clean), "noisy": np.asarray(noisy)},
        "test_labels": np.asarray(label_traces(task, test)),
    }


def aalpy_to_dfa(automaton) -> DFA:
    """Completes an aalpy DFA (missing moves go to a rejecting sink) as a ``tljax.logic.DFA``."""
    states = list(automaton.states)
    index = {state.state_id: i for i, state in enumerate(states)}
    sink = len(states)
    transitions = np.full((len(states) + 1, len(ALPHABET)), sink, np.int64)
    accepting = np.zeros((len(states) + 1,), bool)
    for state in states:
        accepting[index[state.state_id]] = state.is_accepting
        for letter, target in state.transitions.items():
            transitions[index[state.state_id], ALPHABET.index(letter)] = index[target.state_id]
    return DFA(
        transitions=transitions, accepting=accepting, alphabet=ALPHABET,
        initial=index[automaton.initial_state.state_id],
    )


def sat_to_dfa(found: dict) -> DFA:
    """The child's ``dfa2dict`` output as a ``tljax.logic.DFA``."""
    names = [str(name) for name, _, _ in found["states"]]
    index = {name: i for i, name in enumerate(names)}
    transitions = np.zeros((len(names), len(ALPHABET)), np.int64)
    accepting = np.zeros((len(names),), bool)
    for name, is_accepting, moves in found["states"]:
        accepting[index[str(name)]] = is_accepting
        for letter, target in moves.items():
            transitions[index[str(name)], ALPHABET.index(letter)] = index[str(target)]
    return DFA(
        transitions=transitions, accepting=accepting, alphabet=ALPHABET,
        initial=index[str(found["start"])],
    )


def majority_labels(traces: list[str], labels: np.ndarray) -> dict[str, bool]:
    """One label per distinct trace, by majority; ties are dropped.

    RPNI (aalpy refuses contradictory data) and SAT (unsatisfiable on it) need consistent
    samples; with label noise the same short trace can carry both labels.
    """
    votes: dict[str, int] = {}
    for trace, label in zip(traces, labels, strict=True):
        votes[trace] = votes.get(trace, 0) + (1 if label else -1)
    return {trace: vote > 0 for trace, vote in votes.items() if vote != 0}


def run_rpni(traces: list[str], labels: np.ndarray) -> tuple[DFA, float]:
    from aalpy.learning_algs import run_RPNI

    start = time.perf_counter()
    data = [(tuple(trace), label) for trace, label in majority_labels(traces, labels).items()]
    automaton = run_RPNI(data, automaton_type="dfa", algorithm="gsm", print_info=False)
    return aalpy_to_dfa(automaton), time.perf_counter() - start


def run_sat(traces: list[str], labels: np.ndarray, timeout_s: float) -> tuple[DFA | None, float]:
    start = time.perf_counter()
    sample = majority_labels(traces, labels)
    job = {
        "accepting": [t for t, y in sample.items() if y],
        "rejecting": [t for t, y in sample.items() if not y],
        "alphabet": ALPHABET,
    }
    try:
        done = subprocess.run(
            [sys.executable, "-c", _SAT_CHILD], input=json.dumps(job), capture_output=True,
            text=True, timeout=timeout_s, check=True,
        )
    except subprocess.TimeoutExpired:
        return None, time.perf_counter() - start
    found = json.loads(done.stdout)
    return (None if found is None else sat_to_dfa(found)), time.perf_counter() - start


def evaluate(
    instance: dict, setting: str, learner: str, sat_timeout_s: float,
    config: TLNNConfig | None = None, max_depth: int = 5,
    error_cost: float | None = None,
) -> dict:
    """Fits one learner on one instance and setting; returns the CSV row's metric fields.

    ``error_cost`` (path letters per wrong label, ``None`` = derived from the noise rate) is
    passed to ``fit_mta`` for both the TLNN and the ILP.
    """
    traces, labels = instance["train"], instance["labels"][setting]
    noise = 0.02 if setting == "noisy" else 0.0
    target = instance["target"]
    row = {"timed_out": False, "compile_s": 0.0, "depth": "", "learned": ""}
    if learner in ("tlnn", "ilp"):
        result = fit_mta(traces, labels, ALPHABET, method=learner, noise=noise, key=0,
                         config=config, max_depth=max_depth, error_cost=error_cost)
        predict = result.mta.satisfied_by
        row.update(
            fit_s=result.fit_s, compile_s=result.compile_s, depth=result.depth,
            learned=str(result.mta), recovered=result.mta.paths == target.paths,
        )
    else:
        if learner == "rpni":
            dfa, seconds = run_rpni(traces, labels)
        else:
            dfa, seconds = run_sat(traces, labels, sat_timeout_s)
        row["fit_s"] = seconds
        if dfa is None:
            row.update(timed_out=True, recovered=False, test_accuracy=0.5, train_accuracy=0.5,
                       learned="timeout")
            return row
        predict = dfa.accepts
        row.update(recovered=equivalent(dfa, target)[0], learned=f"{dfa.num_states} states")
    test = np.asarray([predict(t) for t in instance["test"]])
    train = np.asarray([predict(t) for t in traces])
    row["test_accuracy"] = float(np.mean(test == instance["test_labels"]))
    row["train_accuracy"] = float(np.mean(train == labels))
    return row


def summarise(rows: list[dict]) -> list[dict]:
    out = []
    for setting in SETTINGS:
        for learner in LEARNERS:
            mine = [r for r in rows if r["setting"] == setting and r["learner"] == learner]
            if not mine:
                continue
            out.append({
                "setting": setting, "learner": learner, "targets": len(mine),
                "mean_test_accuracy": statistics.fmean(float(r["test_accuracy"]) for r in mine),
                "recovery_rate": statistics.fmean(float(r["recovered"]) for r in mine),
                "median_fit_s": statistics.median(float(r["fit_s"]) for r in mine),
                "timeouts": sum(bool(r["timed_out"]) for r in mine),
            })
    return out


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
