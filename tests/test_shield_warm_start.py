"""Runs started from saved work other than their own full checkpoint, on the tiny toy grid
(``shield_tiny.TINY``; the ``trained`` run is a fixture of conftest.py): a train state exported
without its replay buffer (``export_state``, then ``init_from``, which refills the replay), and a
warm start from a shield's params alone (``init_params``). Apart from test_shield_branch.py, so
that their compiles run beside its under ``pytest -n 2 --dist loadfile``."""

import csv

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from shield_tiny import CHUNK, TINY

from tljax.agents import checkpoint
from tljax.agents.pretrain import make_train
from tljax.logic import path_lengths


def _bytes(directory) -> int:
    return sum(f.stat().st_size for f in directory.rglob("*") if f.is_file())


@pytest.mark.slow
def test_a_state_exported_without_its_replay_carries_a_run_on(trained, tmp_path):
    """``export_state`` writes a run's newest state but for its replay; ``init_from`` on it
    restores the rest, refills an empty replay for ``buffer_capacity / num_envs`` iterations
    without an update, then trains; the branch resumes exactly, mid-refill too. The export
    cannot be resumed itself, and its replay's capacity may change."""
    from tljax.agents.provenance import branch_state as _branch
    from tljax.agents.runner import CSV_FIELDS, export_state, pretrain

    states, _ = trained
    at = states[2]  # iteration 100, learning
    source = tmp_path / "source"
    checkpoint.save(str(source / "checkpoints"), at,
                    {"config": TINY.to_dict(), "level": int(at.level)})  # fmt: skip
    with open(source / "log.csv", "w", newline="") as f:  # a row past the checkpoint: dropped
        writer = csv.DictWriter(f, fieldnames=CSV_FIELDS)
        writer.writeheader()
        for i in (50, 100, 150):
            writer.writerow({**dict.fromkeys(CSV_FIELDS, 0), "iteration": i, "wall_s": i / 10})
    export = tmp_path / "export"
    written = export_state(str(source), str(export))
    assert written == {"dir": str(export), "iteration": 100, "bytes": _bytes(export)}
    import orbax.checkpoint as ocp

    raw = checkpoint._restore(str(export / "checkpoints"), 100,
                              ocp.args.Composite(state=ocp.args.StandardRestore()))  # fmt: skip
    assert "replay" not in raw["state"] and "params" in raw["state"]  # the saved tree itself
    template = jax.eval_shape(make_train(TINY).init, jax.random.key(0))
    with pytest.raises(ValueError, match="without its replay buffer, so it cannot be resumed"):
        checkpoint.restore_state(str(export / "checkpoints"), template)
    saved = checkpoint.restore_state(str(export / "checkpoints"), template, without_replay=True)
    assert saved.replay is None
    chex.assert_trees_all_equal(saved, at.replace(replay=None))
    with pytest.raises(ValueError, match="already holds a checkpoint"):
        export_state(str(source), str(export))
    with pytest.raises(ValueError, match="already saved without its replay"):
        export_state(str(export), str(tmp_path / "again"))
    with pytest.raises(ValueError, match="holds no checkpoint"):
        export_state(str(tmp_path / "missing"), str(tmp_path / "again"))
    with pytest.raises(ValueError, match="without its replay buffer"):
        pretrain(TINY, str(export), resume=True, progress=False)

    refill_until = 100 + TINY.buffer_capacity // TINY.num_envs  # 356
    wider = TINY.replace(buffer_capacity=4096)
    wide = jax.eval_shape(make_train(wider).init, jax.random.key(0))
    bigger, record = _branch(wider, wide, str(export))
    assert bigger.replay.capacity == 4096 and int(bigger.replay.size) == 0
    assert record["refill_until"] == 100 + 4096 // TINY.num_envs
    assert record["changed_fields"] == ["buffer_capacity"]

    mid = str(tmp_path / "mid")  # stopped inside the refill, then resumed
    part = pretrain(TINY.replace(total_iterations=200), mid, init_from=str(export),
                    progress=False, final_episodes=8)  # fmt: skip
    assert part["init_from"] == {"dir": str(export), "iteration": 100, "changed_fields": [],
                                 "refill_until": refill_until}  # fmt: skip
    assert part["updates"] == int(at.updates)
    filled = checkpoint.restore_state(mid + "/checkpoints", template)
    chex.assert_trees_all_equal(filled.params, at.params)
    chex.assert_trees_all_equal(filled.opt_state, at.opt_state)
    assert 0 < int(filled.replay.size) <= TINY.buffer_capacity
    done = pretrain(TINY, mid, resume=True, progress=False, final_episodes=8)
    assert done["updates"] == int(at.updates) + (400 - refill_until) * TINY.updates_per_iteration
    assert done["init_from"] == part["init_from"]
    with open(tmp_path / "mid" / "log.csv") as f:
        iterations = [int(r["iteration"]) for r in csv.DictReader(f)]
    assert iterations == [50, 100, *range(150, 401, CHUNK)]  # the source's rows, then its own

    # The same branch in one scan of 300 iterations: the same state, chunks and resume aside.
    state, _ = _branch(TINY, template, str(export))
    whole = jax.jit(make_train(TINY).make_chunk(300))
    state, m = whole(state, jnp.int32(300), jnp.int32(refill_until))
    assert (np.asarray(m.loss)[: refill_until - 100] == 0).all() and np.asarray(m.loss)[-1] > 0
    chex.assert_trees_all_equal(checkpoint.restore_state(mid + "/checkpoints", template), state)
    moved = jax.tree.map(lambda a, b: not np.array_equal(a, b), state.params, at.params)
    assert all(jax.tree.leaves(moved))


