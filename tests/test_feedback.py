"""The feedback package: the labels file, the three oracles and the episode picture."""

from __future__ import annotations

import io
import json
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tljax.envs import DOWN, LEFT, RIGHT, UP, LetterLayout, make
from tljax.feedback import (
    Episode,
    FileOracle,
    LabelRecord,
    LabelsWriter,
    SimulatedOracle,
    TerminalOracle,
    ascii_episode,
    read_labels,
    truncate_labels,
)
from tljax.feedback.oracles import HINT, PROMPT
from tljax.logic import MTA

ALPHABET = "abcdefgh"
RECORDS = [
    LabelRecord(episode=0, trace="abca", label=True, source="simulated"),
    LabelRecord(episode=1, trace="", label=False, source="person"),
    LabelRecord(episode=2, trace="hh", label=None, source="person"),
    LabelRecord(episode=3, trace="ab", label=True, source="file"),
]


def write_lines(path, lines):
    path.write_text("".join(line + "\n" for line in lines), encoding="utf-8")
    return path


# --- The labels file -----------------------------------------------------------------------


def test_labels_round_trip_and_json_form(tmp_path):
    path = tmp_path / "run" / "deep" / "labels.jsonl"  # folders are created
    with LabelsWriter(path) as writer:
        for record in RECORDS[:2]:
            writer.append(record)
    with LabelsWriter(path) as writer:  # a second writer appends, keeping the first two
        for record in RECORDS[2:]:
            writer.append(record)
    assert read_labels(path, ALPHABET) == RECORDS
    first = json.loads(path.read_text().splitlines()[0])
    assert first == {"episode": 0, "trace": "abca", "label": True, "source": "simulated"}
    assert list(first) == ["episode", "trace", "label", "source"]


def test_every_append_is_fsynced(tmp_path, monkeypatch):
    path = tmp_path / "labels.jsonl"
    synced = []
    real_fsync = os.fsync

    def counting_fsync(fd):
        synced.append(fd)
        real_fsync(fd)

    monkeypatch.setattr(os, "fsync", counting_fsync)
    writer = LabelsWriter(path)
    for count, record in enumerate(RECORDS, start=1):
        writer.append(record)
        assert len(synced) == count
        # On disk before close: another reader sees it now.
        assert len(read_labels(path)) == count
    writer.close()


def test_writer_ends_a_hand_written_last_line_first(tmp_path):
    path = tmp_path / "labels.jsonl"
    path.write_text('{"trace": "ab", "label": true}', encoding="utf-8")  # no newline
    with LabelsWriter(path) as writer:
        writer.append(RECORDS[0])
    assert [r.trace for r in read_labels(path)] == ["ab", "abca"]


def test_writer_rejects_records_the_reader_would_refuse(tmp_path):
    with LabelsWriter(tmp_path / "labels.jsonl") as writer:
        for bad in (
            LabelRecord(episode=0, trace="a", label=1, source="person"),
            LabelRecord(episode=-2, trace="a", label=True, source="person"),
            LabelRecord(episode=0, trace="a", label=True, source="oracle"),
        ):
            with pytest.raises(ValueError):
                writer.append(bad)
    assert read_labels(tmp_path / "labels.jsonl") == []


def test_missing_file_and_blank_lines(tmp_path):
    assert read_labels(tmp_path / "absent.jsonl") == []
    path = write_lines(tmp_path / "l.jsonl", ["", '{"trace": "a", "label": false}', "   "])
    assert len(read_labels(path)) == 1


def test_optional_fields_default(tmp_path):
    path = write_lines(
        tmp_path / "hand.jsonl",
        ['{"trace": "ab", "label": true}', '{"trace": "b", "label": null, "episode": 4}'],
    )
    assert read_labels(path, ALPHABET) == [
        LabelRecord(episode=-1, trace="ab", label=True, source="file"),
        LabelRecord(episode=4, trace="b", label=None, source="file"),
    ]


@pytest.mark.parametrize(
    "bad_line, problem",
    [
        ("{not json", "not JSON"),
        ("[1, 2]", "not a JSON object"),
        ('{"trace": "ab", "label": "yes"}', "label"),
        ('{"trace": "ab", "label": 1}', "label"),
        ('{"trace": "ab"}', "missing field 'label'"),
        ('{"label": true}', "missing field 'trace'"),
        ('{"trace": 3, "label": true}', "trace"),
        ('{"trace": "ab", "label": true, "episode": -1}', "episode"),
        ('{"trace": "ab", "label": true, "episode": "3"}', "episode"),
        ('{"trace": "ab", "label": true, "source": "me"}', "source"),
        ('{"trace": "az", "label": true}', "'z'"),
    ],
)
def test_bad_line_names_file_and_line(tmp_path, bad_line, problem):
    path = write_lines(tmp_path / "bad.jsonl", ['{"trace": "a", "label": true}', "", bad_line])
    with pytest.raises(ValueError) as error:
        read_labels(path, ALPHABET)
    message = str(error.value)
    assert message.startswith(f"{path}:3: ") and problem in message


