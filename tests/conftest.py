"""Test-session settings.

Most of the suite's time is XLA compiling the tiny training configs, and their programs then
run for well under a second. LLVM's optimisation level 0 halves the compile time of a training
step (29.7 s to 14.8 s on 2 cores, beside a training run) and about doubles its run time; the
default suite went from 621 s to 436 s on a fresh clone. It changes no floating-point semantics
(no fast math either way). Set before any test module imports jax;
an ``XLA_FLAGS`` already set by the caller is kept and extended.
"""

import os

_FLAG = "--xla_backend_optimization_level=0"
if _FLAG.split("=")[0] not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} {_FLAG}".strip()
