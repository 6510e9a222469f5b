"""Where a pre-training iteration's time goes: the iteration, its acting share, one update and
the update's parts, each timed alone at the default config's shapes.

Every piece runs inside a ``lax.scan`` of ``--reps`` calls (the training loop is a scan, and
XLA:CPU compiles some ops differently inside loops), each call depending on the previous one
so nothing is hoisted; the line gives the median over ``--repeats`` scans, in ms per call. The
pieces are separately compiled programs, so they do not add up exactly to the whole: inside the
update XLA fuses across them. Prints JSON lines, one per piece, with ``share_of_update``.

- ``iteration``: one whole iteration (act, store, HER, reset, one update; the periodic
  evaluation excluded); ``acting``: the same without the update (``updates_from`` past the run);
- ``update``: one DQN update (sample, loss and gradient, Adam, target and average);
- ``loss_and_grad``: the loss and its gradient on one fixed batch;
- ``online_forward_backward``: the online network's forward and backward on the batch;
- ``target_forward``: the target network on the next observations (and the n-th next);
- ``cnn_forward_backward`` / ``path_encoder_forward_backward``: the observation CNN (with the
  task planes when the config fuses them) and the path encoder alone, forward and backward;
- ``replay_sample``, ``adam_step``.

``--ops`` instead records one scan of ``--reps`` updates with ``jax.profiler`` and prints where
XLA's compiled update spends its time, op by op: each line is one group of HLO instructions
(fusion kind, output shape, the jax operation they come from) with its summed milliseconds per
update and share. The ops of one update run on both cores at once, so the shares are of the
summed op time (``op_ms_total``, printed with the update's wall time over one timed scan), not of
the wall time. The first line also gives XLA's count of one update's floating-point operations
and bytes accessed (``cost_analysis``). ``--members M`` profiles ``M`` copies of the update under
``vmap``, as a sweep runs its members, with every time per member.

``--matmuls`` instead times the update's largest matrix products alone (outside any loop), in
float32 and with bfloat16 inputs, and prints their GFLOP/s: how far the update's products are
from this CPU's matmul peak (a large square product, also printed).

Usage: python benchmarks/profile_train.py [--env Letter-7x7 Maze-11x11] [--reps 50] [--repeats 5]
       python benchmarks/profile_train.py --ops [--top 25] [--members 8]
       python benchmarks/profile_train.py --matmuls
"""

from __future__ import annotations

import argparse
import collections
import gzip
import json
import pathlib
import re
import statistics
import tempfile
import time

import jax
import jax.numpy as jnp

from tljax.agents.config import default_config
from tljax.agents.losses import apply_update, shield_loss
from tljax.agents.pretrain import make_train
from tljax.agents.replay import replay_sample
from tljax.agents.train_setup import build_setup
from tljax.agents.train_step import step_at
from tljax.logic import TaskState, remaining_suffixes

_suffixes = jax.vmap(remaining_suffixes)


def timed_scan(body, carry, reps: int, repeats: int) -> float:
    """Median ms per call of ``carry = body(carry)`` inside a scan of ``reps`` calls."""
    fn = jax.jit(lambda c: jax.lax.scan(lambda c, _: (body(c), None), c, None, length=reps)[0])
    jax.block_until_ready(fn(carry))  # compile
    seconds = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(carry))
        seconds.append(time.perf_counter() - t0)
    return 1e3 * statistics.median(seconds) / reps


def nudge(params, grads):
    """Parameters moved a hair along ``grads``: the next call depends on this one."""
    return jax.tree.map(lambda p, g: p - 1e-12 * g, params, grads)


def warm_state(env: str):
    """``(config, setup, state)``: the env's default config, trained just past
    ``learning_starts`` so that the replay holds a batch and updates run."""
    config = default_config(env).replace(eval_every=10**9)  # no evaluation inside the timing
    setup, trainer = build_setup(config), make_train(config)
    state = jax.jit(trainer.init)(jax.random.key(0))
    warm = jax.jit(trainer.make_chunk(100))
    while int(state.iteration) * config.num_envs < config.learning_starts + config.batch_size:
        state, _ = warm(state, jnp.int32(100))
    return config, setup, state


def update_body(setup):
    """``(state, key) -> (state, key)``: one DQN update, then a fresh key."""

    def body(carry):
        s, key = carry
        key, sub = jax.random.split(key)
        return apply_update(setup, s, sub)[0], key

    return body