def test_letters_are_checked_only_against_a_given_alphabet(tmp_path):
    path = write_lines(tmp_path / "l.jsonl", ['{"trace": "az", "label": true}'])
    assert read_labels(path)[0].trace == "az"


def test_truncate_keeps_chosen_records_atomically(tmp_path):
    path = tmp_path / "labels.jsonl"
    with LabelsWriter(path) as writer:
        for record in RECORDS:
            writer.append(record)
    kept = truncate_labels(path, lambda record: record.episode < 2)
    assert kept == 2
    assert read_labels(path, ALPHABET) == RECORDS[:2]
    assert sorted(os.listdir(tmp_path)) == ["labels.jsonl"]  # no temp file left
    with LabelsWriter(path) as writer:  # appending after a truncate still works
        writer.append(RECORDS[3])
    assert read_labels(path, ALPHABET) == [*RECORDS[:2], RECORDS[3]]


def test_truncate_hand_written_records_stay_readable(tmp_path):
    path = write_lines(tmp_path / "hand.jsonl", ['{"trace": "ab", "label": true}'])
    assert truncate_labels(path, lambda record: True) == 1
    assert read_labels(path) == [LabelRecord(episode=-1, trace="ab", label=True, source="file")]


def test_truncate_missing_file_and_bad_file(tmp_path):
    assert truncate_labels(tmp_path / "absent.jsonl", lambda record: True) == 0
    assert not (tmp_path / "absent.jsonl").exists()
    path = write_lines(tmp_path / "bad.jsonl", ["{oops"])
    with pytest.raises(ValueError, match=":1: "):
        truncate_labels(path, lambda record: True)
    assert path.read_text() == "{oops\n"


# --- Oracles -------------------------------------------------------------------------------

TRUTH = MTA.parse("ab | c", "abc")
TRACES = ["", "a", "ab", "ba", "c", "aab", "bbb", "acb"]


def test_simulated_oracle_without_noise_is_the_truth():
    oracle = SimulatedOracle(TRUTH)
    labels = [oracle.label(Episode(episode=i, trace=t)) for i, t in enumerate(TRACES)]
    assert labels == [TRUTH.satisfied_by(t) for t in TRACES]
    assert labels == [False, False, True, False, True, True, False, True]
    assert oracle.source == "simulated"


def test_simulated_oracle_noise_rate_and_order_independence():
    episodes = [Episode(episode=i, trace="ab") for i in range(2000)]
    oracle = SimulatedOracle(TRUTH, noise=0.3, seed=7)
    forward = [oracle.label(ep) for ep in episodes]
    flipped = np.mean([label is False for label in forward])
    assert 0.25 <= flipped <= 0.35
    # Another oracle asked in a shuffled order gives every episode the same label.
    order = np.random.default_rng(0).permutation(len(episodes))
    again = SimulatedOracle(TRUTH, noise=0.3, seed=7)
    shuffled = {int(i): again.label(episodes[i]) for i in order}
    assert [shuffled[i] for i in range(len(episodes))] == forward
    other_seed = [SimulatedOracle(TRUTH, noise=0.3, seed=8).label(ep) for ep in episodes]
    assert other_seed != forward


@pytest.mark.parametrize("noise", [-0.1, 0.5, 0.9])
def test_simulated_oracle_rejects_bad_noise(noise):
    with pytest.raises(ValueError, match="noise"):
        SimulatedOracle(TRUTH, noise=noise)


def test_file_oracle_lookup_rules(tmp_path):
    path = write_lines(
        tmp_path / "labels.jsonl",
        [
            '{"episode": 0, "trace": "ab", "label": false, "source": "person"}',
            '{"episode": 1, "trace": "ab", "label": true, "source": "person"}',
            '{"episode": 2, "trace": "c", "label": null, "source": "person"}',
            '{"trace": "c", "label": false}',
            '{"trace": "ba", "label": true}',
        ],
    )
    oracle = FileOracle(path, "abc")
    assert oracle.source == "file"
    assert oracle.label(Episode(episode=0, trace="ab")) is False  # episode + trace match
    assert oracle.label(Episode(episode=1, trace="ab")) is True
    assert oracle.label(Episode(episode=2, trace="c")) is None  # a recorded skip replays
    assert oracle.label(Episode(episode=0, trace="c")) is False  # trace fallback
    assert oracle.label(Episode(episode=9, trace="ab")) is True  # the last label for "ab"
    assert oracle.label(Episode(episode=5, trace="ba")) is True  # episode -1 records count
    assert oracle.label(Episode(episode=1, trace="abc")) is None  # unknown trace
    with pytest.raises(ValueError, match=":1: "):
        FileOracle(path, "a")  # letter 'b' outside the alphabet, at construction
    with pytest.raises(ValueError, match="missing.jsonl' does not exist"):
        FileOracle(tmp_path / "missing.jsonl", "abc")  # not a run with no answers


