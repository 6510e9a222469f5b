"""The command line's persistent compilation cache: compiled programs kept on disk across runs.

Compiling is a large share of a short run on a CPU: a 200-iteration Letter ``pretrain`` took
86-91 s, 37-38 s of it compiling its chunk and most of the rest compiling the final evaluation,
and 24-25 s when a previous run had left its programs in JAX's persistent compilation cache
(2-core CPU, 2026-12-24; ``evaluate-shield`` on the Maze shield: 15.5 s against 9.1 s). The cache is
keyed by the program, the XLA flags, the device and the jax version, so a hit never changes a
result. ``python -m tljax`` therefore keeps it, at ``$XDG_CACHE_HOME/tljax/jax-compile``
(``~/.cache/tljax/jax-compile`` without ``XDG_CACHE_HOME``), or at the directory
``TLJAX_COMPILE_CACHE`` names; ``TLJAX_COMPILE_CACHE=off`` turns it off, and a
``JAX_COMPILATION_CACHE_DIR`` set by the user wins (JAX reads it itself). Programs that compile
in under a second are not stored (JAX's ``jax_persistent_cache_min_compile_time_secs``).
Importing tljax as a library changes nothing.
"""

from __future__ import annotations

import os
from collections.abc import Mapping

import jax

OFF = "off"


def cache_dir(environ: Mapping[str, str]) -> str | None:
    """The directory the command line sets, or None: JAX's own variable is set, or it is off.

    Raises:
        ValueError: ``TLJAX_COMPILE_CACHE`` names something that exists and is not a directory.
    """
    if environ.get("JAX_COMPILATION_CACHE_DIR"):
        return None
    chosen = environ.get("TLJAX_COMPILE_CACHE", "").strip()
    if chosen.lower() == OFF:
        return None
    if chosen:
        if os.path.exists(chosen) and not os.path.isdir(chosen):
            raise ValueError(
                f"TLJAX_COMPILE_CACHE={chosen!r} is not a directory: name a directory, or 'off'"
            )
        return chosen
    base = environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(base, "tljax", "jax-compile")


def enable(environ: Mapping[str, str] | None = None) -> str | None:
    """Points JAX's persistent compilation cache at :func:`cache_dir` (before the first compile);
    returns the directory, or None when it left JAX's setting alone."""
    directory = cache_dir(os.environ if environ is None else environ)
    if directory is not None:
        jax.config.update("jax_compilation_cache_dir", directory)
    return directory