def profile(env: str, reps: int, repeats: int) -> None:
    config, setup, state = warm_state(env)
    net = setup.network
    batch = replay_sample(state.replay, jax.random.key(1), config.batch_size)
    suffixes = _suffixes(TaskState(paths=batch.paths, pointers=batch.pointers))
    next_suffixes = _suffixes(TaskState(paths=batch.paths, pointers=batch.next_pointers))
    obs = batch.obs.astype(jnp.float32)

    def grad_of(fn):
        def body(params):
            return nudge(params, jax.grad(lambda p: fn(p).sum())(params))

        return body

    def cnn(m, o, s):
        if config.task_planes > 0:
            return m.obs_encoder(o, m.plane_encoder(o, m.task_encoder(s)))
        return m.obs_encoder(o)

    def target_body(params):
        out = net.apply(params, batch.next_obs, next_suffixes).sum()
        if config.n_step > 1:
            out = out + net.apply(params, batch.far_obs, next_suffixes).sum()
        return jax.tree.map(lambda p: p + 1e-12 * out, params)

    def sample_body(key):  # every field of the batch is read, so none of the gather is dropped
        b = replay_sample(state.replay, key, config.batch_size)
        total = sum(jnp.sum(x.astype(jnp.float32)) for x in jax.tree.leaves(b))
        return jax.random.fold_in(key, total.astype(jnp.int32))

    def adam_body(carry):
        params, opt_state = carry
        updates, opt_state = setup.optimizer.update(params, opt_state, params)
        return nudge(params, updates), opt_state

    pieces = {
        "iteration": (lambda s: step_at(setup, s, s.iteration)[0], state),
        "acting": (lambda s: step_at(setup, s, s.iteration, 10**9)[0], state),
        "update": (update_body(setup), (state, jax.random.key(2))),
        "loss_and_grad": (
            grad_of(lambda p: shield_loss(setup, p, state.target_params, batch)), state.params
        ),
        "online_forward_backward": (grad_of(lambda p: net.apply(p, batch.obs, suffixes)),
                                    state.params),
        "target_forward": (target_body, state.target_params),
        "cnn_forward_backward": (
            grad_of(lambda p: net.apply(p, obs, suffixes, method=cnn)), state.params
        ),
        "path_encoder_forward_backward": (
            grad_of(lambda p: net.apply(p, suffixes, method=lambda m, s: m.task_encoder(s))),
            state.params,
        ),
        "replay_sample": (sample_body, jax.random.key(3)),
        "adam_step": (adam_body, (state.params, state.opt_state)),
    }  # fmt: skip
    ms = {name: timed_scan(body, carry, reps, repeats) for name, (body, carry) in pieces.items()}
    for name, value in ms.items():
        print(json.dumps({
            "benchmark": "profile_train", "env": env, "piece": name, "ms": round(value, 3),
            "share_of_update": round(value / ms["update"], 3),
            "batch_size": config.batch_size, "num_envs": config.num_envs,
            "task_planes": config.task_planes, "n_step": config.n_step,
            "reps": reps, "repeats": repeats, "device": str(jax.devices()[0]),
        }), flush=True)  # fmt: skip


def hlo_instructions(hlo_text: str) -> dict[str, tuple[str, str]]:
    """``{instruction name: (output shape, jax operation)}`` of a compiled module's text; the
    operation is the metadata's ``op_name`` without the scan's ``while/body`` prefix."""
    out = {}
    for line in hlo_text.splitlines():
        m = re.match(r"\s*(?:ROOT )?%([\w.\-]+) = (\S+) ", line)
        if m:
            op = re.search(r'op_name="([^"]*)"', line)
            name = op.group(1) if op else ""
            out[m.group(1)] = (m.group(2), re.sub(r"^.*?closed_call/", "", name))
    return out


