"""Host loop of shield pre-training: jitted chunks, tqdm, CSV log, orbax checkpoints, final report.

The host only repeats ``state, metrics = chunk(state)`` (``chunk`` = ``chunk_iterations``
iterations of the pure :func:`~tljax.agents.pretrain.make_train` step under ``lax.scan``), so the
trained parameters do not depend on the chunk size, and a run resumed from a checkpoint continues
exactly where the saved one stopped.
"""

from __future__ import annotations

import csv
import json
import math
import os
import shutil
import sys
import time
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from tljax.agents import checkpoint
from tljax.agents.config import PretrainConfig
from tljax.agents.pretrain import Trainer, TrainState, make_train, shield_params

CSV_FIELDS = (
    "iteration", "env_steps", "updates", "wall_s", "level", "loss", "train_success",
    "eval_success", "eval_level", "epsilon", "q_mean", "env_steps_per_s", "updates_per_s",
    "ema_eval_success",
)  # fmt: skip


# Fields that only steer the host loop: a resumed run may change them freely.
HOST_ONLY_FIELDS = (
    "total_iterations", "chunk_iterations", "minutes", "target_success", "target_window",
)  # fmt: skip


def evaluate_levels(
    trainer: Trainer,
    params: Any,
    key: jax.Array,
    levels: tuple[int, ...],
    episodes: int,
    max_num_paths: int | None = None,
    epsilon: float = 0.0,
) -> dict[int, float]:
    """Greedy (or epsilon-greedy) success rate per level on fresh layouts and fresh random tasks.

    Args:
        trainer: from ``make_train``.
        params: network parameters.
        key: PRNG key (each level gets ``fold_in(key, level)``).
        levels: levels to evaluate.
        episodes: episodes per level (static; one compile for all levels).
        max_num_paths: most paths per test task (default: the training range).
        epsilon: share of random actions; 0 (default) is greedy.

    Returns:
        ``{level: success_rate}``.
    """
    fn = jax.jit(trainer.evaluate, static_argnums=(3, 4))
    return {
        int(level): float(
            fn(params, jax.random.fold_in(key, level), jnp.int32(level), episodes, max_num_paths,
               jnp.float32(epsilon))  # fmt: skip
        )
        for level in levels
    }


def final_evaluation(trainer: Trainer, params: Any, episodes: int) -> dict[str, dict[str, float]]:
    """A run's final evaluation: greedy held-out success at levels ``1..top_level``, on tasks of
    the training range of paths and on single-path tasks, with a fixed key derived from the seed
    (so every checkpoint of a seed is scored on the same episodes).

    Returns:
        ``{"success_per_level": {"1": rate, ...}, "success_per_level_single_path": {...}}``.
    """
    config = trainer.config
    levels = tuple(range(1, config.top_level + 1))
    key = jax.random.fold_in(jax.random.key(config.seed), 0xE7A1)
    success = evaluate_levels(trainer, params, key, levels, episodes)
    single = evaluate_levels(trainer, params, key, levels, episodes, 1)
    return {
        "success_per_level": {str(lv): round(s, 4) for lv, s in success.items()},
        "success_per_level_single_path": {str(lv): round(s, 4) for lv, s in single.items()},
    }


def _chunk_row(metrics, state, wall: float, chunk_wall: float, config: PretrainConfig) -> dict:
    m = jax.tree.map(np.asarray, metrics)
    ran = m.level >= 0  # a chunk's skipped tail has level -1
    m = jax.tree.map(lambda x: x[ran], m)
    evals = m.eval_success >= 0
    finished = int(m.finished.sum())
    k = max(m.loss.shape[0], 1)
    return {
        "iteration": int(state.iteration),
        "env_steps": int(state.iteration) * config.num_envs,
        "updates": int(state.updates),
        "wall_s": round(wall, 2),
        "level": int(state.level),
        "loss": float(m.loss.mean()),
        "train_success": float(m.succeeded.sum() / max(finished, 1)),
        "eval_success": float(m.eval_success[evals][-1]) if evals.any() else -1.0,
        "ema_eval_success": float(m.ema_eval_success[evals][-1]) if evals.any() else -1.0,
        "eval_level": int(m.eval_level[evals][-1]) if evals.any() else -1,
        "epsilon": float(m.epsilon[-1]),
        "q_mean": float(m.q_mean.mean()),
        "env_steps_per_s": round(k * config.num_envs / chunk_wall, 1),
        "updates_per_s": round(k * config.updates_per_iteration / chunk_wall, 1),
    }


