"""Subcommands ``pretrain``, ``evaluate-shield``, ``export-state``, ``final-eval`` and
``average-shields`` of ``python -m tljax``.

``python -m tljax pretrain`` trains the Letter shield with the embedded default config
(:func:`tljax.agents.config.default_config`), saving orbax checkpoints, ``log.csv`` and
``results.json`` in ``--out`` (default ``runs/letter-shield/``), and prints held-out success per
level. ``python -m tljax evaluate-shield --checkpoint DIR --env Letter-7x7 --level K --episodes N
--seed S`` prints one JSON line with the greedy success rate on fresh layouts and fresh tasks,
under the saved run's policy (blocked actions masked where its config has ``mask_blocked_actions``;
the line says which). ``--checkpoint DIR DIR ...`` scores shields of one shape together, acting
on the mean of their Q-values (an output ensemble). ``python -m tljax export-state --checkpoint
RUN_DIR --out DIR`` writes the run's newest train state without its replay buffer (a Maze run's
11 MB become 4-5 MB), which ``pretrain --init-from DIR`` continues elsewhere. ``final-eval`` and
``average-shields`` re-score a run's checkpoint or the weight average of several runs, and can
save either as a shield (:mod:`tljax.agents.shield_tools`).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections.abc import Sequence

from tljax.agents.config import (
    ABLATIONS,
    PretrainConfig,
    default_config,
    preset_names,
    read_preset,
    with_ablation,
)

_OFF = "none"


def _target(text: str) -> float | str:
    if text.lower() == _OFF:
        return _OFF
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number or 'none', got {text!r}") from None


def register(subparsers) -> None:
    """Adds ``pretrain``, ``evaluate-shield``, ``export-state``, ``final-eval`` and
    ``average-shields`` to an argparse subparsers."""
    p = subparsers.add_parser("pretrain", help="pre-train the shield (DQN + temporal-logic HER)")
    p.add_argument("--env", default=None,
                   help="Letter-7x7 (default), Maze-11x11, ...; overrides the config file's")
    p.add_argument("--preset", metavar="NAME", default=None,
                   help="start from a named complete config (see --list-presets) instead of the "
                        "env's default; --config and the flags then change it")
    p.add_argument("--list-presets", action="store_true",
                   help="print the presets (name, env, what it is) and exit")
    p.add_argument("--config", metavar="FILE",
                   help="JSON object of PretrainConfig fields over the env's default config "
                        "(or over --preset)")
    p.add_argument("--out", default=None, help="output dir (default runs/<letter|maze>-shield/)")
    p.add_argument("--resume", action="store_true", help="continue from the newest checkpoint")
    start = p.add_mutually_exclusive_group()
    start.add_argument("--init-from", metavar="DIR", default=None,
                       help="start from the newest train state of the pretrain run in DIR, "
                            "under this config (a branch: fields that keep the state's shapes "
                            "may differ)")
    start.add_argument("--init-params", metavar="DIR", default=None,
                       help="a fresh run whose networks start at the shield in DIR (a pretrain "
                            "run or a params-only shield such as pretrained/maze-shield), at its "
                            "curriculum level: a warm start, not a resume (new replay, optimiser "
                            "and iteration count, so epsilon decays again unless the config's "
                            "epsilon_start says otherwise)")
    p.add_argument("--ablation", choices=ABLATIONS, default="none")
    p.add_argument("--minutes", type=float, default=None, help="training wall-clock budget")
    p.add_argument("--target-success", type=_target, default=None, metavar="P|none",
                   help="end once the mean of the last target_window in-loop evaluations at the "
                        "top level (mixed phase) reaches P; none: train for the whole budget "
                        "(default: the config's, 0.96 on Letter, none on the Maze)")
    p.add_argument("--total-iterations", type=int, default=None)
    p.add_argument("--num-envs", type=int, default=None)
    p.add_argument("--chunk-iterations", type=int, default=None)
    p.add_argument("--seed", type=int, default=None)
    p.add_argument("--final-episodes", type=int, default=500)
    p.add_argument("--devices", type=int, default=1,
                   help="split the envs and each update's batch over this many of the devices "
                        "JAX sees (default 1)")
    p.add_argument("--cpu-devices", type=int, default=None, metavar="N",
                   help="on a CPU backend, present its cores as N devices (jax_num_cpu_devices), "
                        "so that --devices can split the envs over them")
    p.add_argument("--no-progress", action="store_true", help="hide the tqdm bar")
    p.set_defaults(func=run_pretrain)

    e = subparsers.add_parser("evaluate-shield", help="success rate of a saved shield")
    e.add_argument("--checkpoint", required=True, nargs="+", metavar="DIR",
                   help="a pretrain --out dir or its checkpoints/; several: the mean of their "
                        "Q-values (shields of one network shape and evaluation config)")
    e.add_argument("--env", default=None, help="env name (default: the checkpoint's)")
    e.add_argument("--level", type=int, default=5, help="path length of the test tasks")
    e.add_argument("--episodes", type=int, default=500)
    e.add_argument("--seed", type=int, default=0)
    e.add_argument("--max-num-paths", type=int, default=None,
                   help="most paths per test task (default: the training range)")
    e.add_argument("--epsilon", type=float, default=0.0,
                   help="share of random actions (default 0: greedy, as in training's evaluation)")
    e.set_defaults(func=run_evaluate)

    x = subparsers.add_parser(
        "export-state", help="a run's newest train state without its replay, to carry it on"
    )
    x.add_argument("--checkpoint", required=True, metavar="DIR", help="a pretrain --out dir")
    x.add_argument("--out", required=True, metavar="DIR",
                   help="new dir for the state (pretrain --init-from DIR continues the run)")
    x.set_defaults(func=run_export)

    f = subparsers.add_parser(
        "final-eval", help="a run's final evaluation on its newest checkpoint (any params)"
    )
    f.add_argument("run_dir", help="a pretrain --out dir")
    f.add_argument("--episodes", type=int, default=500)
    f.add_argument("--params", choices=("online", "target", "ema"), default="online",
                   help="which parameters to score (ema: the weight average)")
    f.add_argument("--save", default=None, metavar="DIR", help="write them as a shield here")
    f.set_defaults(func=run_final_eval)

    a = subparsers.add_parser(
        "average-shields", help="the weight average of runs of one network shape, scored"
    )
    a.add_argument("run_dirs", nargs="+", help="pretrain --out dirs of one network shape")
    a.add_argument("--episodes", type=int, default=2000)
    a.add_argument("--seed", type=int, default=None, help="default: the first run's seed")
    a.add_argument("--save", default=None, metavar="DIR",
                   help="write the average as a shield here (and the line as results.json)")
    a.set_defaults(func=run_average)


def build_config(args: argparse.Namespace) -> PretrainConfig:
    """The config that ``pretrain`` flags describe: the preset (``--preset``) or the env's default
    config (``--env``, else the file's ``env``, else Letter-7x7), then the config file's fields,
    then the ablation, then the flag overrides. A file names only the fields it changes.

    Raises:
        ValueError: an unknown preset, an ``--env`` (or file ``env``) other than the preset's, or
            a bad config field.
    """
    values = PretrainConfig.read_json(args.config) if args.config else {}
    if args.preset is not None:
        base = read_preset(args.preset)[0]
        for source, env in (("--env", args.env), ("the config file's 'env'", values.get("env"))):
            if env is not None and env != base.env:
                raise ValueError(
                    f"preset {args.preset!r} is for {base.env}; {source} asks for {env!r}"
                )
        env = base.env
    else:
        env = args.env or values.get("env") or "Letter-7x7"
        if not isinstance(env, str):
            raise ValueError(f"config field 'env' must be an env name, got {env!r}")
        base = default_config(env)
    config = PretrainConfig.from_dict({**base.to_dict(), **values, "env": env})
    config = with_ablation(config, args.ablation)
    overrides = {
        "minutes": args.minutes,
        "total_iterations": args.total_iterations,
        "num_envs": args.num_envs,
        "chunk_iterations": args.chunk_iterations,
        "seed": args.seed,
    }
    config = config.replace(**{k: v for k, v in overrides.items() if v is not None})
    if args.target_success is not None:
        target = None if args.target_success == _OFF else args.target_success
        config = config.replace(target_success=target)
    return config


def run_pretrain(args: argparse.Namespace) -> int:
    """Runs ``pretrain``; prints the results JSON (one line) and a per-level table."""
    from tljax.agents.runner import pretrain

    if args.list_presets:
        for name in preset_names():
            config, description = read_preset(name)
            print(f"{name}  ({config.env})  {description}")
        return 0
    try:
        config = build_config(args)
    except ValueError as error:
        print(f"pretrain: {error}", file=sys.stderr)
        return 2
    if args.cpu_devices is not None:
        if args.cpu_devices < 1:
            print(f"pretrain: --cpu-devices must be >= 1, got {args.cpu_devices}", file=sys.stderr)
            return 2
        import jax

        jax.config.update("jax_num_cpu_devices", args.cpu_devices)  # before any device is used
    out = args.out or os.path.join("runs", f"{config.env.split('-')[0].lower()}-shield")
    if args.ablation != "none" and args.out is None:
        out = f"{out}-{args.ablation}"
    try:
        results = pretrain(
            config, out, resume=args.resume, init_from=args.init_from,
            init_params=args.init_params,
            progress=not args.no_progress,
            final_episodes=args.final_episodes, devices=args.devices,
        )  # fmt: skip
    except ValueError as error:
        print(f"pretrain: {error}", file=sys.stderr)
        return 2
    print(json.dumps(results))
    print("held-out success per level (fresh layouts, fresh random tasks):")
    single = results["success_per_level_single_path"]
    for level, rate in results["success_per_level"].items():
        print(f"  level {level}: {rate:.3f}  (single-path tasks: {single[level]:.3f})")
    return 0


# Config fields that several checkpoints scored together must share: the network's shape and
# what the evaluation runs (the first checkpoint's config sets the rest).
ENSEMBLE_FIELDS = (
    "env", "max_episode_steps", "mask_blocked_actions", "max_paths", "max_depth", "min_paths",
    "max_num_paths", "holdout", "path_encoder", "features", "obs_features", "hidden",
    "gnn_rounds", "task_planes", "conv_strides",
)  # fmt: skip


def check_env_fits(config: PretrainConfig, env: str) -> None:
    """Raises ValueError unless a shield trained with ``config`` can act in ``env``: the same
    letters and the same observation shape (what its parameters were built for)."""
    import jax

    from tljax.agents.pretrain import make_env

    config.replace(env=env)  # an unknown name: ValueError naming the field
    shapes = {}
    for name in (config.env, env):
        world, params = make_env(name, config.max_episode_steps)
        obs = jax.eval_shape(world.reset, jax.random.key(0), params)[0]
        shapes[name] = (tuple(obs.shape), int(world.num_letters))
    if shapes[config.env] != shapes[env]:
        (trained_obs, trained_letters), (obs, letters) = shapes[config.env], shapes[env]
        raise ValueError(
            f"the shield was trained on {config.env} (observation {trained_obs}, "
            f"{trained_letters} letters) and cannot act in {env} (observation {obs}, "
            f"{letters} letters): pass --env {config.env} or another shield"
        )


def evaluate_checkpoint(
    checkpoint_dir: str | Sequence[str],
    *,
    env: str | None,
    level: int,
    episodes: int,
    seed: int,
    max_num_paths: int | None = None,
    epsilon: float = 0.0,
) -> dict:
    """Success rate of the shield saved in ``checkpoint_dir`` (a pretrain out dir or its
    ``checkpoints/``) on fresh layouts and fresh random tasks of ``level``. Several dirs score
    the mean of their shields' Q-values (``make_train(..., ensemble=k)``) under the first one's
    config.

    Raises:
        ValueError: no checkpoint, checkpoints that differ in a field of ``ENSEMBLE_FIELDS`` or
            in their parameters' shapes, a level outside ``1..max_depth``, or an epsilon
            outside ``[0, 1]``.
    """
    import jax

    from tljax.agents import checkpoint, programs
    from tljax.agents.policy import load_shield
    from tljax.agents.runner import evaluate_levels
    from tljax.networks import stack_params

    dirs = [checkpoint_dir] if isinstance(checkpoint_dir, str) else list(checkpoint_dir)
    shields = [load_shield(d) for d in dirs]
    restored = [
        (params, checkpoint.read_meta(checkpoint.checkpoints_in(d)))
        for d, (_, params, _) in zip(dirs, shields, strict=True)
    ]
    configs = [config for _, _, config in shields]
    params, config = restored[0][0], configs[0]
    for d, other in zip(dirs[1:], configs[1:], strict=True):
        for field in ENSEMBLE_FIELDS:
            if getattr(other, field) != getattr(config, field):
                raise ValueError(
                    f"checkpoint {d!r} has config field {field!r} = {getattr(other, field)!r}, "
                    f"unlike the first checkpoint's {getattr(config, field)!r}"
                )
    if len(restored) > 1:
        try:
            params = stack_params([p for p, _ in restored])
        except ValueError as error:  # network i is dirs[i]
            raise ValueError(f"checkpoints {dirs}: {error}") from None
    if env is not None and env != config.env:
        check_env_fits(config, env)
        config = config.replace(env=env)
    if not 1 <= level <= config.max_depth:
        raise ValueError(f"level must be in 1..{config.max_depth}, got {level}")
    if episodes <= 0:
        raise ValueError(f"episodes must be positive, got {episodes}")
    if not 0.0 <= epsilon <= 1.0:
        raise ValueError(f"epsilon must be in [0, 1], got {epsilon}")
    trainer = programs.trainer(config.replace(layout_pool_size=0), len(restored))
    key = jax.random.key(seed)
    if max_num_paths is not None and not 1 <= max_num_paths <= config.max_paths:
        raise ValueError(f"max_num_paths must be in 1..{config.max_paths}, got {max_num_paths}")
    success = evaluate_levels(
        trainer, params, key, (level,), episodes, max_num_paths, float(epsilon)
    )[level]
    iterations = [m.get("iteration") for _, m in restored]
    several = len(restored) > 1
    return {
        "checkpoint": dirs if several else dirs[0],
        "iteration": iterations if several else iterations[0],
        "env": config.env,
        "level": level,
        "episodes": episodes,
        "seed": seed,
        "max_num_paths": max_num_paths or config.max_num_paths,
        "epsilon": epsilon,
        "mask_blocked_actions": config.mask_blocked_actions,
        "success_rate": round(success, 4),
    }


def _print_result(command: str, compute, save: str | None = None) -> int:
    """Runs ``compute()`` and prints its dict as one JSON line (also to ``save/results.json``
    when given); a ValueError is printed as ``command: message`` with exit status 2."""
    try:
        result = compute()
    except ValueError as error:
        print(f"{command}: {error}", file=sys.stderr)
        return 2
    line = json.dumps(result)
    if save is not None:
        with open(os.path.join(save, "results.json"), "w") as f:
            f.write(line + "\n")
    print(line)
    return 0


def run_evaluate(args: argparse.Namespace) -> int:
    """Runs ``evaluate-shield``; prints one JSON line."""
    return _print_result("evaluate-shield", lambda: evaluate_checkpoint(
        args.checkpoint, env=args.env, level=args.level, episodes=args.episodes,
        seed=args.seed, max_num_paths=args.max_num_paths, epsilon=args.epsilon,
    ))  # fmt: skip


def run_export(args: argparse.Namespace) -> int:
    """Runs ``export-state``; prints one JSON line (the dir, the iteration, the bytes written)."""
    from tljax.agents.runner import export_state

    return _print_result("export-state", lambda: export_state(args.checkpoint, args.out))


def run_final_eval(args: argparse.Namespace) -> int:
    """Runs ``final-eval``; prints one JSON line."""
    from tljax.agents.shield_tools import final_eval

    return _print_result(
        "final-eval", lambda: final_eval(args.run_dir, args.episodes, args.params, args.save)
    )


def run_average(args: argparse.Namespace) -> int:
    """Runs ``average-shields``; prints one JSON line (also ``--save``'s ``results.json``)."""
    from tljax.agents.shield_tools import average_shields

    return _print_result(
        "average-shields",
        lambda: average_shields(args.run_dirs, args.episodes, args.seed, args.save),
        save=args.save,
    )
