"""The early stop of pre-training (``target_success``): what it judges, and that it ends a run
when its target is reached and not before, resumed or not."""

from __future__ import annotations

import pytest


def test_target_scores_are_the_top_level_mixed_phase_evaluations():
    from shield_tiny import TINY

    from tljax.agents.runner import target_reached, target_scores

    config = TINY.replace(top_level=2, target_success=0.5, target_window=2)
    rows = [
        {"level": 2, "eval_level": 2, "eval_success": 0.9, "ema_eval_success": -1},  # not mixed
        {"level": 3, "eval_level": 2, "eval_success": -1.0, "ema_eval_success": -1},  # no eval
        {"level": 3, "eval_level": 2, "eval_success": 0.4, "ema_eval_success": -1},
        {"level": 3, "eval_level": 2, "eval_success": "0.7", "ema_eval_success": -1},  # csv text
    ]
    assert target_scores(rows, config) == [0.4, 0.7]
    assert target_reached([0.4, 0.7], config)  # mean 0.55
    assert not target_reached([0.7], config)  # fewer than target_window
    assert not target_reached([0.4, 0.5], config)
    assert not target_reached([0.9, 0.9], config.replace(target_success=None))


def test_with_a_weight_average_the_early_stop_judges_the_average_it_exports():
    from shield_tiny import TINY

    from tljax.agents.runner import target_scores

    rows = [
        {"level": 3, "eval_level": 2, "eval_success": 0.4, "ema_eval_success": 0.6},
        {"level": 3, "eval_level": 2, "eval_success": 0.5, "ema_eval_success": "0.8"},
        {"level": 2, "eval_level": 2, "eval_success": 0.9, "ema_eval_success": 0.9},  # not mixed
    ]
    plain = TINY.replace(top_level=2, target_success=0.5)
    assert target_scores(rows, plain) == [0.4, 0.5]
    for promote_on in ("online", "ema"):  # whichever params promote the curriculum
        config = plain.replace(ema_tau=1e-3, promote_on=promote_on)
        assert target_scores(rows, config) == [0.6, 0.8]


@pytest.mark.slow
def test_the_early_stop_ends_a_run_when_the_target_is_reached_and_not_before(tmp_path):
    import csv

    from shield_tiny import TINY

    from tljax.agents.runner import pretrain, target_scores

    config = TINY.replace(top_level=1, promote_threshold=0.2, target_window=2)
    full = pretrain(config, str(tmp_path / "full"), progress=False, final_episodes=8)
    with open(tmp_path / "full" / "log.csv") as f:
        rows = list(csv.DictReader(f))
    assert not full["stopped_early"] and full["iterations"] == config.total_iterations
    means = [
        (sum(target_scores(rows[: i + 1], config)[-2:]) / 2, int(row["iteration"]))
        for i, row in enumerate(rows) if len(target_scores(rows[: i + 1], config)) >= 2
    ]  # fmt: skip
    assert len(means) >= 3, rows  # the mixed phase is reached with evaluations to spare
    target, expected = max(means[:-1])  # the first time the best mean before the end appears
    expected = min(it for mean, it in means if mean >= target)
    early = pretrain(config.replace(target_success=target), str(tmp_path / "early"),
                     progress=False, final_episodes=8)  # fmt: skip
    assert early["stopped_early"] and early["iterations"] == expected < config.total_iterations
    reached = next(mean for mean, it in means if it == expected)
    assert reached >= target and early["target_mean"] == pytest.approx(reached, abs=1e-4)
    with open(tmp_path / "early" / "log.csv") as f:
        early_rows = list(csv.DictReader(f))
    strip = lambda r: {k: v for k, v in r.items() if not k.endswith(("wall_s", "_per_s"))}
    assert [strip(r) for r in early_rows] == [strip(r) for r in rows[: len(early_rows)]]
    # Resumed, a run that has reached its target trains no further.
    again = pretrain(config.replace(target_success=target), str(tmp_path / "early"),
                     resume=True, progress=False, final_episodes=8)  # fmt: skip
    assert again["iterations"] == expected and again["stopped_early"]
    assert again["compile_s"] == 0.0  # nothing left to train: the chunk is not compiled
