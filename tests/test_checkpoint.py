"""Checkpoints a crash damaged: ``restore_newest`` sets them aside and falls back, naming why."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys

import jax
import numpy as np
import pytest

from tljax.agents import checkpoint


def saved(tmp_path, steps=(1, 2)) -> str:
    directory = str(tmp_path / "ckpt")
    for step in steps:
        tree = {"x": np.arange(3, dtype=np.int32) + step}
        checkpoint.save_tree(directory, tree, {"step": step}, step)
    return directory


def restore(directory: str):
    template = {"x": np.zeros(3, np.int32)}
    return lambda step: (checkpoint.read_meta(directory, step),
                         checkpoint.restore_state(directory, template, step))  # fmt: skip


def test_an_intact_newest_checkpoint_is_restored_and_nothing_is_set_aside(tmp_path):
    directory = saved(tmp_path)
    (meta, state), step, skipped = checkpoint.restore_newest(directory, restore(directory))
    assert step == 2 and skipped == [] and meta["step"] == 2
    np.testing.assert_array_equal(state["x"], np.arange(3) + 2)
    assert sorted(os.listdir(directory)) == ["1", "2"]


@pytest.mark.parametrize("damage", ["garbage-meta", "truncated-meta", "missing-state"])
def test_a_damaged_newest_checkpoint_is_set_aside_and_the_one_before_restored(tmp_path, damage):
    directory = saved(tmp_path)
    meta_file = os.path.join(directory, "2", "meta", "metadata")
    if damage == "garbage-meta":
        with open(meta_file, "w") as f:
            f.write("{not json")
    elif damage == "truncated-meta":
        with open(meta_file, "r+") as f:
            f.truncate(5)
    else:
        shutil.rmtree(os.path.join(directory, "2", "state"))
    (meta, state), step, skipped = checkpoint.restore_newest(directory, restore(directory))
    assert step == 1 and meta["step"] == 1
    np.testing.assert_array_equal(state["x"], np.arange(3) + 1)
    [(bad, reason)] = skipped
    assert bad == 2 and "step 2 is unreadable or incomplete" in reason
    assert os.path.join(directory, "2") in reason  # the files it read
    assert sorted(os.listdir(directory)) == ["1", f"{checkpoint.DAMAGED_PREFIX}2"]  # kept
    assert checkpoint.latest_step(directory) == 1
    # The run goes on: the same step can be written again.
    checkpoint.save_tree(directory, {"x": np.arange(3, dtype=np.int32)}, {"step": 2}, 2)
    assert checkpoint.latest_step(directory) == 2


def test_no_readable_checkpoint_is_a_value_error_naming_each_step(tmp_path):
    directory = saved(tmp_path)
    for step in ("1", "2"):
        with open(os.path.join(directory, step, "meta", "metadata"), "w") as f:
            f.write("[")
    with pytest.raises(ValueError, match="no readable checkpoint.*step 2.*step 1"):
        checkpoint.restore_newest(directory, restore(directory))


def test_an_error_that_is_not_damage_is_raised_not_skipped(tmp_path):
    directory = saved(tmp_path)

    def refuse(step):
        raise ValueError(f"--resume: checkpoint config differs (step {step})")

    with pytest.raises(ValueError, match="config differs"):
        checkpoint.restore_newest(directory, refuse)
    assert sorted(os.listdir(directory)) == ["1", "2"]


@pytest.mark.slow
def test_pretrain_resume_skips_a_damaged_newest_checkpoint_and_ends_where_it_would(
    tmp_path, capsys
):
    from lowered import lowered
    from shield_tiny import CHUNK, TINY

    from tljax.agents.runner import pretrain

    config = TINY.replace(total_iterations=2 * CHUNK)
    out = tmp_path / "run"
    pretrain(config, str(out), progress=False, final_episodes=8)
    ckpt = out / "checkpoints"
    intact, _ = checkpoint.restore_params(str(ckpt))
    with open(ckpt / str(2 * CHUNK) / "meta" / "metadata", "w") as f:
        f.write("{")  # a crash while the last save was written
    with lowered() as names:  # the same config in this process: its chunk is not lowered again
        results = pretrain(config, str(out), resume=True, progress=False, final_episodes=8)
    assert "jit(chunk)" not in names
    assert f"--resume skipped step {2 * CHUNK}" in capsys.readouterr().err
    assert results["iterations"] == 2 * CHUNK
    again, _ = checkpoint.restore_params(str(ckpt))
    for a, b in zip(jax.tree.leaves(intact), jax.tree.leaves(again), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


@pytest.mark.slow
def test_pretrain_saves_every_checkpoint_every_chunks_and_resumes_from_the_last_save(tmp_path):
    """A run that died after chunks it had not saved goes on from the save before them, trims
    the log to it, and ends where the unbroken run ended."""
    import csv

    from shield_tiny import CHUNK, TINY

    from tljax.agents.runner import pretrain

    config = TINY.replace(total_iterations=5 * CHUNK, checkpoint_every=3)
    out = tmp_path / "run"
    whole = pretrain(config, str(out), progress=False, final_episodes=8)
    ckpt = out / "checkpoints"
    # Saved after chunk 3 and after the last, chunk 5 (orbax keeps the newest two).
    assert sorted(int(name) for name in os.listdir(ckpt) if name.isdigit()) == [
        3 * CHUNK, 5 * CHUNK
    ]  # fmt: skip
    unbroken, _ = checkpoint.restore_params(str(ckpt))
    shutil.rmtree(ckpt / str(5 * CHUNK))  # as if killed after chunks 4 and 5, before a save
    again = pretrain(config, str(out), resume=True, progress=False, final_episodes=8)
    assert again["iterations"] == 5 * CHUNK
    assert again["success_per_level"] == whole["success_per_level"]
    resumed, _ = checkpoint.restore_params(str(ckpt))
    for a, b in zip(jax.tree.leaves(unbroken), jax.tree.leaves(resumed), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    with open(out / "log.csv", newline="") as f:
        assert [int(row["iteration"]) for row in csv.DictReader(f)] == [
            CHUNK * i for i in range(1, 6)
        ]  # fmt: skip


@pytest.mark.slow
def test_pretrain_survives_sigkills_mid_chunk_and_mid_save(tmp_path):
    """The user's script: 5 SIGKILLs of ``python -m tljax pretrain`` (about 3 min)."""
    script = os.path.join(os.path.dirname(__file__), "..", "experiments", "crash_resume.py")
    done = subprocess.run([sys.executable, script, "--kills", "5", "--work", str(tmp_path / "w")],
                          capture_output=True, text=True, timeout=1200)  # fmt: skip
    assert done.returncode == 0, done.stderr
    result = json.loads(done.stdout.strip().splitlines()[-1])
    assert result["kills"] == 5 and result["final_params_equal"] is True
    assert result["iterations"] == 400

