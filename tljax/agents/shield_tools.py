"""Making shields out of runs: re-scoring a run's checkpoint, and averaging runs' weights.

* :func:`final_eval` (``python -m tljax final-eval RUN_DIR``): a run's final evaluation re-run on
  its newest checkpoint, with the online, the target or the averaged (``ema_tau``) parameters,
  on the same key and episodes as its ``results.json``, so checkpoints taken mid-run (or a
  branch's) compare with a run's final figures;
* :func:`average_shields` (``python -m tljax average-shields RUN_DIR ...``): the uniform average
  of several runs' exported parameters (a "model soup": runs branched from one parent, whose
  weights lie in one basin), scored the same way.

Both can ``save`` the parameters as a shield (params and meta, no train state) that
``evaluate-shield``, ``pretrain --init-params`` and the online phase read.
"""

from __future__ import annotations

import os
from typing import Any

import jax

from tljax.agents import checkpoint
from tljax.agents.config import PretrainConfig
from tljax.agents.evaluation import final_evaluation
from tljax.agents.pretrain import make_train
from tljax.agents.provenance import saved_run
from tljax.networks.shield import stack_params

PARAMS_KINDS = ("online", "target", "ema")


def average_params(trees: list[Any]) -> Any:
    """The leaf-wise mean of parameter pytrees of one structure.

    Raises:
        ValueError: the trees differ in structure or in a leaf's shape.
    """
    return jax.tree.map(lambda x: sum(x) / len(x), stack_params(trees))


def _name(run_dir: str) -> str:
    return os.path.basename(os.path.normpath(run_dir))


def final_eval(
    run_dir: str, episodes: int = 500, params: str = "online", save: str | None = None
) -> dict[str, Any]:
    """Greedy held-out success per level of the newest checkpoint of ``run_dir``.

    Args:
        run_dir: a ``pretrain --out`` dir.
        episodes: episodes per level.
        params: ``"online"``, ``"target"`` or ``"ema"`` (the weight average).
        save: a new dir to write these parameters to as a shield.

    Returns:
        The record printed by the command (``run_dir``, ``params``, ``iteration``, the success
        per level, ...).

    Raises:
        ValueError: an unknown ``params``, ``ema`` for a run without an average, no checkpoint
            in ``run_dir`` or one without a train state, or a ``save`` dir that already holds
            one.
    """
    if params not in PARAMS_KINDS:
        raise ValueError(f"params must be one of {PARAMS_KINDS}, got {params!r}")
    directory = os.path.join(run_dir, "checkpoints")
    _, meta = checkpoint.restore_params(directory)
    if not os.path.isdir(os.path.join(directory, str(meta["iteration"]), "state")):
        raise ValueError(
            f"{run_dir} holds a shield without a train state; final-eval reads a pretrain --out "
            "dir (evaluate-shield scores a shield)"
        )
    config, template = saved_run(meta)
    state = checkpoint.restore_state(directory, template)
    if params == "ema" and state.ema_params is None:
        raise ValueError(f"params 'ema': run {run_dir!r} keeps no average (ema_tau unset)")
    chosen = {"online": state.params, "target": state.target_params, "ema": state.ema_params}
    if save is not None:
        saved = {"config": meta["config"], "level": int(state.level),
                 "params_of": {"run_dir": _name(run_dir), "params": params}}  # fmt: skip
        checkpoint.save_params(
            os.path.join(save, "checkpoints"), chosen[params], saved, int(state.iteration)
        )
    return {
        "experiment": "final_eval", "run_dir": _name(run_dir), "params": params,
        "iteration": int(state.iteration), "env_steps": int(state.iteration) * config.num_envs,
        "level": int(state.level), "episodes": episodes,
        **final_evaluation(make_train(config), chosen[params], episodes),
    }  # fmt: skip


def average_shields(
    run_dirs: list[str], episodes: int = 2000, seed: int | None = None, save: str | None = None
) -> dict[str, Any]:
    """The uniform average of the runs' exported parameters, scored by a final evaluation.

    The episodes are those of ``results.json`` for the first run's seed, or for ``seed`` (e.g.
    one no run was chosen on), so a soup and each ingredient (one run alone) are scored alike.

    Args:
        run_dirs: ``pretrain --out`` dirs (or shields) of one network shape.
        episodes: episodes per level.
        seed: the evaluation seed (default: the first run's).
        save: a new dir to write the average to as a shield (and the record as
            ``results.json``).

    Returns:
        The record printed by the command (ingredients, fields that differ, success per level).

    Raises:
        ValueError: no run dirs, runs of different envs or action masks, or of different network
            shapes; a ``save`` dir that already holds a checkpoint.
    """
    if not run_dirs:
        raise ValueError("average-shields needs at least one run dir")
    restored = [checkpoint.restore_params(os.path.join(d, "checkpoints")) for d in run_dirs]
    # A saved config lacks the fields added after its run; they held their defaults then.
    defaults = PretrainConfig().to_dict()
    configs = [{**defaults, **meta["config"]} for _, meta in restored]
    first = configs[0]
    for d, saved in zip(run_dirs, configs, strict=True):
        for field in ("env", "mask_blocked_actions"):
            if saved[field] != first[field]:
                raise ValueError(
                    f"run {d!r} has config field {field!r} = {saved[field]!r} unlike the first "
                    f"run's {first[field]!r}"
                )
    differ = sorted({f for saved in configs for f in first if saved[f] != first[f]})
    config = PretrainConfig.from_dict(first)
    config = config if seed is None else config.replace(seed=seed)
    params = average_params([p for p, _ in restored])
    ingredients = [
        {"run_dir": _name(d), "iteration": int(meta["iteration"])}
        for d, (_, meta) in zip(run_dirs, restored, strict=True)
    ]
    if save is not None:
        checkpoint.save_params(
            os.path.join(save, "checkpoints"), params,
            {"config": restored[0][1]["config"], "level": restored[0][1]["level"],
             "weight_average_of": ingredients},
            max(i["iteration"] for i in ingredients),
        )  # fmt: skip
    return {
        "experiment": "weight_average", "ingredients": ingredients,
        "config_fields_differing": differ, "seed": config.seed, "episodes": episodes,
        **final_evaluation(make_train(config), params, episodes),
    }  # fmt: skip
