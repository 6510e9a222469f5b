"""Loads a script of ``experiments/`` (not a package) as a module, for tests of its pieces."""

from __future__ import annotations

import importlib.util
import pathlib
import sys
from types import ModuleType

EXPERIMENTS = pathlib.Path(__file__).resolve().parents[1] / "experiments"


def load(name: str) -> ModuleType:
    """The module of ``experiments/<name>.py`` (``name`` may name a subfolder,
    ``diagnostics/maze_probes``), as if run from its folder (which goes on the path)."""
    path = EXPERIMENTS / f"{name}.py"
    if str(path.parent) not in sys.path:
        sys.path.insert(0, str(path.parent))
    spec = importlib.util.spec_from_file_location(path.stem, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module
