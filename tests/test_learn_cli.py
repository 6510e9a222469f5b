"""Tests of the ``learn`` subcommand: JSON-lines in, canonical MTA JSON out, errors as exit 2."""

from __future__ import annotations

import argparse
import importlib.util
import json
import subprocess
import sys

import numpy as np
import pytest

from tljax.learn import cli
from tljax.logic import MTA


def write_traces(path, target: str, alphabet: str, num: int = 512, seed: int = 0) -> None:
    mta = MTA.parse(target, alphabet)
    rng = np.random.default_rng(seed)
    with open(path, "w") as handle:
        for _ in range(num):
            trace = "".join(rng.choice(list(alphabet), rng.integers(1, 9)))
            handle.write(json.dumps({"trace": trace, "label": mta.satisfied_by(trace)}) + "\n")


@pytest.mark.parametrize("method", ["tlnn", "ilp"])
def test_round_trip(tmp_path, method):
    traces, out = tmp_path / "labelled.jsonl", tmp_path / "mta.json"
    write_traces(traces, "adc | ade | bdc | bde", "abcdef")
    code = cli.main(["learn", "--traces", str(traces), "--alphabet", "abcdef", "--out", str(out),
                     "--method", method, "--max-depth", "4"])
    assert code == 0
    result = json.loads(out.read_text())
    assert result["mta"] == "adc | ade | bdc | bde"
    assert result["paths"] == ["adc", "ade", "bdc", "bde"]
    assert MTA.parse(result["ltl"], "abcdef") == MTA.parse(result["mta"], "abcdef")
    assert result["train_accuracy"] == 1.0 and result["num_traces"] == 512


def test_register_sets_func():
    parser = argparse.ArgumentParser()
    cli.register(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["learn", "--traces", "x", "--alphabet", "ab"])
    assert args.func is cli.run and args.method == "tlnn" and args.max_depth == 5


@pytest.mark.parametrize(
    ("lines", "message"),
    [
        (['{"trace": "ab", "label": true}', "not json"], "line 2: not JSON"),
        (['{"trace": "ab"}'], "line 1: expected"),
        (['{"trace": "ab", "label": 1}'], "line 1: label must be true or false"),
        (['{"trace": 5, "label": true}'], "line 1: trace must be a string"),
        (['{"trace": "az", "label": true}'], "unknown letter 'z' at position 1 of trace 0"),
        ([], "empty trace set"),
    ],
)
def test_bad_input_exits_2_with_message(tmp_path, capsys, lines, message):
    traces = tmp_path / "bad.jsonl"
    traces.write_text("\n".join(lines) + "\n")
    code = cli.main(["learn", "--traces", str(traces), "--alphabet", "abc"])
    assert code == 2
    assert message in capsys.readouterr().err


def test_missing_file_exits_2(tmp_path, capsys):
    code = cli.main(["learn", "--traces", str(tmp_path / "none.jsonl"), "--alphabet", "abc"])
    assert code == 2 and "error" in capsys.readouterr().err


@pytest.mark.slow  # a fresh interpreter: jax import plus compilation, ~15 s on this CPU
@pytest.mark.skipif(importlib.util.find_spec("tljax.__main__") is None,
                    reason="tljax/__main__.py (the lead's) is not there yet")
def test_python_dash_m_tljax_learn(tmp_path):
    traces, out = tmp_path / "labelled.jsonl", tmp_path / "mta.json"
    write_traces(traces, "ab", "abc", num=256)
    done = subprocess.run(
        [sys.executable, "-m", "tljax", "learn", "--traces", str(traces), "--alphabet", "abc",
         "--out", str(out), "--method", "ilp", "--max-depth", "3"],
        capture_output=True, text=True, timeout=120,
    )
    assert done.returncode == 0, done.stderr
    assert json.loads(out.read_text())["mta"] == "ab"


def test_error_cost_option_is_passed_and_checked(tmp_path, capsys):
    traces = tmp_path / "labelled.jsonl"
    write_traces(traces, "ab", "abc", num=64)
    parser = argparse.ArgumentParser()
    cli.register(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["learn", "--traces", "x", "--alphabet", "ab"])
    assert args.error_cost is None  # derived from --noise by default
    code = cli.main(["learn", "--traces", str(traces), "--alphabet", "abc", "--noise", "0.02",
                     "--error-cost", "0", "--method", "ilp"])
    assert code == 2 and "error_cost must be a number > 0" in capsys.readouterr().err
