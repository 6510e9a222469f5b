"""Where a pre-training run starts from: a branch of another run, a warm start from a shield,
or an exported state; and the checks that the start fits the config.

* :func:`branch_state` (``pretrain --init-from DIR``): the newest train state of another run,
  under a config that may change any field that keeps the state's shapes;
* :func:`warm_start` (``--init-params DIR``): a fresh state whose networks start at a saved
  shield;
* :func:`export_state` (``export-state``): a run's newest state without its replay buffer, small
  enough to carry to another machine.
"""

from __future__ import annotations

import math
import os
import shutil
from typing import Any

import jax
import jax.numpy as jnp

from tljax.agents import checkpoint
from tljax.agents.config import PretrainConfig
from tljax.agents.pretrain import Trainer, TrainState, state_template
from tljax.agents.run_log import trim_log
from tljax.networks.shield import PATH_ENCODER_ALIASES

# Fields that only steer the host loop: a resumed run may change them freely.
HOST_ONLY_FIELDS = (
    "total_iterations", "chunk_iterations", "checkpoint_every", "minutes", "target_success",
    "target_window",
)  # fmt: skip


def config_diff(config: PretrainConfig, meta: dict[str, Any]) -> list[str]:
    """The fields (host-only ones aside) in which ``config`` differs from a checkpoint's.

    A field missing from the saved config is compared as its dataclass default: the run predates
    the field, and fields are added with defaults that keep the old behaviour (but a default
    config may set them otherwise, e.g. the Maze ``mixed_learning_rate``, and then differs).
    """
    saved = {**PretrainConfig().to_dict(), **meta.get("config", {})}
    saved["path_encoder"] = PATH_ENCODER_ALIASES.get(saved["path_encoder"], saved["path_encoder"])
    return sorted(
        k for k, v in config.to_dict().items() if k not in HOST_ONLY_FIELDS and saved[k] != v
    )


def with_average(state: TrainState, config: PretrainConfig) -> TrainState:
    """``state`` keeping a weight average iff ``config.ema_tau`` does: a branch that starts one
    starts it at the online params; one that stops it drops it."""
    if config.ema_tau is None:
        return state.replace(ema_params=None)
    if state.ema_params is None:
        return state.replace(ema_params=jax.tree.map(jnp.copy, state.params))
    return state


def saved_run(meta: dict[str, Any]) -> tuple[PretrainConfig, Any]:
    """``(config, template)`` of a checkpoint's ``meta``: the config it was saved with and the
    shapes of its train state (:func:`tljax.agents.pretrain.state_template`)."""
    config = PretrainConfig.from_dict(meta["config"])
    return config, state_template(config)


def same_layout(tree: Any, template: Any) -> bool:
    """Whether ``tree`` has ``template``'s structure and every leaf its shape and dtype (arrays
    or ``jax.ShapeDtypeStruct``)."""
    return jax.tree.structure(tree) == jax.tree.structure(template) and all(
        (a.shape, a.dtype) == (b.shape, b.dtype)
        for a, b in zip(jax.tree.leaves(tree), jax.tree.leaves(template), strict=True)
    )


def branch_state(config: PretrainConfig, template: Any, source: str) -> tuple[Any, dict[str, Any]]:
    """The newest train state of the run in ``source``, restored as ``template`` (the state of
    ``config``), and a record of the branch point. The branch may start or stop the weight
    average (``ema_tau``), see :func:`with_average`. A state saved without its replay
    (:func:`export_state`) gets an empty one, and the record a ``refill_until`` iteration:
    :func:`tljax.agents.runner.pretrain` takes no update before it (``buffer_capacity /
    num_envs`` iterations, the env steps that fill the buffer; the iterations act, store,
    relabel, evaluate and promote as ever), so the first updates sample a replay as full as the
    source's was, of the restored policy's own play.

    Raises:
        ValueError: ``source`` holds no checkpoint, or ``config`` changes the train state's
            structure or shapes (then the state cannot carry over), naming the fields.
    """
    src_ckpt = os.path.join(source, "checkpoints")
    if checkpoint.latest_step(src_ckpt) is None:
        raise ValueError(f"--init-from: {source} holds no checkpoint")
    meta = checkpoint.read_meta(src_ckpt)
    changed = config_diff(config, meta)
    _, saved_template = saved_run(meta)
    adapted = jax.eval_shape(lambda s: with_average(s, config), saved_template)
    compact = bool(meta.get("without_replay"))  # then the replay is new: any capacity will do

    def layout(s: Any) -> Any:
        return s.replace(replay=None) if compact else s

    if not same_layout(layout(adapted), layout(template)):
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
    return with_average(state, config), branch


def export_state(run_dir: str, out_dir: str) -> dict[str, Any]:
    """Writes the newest train state of the run in ``run_dir`` to ``out_dir`` without its replay
    buffer (``out_dir/checkpoints``, with the run's meta, and its ``log.csv`` up to that state):
    a few MB that carry a run to another machine, where ``pretrain --init-from out_dir``
    continues it (see :func:`branch_state`; not bit-exact, as the replay is refilled).

    Returns:
        ``{"dir", "iteration", "bytes"}`` of what was written.

    Raises:
        ValueError: ``run_dir`` holds no checkpoint, its newest one has no replay to drop, or
            ``out_dir`` already holds a checkpoint.
    """
    src_ckpt = os.path.join(run_dir, "checkpoints")
    if checkpoint.latest_step(src_ckpt) is None:
        raise ValueError(f"{run_dir} holds no checkpoint")
    out_ckpt = os.path.join(out_dir, "checkpoints")
    if checkpoint.latest_step(out_ckpt) is not None:
        raise ValueError(f"{out_dir} already holds a checkpoint; pick another dir")
    meta = checkpoint.read_meta(src_ckpt)
    if meta.get("without_replay"):
        raise ValueError(f"{run_dir} was already saved without its replay")
    _, template = saved_run(meta)
    state = checkpoint.restore_state(src_ckpt, template)
    meta.pop("iteration")
    checkpoint.save(out_ckpt, state, meta, replay=False)
    if os.path.exists(os.path.join(run_dir, "log.csv")):
        shutil.copyfile(os.path.join(run_dir, "log.csv"), os.path.join(out_dir, "log.csv"))
        trim_log(os.path.join(out_dir, "log.csv"), int(state.iteration))
    written = sum(
        os.path.getsize(os.path.join(root, name))
        for root, _, names in os.walk(out_dir)
        for name in names
    )
    return {"dir": out_dir, "iteration": int(state.iteration), "bytes": written}


def warm_start(trainer: Trainer, key: jax.Array, source: str) -> tuple[Any, dict[str, Any]]:
    """A fresh train state of ``trainer.config`` (its seed's envs and keys, an empty replay, a
    fresh optimiser, iteration 0) whose networks start at the shield saved in ``source``: the online
    and target params, and the weight average where ``config.ema_tau`` keeps one, are its params,
    and the curriculum starts at its saved level (at most the config's last one), the first
    tasks included. ``source`` is a pretrain ``--out`` dir, its ``checkpoints/``, or a shield
    without a train state (``pretrained/maze-shield``, ``python -m tljax final-eval --save``).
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
    changed = config_diff(config, meta)
    if not same_layout(params, state.params):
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
