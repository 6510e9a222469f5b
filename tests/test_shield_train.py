"""End-to-end shield pre-training on a tiny toy grid (``shield_tiny.TINY``; the ``trained`` run
is a fixture of conftest.py): learning signal, chunk invariance, seeds under vmap, resume, no
retrace, checkpoints, the evaluate-shield command and config validation."""

import json
import os
import re

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from shield_tiny import CHUNK, TINY

from tljax.agents import checkpoint
from tljax.agents.config import PretrainConfig, with_ablation


def test_learning_signal_and_finite_params(trained):
    states, metrics = trained
    final = states[-1]
    chex.assert_tree_all_finite(final.params)
    assert int(final.updates) > 0
    evals = metrics.eval_success[metrics.eval_success >= 0]
    levels = metrics.eval_level[metrics.eval_success >= 0]
    level1 = evals[levels == 1]
    assert len(level1) >= 2
    # Level-1 success rises (the first evaluation runs after 50 iterations, near-random).
    assert level1.max() > level1[0] + 0.1, level1
    assert np.isfinite(metrics.loss).all()


def test_chunk_size_invariance(trainer, chunk, trained):
    """Chunks of 20 + 30 iterations give bit-for-bit the state of one chunk of 50."""
    states, _ = trained
    state = states[3]
    state, m1 = chunk(state, jnp.int32(20))
    assert int(state.iteration) == 3 * CHUNK + 20
    assert (np.asarray(m1.level)[20:] == -1).all()  # skipped tail of the chunk
    state, _ = chunk(state, jnp.int32(30))
    chex.assert_trees_all_equal(
        jax.random.key_data(state.key), jax.random.key_data(states[4].key)
    )
    chex.assert_trees_all_equal(state.params, states[4].params)
    chex.assert_trees_all_equal(state.replay, states[4].replay)


@pytest.mark.slow
def test_seeds_under_vmap_match_single_seed_runs(trainer, chunk, trained):
    """A vmapped stack of seeds 0 and 1 follows each seed's own single-seed run, with real
    conditionals (evaluation runs only every eval_every iterations)."""
    states, _ = trained
    keys = jnp.stack([jax.random.key(0), jax.random.key(1)])
    stacked = jax.jit(jax.vmap(trainer.init))(keys)
    multi = jax.jit(trainer.make_chunk(CHUNK, seeds=True))
    seed1 = jax.jit(trainer.init)(jax.random.key(1))
    for _ in range(2):
        stacked, metrics = multi(stacked, jnp.int32(CHUNK))
        seed1, metrics1 = chunk(seed1, jnp.int32(CHUNK))
    chex.assert_shape(metrics.loss, (CHUNK, 2))
    evals = np.asarray(metrics.eval_success)
    assert ((evals >= 0).sum(0) == 1).all()  # one evaluation per 50 iterations, per seed
    for i, reference in ((0, states[2]), (1, seed1)):
        got = jax.tree.map(lambda x, i=i: x[i], stacked)
        assert int(got.iteration) == int(reference.iteration) == 2 * CHUNK
        chex.assert_trees_all_close(got.params, reference.params, rtol=1e-4, atol=1e-5)
        chex.assert_trees_all_equal(got.replay.size, reference.replay.size)
        assert int(got.level) == int(reference.level)
    np.testing.assert_allclose(evals[:, 1], np.asarray(metrics1.eval_success), atol=1e-6)
    assert not np.allclose(stacked.params["params"]["head_out"]["kernel"][0],
                           stacked.params["params"]["head_out"]["kernel"][1])  # fmt: skip


def test_resume_equivalence_and_no_retrace(trainer, chunk, trained, tmp_path):
    """Save mid-run, restore into a fresh template, continue: same final params as unbroken."""
    states, _ = trained
    directory = str(tmp_path / "ckpt")
    checkpoint.save(directory, states[2], {"config": TINY.to_dict(), "level": 1})
    template = jax.eval_shape(trainer.init, jax.random.key(0))
    restored = checkpoint.restore_state(directory, template)
    chex.assert_trees_all_equal(
        jax.tree.map(jnp.asarray, checkpoint.keys_to_data(restored)),
        checkpoint.keys_to_data(states[2]),
    )
    state = restored
    for _ in range(len(states) - 3):
        # chex.assert_max_traces(n=1): no retrace on a restored state or another count.
        state, _ = chunk(state, jnp.int32(CHUNK))
    chex.assert_trees_all_equal(state.params, states[-1].params)
    chex.assert_trees_all_equal(state.target_params, states[-1].target_params)
    if hasattr(chunk, "_cache_size"):  # nor a second executable (committed vs host arrays)
        assert chunk._cache_size() == 1
    assert int(state.level) == int(states[-1].level)


