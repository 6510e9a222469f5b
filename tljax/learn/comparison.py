"""Figure 4's comparison: one random target and its traces (paper section 5.1), each learner's
scores on it, and their summary (``experiments/automaton_learning.py`` runs it).

Data: P = {a..f}; a target MTA with 2..16 skeleton paths, each of uniform length 2..
``max_path_length`` and uniform letters (``tljax.logic.sample_task``, canonicalised); training
and test traces of uniform letters and length 1..10, labelled by the target; the noisy setting
swaps exactly the ``noise`` share of the training labels. Learners: the TLNN and the exact ILP
(``fit_mta``), RPNI and SAT (:mod:`tljax.learn.baselines`; a SAT timeout scores 0.5).
"""

from __future__ import annotations

import statistics

import jax
import numpy as np

from tljax.learn.baselines import fit_rpni, fit_sat
from tljax.learn.fit import TLNNConfig, fit_mta
from tljax.logic import (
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
NOISE = 0.02  # the noisy setting's share of swapped training labels


def make_instance(
    seed: int, *, num_train: int, num_test: int, noise: float = NOISE, max_path_length: int = 5
) -> dict:
    """One target and its data, from ``jax.random.key(seed)``.

    Returns:
        ``{"target": MTA, "train": [num_train] str, "test": [num_test] str, "labels": {"clean":
        bool[num_train], "noisy": bool[num_train]}, "test_labels": bool[num_test]}``.
    """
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


def evaluate(
    instance: dict, setting: str, learner: str, sat_timeout_s: float,
    config: TLNNConfig | None = None, max_depth: int = 5,
    error_cost: float | None = None,
) -> dict:
    """Fits one learner on one instance and setting; returns the metric fields of its row.

    ``error_cost`` (path letters per wrong label, ``None`` = derived from the noise rate) is
    passed to ``fit_mta`` for both the TLNN and the ILP. The row has ``test_accuracy``,
    ``train_accuracy`` (against the setting's labels, noisy ones included), ``recovered``
    (language-equivalent to the target), ``fit_s``, ``compile_s``, ``depth``, ``learned``,
    ``timed_out``.
    """
    traces, labels = instance["train"], instance["labels"][setting]
    noise = NOISE if setting == "noisy" else 0.0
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
            dfa, seconds = fit_rpni(traces, labels, ALPHABET)
        else:
            dfa, seconds = fit_sat(traces, labels, ALPHABET, sat_timeout_s)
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
    """Per (setting, learner) with rows: the target count, mean test accuracy, recovery rate,
    median fit seconds and timeouts."""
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
