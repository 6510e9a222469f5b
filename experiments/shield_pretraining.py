"""Paper Figure 5: shield pre-training progress for the proposed model and its three ablations.

For every env and variant (``none`` = proposed jraph GNN + HER, ``gcn`` = a different GNN
structure (GCN), ``noher`` = no temporal-logic HER, ``lstm`` = LSTM path encoder) and seed, trains
with the default config of that env (less its weight average, as in the paper) for
``--iterations`` iterations or ``--minutes`` each, whichever comes first, and records after every
chunk: env steps, wall time, curriculum level and the latest in-loop evaluation success (greedy,
fresh layouts, fresh tasks of the current level).
Each run ends with a success-per-level evaluation. Writes ``curves.csv``, ``final.json`` and
``shield_pretraining.png`` (curriculum level and evaluation success vs env steps) to ``--out``.

All seeds of a variant train together as one sweep over the seed (``python -m tljax sweep``,
:mod:`tljax.agents.sweep_runner`; each variant's sweep, with its log, checkpoints and one shield
per seed, in ``OUT/runs/<env>/<variant>``). ``--minutes`` is the budget of one variant, all its
seeds together. The figure shows the median over seeds and their range.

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

import numpy as np

from tljax.agents.config import ABLATIONS, default_config, with_ablation
from tljax.agents.sweep_runner import run_sweep
from tljax.agents.sweep_spec import parse_spec

FIELDS = ("env", "variant", "seed", "iteration", "env_steps", "wall_s", "level", "eval_success",
          "eval_level")  # fmt: skip


def run_variant(
    env: str, variant: str, seeds: list[int], iterations: int, minutes: float, chunk: int,
    final_episodes: int, out: str,
) -> tuple[list[dict], list[dict]]:  # fmt: skip
    """Trains one variant for all ``seeds`` at once, as a sweep over the seed (its outputs in
    ``out/runs/<env>/<variant>``); returns per-chunk rows and the final per-level success of
    each seed."""
    config = with_ablation(default_config(env), variant).replace(
        chunk_iterations=chunk, total_iterations=iterations, minutes=minutes,
        target_success=None,  # the curves run to the budget
        ema_tau=None,  # the trained params are scored, as in the paper (no weight average)
    )  # fmt: skip
    spec = parse_spec({"base": config.to_dict(), "grid": {"seed": seeds}})
    sweep_dir = os.path.join(out, "runs", env, variant)
    results = run_sweep(spec, sweep_dir, final_episodes=final_episodes)
    with open(os.path.join(sweep_dir, "log.csv"), newline="") as f:
        log = list(csv.DictReader(f))
    rows = [
        {
            "env": env, "variant": variant, "seed": seeds[int(r["member"])],
            "iteration": int(r["iteration"]), "env_steps": int(r["env_steps"]),
            "wall_s": float(r["wall_s"]), "level": int(r["level"]),
            "eval_success": float(r["eval_success"]) if float(r["eval_success"]) >= 0 else np.nan,
            "eval_level": int(r["eval_level"]),
        }
        for r in log
    ]  # fmt: skip
    finals = [
        {
            "env": env, "variant": variant, "seed": m["seed"], "iterations": m["iterations"],
            "env_steps": m["env_steps"], "level": m["level"],
            "wall_s_all_seeds": results["train_wall_s"], "num_seeds_vmapped": len(seeds),
            "success_per_level": m["success_per_level"],
        }
        for m in results["members"]
    ]  # fmt: skip
    return rows, finals


def plot(rows: list[dict], path: str) -> None:
    """Curriculum level and evaluation success vs env steps, one column per env: the median over
    seeds as a line, the range over seeds shaded."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    envs = sorted({r["env"] for r in rows})
    fig, axes = plt.subplots(2, len(envs), figsize=(6 * len(envs), 7), squeeze=False)
    for col, env in enumerate(envs):
        for variant in ABLATIONS:
            sel = [r for r in rows if r["env"] == env and r["variant"] == variant]
            seeds = sorted({r["seed"] for r in sel})
            if not sel:
                continue
            steps = sorted({r["env_steps"] for r in sel})
            for row, field in ((0, "level"), (1, "eval_success")):
                table = np.full((len(seeds), len(steps)), np.nan)
                for r in sel:
                    table[seeds.index(r["seed"]), steps.index(r["env_steps"])] = r[field]
                if field == "eval_success":  # carry the latest evaluation forward
                    for t in range(1, len(steps)):
                        gap = np.isnan(table[:, t])
                        table[gap, t] = table[gap, t - 1]
                ok = ~np.isnan(table).any(0)
                x = np.asarray(steps)[ok]
                lo, mid, hi = np.percentile(table[:, ok], [0, 50, 100], axis=0)
                label = f"{variant} ({len(seeds)} seed{'s' if len(seeds) > 1 else ''})"
                (line,) = axes[row, col].plot(x, mid, label=label)
                axes[row, col].fill_between(x, lo, hi, color=line.get_color(), alpha=0.2)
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
    parser.add_argument("--minutes", type=float, default=10.0,
                        help="budget per variant (all seeds together)")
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
            rows, variant_finals = run_variant(env, variant, args.seeds, args.iterations,
                                               args.minutes, args.chunk, args.final_episodes,
                                               args.out)
            all_rows += rows
            finals += variant_finals
            for final in variant_finals:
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
