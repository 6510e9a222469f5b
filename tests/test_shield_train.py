"""End-to-end shield pre-training on a tiny toy grid: learning signal, chunk invariance, resume,
no retrace, checkpoints and the evaluate-shield command."""

import json
import os

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tljax.agents import checkpoint
from tljax.agents.config import PretrainConfig, with_ablation
from tljax.agents.pretrain import make_train

TINY = PretrainConfig(
    env="Toy-4x4-3",
    num_envs=8,
    max_episode_steps=6,
    layout_pool_size=0,
    max_paths=2,
    max_depth=3,
    max_num_paths=1,
    top_level=2,
    buffer_capacity=2048,
    batch_size=32,
    learning_starts=64,
    learning_rate=2e-3,
    epsilon_decay_iterations=300,
    her_episodes_per_iteration=2,
    features=16,
    obs_features=32,
    hidden=32,
    eval_every=50,
    eval_episodes=128,
    lower_level_fraction=0.0,
    total_iterations=400,
    chunk_iterations=50,
    minutes=None,
)
CHUNK = 50


@pytest.fixture(scope="module")
def trainer():
    return make_train(TINY)


@pytest.fixture(scope="module")
def chunk(trainer):
    return jax.jit(chex.assert_max_traces(trainer.make_chunk(CHUNK), n=1))


