"""Test-session settings.

Most of the suite's time is XLA compiling the tiny training configs, and their programs then
run for well under a second. Two XLA flags make that compile cheaper:

* LLVM's optimisation level 0 halves the compile time of a training step (29.7 s to 14.8 s on 2
  cores, beside a training run) and about doubles its run time; the default suite went from
  621 s to 436 s on a fresh clone. It changes no floating-point semantics (no fast math either
  way).
* ``--xla_cpu_use_fusion_emitters=false`` has XLA:CPU emit its fused loops with the older loop
  emitters instead of the MLIR fusion emitters: the tiny config's chunk compiles in 4.8 s
  instead of 9.8 s, and test_shield_branch.py with test_shield_masking.py took 160 s instead of
  247 s from an empty cache (2026-12-20, beside a training run). 60 iterations of the tiny, the
  Letter and the Maze default configs gave the same train states and metrics bit for bit with
  either emitter. Its programs run slower (a Letter update 10.3-10.7 ms against 7.1-7.2, a
  Maze update 66-70 against 56-63, beside a training run), so only the tests use it. The flag
  exists in every jaxlib the project allows (0.6 to 0.10).

Set before any test module imports jax; an ``XLA_FLAGS`` already set by the caller is kept and
extended (a flag it already names is left as it says).

Many tests compile the same programs (a ``pretrain`` or ``run_online`` call reuses an earlier
call's trace only in the same process and for the same config, :mod:`tljax.agents.programs`),
so the session also keeps JAX's persistent compilation cache
in ``.pytest_cache/jax-compile`` (unless ``JAX_COMPILATION_CACHE_DIR`` says otherwise), shared by
the xdist workers: a program compiled once is loaded, not compiled again, by the next call, the
next test or the next run. A cache entry is keyed by the program, the flags and the jax version,
so results do not depend on it. A fresh clone starts with it empty. Every program is cached,
not only those that took over a second to compile (JAX's default): the many small ones are
compiled again by the other worker and by the subprocess tests otherwise. From a fresh clone
that took the default suite's tests from 406 s and 394 s to 353 s and 354 s (2026-12-20, 2
cores, quiet, two runs each way, interleaved; two later fresh clones took 373 s and 391 s),
with about 2000 cache entries (57 MB) against 65 (38 MB).

The fixtures below are the tiny pre-training run (``shield_tiny.TINY``) that
test_shield_train.py, test_shield_branch.py, test_shield_warm_start.py and test_sweep.py share,
built once per test process: the modules an xdist worker runs reuse one trace and one run
(their states are immutable arrays, and the chunk is not donated). They import jax in their
bodies, not here: the xdist controller loads this file too but runs no test, and the jax import
there (4-5 s on 2 cores) came before the workers started.
"""

import os
import pathlib

for _flag in ("--xla_backend_optimization_level=0", "--xla_cpu_use_fusion_emitters=false"):
    if _flag.split("=")[0] not in os.environ.get("XLA_FLAGS", ""):
        os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} {_flag}".strip()
os.environ.setdefault(
    "JAX_COMPILATION_CACHE_DIR",
    str(pathlib.Path(__file__).resolve().parents[1] / ".pytest_cache" / "jax-compile"),
)
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")

import pytest  # noqa: E402


@pytest.fixture(scope="session")
def trainer():
    """``make_train(TINY)``, once per test process (each xdist worker builds its own)."""
    from shield_tiny import TINY

    from tljax.agents.pretrain import make_train

    return make_train(TINY)


@pytest.fixture(scope="session")
def chunk(trainer):
    """The jitted chunk of ``CHUNK`` iterations; it fails a test that traces it twice."""
    import chex
    import jax
    from shield_tiny import CHUNK

    chex.clear_trace_counter()  # the count is per function: start it for this chunk
    return jax.jit(chex.assert_max_traces(trainer.make_chunk(CHUNK), n=1))


@pytest.fixture(scope="session")
def trained(trainer, chunk):
    """States after each chunk and the stacked metrics of an uninterrupted 400-iteration run."""
    import jax
    import jax.numpy as jnp
    import numpy as np
    from shield_tiny import CHUNK, TINY

    state = jax.jit(trainer.init)(jax.random.key(0))
    states, metrics = [state], []
    for _ in range(TINY.total_iterations // CHUNK):
        state, m = chunk(state, jnp.int32(CHUNK))
        states.append(state)
        metrics.append(m)
    return states, jax.tree.map(lambda *x: np.concatenate(x), *metrics)
