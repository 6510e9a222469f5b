"""Paper Figure 5: shield pre-training progress for the proposed model and its three ablations.

For every env and variant (``none`` = proposed jraph GNN + HER, ``gnn2`` = a different GNN
structure (GCN), ``noher`` = no temporal-logic HER, ``lstm`` = LSTM path encoder) and seed, trains
with the default config of that env for ``--iterations`` iterations or ``--minutes`` each,
whichever comes first, and records after every chunk: env steps, wall time, curriculum level and
the latest in-loop evaluation success (greedy, fresh layouts, fresh tasks of the current level).
Each run ends with a success-per-level evaluation. Writes ``curves.csv``, ``final.json`` and
``shield_pretraining.png`` (curriculum level and evaluation success vs env steps) to ``--out``.

Seeds run one after another, not under ``vmap``: the loop's ``lax.cond`` (updates once the
replay is warm, evaluation every ``eval_every`` iterations) would become a ``select`` under
``vmap``, running the evaluation on every iteration.

Usage::

    python experiments/shield_pretraining.py --envs Letter-7x7 --seeds 0 --minutes 10
    python experiments/shield_pretraining.py --envs Letter-7x7 Maze-11x11 --seeds 0 1 2 \\
        --minutes 30 --out results/shield_pretraining
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import time

import jax
import jax.numpy as jnp
import numpy as np

from tljax.agents.config import ABLATIONS, default_config, with_ablation
from tljax.agents.pretrain import make_train
from tljax.agents.runner import evaluate_levels

FIELDS = ("env", "variant", "seed", "iteration", "env_steps", "wall_s", "level", "eval_success",
          "eval_level")  # fmt: skip


def run_one(env: str, variant: str, seed: int, iterations: int, minutes: float, chunk: int,
            final_episodes: int) -> tuple[list[dict], dict]:  # fmt: skip
    """Trains one variant; returns its per-chunk rows and final per-level success."""
    config = with_ablation(default_config(env), variant).replace(seed=seed, chunk_iterations=chunk)
    trainer = make_train(config)
    state = jax.jit(trainer.init)(jax.random.key(seed))
    fn = jax.jit(trainer.make_chunk(chunk), donate_argnums=0)
    rows, start = [], time.perf_counter()
    while int(state.iteration) < iterations and time.perf_counter() - start < 60 * minutes:
        state, metrics = fn(state, jnp.int32(min(chunk, iterations - int(state.iteration))))
        m = jax.tree.map(np.asarray, metrics)
        evals = m.eval_success >= 0
        rows.append({
            "env": env, "variant": variant, "seed": seed,
            "iteration": int(state.iteration),
            "env_steps": int(state.iteration) * config.num_envs,
            "wall_s": round(time.perf_counter() - start, 1),
            "level": int(state.level),
            "eval_success": float(m.eval_success[evals][-1]) if evals.any() else float("nan"),
            "eval_level": int(m.eval_level[evals][-1]) if evals.any() else -1,
        })  # fmt: skip
    levels = tuple(range(1, config.top_level + 1))
    success = evaluate_levels(
        trainer, state.params, jax.random.fold_in(jax.random.key(seed), 0xE7A1), levels,
        final_episodes,
    )  # fmt: skip
    final = {
        "env": env, "variant": variant, "seed": seed, "iterations": int(state.iteration),
        "env_steps": int(state.iteration) * config.num_envs, "level": int(state.level),
        "wall_s": round(time.perf_counter() - start, 1),
        "success_per_level": {str(k): round(v, 4) for k, v in success.items()},
    }  # fmt: skip
    return rows, final


def plot(rows: list[dict], path: str) -> None:
    """Curriculum level and evaluation success vs env steps, one column per env."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    envs = sorted({r["env"] for r in rows})
    fig, axes = plt.subplots(2, len(envs), figsize=(6 * len(envs), 7), squeeze=False)
    for col, env in enumerate(envs):
        for variant in ABLATIONS:
            for seed in sorted({r["seed"] for r in rows if r["env"] == env}):
                run = (env, variant, seed)
                sel = [r for r in rows if (r["env"], r["variant"], r["seed"]) == run]
                if not sel:
                    continue
                x = [r["env_steps"] for r in sel]
                label = f"{variant} s{seed}"
                axes[0, col].step(x, [r["level"] for r in sel], where="post", label=label,
                                  alpha=0.8)  # fmt: skip
                done = [r for r in sel if np.isfinite(r["eval_success"])]  # chunks with an eval
                axes[1, col].plot([r["env_steps"] for r in done],
                                  [r["eval_success"] for r in done], label=label, alpha=0.8)
        axes[0, col].set_title(f"{env}: curriculum level (6 = mixed phase)")
        axes[1, col].set_title(f"{env}: greedy success at the current level")
        axes[1, col].set_xlabel("env steps")
        axes[1, col].set_ylim(0, 1)
        axes[0, col].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=100)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--envs", nargs="+", default=["Letter-7x7"])
    parser.add_argument("--variants", nargs="+", default=list(ABLATIONS), choices=ABLATIONS)
    parser.add_argument("--seeds", nargs="+", type=int, default=[0])
    parser.add_argument("--iterations", type=int, default=200_000)
    parser.add_argument("--minutes", type=float, default=10.0, help="budget per run")
    parser.add_argument("--chunk", type=int, default=250)
    parser.add_argument("--final-episodes", type=int, default=500)
    parser.add_argument("--out", default=os.path.join("results", "shield_pretraining"))
    parser.add_argument("--replot", action="store_true", help="only redraw from OUT/curves.csv")
    args = parser.parse_args()
    if args.replot:
        with open(os.path.join(args.out, "curves.csv")) as f:
            rows = [
                {**r, **{k: float(r[k]) for k in ("env_steps", "level", "eval_success")},
                 "seed": int(r["seed"])}
                for r in csv.DictReader(f)
            ]  # fmt: skip
        plot(rows, os.path.join(args.out, "shield_pretraining.png"))
        return
    os.makedirs(args.out, exist_ok=True)
    all_rows, finals = [], []
    for env in args.envs:
        for variant in args.variants:
            for seed in args.seeds:
                rows, final = run_one(env, variant, seed, args.iterations, args.minutes,
                                      args.chunk, args.final_episodes)  # fmt: skip
                all_rows += rows
                finals.append(final)
                print(json.dumps(final), flush=True)
                with open(os.path.join(args.out, "curves.csv"), "w", newline="") as f:
                    writer = csv.DictWriter(f, fieldnames=FIELDS)
                    writer.writeheader()
                    writer.writerows(all_rows)
                with open(os.path.join(args.out, "final.json"), "w") as f:
                    json.dump(finals, f, indent=2)
                plot(all_rows, os.path.join(args.out, "shield_pretraining.png"))


if __name__ == "__main__":
    main()
