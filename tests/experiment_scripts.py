"""Loads a script of ``experiments/`` (not a package) as a module, for tests of its pieces."""

from __future__ import annotations

import importlib.util
import pathlib
import sys
from types import ModuleType

EXPERIMENTS = pathlib.Path(__file__).resolve().parents[1] / "experiments"


def load(name: str) -> ModuleType:
    """The module of ``experiments/<name>.py``, as if run from there (``experiments/`` on the
    path)."""
    if str(EXPERIMENTS) not in sys.path:
        sys.path.insert(0, str(EXPERIMENTS))
    spec = importlib.util.spec_from_file_location(name, EXPERIMENTS / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module