@pytest.fixture(scope="module")
def trained(trainer, chunk):
    """States after each chunk and the stacked metrics of an uninterrupted 400-iteration run."""
    state = jax.jit(trainer.init)(jax.random.key(0))
    states, metrics = [state], []
    for _ in range(TINY.total_iterations // CHUNK):
        state, m = chunk(state, jnp.int32(CHUNK))
        states.append(state)
        metrics.append(m)
    return states, jax.tree.map(lambda *x: np.concatenate(x), *metrics)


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


def test_seeds_under_vmap_match_single_seed_runs(trainer, trained):
    """A vmapped stack of seeds 0 and 1 follows each seed's own single-seed run, with real
    conditionals (evaluation runs only every eval_every iterations)."""
    states, _ = trained
    keys = jnp.stack([jax.random.key(0), jax.random.key(1)])
    stacked = jax.jit(jax.vmap(trainer.init))(keys)
    multi = jax.jit(trainer.make_chunk(CHUNK, seeds=True))
    single = jax.jit(trainer.make_chunk(CHUNK))
    seed1 = jax.jit(trainer.init)(jax.random.key(1))
    for _ in range(2):
        stacked, metrics = multi(stacked, jnp.int32(CHUNK))
        seed1, metrics1 = single(seed1, jnp.int32(CHUNK))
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


def test_branch_init_from(trained, tmp_path):
    """``init_from`` carries the whole train state over: with the same config the branch ends
    where the unbroken run does; a changed field is recorded; a shape change is refused."""
    import csv

    from tljax.agents.runner import CSV_FIELDS, pretrain

    states, _ = trained
    source = tmp_path / "source"
    checkpoint.save(str(source / "checkpoints"), states[6], {"config": TINY.to_dict(), "level": 1})
    with open(source / "log.csv", "w", newline="") as f:  # rows past the checkpoint: dropped
        writer = csv.DictWriter(f, fieldnames=CSV_FIELDS)
        writer.writeheader()
        for i, w in ((100, 10.0), (200, 20.0), (300, 30.0), (350, 1e6)):
            writer.writerow({**dict.fromkeys(CSV_FIELDS, 0), "iteration": i, "wall_s": w})
    same = pretrain(TINY, str(tmp_path / "same"), init_from=str(source), progress=False,
                    final_episodes=32)  # fmt: skip
    params, _ = checkpoint.restore_params(str(tmp_path / "same" / "checkpoints"))
    chex.assert_trees_all_equal(params, jax.tree.map(np.asarray, states[-1].params))
    assert same["init_from"] == {"dir": str(source), "iteration": 300, "changed_fields": []}
    with open(tmp_path / "same" / "log.csv") as f:
        rows = list(csv.DictReader(f))
    assert [int(r["iteration"]) for r in rows] == [100, 200, 300, 350, 400]
    walls = [float(r["wall_s"]) for r in rows]  # the branch's time goes on from the source's
    assert walls[:3] == [10.0, 20.0, 30.0] and 30.0 < walls[3] <= walls[4] < 1e5

    slower = pretrain(TINY.replace(learning_rate=1e-4), str(tmp_path / "slower"),
                      init_from=str(source), progress=False, final_episodes=32)  # fmt: skip
    assert slower["init_from"]["changed_fields"] == ["learning_rate"]
    assert slower["iterations"] == 400
    other, meta = checkpoint.restore_params(str(tmp_path / "slower" / "checkpoints"))
    assert meta["init_from"]["iteration"] == 300 and meta["config"]["learning_rate"] == 1e-4
    differs = jax.tree.map(lambda a, b: not np.array_equal(a, b), other, params)
    assert any(jax.tree.leaves(differs))

    with pytest.raises(ValueError, match="buffer_capacity change the train state's shapes"):
        pretrain(TINY.replace(buffer_capacity=4096), str(tmp_path / "bigger"),
                 init_from=str(source), progress=False)  # fmt: skip
    with pytest.raises(ValueError, match="holds no checkpoint"):
        pretrain(TINY, str(tmp_path / "none"), init_from=str(tmp_path / "missing"))
    assert not (tmp_path / "bigger").exists() and not (tmp_path / "none").exists()


def test_weight_average_tracks_the_online_params_and_changes_nothing_else(trainer, trained):
    """``ema_tau``: the average follows ``ema <- tau * params + (1 - tau) * ema`` after every
    update, is scored in-loop on the evaluation's own episodes, and leaves training as it was."""
    states, metrics = trained
    averaged = make_train(TINY.replace(ema_tau=0.25))
    step = jax.jit(averaged.step)
    state = jax.jit(averaged.init)(jax.random.key(0))
    chex.assert_trees_all_equal(state.ema_params, state.params)
    assert jax.jit(trainer.init)(jax.random.key(0)).ema_params is None
    expected = state.params
    for _ in range(2 * CHUNK):
        state, m = step(state)
        if int(state.updates) > 0:
            expected = jax.tree.map(lambda p, e: 0.25 * p + 0.75 * e, state.params, expected)
    assert int(state.updates) > 0
    chex.assert_trees_all_close(state.ema_params, expected, rtol=1e-5, atol=1e-6)
    assert not np.allclose(state.ema_params["params"]["head_out"]["kernel"],
                           state.params["params"]["head_out"]["kernel"])  # fmt: skip
    chex.assert_trees_all_close(state.params, states[2].params, rtol=1e-5, atol=1e-6)
    assert int(state.level) == int(states[2].level)

    # tau = 1: the average is the online params, so its in-loop score is the online one.
    same = make_train(TINY.replace(ema_tau=1.0))
    state, m = jax.jit(same.make_chunk(CHUNK))(jax.jit(same.init)(jax.random.key(0)),
                                               jnp.int32(CHUNK))  # fmt: skip
    chex.assert_trees_all_equal(state.ema_params, state.params)
    ran = np.asarray(m.eval_success) >= 0
    assert ran.sum() == 1
    np.testing.assert_array_equal(np.asarray(m.ema_eval_success), np.asarray(m.eval_success))
    assert (np.asarray(metrics.ema_eval_success) == -1).all()  # no average kept


def test_branch_starting_a_weight_average_exports_it(trained, tmp_path, monkeypatch):
    """A branch that sets ``ema_tau`` starts the average at the source's online params; its
    checkpoints' params item and final figures are the average's, the online ones beside."""
    from experiment_scripts import load

    from tljax.agents.runner import pretrain

    states, _ = trained
    source = tmp_path / "source"
    checkpoint.save(str(source / "checkpoints"), states[6], {"config": TINY.to_dict(), "level": 1})
    config = TINY.replace(ema_tau=0.05)
    result = pretrain(config, str(tmp_path / "ema"), init_from=str(source), progress=False,
                      final_episodes=32)  # fmt: skip
    assert result["init_from"]["changed_fields"] == ["ema_tau"]
    assert set(result["online"]) == {"success_per_level", "success_per_level_single_path"}
    directory = str(tmp_path / "ema" / "checkpoints")
    state = checkpoint.restore_state(
        directory, jax.eval_shape(make_train(config).init, jax.random.key(0))
    )
    chex.assert_trees_all_close(state.params, states[-1].params, rtol=1e-5, atol=1e-6)
    shield, _ = checkpoint.restore_params(directory)
    chex.assert_trees_all_equal(shield, jax.tree.map(np.asarray, state.ema_params))
    moved = jax.tree.map(lambda a, b, c: not np.allclose(a, b) and not np.allclose(a, c),
                         shield, states[6].params, states[-1].params)  # fmt: skip
    assert all(jax.tree.leaves(moved))  # neither the start nor the end: between them
    with pytest.raises(ValueError, match="ema_tau"):
        pretrain(TINY, str(tmp_path / "ema"), resume=True, progress=False)

    # experiments/final_eval.py exports the online params of such a run as a shield of its own.
    final_eval = load("final_eval")
    argv = ["final_eval", str(tmp_path / "ema"), "--episodes", "16", "--params", "online"]
    monkeypatch.setattr("sys.argv", [*argv, "--save", str(tmp_path / "online")])
    final_eval.main()
    online, meta = checkpoint.restore_params(str(tmp_path / "online" / "checkpoints"))
    chex.assert_trees_all_equal(online, jax.tree.map(np.asarray, state.params))
    assert meta["params_of"] == {"run_dir": "ema", "params": "online"} and meta["iteration"] == 400
    monkeypatch.setattr("sys.argv", ["final_eval", str(source), "--params", "ema"])
    with pytest.raises(ValueError, match="keeps no average"):
        final_eval.main()


def test_mixed_learning_rate_scales_only_mixed_phase_steps(trainer, trained):
    """``mixed_learning_rate`` changes nothing before the mixed phase (bit for bit) and, in it,
    scales one Adam step by ``mixed_learning_rate / learning_rate`` (Adam's moments unchanged)."""
    states, _ = trained
    start = states[6]  # past learning_starts
    ratio = 0.25
    step = jax.jit(trainer.step)
    # Default: scaled from the mixed phase on; with the field, from level 2 of TINY's two on.
    for from_level, first_scaled in ((None, TINY.top_level + 1), (2, 2)):
        config = TINY.replace(
            mixed_learning_rate=TINY.learning_rate * ratio,
            mixed_learning_rate_from_level=from_level,
        )
        step_slower = jax.jit(make_train(config).step)
        for level in range(1, first_scaled):
            below = start.replace(level=jnp.int32(level))
            chex.assert_trees_all_equal(step_slower(below)[0], step(below)[0])
        scaled = start.replace(level=jnp.int32(first_scaled))
        (base, _), (slow, _) = step(scaled), step_slower(scaled)
        assert int(slow.updates) == int(scaled.updates) + 1
        chex.assert_trees_all_equal(slow.opt_state, base.opt_state)
        delta = jax.tree.map(lambda a, b: a - b, base.params, scaled.params)
        delta_slow = jax.tree.map(lambda a, b: a - b, slow.params, scaled.params)
        assert max(float(jnp.abs(d).max()) for d in jax.tree.leaves(delta)) > 1e-4
        expected = jax.tree.map(lambda d: ratio * d, delta)
        chex.assert_trees_all_close(delta_slow, expected, atol=1e-6)


def test_mixed_learning_rate_steps_equal_a_branch(trained):
    """A step ``(i, r)`` of ``mixed_learning_rate_steps`` gives bit for bit the branch that
    switches ``mixed_learning_rate`` to ``r`` at iteration ``i``, and it changes the run."""
    states, _ = trained
    start = states[6]  # past learning_starts
    rate = TINY.learning_rate
    first = TINY.replace(mixed_learning_rate=rate / 2, mixed_learning_rate_from_level=1)
    switch = int(start.iteration) + 3
    scheduled = first.replace(mixed_learning_rate_steps=[[switch, rate / 8]])  # as JSON gives it
    steps = {}

    def run(config, state, n):
        step = steps.setdefault(config, jax.jit(make_train(config).step))
        for _ in range(n):
            state, _ = step(state)
        return state

    branch = run(first.replace(mixed_learning_rate=rate / 8), run(first, start, 3), 3)
    stepped = run(scheduled, start, 6)
    assert int(stepped.iteration) == switch + 3
    chex.assert_trees_all_equal(stepped.params, branch.params)
    chex.assert_trees_all_equal(stepped.opt_state, branch.opt_state)
    unstepped = run(first, start, 6)
    differs = jax.tree.map(lambda a, b: not np.array_equal(a, b), stepped.params, unstepped.params)
    assert any(jax.tree.leaves(differs))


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
    assert not (tmp_path / "branch").exists()


def test_config_validation():
    with pytest.raises(ValueError, match="num_envs"):
        TINY.replace(num_envs=0)
    with pytest.raises(ValueError, match="loss"):
        TINY.replace(loss="l1")
    with pytest.raises(ValueError, match="n_step"):
        TINY.replace(n_step=0)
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


def test_config_diff_reads_a_missing_field_as_its_default():
    """A checkpoint saved before a field existed matches a config that leaves the field at its
    default, and differs from one that does not (the Maze default's ``mixed_learning_rate``)."""
    from tljax.agents.config import default_config
    from tljax.agents.runner import _config_diff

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
