"""Maze diagnosis: a shield's level-1 greedy success, split by whether the task needs a key.

A level-1 task needs a key when no letter of its paths can be reached from the start without
passing a locked door (flood fill over the fresh layout). The episodes are fresh layouts (not the
training pool) and tasks drawn like level-1 training tasks; the policy is the shield's greedy one
(``Trainer.rollout``, blocked actions masked when the run's config says so), as in the in-loop
evaluation. Of the failed key-needing episodes it also gives the shares that ended holding no key,
that opened a door, and that ended next to a locked door or next to a key still on the map (the
agent's last cell's four neighbours), and the success rate by the task's optimal number of moves
(breadth-first search over position, held keys and opened doors). Prints one JSON line.

Usage: python experiments/diagnostics/maze_key_split.py RUN_DIR [--episodes 512] [--seed 123]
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
from tljax.agents.pretrain import make_env, make_train
from tljax.envs import maze
from tljax.envs.maze_search import next_letter_behind_door, optimal_steps


def neighbour_codes(state: maze.MazeState) -> jax.Array:
    """int32[4]: the cell codes beside the agent (its frame keeps it on the centre cell)."""
    h, w = state.grid.shape
    rows = jnp.array([h // 2 - 1, h // 2 + 1, h // 2, h // 2])
    cols = jnp.array([w // 2, w // 2, w // 2 - 1, w // 2 + 1])
    return state.grid[rows, cols].astype(jnp.int32)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run_dir", help="a pretrain --out dir")
    parser.add_argument("--episodes", type=int, default=512)
    parser.add_argument("--seed", type=int, default=123)
    args = parser.parse_args()
    params, meta = checkpoint.restore_params(os.path.join(args.run_dir, "checkpoints"))
    config = PretrainConfig.from_dict(meta["config"])
    if not config.env.startswith("Maze"):
        raise ValueError(f"the run's env must be a Maze, got {config.env!r}")
    trainer = make_train(config.replace(layout_pool_size=0))
    env, env_params = make_env(config.env, config.max_episode_steps)
    n, num_letters = args.episodes, int(env.num_letters)
    k_reset, k_task, k_run = jax.random.split(jax.random.key(args.seed), 3)
    obs, state = jax.vmap(env.reset, in_axes=(0, None))(jax.random.split(k_reset, n), env_params)
    task = jax.vmap(trainer.sample_level_task, in_axes=(0, None))(
        jax.random.split(k_task, n), jnp.int32(1)
    )
    behind = jax.vmap(next_letter_behind_door, in_axes=(0, 0, None))  # fresh: no key, no letter
    keyed = np.asarray(jax.jit(behind, static_argnums=2)(state, task, num_letters))

    rollout = jax.jit(trainer.rollout)
    done, states = rollout(params, k_run, obs, state, task, env_params)
    done = np.asarray(done)
    final = jax.tree.map(lambda x: x[-1], states)
    held = np.asarray(final.held_keys.any(-1))  # [n] some key picked up by the end
    doors = maze.door_code(num_letters, 0)
    opened = np.asarray(  # some door opened (a door cell gone from the map) by the end
        (state.grid >= doors).sum((1, 2)) > (final.grid >= doors).sum((1, 2))
    )
    beside = np.asarray(jax.vmap(neighbour_codes)(final))  # [n, 4]
    keys = maze.key_code(num_letters, 0)
    by_door = ((beside >= doors) & (beside < doors + maze.NUM_DOORS)).any(-1)
    by_key = ((beside >= keys) & (beside < keys + maze.NUM_DOORS)).any(-1)
    grids = np.asarray(jax.vmap(maze.absolute_grid)(state))
    starts, letters = np.asarray(state.position), np.asarray(task.paths[:, :, 0])
    dist = np.array([optimal_steps(grids[i], starts[i], letters[i], num_letters)
                     for i in range(n)])  # fmt: skip
    def rate(sel):
        return round(float(done[sel].mean()), 3) if sel.any() else None

    by_distance = {}
    for lo, hi in ((1, 5), (6, 10), (11, 15), (16, 20), (21, 25), (26, 10**6)):
        sel = (dist >= lo) & (dist <= hi)
        by_distance[f"{lo}-{hi}" if hi < 10**6 else f">{lo - 1}"] = {
            "episodes": int(sel.sum()), "needing_key": int((sel & keyed).sum()),
            "success_key": rate(sel & keyed), "success_no_key": rate(sel & ~keyed),
        }  # fmt: skip
    failed_key = keyed & ~done
    share = (lambda x: round(float(x[failed_key].mean()), 3) if failed_key.any() else None)
    print(json.dumps({
        "experiment": "maze_key_split", "run_dir": os.path.basename(os.path.normpath(args.run_dir)),
        "level_reached": meta.get("level"), "episodes": n, "seed": args.seed,
        "success": round(float(done.mean()), 3),
        "share_needing_key": round(float(keyed.mean()), 3),
        "success_no_key": round(float(done[~keyed].mean()), 3),
        "success_key": round(float(done[keyed].mean()), 3),
        "failed_key_tasks_holding_no_key": share(~held),
        "failed_key_tasks_with_a_door_opened": share(opened),
        "failed_key_tasks_ending_beside_a_locked_door": share(by_door),
        "failed_key_tasks_ending_beside_a_key": share(by_key),
        "optimal_steps_median_key": float(np.median(dist[keyed])) if keyed.any() else None,
        "optimal_steps_median_no_key": float(np.median(dist[~keyed])) if (~keyed).any() else None,
        "unsolvable_tasks": int((dist < 0).sum()),
        "success_by_optimal_steps": by_distance,
    }))  # fmt: skip


if __name__ == "__main__":
    main()