def op_profile(env: str, reps: int, top: int, members: int = 1) -> None:
    """Prints the ``top`` op groups of one update by summed time (see the module doc); with
    ``members > 1``, of one update of that many copies of the state under ``vmap`` (as a sweep
    runs its members), every time then per member."""
    config, setup, state = warm_state(env)
    body = update_body(setup)
    carry = (state, jax.random.key(2))
    if members > 1:
        body = jax.vmap(body)
        carry = (jax.tree.map(lambda x: jnp.stack([x] * members), state),
                 jax.random.split(jax.random.key(2), members))  # fmt: skip
    per = reps * members  # the times below are per update of one member
    fn = jax.jit(lambda c: jax.lax.scan(lambda c, _: (body(c), None), c, None, length=reps)[0])
    compiled = fn.lower(carry).compile()
    jax.block_until_ready(compiled(carry))
    t0 = time.perf_counter()
    jax.block_until_ready(compiled(carry))
    wall_ms = 1e3 * (time.perf_counter() - t0) / per
    with tempfile.TemporaryDirectory() as tmp:
        with jax.profiler.trace(tmp, create_perfetto_trace=True):
            jax.block_until_ready(compiled(carry))
        (trace,) = pathlib.Path(tmp).rglob("*.trace.json.gz")
        events = json.loads(gzip.decompress(trace.read_bytes()))["traceEvents"]
    instructions = hlo_instructions(compiled.as_text())
    cost = jax.jit(body).lower(carry).compile().cost_analysis()  # one update, XLA's count
    cost = cost[0] if isinstance(cost, list) else cost
    us, count = collections.Counter(), collections.Counter()
    for event in events:  # the thunks: events named after an instruction of this module
        if event.get("ph") == "X" and event["name"] in instructions:
            shape, op = instructions[event["name"]]
            group = (re.sub(r"[.\d]+$", "", event["name"]), shape, op)
            us[group] += event.get("dur", 0)
            count[group] += 1
    total = sum(us.values())
    print(json.dumps({
        "benchmark": "profile_ops", "env": env, "piece": "update", "members": members,
        "wall_ms": round(wall_ms, 3), "op_ms_total": round(total / per / 1e3, 3), "reps": reps,
        "gflop": round(cost.get("flops", 0.0) / 1e9 / members, 3),
        "gbytes_accessed": round(cost.get("bytes accessed", 0.0) / 1e9 / members, 3),
        "device": str(jax.devices()[0]),
    }), flush=True)  # fmt: skip
    for (kind, shape, op), t in us.most_common(top):
        print(json.dumps({
            "benchmark": "profile_ops", "env": env, "members": members, "kind": kind,
            "shape": shape, "op": op, "ms": round(t / per / 1e3, 3),
            "share_of_op_time": round(t / total, 3),
            "instructions": count[(kind, shape, op)] // reps,
        }), flush=True)  # fmt: skip


# (rows, inner, columns) of the update's largest products at the default configs: Maze's
# Conv_0 on the observation and on the task planes, its Conv_1 and the CNN's Dense, the head;
# then one large square product for the CPU's peak.
MATMULS = [(15488, 126, 16), (30976, 36, 16), (9216, 144, 32), (256, 1152, 128),
           (256, 320, 128), (4096, 1024, 1024)]  # fmt: skip


def matmul_rates(repeats: int = 20) -> None:
    """Prints the GFLOP/s of each product of :data:`MATMULS`, float32 and bfloat16 inputs."""
    key = jax.random.key(0)
    fn = jax.jit(lambda a, b: jnp.dot(a, b, preferred_element_type=jnp.float32))
    for rows, inner, cols in MATMULS:
        a = jax.random.normal(key, (rows, inner))
        b = jax.random.normal(key, (inner, cols))
        line = {"benchmark": "matmul_rate", "shape": [rows, inner, cols]}
        for dtype in (jnp.float32, jnp.bfloat16):
            args = (a.astype(dtype), b.astype(dtype))
            jax.block_until_ready(fn(*args))
            seconds = []
            for _ in range(repeats):
                t0 = time.perf_counter()
                jax.block_until_ready(fn(*args))
                seconds.append(time.perf_counter() - t0)
            ms = 1e3 * statistics.median(seconds)
            line[f"{jnp.dtype(dtype).name}_ms"] = round(ms, 4)
            line[f"{jnp.dtype(dtype).name}_gflops"] = round(2 * rows * inner * cols / ms / 1e6, 1)
        line["device"] = str(jax.devices()[0])
        print(json.dumps(line), flush=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", nargs="+", default=["Letter-7x7", "Maze-11x11"])
    parser.add_argument("--reps", type=int, default=50)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--ops", action="store_true", help="op-by-op profile of one update")
    parser.add_argument("--top", type=int, default=25, help="--ops: op groups printed")
    parser.add_argument("--members", type=int, default=1,
                        help="--ops: profile this many vmapped copies of the update (a sweep)")
    parser.add_argument("--matmuls", action="store_true", help="GFLOP/s of the update's products")
    args = parser.parse_args()
    if args.matmuls:
        matmul_rates()
        return
    for env in args.env:
        if args.ops:
            op_profile(env, args.reps, args.top, args.members)
        else:
            profile(env, args.reps, args.repeats)


if __name__ == "__main__":
    main()
