"""Property tests over what a user types or writes: constraint text, ``learn``'s JSONL lines, a
``--config`` object for ``pretrain`` and for ``online``. Each is accepted or refused with a
ValueError that says something, never another exception from inside. And a blank argument to
any command is refused by name before the command runs."""

import json

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from json_strategies import json_values

from tljax.agents.config import PretrainConfig
from tljax.agents.online_config import OnlineConfig
from tljax.learn.cli import read_labelled
from tljax.logic import MTA

_json = json_values(max_int=70000, max_text=6)  # ints up to a buffer size


def _accepted_or_refused(fn, *args):
    try:
        return fn(*args)
    except ValueError as error:
        assert str(error), "a ValueError without a message"
        return None


@settings(max_examples=400, deadline=None)
@given(st.text(alphabet="abcxyz|&()F !,_-", max_size=16))
def test_constraint_text(text):
    mta = _accepted_or_refused(MTA.parse, text, "abcdef")
    if mta is not None:
        assert all(set(path) <= set("abcdef") for path in mta.paths)


@settings(max_examples=300, deadline=None)
@given(st.lists(st.one_of(st.text(max_size=12), _json.map(json.dumps)), max_size=4))
def test_learn_jsonl_lines(lines):
    got = _accepted_or_refused(read_labelled, lines)
    if got is not None:
        traces, labels = got
        assert len(traces) == len(labels)


_pretrain_fields = st.sampled_from([f for f in PretrainConfig.__dataclass_fields__] + ["nope"])
_online_fields = st.sampled_from([f for f in OnlineConfig.__dataclass_fields__] + ["nope"])


@settings(max_examples=400, deadline=None)
@given(st.dictionaries(_pretrain_fields, _json, max_size=3))
def test_pretrain_config_object(values):
    config = _accepted_or_refused(PretrainConfig.from_dict, values)
    if config is not None:
        assert PretrainConfig.from_dict(config.to_dict()) == config  # a valid config round-trips


@settings(max_examples=400, deadline=None)
@given(st.dictionaries(_online_fields, _json, max_size=3))
def test_online_config_object(values):
    _accepted_or_refused(OnlineConfig.from_dict, values)



# Each command with the fewest arguments it runs with, then the same with one of them blank.
COMMANDS = [
    (["learn", "--traces", "t.jsonl", "--alphabet", "ab"], ["--alphabet", ""], "--alphabet"),
    (["pretrain"], ["--out", " "], "--out"),
    (["evaluate-shield", "--checkpoint", "shield"], ["--env", ""], "--env"),
    (["export-state", "--checkpoint", "run", "--out", "state"], ["--out", ""], "--out"),
    (["final-eval", "run"], ["final-eval", ""], "run_dir"),
    (["average-shields", "run"], ["average-shields", "run", ""], "run_dirs"),
    (["sweep", "--spec", "sweep.json"], ["--spec", ""], "--spec"),
    (["online"], ["--constraint", "  "], "--constraint"),
]


@pytest.mark.parametrize(("argv", "blank", "flag"), COMMANDS, ids=[c[0][0] for c in COMMANDS])
def test_a_blank_argument_is_named(argv, blank, flag):
    from tljax.__main__ import _empty_argument, build_parser

    parse = build_parser().parse_args
    assert _empty_argument(parse(argv)) is None  # no command's default is blank
    blank_argv = blank if blank[0] == argv[0] else [*argv, *blank]
    assert _empty_argument(parse(blank_argv)) == flag


def test_a_blank_argument_stops_the_command_before_it_writes(tmp_path, monkeypatch, capsys):
    from tljax.__main__ import main

    monkeypatch.chdir(tmp_path)
    assert main(["online", "--out", " ", "--episodes", "16"]) == 2
    assert "tljax online: --out is empty" in capsys.readouterr().err
    assert not list(tmp_path.iterdir())
