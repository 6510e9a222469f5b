"""Re-runs a pretrain run's final evaluation on its newest checkpoint (or the target network's
parameters): greedy held-out success per level on fresh layouts and fresh random tasks, with the
same key and episodes as ``results.json`` of :func:`tljax.agents.runner.pretrain`, so checkpoints
taken mid-run (or a branch's) compare with a run's final figures. Prints one JSON line.

Usage: python experiments/final_eval.py RUN_DIR [--episodes 500] [--params online|target]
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
    parser.add_argument("--params", choices=("online", "target"), default="online")
    args = parser.parse_args()
    directory = os.path.join(args.run_dir, "checkpoints")
    _, meta = checkpoint.restore_params(directory)
    config = PretrainConfig.from_dict(meta["config"])
    trainer = make_train(config)
    key = jax.random.key(config.seed)
    state = checkpoint.restore_state(directory, jax.eval_shape(trainer.init, key))
    params = state.params if args.params == "online" else state.target_params
    print(json.dumps({
        "experiment": "final_eval", "run_dir": os.path.basename(os.path.normpath(args.run_dir)),
        "params": args.params, "iteration": int(state.iteration),
        "env_steps": int(state.iteration) * config.num_envs, "level": int(state.level),
        "episodes": args.episodes, **final_evaluation(trainer, params, args.episodes),
    }))  # fmt: skip


if __name__ == "__main__":
    main()
