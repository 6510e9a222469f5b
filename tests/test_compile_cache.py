"""The command line keeps JAX's persistent compilation cache (:mod:`tljax.compile_cache`):
where it goes, the switch that turns it off, and JAX's own variable winning."""

import os
import pathlib
import subprocess
import sys

import pytest

from tljax.__main__ import main
from tljax.compile_cache import cache_dir

REPO = pathlib.Path(__file__).resolve().parents[1]


def test_cache_dir_follows_the_environment(tmp_path):
    home = os.path.join(os.path.expanduser("~"), ".cache", "tljax", "jax-compile")
    assert cache_dir({}) == home
    assert cache_dir({"XDG_CACHE_HOME": "/x"}) == os.path.join("/x", "tljax", "jax-compile")
    assert cache_dir({"TLJAX_COMPILE_CACHE": str(tmp_path)}) == str(tmp_path)
    assert cache_dir({"TLJAX_COMPILE_CACHE": "off"}) is None
    assert cache_dir({"TLJAX_COMPILE_CACHE": " OFF "}) is None
    assert cache_dir({"JAX_COMPILATION_CACHE_DIR": "/j", "TLJAX_COMPILE_CACHE": "/t"}) is None


def test_a_cache_that_is_a_file_is_refused_by_name(tmp_path, monkeypatch, capsys):
    afile = tmp_path / "afile"
    afile.write_text("kept")
    with pytest.raises(ValueError, match="TLJAX_COMPILE_CACHE=.*afile.* is not a directory"):
        cache_dir({"TLJAX_COMPILE_CACHE": str(afile)})
    monkeypatch.delenv("JAX_COMPILATION_CACHE_DIR", raising=False)
    monkeypatch.setenv("TLJAX_COMPILE_CACHE", str(afile))
    out = tmp_path / "state"
    assert main(["export-state", "--checkpoint", str(tmp_path / "run"), "--out", str(out)]) == 2
    assert "TLJAX_COMPILE_CACHE" in capsys.readouterr().err
    assert afile.read_text() == "kept" and not out.exists()  # refused before anything ran


@pytest.mark.slow  # a fresh interpreter: the jax import and a compile, ~12 s on this CPU
def test_the_command_line_stores_its_programs_under_xdg_cache_home(tmp_path):
    env = {k: v for k, v in os.environ.items()
           if k not in ("JAX_COMPILATION_CACHE_DIR", "TLJAX_COMPILE_CACHE")}  # fmt: skip
    env.update(XDG_CACHE_HOME=str(tmp_path), JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0")
    done = subprocess.run(
        [sys.executable, "-m", "tljax", "evaluate-shield", "--checkpoint",
         str(REPO / "pretrained" / "letter-shield"), "--level", "1", "--episodes", "4"],
        capture_output=True, text=True, env=env, cwd=tmp_path, timeout=600,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    stored = os.listdir(tmp_path / "tljax" / "jax-compile")
    assert any(name.startswith("jit_evaluate") for name in stored), stored
