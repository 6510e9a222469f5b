"""The functions a process shares between runs (:mod:`tljax.agents.programs`): a run whose
inner loop equals an earlier one's reuses its trace, and the outer loop's fields are not part
of the inner loop."""

import dataclasses
import pathlib

import jax
import jax.numpy as jnp
import numpy as np
from lowered import lowered
from online_small import LETTER_INNER

from tljax.agents import programs
from tljax.agents.online import make_online
from tljax.agents.online_config import OUTER_LOOP_FIELDS, OnlineConfig
from tljax.agents.online_loop import run_online
from tljax.agents.policy import load_shield
from tljax.logic import MTA, encode

REPO = pathlib.Path(__file__).resolve().parents[1]
LETTER_SHIELD = str(REPO / "pretrained" / "letter-shield")
TRUTH = "ab | cd"
LETTER = OnlineConfig(**LETTER_INNER, episodes=16, refit_every=8)
# Every outer-loop field away from its default, over two configs (learn_implied needs clean
# labels, so it moves in the second).
OUTER_MOVED = (
    dict(
        episodes=7, refit_every=3, learner="ilp", learner_max_depth=2, label_noise=0.02,
        max_labels_per_refit=2, query="committee", audit=0.3, audit_schedule="harmonic",
        committee_size=4, committee_noise=0.5, committee_quorum=1, label_budget=9,
        checkpoint_every=3,
    ),
    dict(query="uncertain", learn_implied=True),
)  # fmt: skip


def test_the_inner_loop_reads_no_field_of_the_outer_loop():
    defaults = OnlineConfig()
    moved = {name for changes in OUTER_MOVED for name in changes}
    assert moved == set(OUTER_LOOP_FIELDS)
    for changes in OUTER_MOVED:
        for name, value in changes.items():
            assert getattr(defaults, name) != value, name
    network, shield_params, shield_config = load_shield(LETTER_SHIELD)
    truth = MTA.parse(TRUTH, "abcdefgh", max_depth=shield_config.max_depth)
    task = encode(truth, max_paths=len(truth.paths), max_depth=shield_config.max_depth)

    def jaxprs(config):
        """The jaxprs (text and constants) of the agent's init, step and set_constraint."""
        agent = make_online(config, network, shield_config, task)
        key = jax.random.key(config.seed)
        state = jax.eval_shape(agent.init, key)
        paths = jnp.full((config.max_paths, shield_config.max_depth), -1, jnp.int8)
        active = jnp.bool_(True)
        return [
            jax.make_jaxpr(agent.init)(key),
            jax.make_jaxpr(agent.step)(state, shield_params),  # what a chunk scans
            jax.make_jaxpr(agent.set_constraint)(state, paths, active),
        ]

    base = jaxprs(LETTER.inner_loop())
    for changes in OUTER_MOVED:
        config = LETTER.replace(**changes)
        assert config.inner_loop() == LETTER.inner_loop()
        for closed, expected in zip(jaxprs(config), base, strict=True):
            assert str(closed.jaxpr) == str(expected.jaxpr)
            assert len(closed.consts) == len(expected.consts)
            for a, b in zip(closed.consts, expected.consts, strict=True):
                np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_inner_loop_keeps_the_inner_fields_and_resets_the_outer_ones():
    config = LETTER.replace(method="known", seed=3, **OUTER_MOVED[0])
    inner = config.inner_loop()
    for field in dataclasses.fields(OnlineConfig):
        expected = field.default if field.name in OUTER_LOOP_FIELDS else getattr(config, field.name)
        assert getattr(inner, field.name) == expected, field.name


def test_a_second_online_run_of_one_inner_loop_lowers_no_chunk(tmp_path):
    config = LETTER
    programs.clear()  # so that the first run lowers its chunk (compiled by test_online.py too)
    with lowered() as first:
        a = run_online(config, LETTER_SHIELD, TRUTH, str(tmp_path / "a"), progress=False)
    assert "jit(chunk)" in first
    with lowered() as second:
        b = run_online(config.replace(episodes=32, refit_every=16), LETTER_SHIELD, TRUTH,
                       str(tmp_path / "b"), progress=False)  # fmt: skip
    assert "jit(chunk)" not in second
    assert b["episodes"] == 32 and a["episodes"] == 16
    shield_config = load_shield(LETTER_SHIELD)[2]
    truth = MTA.parse(TRUTH, "abcdefgh", max_depth=shield_config.max_depth)
    assert programs.online_program(config.replace(episodes=5), shield_config, truth) is (
        programs.online_program(config, shield_config, truth)
    )
    assert programs.online_program(config.replace(seed=1), shield_config, truth) is not (
        programs.online_program(config, shield_config, truth)
    )
