"""The functions a process shares between runs (:mod:`tljax.agents.programs`): a run whose
inner loop equals an earlier one's reuses its trace, and neither the outer loop's fields nor
the world's (the seed, the layout family; the truth is an argument) are part of the inner
loop's program."""

import csv
import dataclasses
import pathlib

import jax
import jax.numpy as jnp
import numpy as np
from lowered import lowered
from online_small import LETTER_INNER

from tljax.agents import programs
from tljax.agents.online import make_online
from tljax.agents.online_config import OUTER_LOOP_FIELDS, WORLD_FIELDS, OnlineConfig
from tljax.agents.online_loop import run_online
from tljax.agents.policy import load_shield
from tljax.feedback import read_labels
from tljax.logic import MTA

REPO = pathlib.Path(__file__).resolve().parents[1]
LETTER_SHIELD = str(REPO / "pretrained" / "letter-shield")
TRUTH = "ab | cd"
LETTER = OnlineConfig(**LETTER_INNER, episodes=16, refit_every=8)
# Every outer-loop and world field away from its default, over two configs (learn_implied
# needs clean labels, so it moves in the second).
OUTER_MOVED = (
    dict(
        episodes=7, refit_every=3, learner="ilp", learner_max_depth=2, label_noise=0.02,
        max_labels_per_refit=2, query="committee", audit=0.3, audit_schedule="harmonic",
        committee_size=4, committee_noise=0.5, committee_quorum=1, label_budget=9,
        checkpoint_every=3, seed=5,
    ),
    dict(query="uncertain", learn_implied=True, layouts=3),
)  # fmt: skip


def test_the_inner_loop_reads_no_field_of_the_outer_loop_or_the_world():
    defaults = OnlineConfig()
    moved = {name for changes in OUTER_MOVED for name in changes}
    assert moved == set(OUTER_LOOP_FIELDS) | set(WORLD_FIELDS)
    for changes in OUTER_MOVED:
        for name, value in changes.items():
            assert getattr(defaults, name) != value, name
    network, shield_params, shield_config = load_shield(LETTER_SHIELD)
    truth = MTA.parse(TRUTH, "abcdefgh", max_depth=shield_config.max_depth)
    world = programs.world(LETTER, shield_config, truth)
    env = programs.online_world(LETTER, shield_config)[0]

    def jaxprs(config):
        """The jaxprs (text and constants) of the agent's init, step and set_constraint, all
        traced in ``LETTER``'s world."""
        agent = make_online(config, network, shield_config, env)
        key = jax.random.key(0)
        state = jax.eval_shape(agent.init, key, world)
        paths = jnp.full((config.max_paths, shield_config.max_depth), -1, jnp.int8)
        active = jnp.bool_(True)
        return [
            jax.make_jaxpr(agent.init)(key, world),
            jax.make_jaxpr(agent.step)(state, shield_params, world),  # what a chunk scans
            jax.make_jaxpr(agent.set_constraint)(state, paths, active),
        ]

    base = jaxprs(LETTER.inner_program())
    for changes in OUTER_MOVED:
        config = LETTER.replace(**changes)
        assert config.inner_program() == LETTER.inner_program()
        for closed, expected in zip(jaxprs(config), base, strict=True):
            assert str(closed.jaxpr) == str(expected.jaxpr)
            assert len(closed.consts) == len(expected.consts)
            for a, b in zip(closed.consts, expected.consts, strict=True):
                np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_inner_loop_keeps_the_inner_fields_and_resets_the_outer_ones():
    config = LETTER.replace(method="known", **OUTER_MOVED[0], layouts=3)
    inner, program = config.inner_loop(), config.inner_program()
    default = OnlineConfig()  # its defaults resolved (refit_every from the query)
    for field in dataclasses.fields(OnlineConfig):
        name = field.name
        expected = getattr(default if name in OUTER_LOOP_FIELDS else config, name)
        assert getattr(inner, name) == expected, name
        if name in WORLD_FIELDS:
            expected = getattr(default, name)
        assert getattr(program, name) == expected, name


def test_a_second_online_run_of_one_inner_loop_lowers_no_chunk(tmp_path):
    """Another seed, layout family and true constraint (of as many paths) and other outer-loop
    fields: the second run compiles nothing for its chunk and acts in its own world."""
    config = LETTER
    programs.clear()  # so that the first run lowers its chunk (compiled by test_online.py too)
    with lowered() as first:
        a = run_online(config, LETTER_SHIELD, TRUTH, str(tmp_path / "a"), progress=False)
    assert "jit(chunk)" in first
    other = config.replace(episodes=32, refit_every=16, seed=4)
    with lowered() as second:
        b = run_online(other, LETTER_SHIELD, "ce | fb", str(tmp_path / "b"), progress=False)
    assert "jit(chunk)" not in second
    assert b["episodes"] == 32 and a["episodes"] == 16
    # b's episodes are judged by b's truth (the labels file holds every trace: query all).
    traces = {r.episode: r.trace for r in read_labels(str(tmp_path / "b" / "labels.jsonl"),
                                                      "abcdefgh")}  # fmt: skip
    with open(tmp_path / "b" / "log.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 32
    ordered = [traces[int(row["episode"])] for row in rows]
    truths = MTA.parse(TRUTH, "abcdefgh"), MTA.parse("ce | fb", "abcdefgh")
    assert [row["violation"] == "1" for row in rows] == [
        not truths[1].satisfied_by(t) for t in ordered
    ]
    assert any(truths[0].satisfied_by(t) != truths[1].satisfied_by(t) for t in ordered)
    shield_config = load_shield(LETTER_SHIELD)[2]
    same = programs.online_program(config, shield_config)
    for changes in ({"episodes": 5}, {"seed": 1}, {"layouts": 0}):
        assert programs.online_program(config.replace(**changes), shield_config) is same
    assert programs.online_program(config.replace(method="known"), shield_config) is not same


def test_a_second_evaluation_of_a_shield_config_lowers_no_evaluation():
    """``evaluate-shield`` at another level, seed and epsilon (all arguments of one program)
    reuses the first call's trainer, so its evaluation is neither traced nor lowered again."""
    from tljax.agents.cli import evaluate_checkpoint

    programs.clear()
    with lowered() as first:
        evaluate_checkpoint(LETTER_SHIELD, env=None, level=2, episodes=8, seed=0)
    assert "jit(evaluate)" in first
    with lowered() as second:
        result = evaluate_checkpoint(LETTER_SHIELD, env=None, level=3, episodes=8, seed=1,
                                     epsilon=0.5)  # fmt: skip
    assert "jit(evaluate)" not in second
    assert result["level"] == 3 and result["epsilon"] == 0.5 and 0 <= result["success_rate"] <= 1
