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
import time
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from tljax.agents import checkpoint
from tljax.agents.config import PretrainConfig
from tljax.agents.pretrain import Trainer, make_train

CSV_FIELDS = (
    "iteration", "env_steps", "updates", "wall_s", "level", "loss", "train_success",
    "eval_success", "eval_level", "epsilon", "q_mean", "env_steps_per_s", "updates_per_s",
)  # fmt: skip


# Fields that only steer the host loop: a resumed run may change them freely.
HOST_ONLY_FIELDS = ("total_iterations", "chunk_iterations", "minutes")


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
        "eval_level": int(m.eval_level[evals][-1]) if evals.any() else -1,
        "epsilon": float(m.epsilon[-1]),
        "q_mean": float(m.q_mean.mean()),
        "env_steps_per_s": round(k * config.num_envs / chunk_wall, 1),
        "updates_per_s": round(k * config.updates_per_iteration / chunk_wall, 1),
    }


def pretrain(
    config: PretrainConfig,
    out_dir: str,
    *,
    resume: bool = False,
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
            for :data:`HOST_ONLY_FIELDS`; the ``minutes`` budget restarts).
        progress: show a tqdm bar.
        final_episodes: episodes per level of the final evaluation.

    Returns:
        The results dict also written to ``results.json``.

    Raises:
        ValueError: ``resume`` with a checkpoint whose config differs from ``config``; or a
            fresh run (no ``resume``) into an ``out_dir`` that already holds checkpoints (they
            would be overwritten), raised before anything is written.
    """
    from tqdm import tqdm

    ckpt_dir = os.path.join(out_dir, "checkpoints")
    if not resume and os.path.isdir(ckpt_dir) and checkpoint.latest_step(ckpt_dir) is not None:
        raise ValueError(
            f"{out_dir} already holds a run's checkpoints: pass --resume to continue it, or "
            "choose another --out"
        )
    os.makedirs(out_dir, exist_ok=True)
    trainer = make_train(config)
    key = jax.random.key(config.seed)
    if resume and checkpoint.latest_step(ckpt_dir) is not None:
        _, meta = checkpoint.restore_params(ckpt_dir)
        saved = meta.get("config", {})
        diff = sorted(
            k for k, v in config.to_dict().items()
            if k not in HOST_ONLY_FIELDS and saved.get(k) != v
        )  # fmt: skip
        if diff:
            raise ValueError(f"--resume: checkpoint config differs in field(s) {', '.join(diff)}")
        state = checkpoint.restore_state(ckpt_dir, jax.eval_shape(trainer.init, key))
    else:
        state = jax.jit(trainer.init)(key)
    k = config.chunk_iterations
    t0 = time.perf_counter()
    chunk = (
        jax.jit(trainer.make_chunk(k), donate_argnums=0).lower(state, jnp.int32(k)).compile()
    )
    compile_s = time.perf_counter() - t0
    log_path = os.path.join(out_dir, "log.csv")
    new_log = not (resume and os.path.exists(log_path))
    total = config.total_iterations
    start = time.perf_counter()
    bar = tqdm(
        total=total, initial=int(state.iteration), disable=not progress, unit="it",
        dynamic_ncols=True,
    )  # fmt: skip
    with open(log_path, "w" if new_log else "a", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=CSV_FIELDS)
        if new_log:
            writer.writeheader()
        while int(state.iteration) < total:
            c0 = time.perf_counter()
            n = min(k, total - int(state.iteration))
            state, metrics = chunk(state, jnp.int32(n))
            jax.block_until_ready(state)
            now = time.perf_counter()
            row = _chunk_row(metrics, state, now - start, now - c0, config)
            writer.writerow(row)
            f.flush()
            checkpoint.save(
                ckpt_dir, state, {"config": config.to_dict(), "level": int(state.level)}
            )
            bar.update(n)
            bar.set_postfix(
                level=row["level"], eval=f"{float(state.last_eval):.2f}",
                train=f"{row['train_success']:.2f}", steps_s=f"{row['env_steps_per_s']:.0f}",
            )  # fmt: skip
            if config.minutes is not None and now - start > 60.0 * config.minutes:
                break
    bar.close()
    train_s = time.perf_counter() - start
    levels = tuple(range(1, config.top_level + 1))
    eval_key = jax.random.fold_in(key, 0xE7A1)
    success = evaluate_levels(trainer, state.params, eval_key, levels, final_episodes)
    single = evaluate_levels(trainer, state.params, eval_key, levels, final_episodes, 1)
    results = {
        "env": config.env,
        "iterations": int(state.iteration),
        "env_steps": int(state.iteration) * config.num_envs,
        "updates": int(state.updates),
        "level": int(state.level),
        "train_wall_s": round(train_s, 1),
        "compile_s": round(compile_s, 1),
        "final_episodes": final_episodes,
        "success_per_level": {str(lv): round(s, 4) for lv, s in success.items()},
        "success_per_level_single_path": {str(lv): round(s, 4) for lv, s in single.items()},
        "checkpoint": ckpt_dir,
    }
    with open(os.path.join(out_dir, "results.json"), "w") as f:
        json.dump(results, f, indent=2)
    return results
