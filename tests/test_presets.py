"""Config presets: complete configs shipped in the package, chosen by ``pretrain --preset``."""

import json

import pytest

from tljax.__main__ import build_parser, main
from tljax.agents import checkpoint
from tljax.agents.cli import build_config
from tljax.agents.config import PretrainConfig, default_config, preset_names, read_preset
from tljax.agents.provenance import HOST_ONLY_FIELDS


def args(*argv: str):
    """The parsed ``pretrain`` flags."""
    return build_parser().parse_args(["pretrain", *argv])


def differing(config: PretrainConfig, saved: dict, ignore=()) -> dict:
    saved = {**PretrainConfig().to_dict(), **saved}
    return {
        k: (v, saved[k])
        for k, v in config.to_dict().items()
        if k not in HOST_ONLY_FIELDS and k not in ignore and saved[k] != v
    }


def test_every_preset_is_a_complete_valid_config():
    assert set(preset_names()) >= {"letter", "letter-no-ema", "maze", "maze-log-ema"}
    for name in preset_names():
        config, description = read_preset(name)
        assert isinstance(config, PretrainConfig) and len(description) > 40
    assert default_config("Letter-7x7") == read_preset("letter")[0]
    assert default_config("Maze-11x11") == read_preset("maze")[0]
    assert default_config("Maze-9x9") == read_preset("maze")[0].replace(env="Maze-9x9")


def test_the_committed_shields_configs_are_presets():
    """Each committed shield's saved config is a preset's, host-only fields (budgets, the early
    stop) aside, and the seed for the Maze shield (a preset runs any seed)."""
    for shield, preset, ignore in (
        ("letter-shield", "letter-no-ema", ()),
        ("maze-shield", "maze-log-ema", ("seed",)),
    ):
        _, meta = checkpoint.restore_params(f"pretrained/{shield}/checkpoints")
        assert differing(read_preset(preset)[0], meta["config"], ignore) == {}, shield


def test_preset_then_config_file_then_flags(tmp_path):
    path = tmp_path / "more.json"
    path.write_text(json.dumps({"ema_tau": 2e-4}))
    config = build_config(args("--preset", "maze-log-ema", "--config", str(path), "--seed", "3"))
    expected = read_preset("maze-log-ema")[0].replace(ema_tau=2e-4, seed=3)
    assert config == expected
    assert build_config(args("--preset", "maze", "--env", "Maze-11x11")) == read_preset("maze")[0]


def test_bad_presets_are_value_errors_naming_the_problem(tmp_path):
    with pytest.raises(ValueError, match="unknown preset 'mazes'.*maze-log-ema"):
        build_config(args("--preset", "mazes"))
    with pytest.raises(ValueError, match="preset 'maze' is for Maze-11x11; --env"):
        build_config(args("--preset", "maze", "--env", "Letter-7x7"))
    path = tmp_path / "letter.json"
    path.write_text(json.dumps({"env": "Letter-7x7"}))
    with pytest.raises(ValueError, match="config file's 'env'"):
        build_config(args("--preset", "maze", "--config", str(path)))
    assert main(["pretrain", "--preset", "mazes"]) == 2


def test_list_presets_prints_each_name_and_env(capsys):
    assert main(["pretrain", "--list-presets"]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert [line.split()[0] for line in lines] == list(preset_names())
    assert "(Maze-11x11)" in lines[list(preset_names()).index("maze-log-ema")]
