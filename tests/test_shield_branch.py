"""Branches of a pre-training run on the tiny toy grid (``shield_tiny.TINY``; the ``trained``
run is a fixture of conftest.py): ``init_from``, the moving average of the weights (``ema_tau``),
and the mixed-phase learning rate and its schedule. Apart from test_shield_train.py, so that the
two files' compiles run side by side under ``pytest -n 2 --dist loadfile``."""

import json

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from shield_tiny import CHUNK, TINY

from tljax.agents import checkpoint
from tljax.agents.pretrain import make_train


@pytest.mark.slow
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


@pytest.mark.slow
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


@pytest.mark.slow
def test_the_curriculum_can_be_promoted_on_the_weight_average(trained):
    """``promote_on="ema"``: a level rises at an evaluation exactly when the average's score
    passes the threshold. The average barely moves from the random init here (tau 1e-6), and at
    a threshold of 0.1 it promotes where the online params would not, and the other way round.
    Without an average the field is refused."""
    _, online_metrics = trained
    config = TINY.replace(ema_tau=1e-6, promote_on="ema", promote_threshold=0.1)
    train = make_train(config)
    state, m = jax.jit(train.make_chunk(TINY.total_iterations))(
        jax.jit(train.init)(jax.random.key(0)), jnp.int32(TINY.total_iterations)
    )
    ran = np.asarray(m.eval_success) >= 0
    assert ran.sum() == TINY.total_iterations // TINY.eval_every
    average, online = np.asarray(m.ema_eval_success)[ran], np.asarray(m.eval_success)[ran]
    levels, expected = np.asarray(m.level)[ran], []
    level, top = TINY.start_level, TINY.top_level + 1
    for score in average:
        level += int(score > config.promote_threshold and level < top)
        expected.append(level)
    np.testing.assert_array_equal(levels, expected)
    assert int(state.level) == expected[-1] > TINY.start_level
    promoted, would = average > config.promote_threshold, online > config.promote_threshold
    assert (promoted & ~would).any() and (would & ~promoted).any()  # the choice is seen
    np.testing.assert_array_equal(np.asarray(online_metrics.ema_eval_success), -1)
    with pytest.raises(ValueError, match="'promote_on' is 'ema' but 'ema_tau' is None"):
        TINY.replace(promote_on="ema")
    with pytest.raises(ValueError, match="'promote_on' must be one of"):
        TINY.replace(ema_tau=0.1, promote_on="average")


@pytest.mark.slow
def test_branch_starting_a_weight_average_exports_it(trained, tmp_path, capsys):
    """A branch that sets ``ema_tau`` starts the average at the source's online params; its
    checkpoints' params item and final figures are the average's, the online ones beside."""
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

    # `final-eval --save` exports the online params of such a run as a shield of its own.
    from tljax.__main__ import main

    argv = ["final-eval", str(tmp_path / "ema"), "--episodes", "16", "--params", "online"]
    assert main([*argv, "--save", str(tmp_path / "online")]) == 0
    online, meta = checkpoint.restore_params(str(tmp_path / "online" / "checkpoints"))
    chex.assert_trees_all_equal(online, jax.tree.map(np.asarray, state.params))
    assert meta["params_of"] == {"run_dir": "ema", "params": "online"} and meta["iteration"] == 400
    assert main(["final-eval", str(source), "--params", "ema"]) == 2
    assert "keeps no average" in capsys.readouterr().err
    # `average-shields` averages the run's exported average with those online params.
    runs = [str(tmp_path / "ema"), str(tmp_path / "online")]
    soup_dir = tmp_path / "soup"
    assert main(["average-shields", *runs, "--episodes", "16", "--save", str(soup_dir)]) == 0
    line = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert [i["run_dir"] for i in line["ingredients"]] == ["ema", "online"]
    assert json.loads((soup_dir / "results.json").read_text()) == line
    soup, _ = checkpoint.restore_params(str(soup_dir / "checkpoints"))
    expected = jax.tree.map(lambda a, b: (a + b) / 2, shield, online)
    chex.assert_trees_all_close(soup, expected, rtol=1e-6)


@pytest.mark.slow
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


@pytest.mark.slow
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


@pytest.mark.parametrize("env", ["Letter-7x7", "Maze-11x11"])
def test_state_template_is_the_train_states_shapes_without_a_pool(env):
    """The template that restores read, traced abstractly, is the train state's layout."""
    from tljax.agents.config import default_config
    from tljax.agents.pretrain import state_template
    from tljax.agents.provenance import same_layout

    config = default_config(env)
    built = jax.eval_shape(make_train(config).init, jax.random.key(config.seed))
    template = state_template(config)
    assert same_layout(template, built)
    assert all(isinstance(leaf, jax.ShapeDtypeStruct) for leaf in jax.tree.leaves(template))