def _config_diff(config: PretrainConfig, meta: dict[str, Any]) -> list[str]:
    """The fields (host-only ones aside) in which ``config`` differs from a checkpoint's.

    A field missing from the saved config is compared as its dataclass default: the run predates
    the field, and fields are added with defaults that keep the old behaviour (but a default
    config may set them otherwise, e.g. the Maze ``mixed_learning_rate``, and then differs).
    """
    saved = {**PretrainConfig().to_dict(), **meta.get("config", {})}
    return sorted(
        k for k, v in config.to_dict().items() if k not in HOST_ONLY_FIELDS and saved[k] != v
    )


def _with_average(state: TrainState, config: PretrainConfig) -> TrainState:
    """``state`` keeping a weight average iff ``config.ema_tau`` does: a branch that starts one
    starts it at the online params; one that stops it drops it."""
    if config.ema_tau is None:
        return state.replace(ema_params=None)
    if state.ema_params is None:
        return state.replace(ema_params=jax.tree.map(jnp.copy, state.params))
    return state


def _same_layout(tree: Any, template: Any) -> bool:
    """Whether ``tree`` has ``template``'s structure and every leaf its shape and dtype (arrays
    or ``jax.ShapeDtypeStruct``)."""
    return jax.tree.structure(tree) == jax.tree.structure(template) and all(
        (a.shape, a.dtype) == (b.shape, b.dtype)
        for a, b in zip(jax.tree.leaves(tree), jax.tree.leaves(template), strict=True)
    )


def _branch(config: PretrainConfig, template: Any, source: str) -> tuple[Any, dict[str, Any]]:
    """The newest train state of the run in ``source``, restored as ``template`` (the state of
    ``config``), and a record of the branch point. The branch may start or stop the weight
    average (``ema_tau``), see :func:`_with_average`. A state saved without its replay
    (:func:`export_state`) gets an empty one, and the record a ``refill_until`` iteration:
    :func:`pretrain` takes no update before it (``buffer_capacity / num_envs`` iterations, the
    env steps that fill the buffer; the iterations act, store, relabel, evaluate and promote as
    ever), so the first updates sample a replay as full as the source's was, of the restored
    policy's own play.

    Raises:
        ValueError: ``source`` holds no checkpoint, or ``config`` changes the train state's
            structure or shapes (then the state cannot carry over), naming the fields.
    """
    src_ckpt = os.path.join(source, "checkpoints")
    if checkpoint.latest_step(src_ckpt) is None:
        raise ValueError(f"--init-from: {source} holds no checkpoint")
    meta = checkpoint.read_meta(src_ckpt)
    changed = _config_diff(config, meta)
    saved_template = jax.eval_shape(
        make_train(PretrainConfig.from_dict(meta["config"])).init, jax.random.key(0)
    )
    adapted = jax.eval_shape(lambda s: _with_average(s, config), saved_template)
    compact = bool(meta.get("without_replay"))  # then the replay is new: any capacity will do

    def layout(s: Any) -> Any:
        return s.replace(replay=None) if compact else s

    if not _same_layout(layout(adapted), layout(template)):
        raise ValueError(
            f"--init-from: field(s) {', '.join(changed)} change the train state's shapes, so "
            f"the state of {source} cannot carry over"
        )
    state = checkpoint.restore_state(src_ckpt, saved_template, without_replay=True)
    branch = {"dir": source, "iteration": int(state.iteration), "changed_fields": changed}
    if compact:
        empty = jax.tree.map(lambda x: jnp.zeros(x.shape, x.dtype), template.replay)
        state = state.replace(replay=empty)
        refill = math.ceil(config.buffer_capacity / config.num_envs)
        branch["refill_until"] = branch["iteration"] + refill
    return _with_average(state, config), branch


