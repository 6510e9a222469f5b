"""A shield saved without a train state, and the parameter average of ``average-shields``."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest

from tljax.agents import checkpoint
from tljax.agents.shield_tools import average_params


def _tree(scale: float) -> dict:
    return {"dense": {"kernel": scale * jnp.arange(6.0).reshape(2, 3), "bias": jnp.full(3, scale)}}


def test_average_is_the_leafwise_mean():
    mean = average_params([_tree(1.0), _tree(2.0), _tree(6.0)])
    np.testing.assert_allclose(mean["dense"]["kernel"], 3.0 * np.arange(6.0).reshape(2, 3))
    np.testing.assert_allclose(mean["dense"]["bias"], np.full(3, 3.0))


def test_average_refuses_other_shapes_or_structures():
    other_shape = {"dense": {"kernel": jnp.zeros((3, 2)), "bias": jnp.zeros(3)}}
    with pytest.raises(ValueError, match="structure or shape"):
        average_params([_tree(1.0), other_shape])
    with pytest.raises(ValueError, match="structure or shape"):
        average_params([_tree(1.0), {"dense": {"kernel": jnp.zeros((2, 3))}}])


def test_saved_params_restore_without_a_state(tmp_path):
    meta = {"config": {"env": "Maze-11x11"}, "level": 6, "weight_average_of": ["a", "b"]}
    checkpoint.save_params(str(tmp_path), _tree(2.0), meta, 1234)
    params, restored_meta = checkpoint.restore_params(str(tmp_path))
    np.testing.assert_array_equal(params["dense"]["kernel"], _tree(2.0)["dense"]["kernel"])
    np.testing.assert_array_equal(params["dense"]["bias"], _tree(2.0)["dense"]["bias"])
    assert restored_meta == {**meta, "iteration": 1234}
    assert checkpoint.latest_step(str(tmp_path)) == 1234
    with pytest.raises(ValueError, match="already holds a checkpoint"):
        checkpoint.save_params(str(tmp_path), _tree(3.0), meta, 1235)
    assert checkpoint.latest_step(str(tmp_path)) == 1234
    with pytest.raises(ValueError, match="unreadable or incomplete.*state"):
        checkpoint.restore_state(str(tmp_path), {"w": jnp.zeros(3)})


def test_shield_tools_refuse_what_they_cannot_score(capsys):
    """`average-shields` compares saved configs completed with the defaults (the Letter shield's
    predates `mask_blocked_actions`) and refuses shields of different envs; `final-eval` needs a
    train state, which a committed shield does not have."""
    from tljax.__main__ import main

    assert main(["average-shields", "pretrained/letter-shield", "pretrained/maze-shield"]) == 2
    assert "config field 'env' = 'Maze-11x11' unlike the first run's" in capsys.readouterr().err
    assert main(["final-eval", "pretrained/letter-shield"]) == 2
    assert "without a train state" in capsys.readouterr().err
