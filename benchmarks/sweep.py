"""Throughput of a sweep (``python -m tljax sweep``) against the same configs run one by one.

``--members`` members of the env's default config, differing in the learning rate and the seed
(two rates, ``members / 2`` seeds), train in one vmapped chunk (:mod:`tljax.agents.sweep`); the
same configs then run one after another as single runs (``make_train``), in the same process.
Both first run ``--warmup`` iterations (past ``learning_starts``, untimed), then the median of
``--repeats`` timed chunks of ``--chunk`` iterations. With ``--devices 2`` (which forces two CPU
devices through ``XLA_FLAGS``) the sweep is also timed with its members split over both.

Prints JSON lines: one per mode with the summed env steps/s, the per-member seconds per
iteration and the compile time (apart), then a ``ratio`` line.

``--compile-members 1 2 4 8`` instead times only the compile of
the sweep's chunk at each member count (seeds swept), one line each.

Usage: python benchmarks/sweep.py [--env Letter-7x7] [--members 8] [--chunk 500] [--devices 2]
       python benchmarks/sweep.py --compile-members 1 2 4 8
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time


def parse_args() -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="Letter-7x7")
    parser.add_argument("--members", type=int, default=8)
    parser.add_argument("--chunk", type=int, default=500, help="iterations per timed chunk")
    parser.add_argument("--warmup", type=int, default=100, help="untimed iterations first")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--devices", type=int, default=1, help="also time over this many devices")
    parser.add_argument("--compile-members", type=int, nargs="+", default=None, metavar="M",
                        help="instead: only the sweep's compile time at each member count")
    return parser.parse_args()


ARGS = parse_args()
if ARGS.devices > 1:  # before jax is imported
    os.environ["XLA_FLAGS"] = (
        os.environ.get("XLA_FLAGS", "") + f" --xla_force_host_platform_device_count={ARGS.devices}"
    )

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

from tljax.agents import sweep  # noqa: E402
from tljax.agents.config import default_config  # noqa: E402
from tljax.agents.pretrain import make_train  # noqa: E402
from tljax.agents.sweep_spec import parse_spec  # noqa: E402


def timed(fn, state, *args) -> tuple[object, list[float]]:
    """``state`` after the warmup and the timed chunks, and each timed chunk's seconds."""
    state, _ = fn(state, *args, jnp.int32(ARGS.warmup))
    jax.block_until_ready(state)
    seconds = []
    for _ in range(ARGS.repeats):
        t0 = time.perf_counter()
        state, _ = fn(state, *args, jnp.int32(ARGS.chunk))
        jax.block_until_ready(state)
        seconds.append(time.perf_counter() - t0)
    return state, seconds


def sweep_row(spec, devices: int) -> dict:
    parts = sweep.prepare(spec)
    setup, pools, axes, seeds = parts.setup, parts.pools, parts.pool_axes, parts.seeds
    mesh = sweep.member_mesh(len(seeds), devices)
    state = parts.init()
    if mesh is not None:
        state, pools = sweep.place(state, mesh), sweep.place(pools, mesh, axes)
    t0 = time.perf_counter()
    size = max(ARGS.chunk, ARGS.warmup)
    fn = jax.jit(sweep.make_sweep_chunk(setup, size, axes, mesh), donate_argnums=0)
    fn = fn.lower(state, pools, jnp.int32(size)).compile()
    compile_s = time.perf_counter() - t0
    _, seconds = timed(lambda s, n: fn(s, pools, n), state)
    median = statistics.median(seconds)
    steps = ARGS.chunk * spec.base.num_envs * len(seeds)
    return {"mode": f"sweep_{devices}dev", "members": len(seeds), "compile_s": round(compile_s, 1),
            "seconds": [round(s, 3) for s in seconds], "env_steps_per_s": round(steps / median, 1),
            "member_ms_per_iteration": round(1e3 * median / ARGS.chunk / len(seeds), 3),
            }  # fmt: skip


def sequential_row(spec) -> dict:
    total, compile_s = 0.0, 0.0
    size = max(ARGS.chunk, ARGS.warmup)
    for config in spec.configs:
        trainer = make_train(config)
        state = jax.jit(trainer.init)(jax.random.key(config.seed))
        t0 = time.perf_counter()
        fn = jax.jit(trainer.make_chunk(size), donate_argnums=0)
        fn = fn.lower(state, jnp.int32(size)).compile()
        compile_s += time.perf_counter() - t0
        _, seconds = timed(fn, state)
        total += statistics.median(seconds)
    steps = ARGS.chunk * spec.base.num_envs * len(spec.configs)
    return {"mode": "sequential", "members": len(spec.configs), "compile_s": round(compile_s, 1),
            "env_steps_per_s": round(steps / total, 1),
            "member_ms_per_iteration": round(1e3 * total / ARGS.chunk / len(spec.configs), 3),
            }  # fmt: skip


def compile_rows() -> None:
    """The sweep chunk's compile time at each of ``--compile-members``."""
    for members in ARGS.compile_members:
        spec = parse_spec({"env": ARGS.env, "grid": {"seed": list(range(members))}})
        parts = sweep.prepare(spec)
        state = jax.eval_shape(parts.init_fn(), parts.values, parts.pools)
        t0 = time.perf_counter()
        jax.jit(sweep.make_sweep_chunk(parts.setup, ARGS.chunk, parts.pool_axes)).lower(
            state, parts.pools, jnp.int32(ARGS.chunk)
        ).compile()
        seconds = round(time.perf_counter() - t0, 1)
        row = {"env": ARGS.env, "mode": "compile", "members": members, "compile_s": seconds}
        print(json.dumps(row), flush=True)


def main() -> None:
    if ARGS.compile_members:
        compile_rows()
        return
    if ARGS.members % 2:
        sys.exit("--members must be even (two learning rates)")
    base = default_config(ARGS.env)
    spec = parse_spec({
        "env": ARGS.env, "base": {"chunk_iterations": ARGS.chunk},
        "grid": {"learning_rate": [base.learning_rate, base.learning_rate / 2],
                 "seed": list(range(ARGS.members // 2))},
    })  # fmt: skip
    rows = [sweep_row(spec, 1)]
    if ARGS.devices > 1:
        rows.append(sweep_row(spec, ARGS.devices))
    rows.append(sequential_row(spec))
    common = {"env": ARGS.env, "chunk": ARGS.chunk, "num_envs": base.num_envs,
              "backend": jax.default_backend()}  # fmt: skip
    for row in rows:
        print(json.dumps({**common, **row}), flush=True)
    by_mode = {row["mode"]: row["env_steps_per_s"] for row in rows}
    ratio = {
        f"{mode}_over_sequential": round(speed / by_mode["sequential"], 3)
        for mode, speed in by_mode.items() if mode.startswith("sweep")
    }  # fmt: skip
    if ARGS.devices > 1:  # the same sweep over several devices against one
        ratio[f"{ARGS.devices}dev_over_1dev"] = round(
            by_mode[f"sweep_{ARGS.devices}dev"] / by_mode["sweep_1dev"], 3
        )
    print(json.dumps({**common, "mode": "ratio", **ratio}), flush=True)


if __name__ == "__main__":
    main()
