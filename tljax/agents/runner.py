"""Host loop of shield pre-training: jitted chunks, tqdm, CSV log, orbax checkpoints, final report.

The host only repeats ``state, metrics = chunk(state)`` (``chunk`` = ``chunk_iterations``
iterations of the pure :func:`~tljax.agents.pretrain.make_train` step under ``lax.scan``), so the
trained parameters do not depend on the chunk size, and a run resumed from a checkpoint continues
exactly where the saved one stopped.
"""

from __future__ import annotations

import csv
import json
import os
import shutil
import sys
import time
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from tljax.agents import checkpoint, programs
from tljax.agents.config import PretrainConfig
from tljax.agents.env_sharding import data_parallel, env_mesh
from tljax.agents.evaluation import evaluate_levels, final_evaluation
from tljax.agents.pretrain import shield_params
from tljax.agents.provenance import (
    HOST_ONLY_FIELDS,
    branch_state,
    config_diff,
    export_state,
    warm_start,
)
from tljax.agents.run_log import CSV_FIELDS, trim_log

__all__ = [  # the evaluation and provenance helpers are re-exported for callers of the runner
    "CSV_FIELDS",
    "HOST_ONLY_FIELDS",
    "evaluate_levels",
    "export_state",
    "final_evaluation",
    "pretrain",
    "target_reached",
    "target_scores",
]

def chunk_row(metrics, state, wall: float, chunk_wall: float, config: PretrainConfig) -> dict:
    """One ``log.csv`` row (:data:`CSV_FIELDS`) of a chunk's ``metrics`` (``[size]``, the skipped
    tail included) and the ``state`` after it (its ``iteration``, ``updates`` and ``level``)."""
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


def target_scores(rows: list[dict], config: PretrainConfig) -> list[float]:
    """The logged in-loop evaluations the early stop judges: those at the top level in the mixed
    phase of the params the run exports as its shield (the weight average's when ``ema_tau`` is
    set, whichever params promote the curriculum), in log order.

    Args:
        rows: ``log.csv`` rows (strings or numbers), one per chunk.
        config: the run's config.
    """
    column = "ema_eval_success" if config.ema_tau is not None else "eval_success"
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


def _initial_state(config: PretrainConfig, trainer: Any, key: jax.Array, ckpt_dir: str,
                   resuming: bool, init_from: str | None,
                   init_params: str | None) -> tuple[Any, dict[str, Any]]:
    """``(state, origin)``: the train state a run starts from (the newest readable checkpoint
    of a resumed run, a branch's source state, a warm start's or a fresh one) and where a
    branched or warm-started run came from (``init_from`` / ``init_params``, saved with
    every checkpoint)."""
    template = jax.eval_shape(trainer.init, key)
    if resuming:

        def restore(step: int) -> tuple[dict, Any]:
            meta = checkpoint.read_meta(ckpt_dir, step)
            diff = config_diff(config, meta)
            if diff:
                raise ValueError(
                    f"--resume: checkpoint config differs in field(s) {', '.join(diff)}"
                )
            return meta, checkpoint.restore_state(ckpt_dir, template, step)

        (meta, state), _, skipped = checkpoint.restore_newest(ckpt_dir, restore)
        for step, reason in skipped:
            print(f"pretrain: --resume skipped step {step}, set aside as "
                  f"{checkpoint.DAMAGED_PREFIX}{step}: {reason}", file=sys.stderr)  # fmt: skip
        return state, {k: meta[k] for k in ("init_from", "init_params") if k in meta}
    if init_from is not None:
        state, source = branch_state(config, template, init_from)
        return state, {"init_from": source}
    if init_params is not None:
        state, source = warm_start(trainer, key, init_params)
        return state, {"init_params": source}
    return jax.jit(trainer.init)(key), {}