def test_evaluate_shield_cli(trained, tmp_path, capsys):
    from tljax.__main__ import main

    states, metrics = trained
    out = tmp_path / "run"
    checkpoint.save(str(out / "checkpoints"), states[-1], {"config": TINY.to_dict(), "level": 1})
    args = ["evaluate-shield", "--checkpoint", str(out), "--level", "1", "--episodes", "128"]
    assert main([*args, "--seed", "3"]) == 0
    line = capsys.readouterr().out.strip().splitlines()[-1]
    result = json.loads(line)
    assert result["level"] == 1 and result["episodes"] == 128
    assert result["mask_blocked_actions"] is False
    assert 0.0 <= result["success_rate"] <= 1.0
    # The saved shield does better than the first in-loop evaluation (after 50 iterations).
    first = metrics.eval_success[metrics.eval_success >= 0][0]
    assert result["success_rate"] > first + 0.1, (result, first)
    assert main(["evaluate-shield", "--checkpoint", str(tmp_path / "none")]) == 2
    # A fresh pretrain into that run's dir is refused before anything is written.
    config_file = tmp_path / "tiny.json"
    config_file.write_text(json.dumps(TINY.to_dict()))
    before = sorted(os.listdir(out / "checkpoints"))
    capsys.readouterr()
    assert main(["pretrain", "--config", str(config_file), "--out", str(out)]) == 2
    assert "already holds a run's checkpoints" in capsys.readouterr().err
    assert sorted(os.listdir(out / "checkpoints")) == before
    branch = ["pretrain", "--config", str(config_file), "--out", str(tmp_path / "branch")]
    assert main([*branch, "--init-from", str(tmp_path / "none")]) == 2
    assert "holds no checkpoint" in capsys.readouterr().err
    assert main([*branch, "--init-params", str(tmp_path / "none")]) == 2
    assert "--init-params" in capsys.readouterr().err
    with pytest.raises(SystemExit):  # argparse: the two starts exclude each other
        main([*branch, "--init-from", str(out), "--init-params", str(out)])
    assert "not allowed with argument" in capsys.readouterr().err
    assert not (tmp_path / "branch").exists()
    carry = ["export-state", "--checkpoint", str(out), "--out", str(tmp_path / "carry")]
    assert main(carry) == 0
    exported = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert exported["iteration"] == int(states[-1].iteration) and exported["bytes"] > 0
    assert main(carry) == 2
    assert "already holds a checkpoint" in capsys.readouterr().err


