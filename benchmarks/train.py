"""Throughput of shield pre-training: env steps/s and gradient updates/s of the jitted chunk.

Prints JSON lines (one dict per line): compile time apart from run time
(``fn.lower(...).compile()``) and the median of ``--repeats`` timed chunks, for the default
config and for peers timed in the same process, interleaved: without HER, acting only (no
updates), with the other n-step setting (4 if the default is one-step, else 1) and with the
other conv strides ((1, 2) if the default is (2, 2), else (2, 2)) and, where the default masks
blocked actions (the Maze), without the mask. Each row has
``ratio_to_default`` (env-step throughput ratio). Figures on a shared 2-core CPU move by +-30%
between runs; compare rows of one run only.

``--conv`` instead times one gradient step of the observation CNN's two layers (batch 128 on the
env's observation) with ``flax.linen.Conv`` and with ``tljax.networks.PatchConv``, inside a
``lax.scan`` and outside one: XLA:CPU runs convolutions inside loops several times slower
(jax-ml/jax#12868), which is why the shield uses ``PatchConv``.

Usage: python benchmarks/train.py [--env Letter-7x7] [--chunk 100] [--repeats 3] [--conv]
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
    parser.add_argument("--conv", action="store_true", help="time nn.Conv vs PatchConv")
    args = parser.parse_args()
    if args.conv:
        conv_rows(args.env, args.repeats)
        return
    base = default_config(args.env).replace(chunk_iterations=args.chunk)
    n_step = 4 if base.n_step == 1 else 1  # n_step > 1: one more target forward pass
    strides = (1, 2) if base.conv_strides == (2, 2) else (2, 2)
    variants = {
        "default": base,
        "no_her": base.replace(her=False),
        f"n_step_{n_step}": base.replace(n_step=n_step),
        f"conv_strides_{strides[0]}_{strides[1]}": base.replace(conv_strides=strides),
        "acting_only": base.replace(learning_starts=10**9),  # updates never start
    }
    if base.mask_blocked_actions:  # the Maze default
        variants["no_action_mask"] = base.replace(mask_blocked_actions=False)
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


def conv_rows(env_name: str, repeats: int, steps: int = 20) -> None:
    """Prints ms per gradient step of the CNN's conv layers, in and out of a scan."""
    import flax.linen as nn

    from tljax.agents.pretrain import make_env
    from tljax.networks import PatchConv

    env, params = make_env(env_name, 64)
    obs = jnp.ones((128, *env.observation_shape(params)), jnp.float32)

    def make(layer):
        class Net(nn.Module):
            @nn.compact
            def __call__(self, x):
                for i, ch in enumerate((16, 32)):
                    x = nn.relu(layer(ch, (3, 3), strides=(2, 2), name=f"Conv_{i}")(x))
                return x.sum()

        return Net()

    layers = {
        "flax_conv": lambda *a, **k: nn.Conv(*a, padding="SAME", **k),
        "patch_conv": PatchConv,
    }
    rows = {}
    for name, layer in layers.items():
        net = make(layer)
        p = net.init(jax.random.key(0), obs)

        def grad_step(p, net=net):
            g = jax.grad(lambda q: net.apply(q, obs))(p)
            return jax.tree.map(lambda a, b: a - 1e-3 * b, p, g)

        in_scan = jax.jit(
            lambda p, f=grad_step: jax.lax.scan(lambda q, _: (f(q), None), p, None, length=steps)[0]
        )
        outside = jax.jit(grad_step)
        jax.block_until_ready((in_scan(p), outside(p)))
        t_scan, t_out = [], []
        for _ in range(repeats):
            t0 = time.perf_counter()
            jax.block_until_ready(in_scan(p))
            t_scan.append((time.perf_counter() - t0) / steps)
            t0 = time.perf_counter()
            for _ in range(steps):
                p_out = outside(p)
            jax.block_until_ready(p_out)
            t_out.append((time.perf_counter() - t0) / steps)
        rows[name] = (statistics.median(t_scan), statistics.median(t_out))
    for name, (t_scan, t_out) in rows.items():
        print(json.dumps({
            "benchmark": "cnn_grad_step",
            "variant": name,
            "env": env_name,
            "batch": 128,
            "repeats": repeats,
            "ms_in_scan": round(1e3 * t_scan, 3),
            "ms_outside_scan": round(1e3 * t_out, 3),
            "in_scan_ratio_to_flax_conv": round(t_scan / rows["flax_conv"][0], 3),
            "device": str(jax.devices()[0]),
        }))  # fmt: skip


if __name__ == "__main__":
    main()
