"""Slow shield checks on the real envs (``pytest -m slow``): Letter learns level 1, Maze runs."""

import os

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tljax.agents.config import default_config
from tljax.agents.pretrain import make_train


@pytest.mark.slow
def test_letter_default_config_learns_level_one():
    config = default_config("Letter-7x7").replace(eval_every=250)
    trainer = make_train(config)
    state = jax.jit(trainer.init)(jax.random.key(0))
    chunk = jax.jit(trainer.make_chunk(500), donate_argnums=0)
    evals = []
    for _ in range(8):  # 4000 iterations, 128k env steps: ~1-2 minutes here
        state, m = chunk(state, jnp.int32(500))
        m = jax.tree.map(np.asarray, m)
        evals += m.eval_success[m.eval_success >= 0].tolist()
    chex.assert_tree_all_finite(state.params)
    # The first evaluation (after 250 iterations) is near-random; level 1 is passed (> 0.8)
    # within 4000 iterations in every run we made, which promotes the curriculum.
    assert max(evals) > 0.8 and int(state.level) >= 2, (evals, int(state.level))


@pytest.mark.slow
def test_maze_smoke():
    config = default_config("Maze-11x11").replace(num_envs=16, eval_every=100, eval_episodes=32)
    trainer = make_train(config)
    state = jax.jit(trainer.init)(jax.random.key(1))
    state, m = jax.jit(trainer.make_chunk(200))(state, jnp.int32(200))
    chex.assert_tree_all_finite(state.params)
    assert int(state.updates) > 0
    assert int(np.asarray(m.finished).sum()) > 0


@pytest.mark.slow
def test_runner_resume_matches_uninterrupted(tmp_path):
    """The host loop (CSV, orbax after each chunk): 150 + resume to 300 == 300 straight."""
    import csv

    from shield_tiny import TINY

    from tljax.agents import checkpoint
    from tljax.agents.runner import pretrain

    config = TINY.replace(total_iterations=300, chunk_iterations=100)
    straight = pretrain(config, str(tmp_path / "a"), progress=False, final_episodes=32)
    pretrain(config.replace(total_iterations=150), str(tmp_path / "b"), progress=False,
             final_episodes=32)  # fmt: skip
    log_b = tmp_path / "b" / "log.csv"
    with open(log_b) as f:
        first_call = list(csv.DictReader(f))
    with open(log_b, "a", newline="") as f:  # a chunk logged but not checkpointed (a crash)
        writer = csv.DictWriter(f, fieldnames=list(first_call[-1]))
        writer.writerow({**first_call[-1], "iteration": 250, "wall_s": 1e6})
    resumed = pretrain(config, str(tmp_path / "b"), resume=True, progress=False,
                       final_episodes=32)  # fmt: skip
    assert straight["iterations"] == resumed["iterations"] == 300
    pa, _ = checkpoint.restore_params(str(tmp_path / "a" / "checkpoints"))
    pb, _ = checkpoint.restore_params(str(tmp_path / "b" / "checkpoints"))
    chex.assert_trees_all_equal(pa, pb)
    assert straight["success_per_level"] == resumed["success_per_level"]
    with open(tmp_path / "b" / "log.csv") as f:
        rows = list(csv.DictReader(f))
    assert [int(r["iteration"]) for r in rows] == [100, 150, 250, 300]
    walls = [float(r["wall_s"]) for r in rows]
    assert walls == sorted(walls) and walls[-1] < 1e6  # summed over calls, the stray row gone
    assert resumed["train_wall_s"] >= float(first_call[-1]["wall_s"])
    with pytest.raises(ValueError, match="batch_size"):
        pretrain(config.replace(batch_size=16), str(tmp_path / "b"), resume=True, progress=False)
    before = sorted(os.listdir(tmp_path / "b" / "checkpoints"))
    with pytest.raises(ValueError, match="already holds a run's checkpoints"):
        pretrain(config, str(tmp_path / "b"), progress=False)  # a fresh run: refused
    assert sorted(os.listdir(tmp_path / "b" / "checkpoints")) == before