def test_config_validation():
    with pytest.raises(ValueError, match="num_envs"):
        TINY.replace(num_envs=0)
    with pytest.raises(ValueError, match="loss"):
        TINY.replace(loss="l1")
    with pytest.raises(ValueError, match="n_step"):
        TINY.replace(n_step=0)
    with pytest.raises(ValueError, match="'checkpoint_every' must be positive"):
        TINY.replace(checkpoint_every=0)
    with pytest.raises(ValueError, match="'n_step' .* exceeds max_episode_steps"):
        TINY.replace(n_step=TINY.max_episode_steps + 1)
    with pytest.raises(ValueError, match="unknown config field"):
        PretrainConfig.from_dict({"num_env": 3})
    with pytest.raises(ValueError, match="ablation"):
        with_ablation(TINY, "nogate")
    assert with_ablation(TINY, "noher").her is False
    assert with_ablation(TINY, "lstm").path_encoder == "lstm"
    for bad in [(1,), (0, 2), (1.5, 2), (True, 2), "12"]:
        with pytest.raises(ValueError, match="conv_strides"):
            TINY.replace(conv_strides=bad)
    for bad in (0.0, -1e-4):
        with pytest.raises(ValueError, match="'mixed_learning_rate' must be positive"):
            TINY.replace(mixed_learning_rate=bad)
    with pytest.raises(ValueError, match="'learning_rate' must be positive"):
        TINY.replace(learning_rate=0.0)
    for start in (None, TINY.top_level + 1):  # the levels a run without the mixed phase lacks
        with pytest.raises(ValueError, match="'mixed_learning_rate' needs mixed_phase"):
            TINY.replace(
                mixed_learning_rate=1e-4, mixed_phase=False, mixed_learning_rate_from_level=start
            )
    no_mixed = TINY.replace(
        mixed_learning_rate=1e-4, mixed_phase=False, mixed_learning_rate_from_level=TINY.top_level
    )
    assert no_mixed.mixed_learning_rate_from_level == TINY.top_level
    with pytest.raises(ValueError, match="'mixed_learning_rate_from_level' needs mixed_learning"):
        TINY.replace(mixed_learning_rate_from_level=3)
    for bad in (0, TINY.top_level + 2, "2", True):
        with pytest.raises(ValueError, match="'mixed_learning_rate_from_level' must be in"):
            TINY.replace(mixed_learning_rate=1e-4, mixed_learning_rate_from_level=bad)
    with pytest.raises(ValueError, match="'mixed_learning_rate_steps' needs mixed_learning_rate"):
        TINY.replace(mixed_learning_rate_steps=[[10, 1e-4]])
    bad_steps = ([[10]], [[10, 0.0]], [[-1, 1e-4]], [[True, 1e-4]], [[10.0, 1e-4]], [[10, "1"]],
                 [[10, 1e-4], [10, 1e-5]], [[20, 1e-4], [10, 1e-5]], "10")  # fmt: skip
    for bad in bad_steps:
        with pytest.raises(ValueError, match="'mixed_learning_rate_steps'"):
            TINY.replace(mixed_learning_rate=1e-4, mixed_learning_rate_steps=bad)
    for bad in (0.0, -0.1, 1.5):
        with pytest.raises(ValueError, match="'ema_tau' must be in"):
            TINY.replace(ema_tau=bad)


def test_conv_strides_round_trip_through_json(tmp_path):
    config = TINY.replace(conv_strides=[1, 2])  # JSON hands a list
    assert config.conv_strides == (1, 2)
    hash(config)  # configs are cache keys
    assert config.to_dict()["conv_strides"] == [1, 2]
    path = tmp_path / "config.json"
    path.write_text(json.dumps(config.to_dict()))
    assert PretrainConfig.from_json(str(path)) == config
    steps = [[10, 1], [20, 2e-5]]
    stepped = TINY.replace(mixed_learning_rate=1e-4, mixed_learning_rate_steps=steps)
    assert stepped.mixed_learning_rate_steps == ((10, 1.0), (20, 2e-5))
    hash(stepped)
    assert stepped.to_dict()["mixed_learning_rate_steps"] == [[10, 1.0], [20, 2e-5]]
    path.write_text(json.dumps(stepped.to_dict()))
    assert PretrainConfig.from_json(str(path)) == stepped


@pytest.mark.parametrize(
    ("field", "value", "message"),
    [
        ("epsilon_decay_iterations", 0, "must be positive"),
        ("epsilon_start", 1.5, r"in \[0, 1\]"),
        ("epsilon_end", -0.1, r"in \[0, 1\]"),
        ("target_tau", 0.0, r"in \(0, 1\]"),
        ("promote_threshold", 2.0, r"in \[0, 1\]"),
        ("lower_level_fraction", -0.5, r"in \[0, 1\]"),
        ("mixed_lower_fraction", 1.5, r"in \[0, 1\]"),
        ("learning_starts", -1, ">= 0"),
        ("layout_pool_size", -8, ">= 0"),
        ("seed", -1, ">= 0"),
        ("total_iterations", 0, "must be positive"),
        ("minutes", 0.0, "positive or null"),
        ("huber_delta", 0.0, "must be positive"),
        ("max_grad_norm", -1.0, "must be positive"),
        ("env", "Lettr-7x7", "must be one of Letter-7x7"),
        ("env", "Toy-5x6-3", "Toy-<size>x<size>-<letters>"),
        ("num_envs", "4", "must be an integer"),
        ("num_envs", 4.0, "must be an integer"),
        ("learning_rate", True, "must be a number"),
        ("minutes", "10", "must be a number or null"),
        ("her", 1, "true or false"),
        ("loss", 3, "must be a string"),
    ],
)
def test_every_field_is_checked_with_an_error_naming_it(field, value, message):
    with pytest.raises(ValueError, match=f"config field '{field}' {message}|'{field}'.*{message}"):
        TINY.replace(**{field: value})


