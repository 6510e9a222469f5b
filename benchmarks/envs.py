"""Random-policy env throughput: tljax Letter/Maze against navix and xminigrid, same process.

Each rollout is one jitted function: ``vmap`` over N envs, ``lax.scan`` over the steps, with
auto-reset. Every step's observation is summed into the carry, so no env can skip building its
observation (a policy would read it). Compile time is measured apart (``lower(...).compile()``);
the run time is the median of ``--repeats`` runs, interleaved across envs. One JSON line per
(env, N), then one line of ratios per N.

    python benchmarks/envs.py                       # N = 1, 64, 1024, 4096, 1000 steps
    python benchmarks/envs.py --devices 2           # shard_map over two CPU devices
    python benchmarks/envs.py --reset pool          # resets drawn from a pre-sampled pool
    python benchmarks/envs.py --reset fresh fresh-select --n 4096 --steps 100  # side by side

``--reset fresh`` (the default) is what a user gets from ``tljax.envs.make`` and
``AutoResetWrapper`` as they are: a fresh layout for every episode, computed only for the envs
that are done (``reset="masked"``). ``fresh-select`` is the plain select, computing a reset for
every env on every step, kept for the side-by-side. Each line also gives the bytes of
observation written per second (``obs_bytes_per_s``), to show the distance to the memory
bandwidth.

Peers: navix ``Navix-Empty-8x8-v0`` (its own auto-reset, symbolic 8x8x3 obs) and xminigrid
``MiniGrid-Empty-8x8`` (``GymAutoResetWrapper``, 7x7x2 egocentric obs), when installed.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--envs", nargs="+", default=["Letter-7x7", "Maze-11x11"])
    parser.add_argument("--n", nargs="+", type=int, default=[1, 64, 1024, 4096])
    parser.add_argument("--steps", type=int, default=1000)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument(
        "--reset",
        nargs="+",
        choices=["fresh", "fresh-select", "pool"],
        default=["fresh"],
        help="fresh: default params, a fresh layout per episode, only done envs reset; "
        "fresh-select: the same, every env's reset computed and selected; "
        "pool: resets drawn from a pre-sampled pool; several are timed in one run",
    )
    parser.add_argument("--pool-size", type=int, default=4096)
    parser.add_argument("--no-peers", action="store_true", help="skip navix and xminigrid")
    parser.add_argument(
        "--devices",
        type=int,
        default=1,
        help="shard the envs over this many CPU devices with shard_map (sets XLA_FLAGS)",
    )
    parser.add_argument(
        "--consume",
        choices=["carry", "sum"],
        default="carry",
        help="carry: every step's observation is written to the scan carry (materialised); "
        "sum: it is also summed into a checksum (read back)",
    )
    parser.add_argument("--seed", type=int, default=0)
    return parser.parse_args(argv)


ARGS = parse_args()
if ARGS.devices > 1:  # must happen before jax is imported
    os.environ["XLA_FLAGS"] = (
        os.environ.get("XLA_FLAGS", "") + f" --xla_force_host_platform_device_count={ARGS.devices}"
    )

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
from jax.sharding import Mesh, PartitionSpec  # noqa: E402

import tljax.envs  # noqa: E402


def generic_rollout(reset, step, num_actions: int, n: int, steps: int, consume: str):
    """``key -> checksum`` running ``steps`` random-policy steps of ``n`` envs in one scan.

    Args:
        reset: ``keys [n] -> (obs [n, ...], env_carry)``.
        step: ``(key, env_carry, actions [n]) -> (obs, env_carry, reward [n])``.
        num_actions: actions are uniform in ``0..num_actions-1``.
        n: number of envs.
        steps: scan length.
        consume: ``"carry"`` keeps each step's obs in the carry (it must be materialised);
            ``"sum"`` also adds it into the checksum.
    """

    def rollout(key: jax.Array) -> jax.Array:
        key_reset, key_loop = jax.random.split(key)
        obs, env_carry = reset(jax.random.split(key_reset, n))

        def body(carry, _):
            env_carry, obs, key, total = carry
            key, key_action, key_step = jax.random.split(key, 3)
            actions = jax.random.randint(key_action, (n,), 0, num_actions)
            obs, env_carry, reward = step(key_step, env_carry, actions)
            total = total + jnp.sum(reward)
            if consume == "sum":
                total = total + jnp.sum(obs, dtype=jnp.int32)
            return (env_carry, obs, key, total), None

        init = (env_carry, obs, key_loop, jnp.float32(0))
        (_, obs, _, total), _ = jax.lax.scan(body, init, None, length=steps)
        return total + jnp.sum(obs, dtype=jnp.int32)

    return rollout


def tljax_rollout(name: str, reset: str, n: int, args: argparse.Namespace, key: jax.Array):
    """Rollout of a tljax env under ``AutoResetWrapper`` (layouts from a pool or fresh)."""
    env, params = tljax.envs.make(name)
    if reset == "pool":
        params = env.make_layout_pool(key, params, args.pool_size)
    env = tljax.envs.AutoResetWrapper(env, reset="select" if reset == "fresh-select" else "masked")

    def reset(keys):
        return jax.vmap(env.reset, in_axes=(0, None))(keys, params)

    def step(key, state, actions):
        obs, state, reward, _, _, _ = jax.vmap(env.step, in_axes=(0, 0, 0, None))(
            jax.random.split(key, n), state, actions, params
        )
        return obs, state, reward

    return generic_rollout(reset, step, env.num_actions, n, args.steps, args.consume)


def navix_rollout(n: int, args: argparse.Namespace):
    """Rollout of navix Empty-8x8 (its step auto-resets)."""
    import navix

    env = navix.make("Navix-Empty-8x8-v0")

    def reset(keys):
        timestep = jax.vmap(env.reset)(keys)
        return timestep.observation, timestep

    def step(key, timestep, actions):
        del key  # navix keeps its key in the state
        timestep = jax.vmap(env.step)(timestep, actions)
        return timestep.observation, timestep, timestep.reward

    return generic_rollout(reset, step, len(env.action_set), n, args.steps, args.consume)


def xminigrid_rollout(n: int, args: argparse.Namespace):
    """Rollout of xminigrid MiniGrid-Empty-8x8 under its GymAutoResetWrapper."""
    import xminigrid
    from xminigrid.wrappers import GymAutoResetWrapper

    env, env_params = xminigrid.make("MiniGrid-Empty-8x8")
    env = GymAutoResetWrapper(env)

    def reset(keys):
        timestep = jax.vmap(env.reset, in_axes=(None, 0))(env_params, keys)
        return timestep.observation, timestep

    def step(key, timestep, actions):
        del key  # xminigrid keeps its key in the state
        timestep = jax.vmap(env.step, in_axes=(None, 0, 0))(env_params, timestep, actions)
        return timestep.observation, timestep, timestep.reward

    return generic_rollout(reset, step, env.num_actions(env_params), n, args.steps, args.consume)


def observation_bytes(label: str, key: jax.Array) -> int:
    """Bytes of one env's observation (shape and dtype as the env returns it), by env name."""
    if label == "navix-Empty-8x8":
        import navix

        env = navix.make("Navix-Empty-8x8-v0")
        obs = jax.eval_shape(lambda k: env.reset(k).observation, key)
    elif label == "xminigrid-Empty-8x8":
        import xminigrid

        env, env_params = xminigrid.make("MiniGrid-Empty-8x8")
        obs = jax.eval_shape(lambda k: env.reset(env_params, k).observation, key)
    else:
        env, params = tljax.envs.make(label)
        obs = jax.eval_shape(lambda k: env.reset(k, params)[0], key)
    return obs.size * obs.dtype.itemsize


