"""The replay buffer inside a jitted scan: tljax's own buffer against flashbax's item buffer.

Each timed iteration does what one pre-training iteration does to the replay: add ``num_envs *
n_step`` rows (the transitions that became ready) and sample one batch of ``batch_size``. The
items are the shield's real transitions for ``--env`` (shapes from ``make_train``), the capacity
is the config's. Both buffers run in the same process, compiled apart, interleaved, state
donated; the rows printed are medians over ``--repeats`` chunks of ``--iters`` iterations.

A third row times the HER insert, which only the own buffer can do with static shapes: ``her
episodes x max_episode_steps`` rows of which a random valid prefix per episode is written
(flashbax's ``add`` writes every row it is given).

Prints JSON lines. Usage: python benchmarks/replay.py [--env Maze-11x11] [--iters 200]
[--repeats 5]
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import flashbax as fbx
import jax
import jax.numpy as jnp

from tljax.agents.config import default_config
from tljax.agents.pretrain import make_train
from tljax.agents.replay import replay_add, replay_init, replay_sample


def checksum(tree) -> jax.Array:
    """A scalar that depends on every leaf (keeps XLA from dropping the sample)."""
    return sum(jnp.sum(leaf.reshape(leaf.shape[0], -1)[:, 0], dtype=jnp.float32)
               for leaf in jax.tree.leaves(tree))  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="Maze-11x11")
    parser.add_argument("--iters", type=int, default=200, help="iterations per timed chunk")
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    config = default_config(args.env)
    shapes = jax.eval_shape(make_train(config).init, jax.random.key(0)).replay.items
    example = jax.tree.map(lambda s: jnp.zeros(s.shape[1:], s.dtype), shapes)
    capacity, batch_size = config.buffer_capacity, config.batch_size
    rows = config.num_envs * config.n_step
    her_rows = config.her_episodes_per_iteration * config.max_episode_steps

    def batch_of(n, i):
        return jax.tree.map(lambda x: jnp.broadcast_to(x, (n, *x.shape)) + i.astype(x.dtype),
                            example)  # fmt: skip

    def make_chunk(add, sample):
        """A jittable scan of ``--iters`` iterations of ``add(buf, i, key)`` then ``sample``."""

        def chunk(state, key):
            def body(carry, i):
                buf, acc = carry
                k = jax.random.fold_in(key, i)
                buf = add(buf, i, k)
                return (buf, acc + checksum(sample(buf, k))), None

            return jax.lax.scan(body, state, jnp.arange(args.iters))[0]

        return chunk

    def own_add(buf, i, _):
        return replay_add(buf, batch_of(rows, i), jnp.ones((rows,), bool))

    def own_her_add(buf, i, k):
        length = jax.random.randint(k, (config.her_episodes_per_iteration, 1), 1,
                                    config.max_episode_steps + 1)  # fmt: skip
        valid = (jnp.arange(config.max_episode_steps) < length).reshape(-1)
        return replay_add(buf, batch_of(her_rows, i), valid)

    def own_sample(buf, k):
        return replay_sample(buf, k, batch_size)

    fbx_buffer = fbx.make_item_buffer(
        max_length=capacity, min_length=1, sample_batch_size=batch_size, add_batches=True
    )

    def fbx_add(buf, i, _):
        return fbx_buffer.add(buf, batch_of(rows, i))

    def fbx_sample(buf, k):
        return fbx_buffer.sample(buf, k).experience

    variants = {
        "own": (make_chunk(own_add, own_sample), replay_init(example, capacity)),
        "flashbax_item_buffer": (make_chunk(fbx_add, fbx_sample), fbx_buffer.init(example)),
        "own_her_masked": (make_chunk(own_her_add, own_sample), replay_init(example, capacity)),
    }
    compiled, states = {}, {}
    key = jax.random.key(0)
    for name, (fn, buf) in variants.items():
        state = (buf, jnp.zeros((), jnp.float32))
        t0 = time.perf_counter()
        fn = jax.jit(fn, donate_argnums=0).lower(state, key).compile()
        compile_s = time.perf_counter() - t0
        states[name] = fn(state, key)  # warm-up; also fills the buffer a bit
        jax.block_until_ready(states[name])
        compiled[name] = (fn, compile_s)
    times = {name: [] for name in variants}
    for r in range(args.repeats):
        for name, (fn, _) in compiled.items():
            t0 = time.perf_counter()
            states[name] = fn(states[name], jax.random.fold_in(key, r))
            jax.block_until_ready(states[name])
            times[name].append(time.perf_counter() - t0)
    own = statistics.median(times["own"])
    for name, (_, compile_s) in compiled.items():
        median = statistics.median(times[name])
        print(json.dumps({
            "benchmark": "replay_add_sample_in_scan",
            "variant": name,
            "env": config.env,
            "capacity": capacity,
            "rows_added_per_iteration": her_rows if name == "own_her_masked" else rows,
            "sample_batch_size": batch_size,
            "us_per_iteration": round(1e6 * median / args.iters, 1),
            "ratio_to_own": round(median / own, 3),
            "compile_s": round(compile_s, 2),
            "repeats": args.repeats,
            "backend": jax.default_backend(),
        }))  # fmt: skip


if __name__ == "__main__":
    main()
