"""Where a shield's training success and its held-out evaluation part: one factor at a time.

The in-loop evaluation is greedy, on fresh layouts, on unseen (held-out) tasks. Training episodes
differ in three ways: epsilon-greedy actions, layouts from the pre-sampled training pool, and
training tasks (seen paths, plus a share of shorter ones). This script evaluates a checkpoint at
one level under each combination it lists, on the same number of episodes, and for greedy runs
also reports the shares of failed episodes that end, over their last 8 steps, moving back and
forth between two cells or standing still (pushing into a wall or a locked door): the failures
of a deterministic policy whose Q-values rank actions the wrong way round. The policy is the
shield's (``Trainer.rollout``): with the run's ``mask_blocked_actions`` it never stands still.
Prints one JSON line per row.

Usage::

    python experiments/diagnostics/maze_eval_gap.py RUN_DIR [--level 2] [--episodes 512] [--seed 7]
"""

from __future__ import annotations

import argparse
import json
import os

import jax
import jax.numpy as jnp
import numpy as np

from tljax.agents import checkpoint
from tljax.agents.config import PretrainConfig
from tljax.agents.curriculum import sample_test_task
from tljax.agents.pretrain import make_env, make_train, training_env_params

LOOP_STEPS = 8


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run_dir", help="a pretrain --out dir")
    parser.add_argument("--level", type=int, default=2)
    parser.add_argument("--episodes", type=int, default=512)
    parser.add_argument("--seed", type=int, default=7)
    args = parser.parse_args()
    params, meta = checkpoint.restore_params(os.path.join(args.run_dir, "checkpoints"))
    config = PretrainConfig.from_dict(meta["config"])
    if not 1 <= args.level <= config.top_level:
        raise ValueError(f"--level must be in 1..{config.top_level}, got {args.level}")
    trainer = make_train(config.replace(layout_pool_size=0))
    env, fresh = make_env(config.env, config.max_episode_steps)
    pool = training_env_params(env, fresh, config.layout_pool_size, config.seed)
    n, num_letters = args.episodes, int(env.num_letters)

    def test_task(key):
        return sample_test_task(
            key, jnp.int32(args.level), num_letters=num_letters, max_paths=config.max_paths,
            max_depth=config.max_depth, min_paths=config.min_paths,
            max_num_paths=config.max_num_paths, held_out_only=config.holdout,
        )  # fmt: skip

    def train_task(key):
        return trainer.sample_level_task(key, jnp.int32(args.level))

    def run(env_params, sampler, epsilon, key):
        k_reset, k_task, k_run = jax.random.split(key, 3)
        obs, state = jax.vmap(env.reset, in_axes=(0, None))(
            jax.random.split(k_reset, n), env_params
        )
        task = jax.vmap(sampler)(jax.random.split(k_task, n))
        done, states = trainer.rollout(params, k_run, obs, state, task, env_params, epsilon)
        positions = states.position  # [T, n, 2]
        tail = positions[-LOOP_STEPS:]  # [L, n, 2]
        looping = jnp.all(tail == positions[-LOOP_STEPS - 2 : -2], axis=(0, 2))
        still = jnp.all(tail == tail[:1], axis=(0, 2))  # pushing into a wall or locked door
        return done, looping & ~still, still

    run = jax.jit(run, static_argnums=(1,))
    rows = [
        ("held-out tasks, fresh layouts, greedy (the in-loop evaluation)", fresh, test_task, 0.0),
        ("held-out tasks, fresh layouts, epsilon 0.05", fresh, test_task, 0.05),
        ("held-out tasks, training pool layouts, greedy", pool, test_task, 0.0),
        ("training tasks, fresh layouts, greedy", fresh, train_task, 0.0),
        ("training tasks, training pool layouts, epsilon 0.05 (training episodes)", pool,
         train_task, 0.05),
    ]  # fmt: skip
    key = jax.random.key(args.seed)
    for name, env_params, sampler, epsilon in rows:
        done, looping, still = map(np.asarray, run(env_params, sampler, jnp.float32(epsilon), key))
        failed = ~done
        share = (lambda x, f=failed: round(float(x[f].mean()), 3) if f.any() else None)
        print(json.dumps({
            "experiment": "maze_eval_gap", "level": args.level, "episodes": n, "seed": args.seed,
            "level_reached": meta.get("level"), "row": name,
            "success": round(float(done.mean()), 3),
            "failed_moving_between_two_cells": share(looping),
            "failed_standing_still": share(still),
        }))  # fmt: skip


if __name__ == "__main__":
    main()
