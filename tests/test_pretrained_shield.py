"""The committed pre-trained Letter and Maze shields load and still solve unseen tasks on fresh
layouts; damaged or missing checkpoints give a clear ValueError."""

import pathlib

import pytest

from tljax.agents import checkpoint
from tljax.agents.cli import evaluate_checkpoint
from tljax.agents.config import PretrainConfig
from tljax.agents.pretrain import make_train

PRETRAINED = pathlib.Path(__file__).resolve().parents[1] / "pretrained" / "letter-shield"
MAZE = PRETRAINED.parent / "maze-shield"


def saved_iteration(shield: pathlib.Path) -> int:
    """The iteration the committed shield's checkpoint records (so a replaced shield needs no
    test edit)."""
    return int(checkpoint.read_meta(checkpoint.checkpoints_in(str(shield)))["iteration"])


LEVEL3 = dict(env=None, level=3, episodes=128, seed=11)


@pytest.fixture(scope="module")
def letter_level3() -> dict:
    """The committed Letter shield's greedy evaluation at level 3 (128 episodes)."""
    return evaluate_checkpoint(str(PRETRAINED), **LEVEL3)


def test_committed_letter_shield_solves_unseen_level3_tasks(letter_level3):
    # 128 episodes: the shield measured 0.992 at level 3 over 500 episodes (results.json), so a
    # rate under 0.85 means the network code no longer matches the committed parameters.
    result = letter_level3
    assert result["env"] == "Letter-7x7" and result["iteration"] == saved_iteration(PRETRAINED)
    assert result["success_rate"] >= 0.85


def test_committed_maze_shield_solves_unseen_level1_tasks():
    # A moving average of the weights saved without a train state (python -m tljax final-eval
    # --params ema --save). 64 episodes: it measured 0.974 at level 1 over 2000 (results.json),
    # so under 0.85 means the network code no longer matches the committed parameters.
    result = evaluate_checkpoint(str(MAZE), env=None, level=1, episodes=64, seed=11)
    assert result["env"] == "Maze-11x11" and result["iteration"] == saved_iteration(MAZE)
    assert result["mask_blocked_actions"] and result["success_rate"] >= 0.85
    with pytest.raises(ValueError, match="config field 'env' = 'Letter-7x7'"):
        evaluate_checkpoint([str(MAZE), str(PRETRAINED)], env=None, level=1, episodes=8, seed=0)
    with pytest.raises(ValueError, match="ensemble must be at least 1, got 0"):
        make_train(PretrainConfig(), ensemble=0)


@pytest.mark.slow
def test_two_copies_of_a_shield_score_as_one():
    """Scored together, shields act on their mean Q: two copies act as one."""
    once = evaluate_checkpoint(str(MAZE), env=None, level=1, episodes=64, seed=11)
    twice = evaluate_checkpoint([str(MAZE)] * 2, env=None, level=1, episodes=64, seed=11)
    assert twice["checkpoint"] == [str(MAZE)] * 2
    assert twice["iteration"] == [saved_iteration(MAZE)] * 2
    assert twice["success_rate"] == once["success_rate"]


def test_epsilon_greedy_evaluation(letter_level3):
    """epsilon 1 is the uniform random policy: far below the trained shield at level 3; a tiny
    epsilon gives the greedy rate within a few episodes' difference."""
    kwargs, greedy = LEVEL3, letter_level3["success_rate"]
    random = evaluate_checkpoint(str(PRETRAINED), epsilon=1.0, **kwargs)
    assert random["epsilon"] == 1.0 and random["success_rate"] < greedy - 0.3
    near = evaluate_checkpoint(str(PRETRAINED), epsilon=0.01, **kwargs)["success_rate"]
    assert abs(near - greedy) <= 0.05
    for bad in (-0.1, 1.5):
        with pytest.raises(ValueError, match="epsilon must be in"):
            evaluate_checkpoint(str(PRETRAINED), epsilon=bad, **kwargs)


def test_missing_and_damaged_checkpoints_raise_value_error(tmp_path):
    with pytest.raises(ValueError, match="holds no checkpoint"):
        checkpoint.restore_params(str(tmp_path / "nothing-here"))
    damaged = tmp_path / "damaged" / "checkpoints" / "5"
    damaged.mkdir(parents=True)
    (damaged / "params").write_text("not a checkpoint")
    with pytest.raises(ValueError, match="step 5 is unreadable or incomplete"):
        checkpoint.restore_params(str(tmp_path / "damaged" / "checkpoints"))
    with pytest.raises(ValueError, match="level must be in 1..5"):
        evaluate_checkpoint(str(PRETRAINED), env=None, level=7, episodes=8, seed=0)


def test_a_shield_in_an_env_it_was_not_trained_for_is_a_clear_error(capsys):
    from tljax.__main__ import main

    args = ["evaluate-shield", "--checkpoint", str(MAZE), "--env", "Letter-7x7", "--episodes", "4"]
    assert main(args) == 2
    err = capsys.readouterr().err
    assert "trained on Maze-11x11" in err and "cannot act in Letter-7x7" in err
    with pytest.raises(ValueError, match="config field 'env' must be one of"):
        evaluate_checkpoint(str(MAZE), env="Maze-12x12", level=1, episodes=4, seed=0)