def shard(rollout_for_n, n: int, devices: int):
    """Runs ``rollout_for_n(n // devices)`` on each device with shard_map; sums the checksums."""
    if devices == 1:
        return rollout_for_n(n)
    if n % devices:
        raise ValueError(f"--n {n} is not divisible by --devices {devices}")
    mesh = Mesh(jax.devices()[:devices], ("envs",))
    local = rollout_for_n(n // devices)

    def per_device(keys: jax.Array) -> jax.Array:
        return local(keys[0])[None]

    sharded = jax.shard_map(
        per_device,
        mesh=mesh,
        in_specs=PartitionSpec("envs"),
        out_specs=PartitionSpec("envs"),
        check_vma=False,  # the per-device rollout is independent; no collectives
    )
    return lambda key: jnp.sum(sharded(jax.random.split(key, devices)))


def main() -> int:
    args = ARGS
    if args.devices > len(jax.devices()):
        print(f"only {len(jax.devices())} devices", file=sys.stderr)
        return 1
    key = jax.random.key(args.seed)
    peers: list[str] = []
    if not args.no_peers:
        for module, label in (("navix", "navix-Empty-8x8"), ("xminigrid", "xminigrid-Empty-8x8")):
            try:
                __import__(module)
                peers.append(label)
            except ImportError:
                print(json.dumps({"skip": label, "reason": f"{module} not installed"}))
    for n in args.n:
        if n % args.devices:
            continue
        builders = {}
        ours = {}  # label -> (env name, reset)
        for name in args.envs:
            for reset in args.reset:
                label = name if len(args.reset) == 1 else f"{name}[{reset}]"
                ours[label] = (name, reset)
                builders[label] = lambda m, name=name, reset=reset: tljax_rollout(
                    name, reset, m, args, key
                )
        if "navix-Empty-8x8" in peers:
            builders["navix-Empty-8x8"] = lambda m: navix_rollout(m, args)
        if "xminigrid-Empty-8x8" in peers:
            builders["xminigrid-Empty-8x8"] = lambda m: xminigrid_rollout(m, args)
        compiled, compile_s = {}, {}
        obs_bytes = {
            label: observation_bytes(ours[label][0] if label in ours else label, key)
            for label in builders
        }
        for label, build in builders.items():
            fn = jax.jit(shard(build, n, args.devices))
            start = time.perf_counter()
            compiled[label] = fn.lower(key).compile()
            compile_s[label] = time.perf_counter() - start
        runs: dict[str, list[float]] = {label: [] for label in builders}
        for repeat in range(args.repeats):  # interleaved, so drifting load hits all alike
            for label, fn in compiled.items():
                run_key = jax.random.fold_in(key, repeat)
                start = time.perf_counter()
                jax.block_until_ready(fn(run_key))
                runs[label].append(time.perf_counter() - start)
        rates = {}
        for label in builders:
            median = statistics.median(runs[label])
            rates[label] = n * args.steps / median
            record = {
                "env": label,
                "n": n,
                "steps": args.steps,
                "devices": args.devices,
                "reset": ours[label][1] if label in ours else "peer",
                "consume": args.consume,
                "steps_per_s": round(rates[label]),
                "obs_bytes": obs_bytes[label],
                "obs_bytes_per_s": round(rates[label] * obs_bytes[label]),
                "median_s": round(median, 4),
                "runs_s": [round(r, 4) for r in runs[label]],
                "compile_s": round(compile_s[label], 3),
            }
            print(json.dumps(record), flush=True)
        ratios = {"n": n, "devices": args.devices}
        for label in ours:
            for peer in peers:
                ratios[f"{label}/{peer}"] = round(rates[label] / rates[peer], 3)
        if peers:
            print(json.dumps({"ratios": ratios}), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
