"""The cost of writing observations alone: ``obs + 1`` on ``uint8[N, *shape]`` in a scan.

A floor for ``benchmarks/envs.py``: whatever an env computes, every step writes its observation.
On XLA's CPU backend the loop emitted for the envs' shapes (``7x7x10``, ``11x11x14``) runs about
4x slower per byte than for the same bytes with a long last axis (``7x70``, ``11x154``, one flat
row); navix's ``8x8x3`` runs at the fast rate. This prints each. One JSON line per shape.

    python benchmarks/obs_write.py [--n 4096] [--steps 100] [--repeats 5]
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import time

import jax
import jax.numpy as jnp

SHAPES = {
    "Letter-7x7": (7, 7, 10),
    "Letter-7x7 rows": (7, 70),
    "Letter-7x7 flat": (490,),
    "Maze-11x11": (11, 11, 14),
    "Maze-11x11 rows": (11, 154),
    "Maze-11x11 flat": (1694,),
    "navix-Empty-8x8": (8, 8, 3),
}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=4096)
    parser.add_argument("--steps", type=int, default=100)
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()

    def write(obs: jax.Array) -> jax.Array:
        def body(obs, step):
            return obs + step.astype(jnp.uint8), None

        obs, _ = jax.lax.scan(body, obs, jnp.arange(args.steps))
        return jnp.sum(obs, dtype=jnp.int32)

    compiled = {}
    for label, shape in SHAPES.items():
        obs = jnp.zeros((args.n, *shape), jnp.uint8)
        compiled[label] = (jax.jit(write).lower(obs).compile(), obs)
    runs: dict[str, list[float]] = {label: [] for label in SHAPES}
    for _ in range(args.repeats):  # interleaved, so drifting load hits all alike
        for label, (fn, obs) in compiled.items():
            start = time.perf_counter()
            jax.block_until_ready(fn(obs))
            runs[label].append(time.perf_counter() - start)
    for label, shape in SHAPES.items():
        seconds = statistics.median(runs[label]) / args.steps
        size = math.prod(shape)
        record = {
            "shape": label,
            "obs_bytes": size,
            "n": args.n,
            "ns_per_env_step": round(seconds / args.n * 1e9, 1),
            "obs_bytes_per_s": round(args.n * size / seconds),
        }
        print(json.dumps(record), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