def export_state(run_dir: str, out_dir: str) -> dict[str, Any]:
    """Writes the newest train state of the run in ``run_dir`` to ``out_dir`` without its replay
    buffer (``out_dir/checkpoints``, with the run's meta, and its ``log.csv`` up to that state):
    a few MB that carry a run to another machine, where ``pretrain --init-from out_dir``
    continues it (see :func:`_branch`; not bit-exact, as the replay is refilled).

    Returns:
        ``{"dir", "iteration", "bytes"}`` of what was written.

    Raises:
        ValueError: ``run_dir`` holds no checkpoint, its newest one has no replay to drop, or
            ``out_dir`` already holds a checkpoint.
    """
    src_ckpt = os.path.join(run_dir, "checkpoints")
    if checkpoint.latest_step(src_ckpt) is None:
        raise ValueError(f"export-state: {run_dir} holds no checkpoint")
    out_ckpt = os.path.join(out_dir, "checkpoints")
    if checkpoint.latest_step(out_ckpt) is not None:
        raise ValueError(f"export-state: {out_dir} already holds a checkpoint; pick another dir")
    meta = checkpoint.read_meta(src_ckpt)
    if meta.get("without_replay"):
        raise ValueError(f"export-state: {run_dir} was already saved without its replay")
    config = PretrainConfig.from_dict(meta["config"])
    template = jax.eval_shape(make_train(config).init, jax.random.key(0))
    state = checkpoint.restore_state(src_ckpt, template)
    meta.pop("iteration")
    checkpoint.save(out_ckpt, state, meta, replay=False)
    if os.path.exists(os.path.join(run_dir, "log.csv")):
        shutil.copyfile(os.path.join(run_dir, "log.csv"), os.path.join(out_dir, "log.csv"))
        _trim_log(os.path.join(out_dir, "log.csv"), int(state.iteration))
    written = sum(
        os.path.getsize(os.path.join(root, name))
        for root, _, names in os.walk(out_dir)
        for name in names
    )
    return {"dir": out_dir, "iteration": int(state.iteration), "bytes": written}


def _warm_start(trainer: Trainer, key: jax.Array, source: str) -> tuple[Any, dict[str, Any]]:
    """A fresh train state of ``trainer.config`` (its seed's envs and keys, an empty replay, a
    fresh optimiser, iteration 0) whose networks start at the shield saved in ``source``: the online
    and target params, and the weight average where ``config.ema_tau`` keeps one, are its params,
    and the curriculum starts at its saved level (at most the config's last one), the first
    tasks included. ``source`` is a pretrain ``--out`` dir, its ``checkpoints/``, or a shield
    without a train state (``pretrained/maze-shield``, ``experiments/final_eval.py --save``).
    Returns the state and a record of the start.

    Raises:
        ValueError: ``source`` holds no checkpoint or one whose meta has no level, or its params
            do not fit ``config``'s network (naming the config fields that differ from the
            source's).
    """
    nested = os.path.join(source, "checkpoints")
    directory = nested if os.path.isdir(nested) else source
    if checkpoint.latest_step(directory) is None:
        raise ValueError(f"--init-params: {source} holds no checkpoint")
    params, meta = checkpoint.restore_params(directory)
    if not isinstance(meta.get("level"), int):
        raise ValueError(f"--init-params: the meta of {source} names no curriculum level")
    config = trainer.config
    top = config.top_level + (1 if config.mixed_phase else 0)
    level = min(int(meta["level"]), top)
    state = jax.jit(trainer.init)(key, jnp.int32(level))
    changed = _config_diff(config, meta)
    if not _same_layout(params, state.params):
        raise ValueError(
            f"--init-params: the params in {source} do not fit this config's network (fields "
            f"that differ from theirs: {', '.join(changed) or 'none'})"
        )
    state = state.replace(
        params=params,
        target_params=jax.tree.map(jnp.copy, params),
        ema_params=None if config.ema_tau is None else jax.tree.map(jnp.copy, params),
    )
    start = {"dir": source, "iteration": int(meta["iteration"]), "level": level,
             "changed_fields": changed}  # fmt: skip
    return state, start


def target_scores(rows: list[dict], config: PretrainConfig) -> list[float]:
    """The logged in-loop evaluations the early stop judges: those at the top level in the mixed
    phase (the average's when it promotes the curriculum), in log order.

    Args:
        rows: ``log.csv`` rows (strings or numbers), one per chunk.
        config: the run's config.
    """
    column = "ema_eval_success" if config.promote_on == "ema" else "eval_success"
    mixed = config.top_level + (1 if config.mixed_phase else 0)
    return [
        float(row[column]) for row in rows
        if int(row["level"]) == mixed and int(row["eval_level"]) == config.top_level
        and float(row[column]) >= 0
    ]  # fmt: skip


def target_reached(scores: list[float], config: PretrainConfig) -> bool:
    """Whether the mean of the last ``target_window`` scores reaches ``target_success``."""
    if config.target_success is None or len(scores) < config.target_window:
        return False
    return float(np.mean(scores[-config.target_window :])) >= config.target_success


