"""The pre-training run's ``log.csv``: its columns, and trimming it back to a checkpoint."""

from __future__ import annotations

import csv

CSV_FIELDS = (
    "iteration", "env_steps", "updates", "wall_s", "level", "loss", "train_success",
    "eval_success", "eval_level", "epsilon", "q_mean", "env_steps_per_s", "updates_per_s",
    "ema_eval_success",
)  # fmt: skip


def trim_log(log_path: str, iteration: int, fields: tuple[str, ...] = CSV_FIELDS) -> float:
    """Drops the log rows after ``iteration`` (chunks that ran after the newest checkpoint was
    written, e.g. before a crash) and returns the training wall-clock of the last row kept
    (``fields``: the log's columns)."""
    with open(log_path, newline="") as f:
        rows = [r for r in csv.DictReader(f) if int(r["iteration"]) <= iteration]
    with open(log_path, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=fields)
        writer.writeheader()
        writer.writerows(rows)
    return float(rows[-1]["wall_s"]) if rows else 0.0