def pretrain(
    config: PretrainConfig,
    out_dir: str,
    *,
    resume: bool = False,
    init_from: str | None = None,
    init_params: str | None = None,
    progress: bool = True,
    final_episodes: int = 500,
    devices: int = 1,
) -> dict[str, Any]:
    """Trains a shield, checkpointing into ``out_dir`` every ``config.checkpoint_every`` chunks
    and after the last.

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
            and takes no update until ``init_from["refill_until"]`` (see
            :func:`~tljax.agents.provenance.branch_state`), which ``resume`` keeps.
        init_params: a fresh run whose networks start at the shield saved in this dir, which
            needs no train state (a warm start, see
            :func:`~tljax.agents.provenance.warm_start`): everything else starts afresh from
            ``config``, the iteration counter, ``learning_starts`` and the epsilon
            schedule included, at the shield's curriculum level. ``results.json`` and the
            checkpoints record ``init_params``; ``resume`` continues such a run like any other.
        progress: show a tqdm bar.
        final_episodes: episodes per level of the final evaluation.
        devices: split the envs and each update's batch over this many of the devices JAX sees
            (:mod:`~tljax.agents.env_sharding`; 1: one device, as without it).

    Returns:
        The results dict also written to ``results.json``.

    Raises:
        ValueError: ``resume`` with a checkpoint whose config differs from ``config``; or a
            fresh run (no ``resume``) into an ``out_dir`` that already holds checkpoints (they
            would be overwritten), raised before anything is written; ``init_from`` without a
            checkpoint or with a config that changes the state's shapes; ``init_params``
            without a checkpoint or with params that do not fit the config's network; both;
            ``devices`` out of range or not dividing ``config.num_envs`` and ``batch_size``.
    """
    from tqdm import tqdm

    mesh = env_mesh(config.num_envs, devices, config.batch_size)  # before anything is written

    ckpt_dir = os.path.join(out_dir, "checkpoints")
    if init_from is not None and init_params is not None:
        raise ValueError("--init-from and --init-params exclude each other: pass one")
    if not resume and os.path.isdir(ckpt_dir) and checkpoint.latest_step(ckpt_dir) is not None:
        raise ValueError(
            f"{out_dir} already holds a run's checkpoints: pass --resume to continue it, or "
            "choose another --out"
        )
    trainer = programs.trainer(config)  # an earlier run's in this process: traced once
    key = jax.random.key(config.seed)
    log_path = os.path.join(out_dir, "log.csv")
    resuming = resume and checkpoint.latest_step(ckpt_dir) is not None
    state, origin = _initial_state(
        config, trainer, key, ckpt_dir, resuming, init_from, init_params
    )
    os.makedirs(out_dir, exist_ok=True)
    branched = "init_from" in origin and not resuming
    if branched and os.path.exists(os.path.join(init_from, "log.csv")):
        shutil.copyfile(os.path.join(init_from, "log.csv"), log_path)
    new_log = not ((resuming or branched) and os.path.exists(log_path))
    wall_before = 0.0 if new_log else trim_log(log_path, int(state.iteration))
    k = config.chunk_iterations
    updates_from = jnp.int32(origin.get("init_from", {}).get("refill_until", 0))
    state, sharded, traced_under = data_parallel(state, mesh)
    total = config.total_iterations
    scores = []  # what the early stop judges, from the log so that a resume judges the same
    if not new_log:
        with open(log_path, newline="") as f:
            scores = target_scores(list(csv.DictReader(f)), config)
    stopped_early = target_reached(scores, config)
    t0 = time.perf_counter()
    if int(state.iteration) < total and not stopped_early:  # else a resume has nothing to train
        with traced_under:  # an update splits its batch over the mesh (split_batch)
            chunk = (
                jax.jit(trainer.make_chunk(k), donate_argnums=0, **sharded)
                .lower(state, jnp.int32(k), updates_from)
                .compile()
            )
    compile_s = time.perf_counter() - t0
    start = time.perf_counter()
    # The bar shows the budget in force: seconds when a wall-clock budget is set (the iteration
    # count then goes in the postfix), iterations otherwise.
    timed = config.minutes is not None
    bar = tqdm(
        total=round(60 * config.minutes) if timed else total,
        initial=0 if timed else int(state.iteration), disable=not progress,
        unit="s" if timed else "it", dynamic_ncols=True,
    )  # fmt: skip
    with open(log_path, "w" if new_log else "a", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=CSV_FIELDS)
        if new_log:
            writer.writeheader()
        chunks = 0
        while int(state.iteration) < total and not stopped_early:
            c0 = time.perf_counter()
            n = min(k, total - int(state.iteration))
            state, metrics = chunk(state, jnp.int32(n), updates_from)
            jax.block_until_ready(state)
            now = time.perf_counter()
            row = chunk_row(metrics, state, wall_before + now - start, now - c0, config)
            writer.writerow(row)
            f.flush()
            scores += target_scores([row], config)
            stopped_early = target_reached(scores, config)
            over_budget = config.minutes is not None and now - start > 60.0 * config.minutes
            chunks += 1
            last = over_budget or stopped_early or int(state.iteration) >= total
            if last or chunks % config.checkpoint_every == 0:  # a resume trims the log to it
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
            if over_budget:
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
        "devices": devices,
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
