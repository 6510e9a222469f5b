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

Usage: python benchmarks/profile_train.py [--env Letter-7x7 Maze-11x11] [--reps 50] [--repeats 5]
"""

from __future__ import annotations

import argparse
import json
import statistics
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


def profile(env: str, reps: int, repeats: int) -> None:
    config = default_config(env).replace(eval_every=10**9)  # no evaluation inside the timing
    setup, trainer = build_setup(config), make_train(config)
    state = jax.jit(trainer.init)(jax.random.key(0))
    warm = jax.jit(trainer.make_chunk(100))
    while int(state.iteration) * config.num_envs < config.learning_starts + config.batch_size:
        state, _ = warm(state, jnp.int32(100))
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

    def update_body(carry):
        s, key = carry
        key, sub = jax.random.split(key)
        return apply_update(setup, s, sub)[0], key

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
        "update": (update_body, (state, jax.random.key(2))),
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


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", nargs="+", default=["Letter-7x7", "Maze-11x11"])
    parser.add_argument("--reps", type=int, default=50)
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    for env in args.env:
        profile(env, args.reps, args.repeats)


if __name__ == "__main__":
    main()