def terminal(answers):
    """A TerminalOracle reading ``answers`` (EOF after them) and the prompts it printed."""
    answers, prompts, output = iter(answers), [], io.StringIO()

    def input_fn(prompt):
        prompts.append(prompt)
        try:
            return next(answers)
        except StopIteration:
            raise EOFError from None

    return TerminalOracle(input_fn=input_fn, output=output), prompts, output


def test_terminal_oracle_asks_again_after_a_bad_answer():
    oracle, prompts, output = terminal(["x", "U"])
    pictures = []
    episode = Episode(
        episode=4, trace="abca", picture=lambda: pictures.append(1) or "MAP", env_return=1.0
    )
    assert oracle.label(episode) is False
    text = output.getvalue()
    assert text.count(HINT) == 1 and prompts == [PROMPT, PROMPT]
    assert "episode 4" in text and "trace: a b c a" in text and "MAP" in text
    assert pictures == [1]
    assert oracle.source == "person"


@pytest.mark.parametrize("answer, label", [("k", None), (" safe ", True), ("SKIP", None)])
def test_terminal_oracle_answers(answer, label):
    oracle, _, output = terminal([answer])
    assert oracle.label(Episode(episode=0, trace="")) is label
    assert "trace: (no letter entered)" in output.getvalue()
    assert HINT not in output.getvalue()


def test_terminal_oracle_eof_propagates():
    oracle, prompts, output = terminal([])
    with pytest.raises(EOFError):
        oracle.label(Episode(episode=0, trace="a"))
    assert len(prompts) == 1 and HINT not in output.getvalue()


# --- Episode pictures ----------------------------------------------------------------------


def stepped_letters(env, params, state, actions):
    """The letters entered, stepping the env directly."""
    letters, step = [], jax.jit(env.step)
    for action in actions:
        _, state, _, _, _, info = step(jax.random.key(1), state, action, params)
        if int(info["letter"]) >= 0:
            letters.append(chr(ord("a") + int(info["letter"])))
    return " ".join(letters) or "(none)"


def test_ascii_episode_on_a_hand_built_letter_layout():
    env, params = make("Letter-7x7")
    letters = np.full((7, 7), -1, np.int8)
    letters[0, 1] = 0
    layout = LetterLayout(
        letters=jnp.asarray(letters),
        reward_region=jnp.zeros((7, 7), bool).at[5:7, 5:7].set(True),
        agent_start=jnp.asarray([0, 0], jnp.int32),
    )
    state = env.state_from_layout(layout)
    picture = ascii_episode(env, params, state, [RIGHT, RIGHT, DOWN])
    lines = picture.split("\n")
    assert lines[:3] == ["Sa*....", "..E....", "......."]
    assert lines[5] == ".....~~"
    assert lines[-1] == "path: 3 steps, letters entered: a"
    # Wrapping round the torus, the agent back on its start: S wins over E.
    around = ascii_episode(env, params, state, [LEFT, RIGHT])
    assert around.split("\n")[0] == "Sa....*"
    assert "E" not in around


@pytest.mark.parametrize(
    "name, seed, actions",
    [
        ("Letter-7x7", 0, [RIGHT, RIGHT, DOWN, DOWN, LEFT, UP]),
        ("Maze-11x11", 0, [UP, UP, UP, LEFT, LEFT, DOWN, DOWN, RIGHT, RIGHT, RIGHT]),
        ("Maze-11x11", 3, [DOWN, DOWN, RIGHT, RIGHT, UP, UP, UP, LEFT]),
    ],
)
def test_ascii_episode_matches_the_env(name, seed, actions):
    env, params = make(name)
    state = jax.jit(env.reset_state)(jax.random.key(seed), params)
    picture = ascii_episode(env, params, state, actions)
    map_lines = env.render_ascii(state, params).split("\n")[:-1]
    lines = picture.split("\n")
    assert len(lines) - 1 == len(map_lines)
    assert "S" in picture and "@" not in picture
    expected = stepped_letters(env, params, state, actions)
    assert lines[-1] == f"path: {len(actions)} steps, letters entered: {expected}"
    for drawn, start in zip(lines[:-1], map_lines, strict=True):  # only empty cells change
        for new, old in zip(drawn, start, strict=True):
            assert new == old or (old in ".~,@" and new in "*SE")


def test_ascii_episode_maze_keeps_walls_keys_and_letters():
    env, params = make("Maze-11x11")
    state = jax.jit(env.reset_state)(jax.random.key(0), params)
    # From (8, 4): up onto 'a' (7, 4), up, bump the wall at (5, 4), then round onto the key 'x'.
    actions = [UP, UP, UP, LEFT, LEFT, DOWN, DOWN, RIGHT]
    lines = ascii_episode(env, params, state, actions).split("\n")
    assert env.render_ascii(state, params).split("\n")[8] == "#..x@#.b..#"
    assert lines[6][1:5] == ".***" and lines[5][4] == "#"
    assert lines[7][2] == "*" and lines[7][4] == "a"
    assert lines[8] == "#.*xS#.b..#"  # ended on the key: 'x' is kept, no 'E'
    assert lines[-1] == "path: 8 steps, letters entered: a"
