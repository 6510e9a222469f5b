"""Maze diagnosis: where a shield's greedy episodes of one level fail.

The episodes are those of the held-out evaluation (fresh layouts, tasks from
:func:`tljax.agents.curriculum.sample_test_task` whose paths all have length ``--level``, the
shield's greedy policy through ``Trainer.rollout``), drawn with their own key. It prints one JSON
line with:

- ``segment_success``: for each j, of the episodes that matched j letters of some path, the share
  that matched j + 1 (a task's progress is its most advanced path's pointer). Level-k success is
  their product.
- ``first_letter_alone_success``: the same episodes (layouts, starts, key) with every path cut
  to its first letter, and ``first_letter_paired``, how many episodes reached a first letter with
  the whole task, alone, both or neither: whether the letters after the first change how the
  shield goes for the first.
- ``start_state_values``: on the first ``--value-episodes`` episodes, whole and cut to the first
  letter, at the start state: the true fewest moves d* to satisfy the task (breadth-first search
  over position, held keys, opened doors and path pointers,
  ``tljax.envs.maze_search.steps_to_satisfy``),
  whether the greedy move is an optimal one, and the error of the shield's value in log space,
  log max_a Q - log gamma^(d* - 1) (the true value, with reward 1 on the satisfying move), binned
  by d*.
  One move costs log gamma (-0.051 at gamma 0.95) in it.
- Of the failed episodes: how far they got (``failed_by_progress``), whether the last 16 steps
  repeat with a period of 1 (standing still), 2 (moving between two cells) or 3-8
  (``failed_ending_in_a_cycle``), whether the next letter of every unfinished path is behind a
  locked door from where the agent ended (flood fill through cells that are not walls and not
  doors whose key it does not hold: ``failed_next_letter_behind_a_door``), and whether it ended
  holding a key.

``--any-paths`` draws the paths from all of them, not only the held-out ones (when the run's config
holds some out), to tell a failure to generalise from one of the task's length.

Usage::

    python experiments/diagnostics/maze_level_failures.py RUN_DIR [--level 5] \\
        [--episodes 1000] [--seed 7] [--value-episodes 300] [--any-paths]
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
from tljax.agents.pretrain import make_env, make_train
from tljax.envs import maze
from tljax.envs.maze_search import (
    cycle_period,
    entered_letters,
    next_letter_behind_door,
    start_value_errors,
)
from tljax.logic.encoding import progress_trace, valid_mask

TAIL = 16  # steps at the end of a failed episode searched for a cycle


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run_dir", help="a pretrain --out dir")
    parser.add_argument("--level", type=int, default=5)
    parser.add_argument("--episodes", type=int, default=1000)
    parser.add_argument("--seed", type=int, default=7)
    parser.add_argument("--value-episodes", type=int, default=300,
                        help="of the episodes, how many get the start-state value check")
    parser.add_argument("--any-paths", action="store_true",
                        help="tasks of any paths, not only the held-out ones of the run's config")
    args = parser.parse_args()
    params, meta = checkpoint.restore_params(os.path.join(args.run_dir, "checkpoints"))
    config = PretrainConfig.from_dict(meta["config"])
    if not config.env.startswith("Maze"):
        raise ValueError(f"the run's env must be a Maze, got {config.env!r}")
    if not 1 <= args.level <= config.max_depth:
        raise ValueError(f"--level must be in 1..{config.max_depth}, got {args.level}")
    trainer = make_train(config.replace(layout_pool_size=0))
    env, env_params = make_env(config.env, config.max_episode_steps)
    n, k, num_letters = args.episodes, args.level, int(env.num_letters)
    k_reset, k_task, k_run = jax.random.split(jax.random.key(args.seed), 3)
    obs, state = jax.vmap(env.reset, in_axes=(0, None))(jax.random.split(k_reset, n), env_params)
    task = jax.vmap(lambda key: sample_test_task(
        key, jnp.int32(k), num_letters=num_letters, max_paths=config.max_paths,
        max_depth=config.max_depth, min_paths=config.min_paths,
        max_num_paths=config.max_num_paths, held_out_only=config.holdout and not args.any_paths,
    ))(jax.random.split(k_task, n))  # fmt: skip

    @jax.jit
    def analyse(params, obs, state, task):
        done, states = trainer.rollout(params, k_run, obs, state, task, env_params)
        positions = jnp.swapaxes(states.position, 0, 1)  # [N, T, 2]
        grid0 = jax.vmap(maze.absolute_grid)(state)
        letters = jax.vmap(entered_letters, in_axes=(0, 0, 0, None))(
            grid0, positions, state.position, num_letters)  # fmt: skip
        end = jax.vmap(progress_trace)(task, letters)
        best = jnp.max(jnp.where(valid_mask(end), end.pointers.astype(jnp.int32), 0), -1)
        final = jax.tree.map(lambda x: x[-1], states)
        behind = jax.vmap(next_letter_behind_door, in_axes=(0, 0, None))(final, end, num_letters)
        return done, best, behind, final.held_keys.any(-1), positions[:, -TAIL:]

    done, best, behind, held, tails = map(np.asarray, analyse(params, obs, state, task))
    # The same episodes with each path cut to its first letter (the same shapes: no recompile).
    first_letters = task.replace(paths=task.paths.at[:, :, 1:].set(-1))
    alone = np.asarray(analyse(params, obs, state, first_letters)[0])
    if not (best[done] == k).all():
        raise RuntimeError("the letters rebuilt from the positions disagree with the rollout")
    failed, first = ~done, best >= 1

    start_q = jax.jit(trainer.task_q)
    grids = np.asarray(jax.vmap(maze.absolute_grid)(state))
    starts = np.asarray(state.position)
    value_checks = {}
    for name, tasks in (("whole_task", task), ("first_letter_alone", first_letters)):
        q, rows = np.asarray(start_q(params, obs, tasks)), []
        for i in range(min(args.value_episodes, n)):
            paths = [tuple(int(x) for x in row if x >= 0) for row in np.asarray(tasks.paths[i])
                     if row[0] >= 0]  # fmt: skip
            row = start_value_errors(q[i], grids[i], starts[i], paths, config.gamma, num_letters)
            if row is not None:
                rows.append(row)
        rows = np.array(rows)
        bins = {}
        for lo, hi in ((1, 10), (11, 20), (21, 30), (31, 45), (46, 10**6)):
            sel = (rows[:, 0] >= lo) & (rows[:, 0] <= hi)
            if sel.any():
                bins[f"{lo}-{hi}" if hi < 10**6 else f">{lo - 1}"] = {
                    "episodes": int(sel.sum()),
                    "greedy_not_optimal": round(float(1 - rows[sel, 1].mean()), 3),
                    "log_value_error_mean": round(float(rows[sel, 2].mean()), 3),
                    "log_value_error_sd": round(float(rows[sel, 2].std()), 3),
                }  # fmt: skip
        value_checks[name] = {"episodes": len(rows),
                              "greedy_not_optimal": round(float(1 - rows[:, 1].mean()), 3),
                              "by_optimal_moves": bins}  # fmt: skip
    periods = np.array([cycle_period(t) for t in tails[failed]])
    reached = [(best >= j).sum() for j in range(k + 1)]
    share = (lambda x: round(float(x.mean()), 3) if x.size else None)
    print(json.dumps({
        "experiment": "maze_level_failures",
        "run_dir": os.path.basename(os.path.normpath(args.run_dir)),
        "iteration": meta.get("iteration"), "level": k, "episodes": n, "seed": args.seed,
        "held_out_paths": config.holdout and not args.any_paths,
        "success": round(float(done.mean()), 3),
        "segment_success": [round(float(reached[j + 1] / reached[j]), 3) if reached[j] else None
                            for j in range(k)],  # fmt: skip
        "first_letter_alone_success": round(float(alone.mean()), 3),
        "first_letter_paired": {  # episodes: first letter reached with the whole task / alone
            "both": int((first & alone).sum()), "whole_task_only": int((first & ~alone).sum()),
            "alone_only": int((~first & alone).sum()), "neither": int((~first & ~alone).sum()),
        },
        "failed": int(failed.sum()),
        "failed_by_progress": {str(j): int((best[failed] == j).sum()) for j in range(k)},
        "failed_ending_in_a_cycle": {
            "period_1": share(periods == 1), "period_2": share(periods == 2),
            "period_3_to_8": share(periods >= 3), "none": share(periods == 0),
        },
        "failed_next_letter_behind_a_door": share(behind[failed]),
        "failed_holding_a_key": share(held[failed]),
        "start_state_values": value_checks,
    }))  # fmt: skip


if __name__ == "__main__":
    main()
