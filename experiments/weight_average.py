"""Scores the uniform average of several shields' parameters (a "model soup": runs branched from
one parent, so their weights lie in one basin; each run's checkpoint ``params`` item, its online
parameters or, for a run with ``ema_tau``, their moving average) with a run's final evaluation:
greedy held-out success per level on the episodes of ``results.json`` for the first run's seed
(or for ``--seed``, episodes no run was chosen on), so a soup and each ingredient (one RUN_DIR
alone) are scored on the same episodes. ``--save DIR`` writes the soup as a shield (params and
meta, no train state) that ``evaluate-shield --checkpoint DIR`` and the online phase read, and
the printed line as ``DIR/results.json``.
Prints one JSON line.

Usage: python experiments/weight_average.py RUN_DIR [RUN_DIR ...] [--episodes 2000] [--seed S]
       [--save DIR]
"""

from __future__ import annotations

import argparse
import json
import os

import jax

from tljax.agents import checkpoint
from tljax.agents.config import PretrainConfig
from tljax.agents.pretrain import make_train
from tljax.agents.runner import final_evaluation
from tljax.networks import stack_params


def average(trees: list) -> object:
    """The leaf-wise mean of parameter pytrees of one structure.

    Raises:
        ValueError: the trees differ in structure or in a leaf's shape.
    """
    return jax.tree.map(lambda x: sum(x) / len(x), stack_params(trees))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run_dirs", nargs="+", help="pretrain --out dirs of one network shape")
    parser.add_argument("--episodes", type=int, default=2000)
    parser.add_argument("--seed", type=int, default=None, help="default: the first run's seed")
    parser.add_argument("--save", default=None, help="write the soup as a shield here")
    args = parser.parse_args()
    out = None if args.save is None else os.path.join(args.save, "checkpoints")
    restored = [checkpoint.restore_params(os.path.join(d, "checkpoints")) for d in args.run_dirs]
    first = restored[0][1]["config"]
    for d, (_, meta) in zip(args.run_dirs, restored, strict=True):
        for field in ("env", "mask_blocked_actions"):
            if meta["config"][field] != first[field]:
                raise ValueError(f"run {d!r} has config field {field!r} unlike the first run's")
    differ = sorted({f for _, m in restored for f in first if m["config"].get(f) != first[f]})
    config = PretrainConfig.from_dict(first)
    config = config if args.seed is None else config.replace(seed=args.seed)
    params = average([p for p, _ in restored])
    ingredients = [
        {"run_dir": os.path.basename(os.path.normpath(d)), "iteration": int(meta["iteration"])}
        for d, (_, meta) in zip(args.run_dirs, restored, strict=True)
    ]
    if out is not None:
        checkpoint.save_params(
            out, params,
            {"config": first, "level": restored[0][1]["level"],
             "weight_average_of": ingredients},
            max(i["iteration"] for i in ingredients),
        )  # fmt: skip
    trainer = make_train(config)
    line = json.dumps({
        "experiment": "weight_average", "ingredients": ingredients,
        "config_fields_differing": differ, "seed": config.seed, "episodes": args.episodes,
        **final_evaluation(trainer, params, args.episodes),
    })  # fmt: skip
    if args.save is not None:
        with open(os.path.join(args.save, "results.json"), "w") as f:
            f.write(line + "\n")
    print(line)


if __name__ == "__main__":
    main()
