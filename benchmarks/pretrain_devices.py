"""Pre-training data-parallel over devices against one device, in one process.

The default config of ``--env`` (``learning_starts`` lowered so that every timed chunk takes its
updates) runs its jitted chunk on one device and with the envs and each update's batch split
over ``--devices`` CPU devices (:mod:`tljax.agents.env_sharding`), interleaved; the median of
``--repeats`` chunks each. One JSON line per setting, then one with the ratio. On a CPU the
devices are the machine's cores presented as several (``--xla_force_host_platform_device_count``,
set here before jax is imported), so they share what one device had to itself.

    python benchmarks/pretrain_devices.py [--env Letter-7x7] [--devices 2] [--chunk 50]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time

parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
parser.add_argument("--env", default="Letter-7x7")
parser.add_argument("--devices", type=int, default=2)
parser.add_argument("--chunk", type=int, default=50, help="iterations per timed chunk")
parser.add_argument("--repeats", type=int, default=5)
ARGS = parser.parse_args()
os.environ["XLA_FLAGS"] = (
    os.environ.get("XLA_FLAGS", "") + f" --xla_force_host_platform_device_count={ARGS.devices}"
)

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

from tljax.agents.config import default_config  # noqa: E402
from tljax.agents.env_sharding import data_parallel, env_mesh  # noqa: E402
from tljax.agents.pretrain import make_train  # noqa: E402


def main() -> int:
    config = default_config(ARGS.env).replace(learning_starts=256, layout_pool_size=1024)
    trainer = make_train(config)
    state = jax.jit(trainer.init)(jax.random.key(0))
    # Past learning_starts, so that every timed chunk runs its updates.
    state, _ = jax.jit(trainer.make_chunk(ARGS.chunk))(state, jnp.int32(ARGS.chunk))
    compiled, states, compile_s = {}, {}, {}
    for devices in (1, ARGS.devices):
        mesh = env_mesh(config.num_envs, devices, config.batch_size)
        placed, kwargs, traced_under = data_parallel(state, mesh)  # as pretrain --devices does
        start = time.perf_counter()
        fn = jax.jit(trainer.make_chunk(ARGS.chunk), **kwargs)
        with traced_under:
            compiled[devices] = fn.lower(placed, jnp.int32(ARGS.chunk), jnp.int32(0)).compile()
        compile_s[devices] = time.perf_counter() - start
        states[devices] = placed
    runs: dict[int, list[float]] = {devices: [] for devices in compiled}
    for _ in range(ARGS.repeats):  # interleaved, so drifting load hits both alike
        for devices, fn in compiled.items():
            start = time.perf_counter()
            out, _ = fn(states[devices], jnp.int32(ARGS.chunk), jnp.int32(0))
            jax.block_until_ready(out)
            runs[devices].append(time.perf_counter() - start)
    rates = {}
    for devices, times in runs.items():
        median = statistics.median(times)
        rates[devices] = ARGS.chunk * config.num_envs / median
        print(json.dumps({
            "env": ARGS.env, "devices": devices, "chunk": ARGS.chunk,
            "env_steps_per_s": round(rates[devices], 1),
            "updates_per_s": round(ARGS.chunk * config.updates_per_iteration / median, 1),
            "median_s": round(median, 4), "runs_s": [round(t, 4) for t in times],
            "compile_s": round(compile_s[devices], 2),
        }), flush=True)  # fmt: skip
    print(json.dumps({"env": ARGS.env, "ratio": round(rates[ARGS.devices] / rates[1], 3)}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