def _trim_log(log_path: str, iteration: int) -> float:
    """Drops the log rows after ``iteration`` (chunks that ran after the newest checkpoint was
    written, e.g. before a crash) and returns the training wall-clock of the last row kept."""
    with open(log_path, newline="") as f:
        rows = [r for r in csv.DictReader(f) if int(r["iteration"]) <= iteration]
    with open(log_path, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=CSV_FIELDS)
        writer.writeheader()
        writer.writerows(rows)
    return float(rows[-1]["wall_s"]) if rows else 0.0


def pretrain(
    config: PretrainConfig,
    out_dir: str,
    *,
    resume: bool = False,
    init_from: str | None = None,
    init_params: str | None = None,
    progress: bool = True,
    final_episodes: int = 500,
) -> dict[str, Any]:
    """Trains a shield, checkpointing into ``out_dir`` after every chunk.

    Stops at ``config.total_iterations`` or after
    ``config.minutes`` of training wall-clock (checked after each chunk; None = no limit), then
    evaluates every level ``1..top_level`` on ``final_episodes`` fresh episodes.

    Args:
        config: the run's config.
        out_dir: checkpoint and log directory (``log.csv``, ``results.json``, orbax steps).
        resume: continue from the newest checkpoint in ``out_dir`` (its config must match, but
            for :data:`HOST_ONLY_FIELDS`; the ``minutes`` budget restarts). Log rows after the
            checkpoint are dropped; ``wall_s`` and ``train_wall_s`` go on from the log's last row
            (training time summed over calls, compile and evaluation excluded).
        init_from: a fresh run starts from the newest train state of the run in this dir
            (params, target, optimiser, replay, envs, keys, counters, level) under ``config``,
            which may differ from that run's in fields that keep the state's shapes (e.g.
            ``learning_rate``, ``epsilon_end``, ``target_tau``): a branch, for comparing a change
            from a common point. The log starts with the source's rows up to that state;
            ``results.json`` and the checkpoints record ``init_from``. Once ``out_dir`` holds
            checkpoints, ``resume`` continues the branch and ``init_from`` is not read again.
            A state saved without its replay (:func:`export_state`) starts with an empty one
            and takes no update until ``init_from["refill_until"]`` (see :func:`_branch`), which
            ``resume`` keeps.
        init_params: a fresh run whose networks start at the shield saved in this dir, which
            needs no train state (a warm start, see :func:`_warm_start`): everything else starts
            afresh from ``config``, the iteration counter, ``learning_starts`` and the epsilon
            schedule included, at the shield's curriculum level. ``results.json`` and the
            checkpoints record ``init_params``; ``resume`` continues such a run like any other.
        progress: show a tqdm bar.
        final_episodes: episodes per level of the final evaluation.

    Returns:
        The results dict also written to ``results.json``.

    Raises:
        ValueError: ``resume`` with a checkpoint whose config differs from ``config``; or a
            fresh run (no ``resume``) into an ``out_dir`` that already holds checkpoints (they
            would be overwritten), raised before anything is written; ``init_from`` without a
            checkpoint or with a config that changes the state's shapes; ``init_params``
            without a checkpoint or with params that do not fit the config's network; both.
    """
    from tqdm import tqdm

    ckpt_dir = os.path.join(out_dir, "checkpoints")
    if init_from is not None and init_params is not None:
        raise ValueError("--init-from and --init-params exclude each other: pass one")
    if not resume and os.path.isdir(ckpt_dir) and checkpoint.latest_step(ckpt_dir) is not None:
        raise ValueError(
            f"{out_dir} already holds a run's checkpoints: pass --resume to continue it, or "
            "choose another --out"
        )
    trainer = make_train(config)
    key = jax.random.key(config.seed)
    template = jax.eval_shape(trainer.init, key)
    log_path = os.path.join(out_dir, "log.csv")
    resuming = resume and checkpoint.latest_step(ckpt_dir) is not None
    origin = {}  # where a run branched (init_from) or warm-started (init_params) from
    if resuming:

        def restore(step: int) -> tuple[dict, Any]:
            meta = checkpoint.read_meta(ckpt_dir, step)
            diff = _config_diff(config, meta)
            if diff:
                raise ValueError(
                    f"--resume: checkpoint config differs in field(s) {', '.join(diff)}"
                )
            return meta, checkpoint.restore_state(ckpt_dir, template, step)

        (meta, state), _, skipped = checkpoint.restore_newest(ckpt_dir, restore)
        for step, reason in skipped:
            print(f"pretrain: --resume skipped step {step}, set aside as "
                  f"{checkpoint.DAMAGED_PREFIX}{step}: {reason}", file=sys.stderr)  # fmt: skip
        origin = {k: meta[k] for k in ("init_from", "init_params") if k in meta}
    elif init_from is not None:
        state, origin["init_from"] = _branch(config, template, init_from)
    elif init_params is not None:
        state, origin["init_params"] = _warm_start(trainer, key, init_params)
    else:
        state = jax.jit(trainer.init)(key)
    os.makedirs(out_dir, exist_ok=True)
    branched = "init_from" in origin and not resuming
    if branched and os.path.exists(os.path.join(init_from, "log.csv")):
        shutil.copyfile(os.path.join(init_from, "log.csv"), log_path)
    new_log = not ((resuming or branched) and os.path.exists(log_path))
    wall_before = 0.0 if new_log else _trim_log(log_path, int(state.iteration))
    k = config.chunk_iterations
    updates_from = jnp.int32(origin.get("init_from", {}).get("refill_until", 0))
    t0 = time.perf_counter()
    chunk = (
        jax.jit(trainer.make_chunk(k), donate_argnums=0)
        .lower(state, jnp.int32(k), updates_from)
        .compile()
    )
    compile_s = time.perf_counter() - t0
    total = config.total_iterations
    scores = []  # what the early stop judges, from the log so that a resume judges the same
    if not new_log:
        with open(log_path, newline="") as f:
            scores = target_scores(list(csv.DictReader(f)), config)
    start = time.perf_counter()
    # The bar shows the budget in force: seconds when a wall-clock budget is set (the iteration
    # count then goes in the postfix), iterations otherwise.
    timed = config.minutes is not None
    bar = tqdm(
        total=round(60 * config.minutes) if timed else total,
        initial=0 if timed else int(state.iteration), disable=not progress,
        unit="s" if timed else "it", dynamic_ncols=True,
    )  # fmt: skip
    stopped_early = target_reached(scores, config)
    with open(log_path, "w" if new_log else "a", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=CSV_FIELDS)
        if new_log:
            writer.writeheader()
        while int(state.iteration) < total and not stopped_early:
            c0 = time.perf_counter()
            n = min(k, total - int(state.iteration))
            state, metrics = chunk(state, jnp.int32(n), updates_from)
            jax.block_until_ready(state)
            now = time.perf_counter()
            row = _chunk_row(metrics, state, wall_before + now - start, now - c0, config)
            writer.writerow(row)
            f.flush()
            meta = {"config": config.to_dict(), "level": int(state.level), **origin}
            checkpoint.save(ckpt_dir, state, meta)
            bar.update(min(round(now - start), bar.total) - bar.n if timed else n)
            postfix = {"level": row["level"], "eval": f"{float(state.last_eval):.2f}"}
            if timed:
                postfix["it"] = f"{int(state.iteration)}/{total}"
            if config.ema_tau is not None and row["ema_eval_success"] >= 0:
                postfix["ema"] = f"{row['ema_eval_success']:.2f}"
            bar.set_postfix(
                **postfix, train=f"{row['train_success']:.2f}",
                steps_s=f"{row['env_steps_per_s']:.0f}",
            )  # fmt: skip
            scores += target_scores([row], config)
            stopped_early = target_reached(scores, config)
            if config.minutes is not None and now - start > 60.0 * config.minutes:
                break
    bar.close()
    train_s = time.perf_counter() - start
    results = {
        "env": config.env,
        "iterations": int(state.iteration),
        "env_steps": int(state.iteration) * config.num_envs,
        "updates": int(state.updates),
        "level": int(state.level),
        "train_wall_s": round(wall_before + train_s, 1),
        "train_wall_s_this_call": round(train_s, 1),
        "compile_s": round(compile_s, 1),
        "stopped_early": stopped_early,
        "target_success": config.target_success,
        "target_mean": (
            round(float(np.mean(scores[-config.target_window :])), 4) if scores else None
        ),
        "final_episodes": final_episodes,
        **final_evaluation(trainer, shield_params(state), final_episodes),
        "checkpoint": ckpt_dir,
    }
    if config.ema_tau is not None:  # the figures above are the average's
        results["online"] = final_evaluation(trainer, state.params, final_episodes)
    results.update(origin)
    with open(os.path.join(out_dir, "results.json"), "w") as f:
        json.dump(results, f, indent=2)
    return results