def test_valid_edge_values_are_accepted():
    for field, value in [("epsilon_end", 0.0), ("epsilon_start", 1.0), ("target_tau", 1.0),
                         ("minutes", None), ("learning_starts", 0), ("env", "Toy-5x5-3"),
                         ("learning_rate", 1)]:  # fmt: skip
        assert getattr(TINY.replace(**{field: value}), field) == value


def test_config_diff_reads_a_missing_field_as_its_default():
    """A checkpoint saved before a field existed matches a config that leaves the field at its
    default, and differs from one that does not (the Maze default's ``mixed_learning_rate``)."""
    from tljax.agents.config import default_config
    from tljax.agents.provenance import config_diff as _config_diff

    for config in (TINY, default_config("Maze-11x11")):
        saved = config.to_dict()
        assert _config_diff(config, {"config": saved}) == []
        old = {k: v for k, v in saved.items() if not k.startswith("mixed_learning_rate")}
        expected = [] if config.mixed_learning_rate is None else ["mixed_learning_rate"]
        assert _config_diff(config, {"config": old}) == expected
    stepped = TINY.replace(mixed_learning_rate=1e-4, mixed_learning_rate_steps=[[10, 1e-5]])
    old = {k: v for k, v in stepped.to_dict().items() if k != "mixed_learning_rate_steps"}
    assert _config_diff(stepped, {"config": old}) == ["mixed_learning_rate_steps"]


def test_config_file_changes_only_its_fields(tmp_path):
    from tljax.__main__ import build_parser
    from tljax.agents.cli import build_config
    from tljax.agents.config import default_config

    path = tmp_path / "ddqn.json"
    path.write_text(json.dumps({"double_dqn": True}))
    parse = build_parser().parse_args
    maze = build_config(parse(["pretrain", "--env", "Maze-11x11", "--config", str(path)]))
    assert maze == default_config("Maze-11x11").replace(double_dqn=True)
    path.write_text(json.dumps({"env": "Maze-11x11", "gamma": 0.9}))
    assert build_config(parse(["pretrain", "--config", str(path), "--seed", "4"])) == (
        default_config("Maze-11x11").replace(gamma=0.9, seed=4)
    )
    letter = build_config(parse(["pretrain", "--env", "Letter-7x7", "--config", str(path)]))
    assert letter == default_config("Letter-7x7").replace(gamma=0.9)
    path.write_text(json.dumps({"env": 7}))
    with pytest.raises(ValueError, match="'env'"):
        build_config(parse(["pretrain", "--config", str(path)]))
    path.write_text(json.dumps({"gama": 0.9}))
    with pytest.raises(ValueError, match="unknown config field.*gama"):
        build_config(parse(["pretrain", "--config", str(path)]))
    path.write_text('{"gamma": 0.9')
    with pytest.raises(ValueError, match=re.escape(f"config file {path} is not JSON")):
        build_config(parse(["pretrain", "--config", str(path)]))
    path.write_text("[0.9]")
    with pytest.raises(ValueError, match="must hold a JSON object"):
        build_config(parse(["pretrain", "--config", str(path)]))


def test_a_config_saved_with_the_old_encoder_name_reads_as_the_gcn():
    """``gnn2`` was the GCN ablation's name: a saved config with it loads, compares equal to
    one that says ``gcn``, and builds the same network."""
    from tljax.agents.pretrain import make_train
    from tljax.agents.provenance import config_diff
    from tljax.agents.train_setup import build_setup

    old = PretrainConfig.from_dict({**TINY.to_dict(), "path_encoder": "gnn2"})
    assert old.path_encoder == "gcn" == with_ablation(TINY, "gcn").path_encoder
    assert config_diff(old, {"config": {**TINY.to_dict(), "path_encoder": "gnn2"}}) == []
    assert config_diff(TINY, {"config": {**TINY.to_dict(), "path_encoder": "gnn2"}}) == [
        "path_encoder"
    ]
    key = jax.random.key(0)
    shapes = jax.eval_shape(make_train(old).init, key).params
    assert build_setup(old).network.path_encoder == "gcn"
    assert jax.tree.structure(shapes) == jax.tree.structure(
        jax.eval_shape(make_train(with_ablation(TINY, "gcn")).init, key).params
    )