@pytest.mark.slow
def test_init_params_warm_starts_a_fresh_run_from_a_shield(trained, tmp_path):
    """``init_params`` starts a fresh run of its config (iteration 0, empty replay, fresh
    optimiser, envs and keys of its seed) whose online, target and averaged networks are a saved
    shield's params, at the shield's level (capped at the config's last). Until
    ``learning_starts`` nothing trains them, so the run's final evaluation is the shield's own;
    ``resume`` then trains on and keeps the record. Params of another shape are refused."""
    from tljax.agents.provenance import warm_start as _warm_start
    from tljax.agents.runner import final_evaluation, pretrain

    states, _ = trained
    shield = states[-1].params
    source = tmp_path / "shield"  # a shield without a train state, as final-eval --save
    checkpoint.save_params(str(source / "checkpoints"), shield,
                           {"config": TINY.to_dict(), "level": 2}, 400)  # fmt: skip
    config = TINY.replace(ema_tau=0.1, seed=3)
    state, start = _warm_start(make_train(config), jax.random.key(3), str(source))
    assert start == {"dir": str(source), "iteration": 400, "level": 2,
                     "changed_fields": ["ema_tau", "seed"]}  # fmt: skip
    for tree in (state.params, state.target_params, state.ema_params):
        chex.assert_trees_all_equal(tree, shield)
    fresh = jax.jit(make_train(config.replace(start_level=2)).init)(jax.random.key(3))
    assert int(state.iteration) == 0 and int(state.updates) == 0 and int(state.replay.size) == 0
    assert int(state.level) == 2
    chex.assert_trees_all_equal(state.envs, fresh.envs)  # the first tasks are level 2's
    chex.assert_trees_all_equal(state.opt_state, fresh.opt_state)
    assert (np.asarray(path_lengths(state.envs.task)).max(axis=1) == 2).all()
    checkpoint.save_params(str(tmp_path / "late" / "checkpoints"), shield,
                           {"config": TINY.to_dict(), "level": 9}, 400)  # fmt: skip
    late = _warm_start(make_train(TINY), jax.random.key(0), str(tmp_path / "late"))
    assert late[1]["level"] == 3

    before = TINY.learning_starts // TINY.num_envs - 1  # iterations that take no update
    out = str(tmp_path / "warm")
    warm = pretrain(TINY.replace(total_iterations=before), out, init_params=str(source),
                    progress=False, final_episodes=32)  # fmt: skip
    assert warm["updates"] == 0 and warm["iterations"] == before
    assert warm["init_params"] == {**start, "changed_fields": []}
    expected = final_evaluation(make_train(TINY), shield, 32)
    assert {k: warm[k] for k in expected} == expected
    params, meta = checkpoint.restore_params(str(tmp_path / "warm" / "checkpoints"))
    chex.assert_trees_all_equal(params, jax.tree.map(np.asarray, shield))
    assert meta["init_params"] == warm["init_params"]
    on = pretrain(TINY.replace(total_iterations=CHUNK), out, resume=True, progress=False,
                  final_episodes=32)  # fmt: skip
    assert on["updates"] == CHUNK - before and on["init_params"] == warm["init_params"]
    trained_on, _ = checkpoint.restore_params(str(tmp_path / "warm" / "checkpoints"))
    differs = jax.tree.map(lambda a, b: not np.array_equal(a, b), trained_on, params)
    assert all(jax.tree.leaves(differs))

    with pytest.raises(ValueError, match=r"do not fit .*hidden"):
        pretrain(TINY.replace(hidden=64), str(tmp_path / "wider"), init_params=str(source),
                 progress=False)  # fmt: skip
    checkpoint.save_params(str(tmp_path / "nolevel" / "checkpoints"), shield,
                           {"config": TINY.to_dict()}, 400)  # fmt: skip
    with pytest.raises(ValueError, match="names no curriculum level"):
        pretrain(TINY, str(tmp_path / "none"), init_params=str(tmp_path / "nolevel"))
    with pytest.raises(ValueError, match="--init-params: .* holds no checkpoint"):
        pretrain(TINY, str(tmp_path / "none"), init_params=str(tmp_path / "missing"))
    with pytest.raises(ValueError, match="exclude each other"):
        pretrain(TINY, str(tmp_path / "both"), init_from=out, init_params=str(source))
    assert not any((tmp_path / d).exists() for d in ("wider", "none", "both"))
