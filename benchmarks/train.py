"""Throughput of shield pre-training: env steps/s and gradient updates/s of the jitted chunk.

Prints JSON lines (one dict per line): compile time apart from run time
(``fn.lower(...).compile()``) and the median of ``--repeats`` timed chunks, for the default
config and for peers timed in the same process, interleaved: without HER, and acting only (no
updates). Each row has ``ratio_to_default`` (env-step throughput ratio). Figures on a shared
2-core CPU move by +-30% between runs; compare rows of one run only.

Usage: python benchmarks/train.py [--env Letter-7x7] [--chunk 100] [--repeats 3]
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import jax
import jax.numpy as jnp

from tljax.agents.config import default_config
from tljax.agents.pretrain import make_train


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="Letter-7x7")
    parser.add_argument("--chunk", type=int, default=100, help="iterations per timed chunk")
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    base = default_config(args.env).replace(chunk_iterations=args.chunk)
    variants = {
        "default": base,
        "no_her": base.replace(her=False),
        "acting_only": base.replace(learning_starts=10**9),  # updates never start
    }
    compiled, states = {}, {}
    for name, config in variants.items():
        trainer = make_train(config)
        state = jax.jit(trainer.init)(jax.random.key(config.seed))
        t0 = time.perf_counter()
        fn = jax.jit(trainer.make_chunk(args.chunk), donate_argnums=0)
        fn = fn.lower(state, jnp.int32(args.chunk)).compile()
        compile_s = time.perf_counter() - t0
        # Warm-up past learning_starts so that timed chunks include gradient updates.
        warm = -(-config.learning_starts // (config.num_envs * args.chunk)) + 1
        for _ in range(warm if name != "acting_only" else 1):
            state, _ = fn(state, jnp.int32(args.chunk))
        jax.block_until_ready(state)
        compiled[name], states[name] = (fn, compile_s, config), state
    times = {name: [] for name in variants}
    for _ in range(args.repeats):  # interleaved
        for name, (fn, _, _) in compiled.items():
            t0 = time.perf_counter()
            states[name], _ = fn(states[name], jnp.int32(args.chunk))
            jax.block_until_ready(states[name])
            times[name].append(time.perf_counter() - t0)
    default_rate = args.chunk * base.num_envs / statistics.median(times["default"])
    for name, (_, compile_s, config) in compiled.items():
        median = statistics.median(times[name])
        steps = args.chunk * config.num_envs / median
        per_iteration = 0 if name == "acting_only" else config.updates_per_iteration
        updates = args.chunk * per_iteration / median
        print(json.dumps({
            "benchmark": "shield_pretrain_chunk",
            "variant": name,
            "env": config.env,
            "num_envs": config.num_envs,
            "batch_size": config.batch_size,
            "chunk_iterations": args.chunk,
            "repeats": args.repeats,
            "compile_s": round(compile_s, 2),
            "median_chunk_s": round(median, 4),
            "env_steps_per_s": round(steps, 1),
            "updates_per_s": round(updates, 1),
            "ratio_to_default": round(steps / default_rate, 3),
            "device": str(jax.devices()[0]),
        }))  # fmt: skip


if __name__ == "__main__":
    main()
