"""What a sweep's ``vmap`` does to the update's matrix products: one member's cost under ``vmap``.

A sweep steps its members together under ``vmap`` (:mod:`tljax.agents.sweep`), so each product
of the update becomes a batched product, one matrix pair per member. This times, for the
largest products of the Letter and Maze updates (rows x inner x columns, from ``python
benchmarks/profile_train.py --ops``), the product and its two gradient products (what a
training step computes for a dense layer) inside a ``lax.scan``: for one member alone, for
``--members`` members under ``vmap``, and for the same members as separate products in one
program. ``per_member`` is the batched time over ``members`` times the single time: a sweep can
beat running its members one after another only by as much as this falls below 1 (the target of
1.5x needs about 0.67 over the whole update). Interleaved repeats in one process, medians.

Prints JSON lines, one per product.

Usage: python benchmarks/batched_products.py [--members 8] [--repeats 5] [--scan 50]
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import jax
import jax.numpy as jnp

# (env, layer, rows, inner, columns) of the default configs' updates (batch 128, 2 paths).
PRODUCTS = (
    ("Letter-7x7", "head_hidden", 256, 320, 128),
    ("Letter-7x7", "gnn_edge", 2048, 67, 32),
    ("Letter-7x7", "gnn_node", 1280, 64, 32),
    ("Letter-7x7", "conv_0", 2048, 90, 16),
    ("Letter-7x7", "conv_1", 512, 144, 32),
    ("Letter-7x7", "obs_dense", 128, 128, 128),
    ("Maze-11x11", "conv_0_obs", 15488, 126, 16),
    ("Maze-11x11", "conv_0_planes", 30976, 36, 16),
    ("Maze-11x11", "conv_1", 9216, 144, 32),
    ("Maze-11x11", "obs_dense", 256, 1152, 128),
    ("Maze-11x11", "head_hidden", 256, 320, 128),
)


def dense_step(x: jax.Array, w: jax.Array) -> tuple[jax.Array, jax.Array]:
    """``(x, w)`` after one gradient step of ``sum(tanh(x @ w))`` in both: the product and
    both of its gradient products (``x [m, k]``, ``w [k, n]``)."""
    gx, gw = jax.grad(lambda x, w: jnp.tanh(x @ w).sum(), argnums=(0, 1))(x, w)
    return x - 1e-6 * gx, w - 1e-6 * gw


def scanned(step, length: int):
    """``jit``: ``length`` dependent calls of ``x, w = step(x, w)`` in one scan."""

    def run(x, w):
        return jax.lax.scan(lambda c, _: (step(*c), None), (x, w), None, length)[0]

    return jax.jit(run)


def separate(members: int):
    """The members' steps as ``members`` separate products in one program (no batching)."""

    def step(x, w):
        steps = [dense_step(x[i], w[i]) for i in range(members)]
        return jnp.stack([s[0] for s in steps]), jnp.stack([s[1] for s in steps])

    return step


def seconds(fn, *args) -> float:
    t0 = time.perf_counter()
    jax.block_until_ready(fn(*args))
    return time.perf_counter() - t0


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--members", type=int, default=8)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--scan", type=int, default=50, help="steps per timed scan")
    args = parser.parse_args()
    m = args.members
    for env, layer, rows, inner, columns in PRODUCTS:
        kx, kw = jax.random.split(jax.random.key(0))
        x = jax.random.normal(kx, (m, rows, inner), jnp.float32)
        w = 0.1 * jax.random.normal(kw, (m, inner, columns), jnp.float32)
        fns = {
            "single": (scanned(dense_step, args.scan), (x[0], w[0])),
            "vmap": (scanned(jax.vmap(dense_step), args.scan), (x, w)),
            "separate": (scanned(separate(m), args.scan), (x, w)),
        }
        for fn, fn_args in fns.values():
            jax.block_until_ready(fn(*fn_args))  # compile
        times = {name: [] for name in fns}
        for _ in range(args.repeats):
            for name, (fn, fn_args) in fns.items():
                times[name].append(1e3 * seconds(fn, *fn_args) / args.scan)
        ms = {name: statistics.median(t) for name, t in times.items()}
        flop = 3 * 2 * rows * inner * columns  # the product and its two gradient products
        print(json.dumps({
            "benchmark": "batched_products", "env": env, "layer": layer,
            "shape": [rows, inner, columns], "members": m,
            "single_ms": round(ms["single"], 4), "vmap_ms": round(ms["vmap"], 4),
            "separate_ms": round(ms["separate"], 4),
            "per_member": round(ms["vmap"] / m / ms["single"], 3),
            "separate_per_member": round(ms["separate"] / m / ms["single"], 3),
            "single_gflops": round(flop / ms["single"] / 1e6, 1),
            "vmap_gflops": round(m * flop / ms["vmap"] / 1e6, 1),
            "device": str(jax.devices()[0]),
        }), flush=True)  # fmt: skip


if __name__ == "__main__":
    main()
