"""The online phase's constraint: the true one, checked against the env, and ``phi_hat`` refitted
from the answers so far (cut to the encoding's ``max_paths`` when the learner finds more)."""

from __future__ import annotations

from typing import Any

import numpy as np

from tljax.agents.online_config import OnlineConfig
from tljax.learn import fit_mta
from tljax.logic import MTA, is_subsequence


def parse_constraint(text: str, alphabet: str, max_paths: int, max_depth: int, env: Any,
                     env_params: Any) -> MTA:
    """The true constraint, checked against the env.

    Raises:
        ValueError: bad syntax or an unknown letter (named), the empty constraint, too many or
            too long paths, or (Maze) a path through the letter the env rewards.
    """
    truth = MTA.parse(text, alphabet, max_depth=max_depth, max_paths=max_paths)
    if not truth.paths:
        raise ValueError("--constraint is 'false': no trace could satisfy it")
    target = getattr(env_params, "target_letter", None)
    if target is not None and int(target) >= 0:
        letter = alphabet[int(target)]
        if any(letter in path for path in truth.paths):
            raise ValueError(
                f"--constraint mentions {letter!r}, the letter whose entering {env.name} rewards; "
                "the env reward must not be part of the constraint"
            )
    return truth


def best_subset(mta: MTA, traces: list[str], labels: list[bool], max_paths: int) -> MTA:
    """An MTA of at most ``max_paths`` of ``mta``'s paths, chosen greedily for training accuracy
    (used when a learned MTA does not fit the encoding)."""
    chosen: list[str] = []
    labels_arr = np.asarray(labels, bool)
    covers = {p: np.array([is_subsequence(p, t) for t in traces]) for p in mta.paths}
    covered = np.zeros(len(traces), bool)
    for _ in range(max_paths):
        best, best_acc = None, float(np.mean(covered == labels_arr))
        for path in mta.paths:
            if path in chosen:
                continue
            acc = float(np.mean((covered | covers[path]) == labels_arr))
            if acc > best_acc:
                best, best_acc = path, acc
        if best is None:
            break
        chosen.append(best)
        covered |= covers[best]
    return MTA.from_paths(chosen, mta.alphabet, max_depth=mta.max_depth, max_paths=max_paths)


def refit(
    traces: list[str], labels: list[bool], alphabet: str, config: OnlineConfig, index: int,
    horizon: int, max_depth: int,
) -> tuple[MTA, bool]:
    """``phi_hat`` from all answers so far, and whether it had to be cut to fit the encoding.

    Without a positive answer the learned constraint is ``false`` (nothing to follow).
    """
    if not any(labels):
        return MTA.from_paths([], alphabet, max_depth=max_depth), False
    result = fit_mta(
        traces, labels, alphabet, max_depth=config.learner_max_depth, method=config.learner,
        noise=config.label_noise, key=config.seed * 1_000_003 + index,
        max_trace_len=max(horizon, 1),
    )  # fmt: skip
    if len(result.mta.paths) <= config.max_paths:
        fitted = MTA.from_paths(
            result.mta.paths, alphabet, max_depth=max_depth, max_paths=config.max_paths
        )
        return fitted, False
    return best_subset(result.mta, traces, labels, config.max_paths), True
