"""Re-runs a pretrain run's final evaluation on its newest checkpoint, on the online, the target
or (a run with ``ema_tau``) the averaged parameters: greedy held-out success per level on fresh
layouts and fresh random tasks, with the same key and episodes as ``results.json`` of
:func:`tljax.agents.runner.pretrain`, so checkpoints taken mid-run (or a branch's) compare with a
run's final figures. ``--save DIR`` also writes those parameters as a shield (params and meta, no
train state) that ``evaluate-shield --checkpoint DIR`` reads, e.g. the online parameters of a run
whose checkpoints export the average. Prints one JSON line.

Usage: python experiments/final_eval.py RUN_DIR [--episodes 500] [--params online|target|ema]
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


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run_dir", help="a pretrain --out dir")
    parser.add_argument("--episodes", type=int, default=500)
    parser.add_argument("--params", choices=("online", "target", "ema"), default="online")
    parser.add_argument("--save", default=None, help="write these params as a shield here")
    args = parser.parse_args()
    out = None if args.save is None else os.path.join(args.save, "checkpoints")
    directory = os.path.join(args.run_dir, "checkpoints")
    _, meta = checkpoint.restore_params(directory)
    config = PretrainConfig.from_dict(meta["config"])
    trainer = make_train(config)
    key = jax.random.key(config.seed)
    state = checkpoint.restore_state(directory, jax.eval_shape(trainer.init, key))
    if args.params == "ema" and state.ema_params is None:
        raise ValueError(f"--params ema: run {args.run_dir!r} keeps no average (ema_tau unset)")
    params = {"online": state.params, "target": state.target_params, "ema": state.ema_params}[
        args.params
    ]
    if out is not None:
        saved = {"config": meta["config"], "level": int(state.level)}
        saved["params_of"] = {"run_dir": os.path.basename(os.path.normpath(args.run_dir)),
                              "params": args.params}  # fmt: skip
        checkpoint.save_params(out, params, saved, int(state.iteration))
    print(json.dumps({
        "experiment": "final_eval", "run_dir": os.path.basename(os.path.normpath(args.run_dir)),
        "params": args.params, "iteration": int(state.iteration),
        "env_steps": int(state.iteration) * config.num_envs, "level": int(state.level),
        "episodes": args.episodes, **final_evaluation(trainer, params, args.episodes),
    }))  # fmt: skip


if __name__ == "__main__":
    main()
