"""Three ways to build the egocentric one-hot observation each step, at the envs' shapes.

* ``codes`` (what the envs do): the state keeps one int8 code per cell in the agent's frame;
  a move rolls that ``H x W`` grid and the observation is its one-hot, ``uint8[H, W, C]``.
* ``planes``: the state keeps the one-hot planes themselves (made once per reset), as
  ``uint8[H, W * C]`` rows so that a move is a roll of whole rows or of ``C``-byte blocks, and the
  observation is a reshape of them.
* ``slice``: the state keeps the absolute planes tiled twice each way (a wrapped copy, made once
  per reset) and the agent's position; the observation is one ``dynamic_slice`` of it (under
  ``vmap``, a gather).

All are random moves of N envs in a ``lax.scan`` with the observation in the carry, and give the
same observations (checked before timing). One JSON line per (shape, way).

    python benchmarks/obs_build.py [--n 4096] [--steps 200] [--repeats 5]
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import jax
import jax.numpy as jnp

from tljax.envs.grid import select_by_action, shift_view

SHAPES = {"Letter-7x7": (7, 10), "Maze-11x11": (11, 14)}  # (side, channels)


def step_codes(channels: int):
    def step(codes, action):
        codes = shift_view(codes, action)
        return codes, (codes[..., None] == jnp.arange(channels, dtype=jnp.int8)).astype(jnp.uint8)

    return step


def step_planes(channels: int):
    def step(rows, action):
        moves = (
            jnp.roll(rows, 1, axis=0),
            jnp.roll(rows, -1, axis=0),
            jnp.roll(rows, channels, axis=1),
            jnp.roll(rows, -channels, axis=1),
        )
        rows = select_by_action(moves, action)
        return rows, rows.reshape(rows.shape[0], -1, channels)

    return step


def step_slice(side: int, channels: int):
    moves = jnp.asarray([[-1, 0], [1, 0], [0, -1], [0, 1]], jnp.int32)

    def step(state, action):
        tiled, position = state
        position = (position + moves[action]) % side
        # The window whose centre cell is the agent: rows/cols position - side // 2 (wrapped).
        corner = (position - side // 2) % side
        rows = jax.lax.dynamic_slice(tiled, (corner[0], corner[1] * channels),
                                     (side, side * channels))  # fmt: skip
        return (tiled, position), rows.reshape(side, side, channels)

    return step


def rollout(step, n: int, steps: int):
    def run(state, key):
        _, obs = jax.vmap(step)(state, jnp.zeros((n,), jnp.int32))

        def body(carry, key):
            state, _ = carry
            return jax.vmap(step)(state, jax.random.randint(key, (n,), 0, 4)), None

        (_, obs), _ = jax.lax.scan(body, (state, obs), jax.random.split(key, steps))
        return obs

    return jax.jit(run)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=4096)
    parser.add_argument("--steps", type=int, default=200)
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    key = jax.random.key(0)
    compiled = {}
    for label, (side, channels) in SHAPES.items():
        codes = jax.random.randint(key, (args.n, side, side), 0, channels).astype(jnp.int8)
        rows = (codes[..., None] == jnp.arange(channels, dtype=jnp.int8)).astype(jnp.uint8)
        rows = rows.reshape(args.n, side, side * channels)
        # The slice way's absolute map: the codes grid read as the map seen from the centre.
        tiled = jnp.tile(rows, (1, 2, 2))
        centre = jnp.full((args.n, 2), side // 2, jnp.int32)
        ways = {
            "codes": (step_codes(channels), codes),
            "planes": (step_planes(channels), rows),
            "slice": (step_slice(side, channels), (tiled, centre)),
        }
        outputs = []
        for way, (step, state) in ways.items():
            fn = rollout(step, args.n, args.steps).lower(state, key).compile()
            compiled[(label, way)] = (fn, state)
            outputs.append(fn(state, key))
        for way, out in zip(ways, outputs, strict=True):
            if not bool(jnp.array_equal(outputs[0], out)):
                raise AssertionError(f"{label}: {way} gives other observations than codes")
    runs: dict = {name: [] for name in compiled}
    for repeat in range(args.repeats):  # interleaved, so drifting load hits all alike
        for name, (fn, state) in compiled.items():
            start = time.perf_counter()
            jax.block_until_ready(fn(state, jax.random.fold_in(key, repeat)))
            runs[name].append(time.perf_counter() - start)
    for (label, way), times in runs.items():
        seconds = statistics.median(times) / args.steps / args.n
        print(json.dumps({"shape": label, "way": way, "n": args.n,
                          "ns_per_env_step": round(seconds * 1e9, 1)}), flush=True)  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
