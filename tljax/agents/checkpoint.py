"""Orbax checkpoints of shield pre-training: the full train state, the params alone, and metadata.

A checkpoint directory (``--out``, default ``runs/letter-shield/``) holds orbax steps named by
iteration, each with three items:

* ``state``: the whole :class:`~tljax.agents.pretrain.TrainState` (params, target params,
  optimiser, replay, envs, keys, counters, level), for bit-exact ``--resume``;
* ``params``: the shield's network parameters alone (the online ones, or their weight average
  when the run keeps one, ``ema_tau``), restorable without a template (``evaluate-shield`` and
  the online phase read only this);
* ``meta``: JSON with the config, the iteration and the level (and, for a run branched with
  ``--init-from`` or warm-started with ``--init-params``, where it started).

``save(..., replay=False)`` leaves the replay buffer out of ``state`` (most of a Maze
checkpoint: 10 of its 11 MB) and says so in ``meta`` (``without_replay``): such a checkpoint
cannot be resumed exactly, but a branch (``--init-from``) carries everything else over and
refills the replay (``python -m tljax export-state``).

:func:`save_params` writes a step with ``params`` and ``meta`` alone, for a shield made outside
training (a weight average): it evaluates like any other and cannot be resumed.

Typed PRNG keys are stored as their raw ``uint32`` key data and wrapped again on restore.
"""

from __future__ import annotations

import dataclasses
import os
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp


def _is_key(x: Any) -> bool:
    # Works for arrays and for jax.ShapeDtypeStruct templates (from jax.eval_shape).
    dtype = getattr(x, "dtype", None)
    return dtype is not None and jnp.issubdtype(dtype, jax.dtypes.prng_key)


def keys_to_data(tree: Any) -> Any:
    """Replaces every typed PRNG key leaf by its ``uint32`` key data."""
    return jax.tree.map(lambda x: jax.random.key_data(x) if _is_key(x) else x, tree)


def _key_impl(template: Any) -> Any:
    if isinstance(template, jax.Array):
        return jax.random.key_impl(template)
    return template.dtype._impl  # ShapeDtypeStruct of a key dtype carries its impl


def data_to_keys(tree: Any, template: Any) -> Any:
    """Inverse of :func:`keys_to_data`, using ``template`` to know which leaves were keys."""
    return jax.tree.map(
        # Through numpy: orbax returns committed arrays, which a jitted function would
        # compile anew for (not a retrace, a second executable); host arrays are uncommitted.
        lambda t, x: jax.random.wrap_key_data(jnp.asarray(np.asarray(x)), impl=_key_impl(t))
        if _is_key(t)
        else jnp.asarray(np.asarray(x), t.dtype),
        template,
        tree,
    )


def _fields(state: Any) -> Any:
    """A train state as the dict of its fields that are not None: the field is then absent on
    disk, so a checkpoint written before an optional field (``ema_params``) existed, and one
    written without it, share one layout. Any other tree: itself."""
    if not dataclasses.is_dataclass(state):
        return state
    return {
        f.name: getattr(state, f.name)
        for f in dataclasses.fields(state)
        if getattr(state, f.name) is not None
    }


def wrap_keys(tree: Any, template: Any) -> Any:
    """Inverse of :func:`keys_to_data` for arrays anywhere, sharded over processes included
    (jitted, so every process of a multi-process job runs it; :func:`data_to_keys` reads the
    data back to the host instead)."""

    def wrap(tmpl, x):
        return jax.random.wrap_key_data(x, impl=_key_impl(tmpl)) if _is_key(tmpl) else x

    return jax.jit(lambda t: jax.tree.map(wrap, template, t))(tree)


def _manager(directory: str, max_to_keep: int = 2, local: bool = False) -> ocp.CheckpointManager:
    # local: this process alone reads or writes (in a multi-process job, orbax otherwise waits
    # for every process at each step).
    multiprocessing = (
        ocp.options.MultiprocessingOptions(
            primary_host=jax.process_index(), active_processes={jax.process_index()}
        )
        if local and jax.process_count() > 1
        else ocp.options.MultiprocessingOptions()
    )
    options = ocp.CheckpointManagerOptions(
        max_to_keep=max_to_keep, create=True, enable_async_checkpointing=False,
        multiprocessing_options=multiprocessing,
    )  # fmt: skip
    return ocp.CheckpointManager(
        os.path.abspath(directory), options=options, item_names=("state", "params", "meta")
    )


def save(directory: str, state: Any, meta: dict[str, Any], *, replay: bool = True) -> int:
    """Saves ``state`` (a TrainState) under step ``int(state.iteration)``.

    Args:
        directory: checkpoint root.
        state: the train state.
        meta: JSON-ready metadata (config, level, ...).
        replay: keep the replay buffer; False leaves it out and sets ``meta["without_replay"]``.

    Returns:
        The step written.
    """
    from tljax.agents.pretrain import shield_params  # pretrain does not import checkpoint

    step = int(state.iteration)
    if not replay:
        state, meta = state.replace(replay=None), {**meta, "without_replay": True}
    items = {"state": _fields(keys_to_data(state)), "params": shield_params(state)}
    return _save(directory, step, meta, **items)


def save_params(
    directory: str, params: Any, meta: dict[str, Any], step: int, *, local: bool = False
) -> int:
    """Saves a shield without a train state (``params`` and ``meta`` only, under ``step``), e.g.
    parameters made outside training: ``evaluate-shield`` and the online phase read it, while
    ``--resume`` from it fails with a ValueError naming the missing state. ``local``: written by
    this process alone (host arrays), in a multi-process job.

    Returns:
        The step written.

    Raises:
        ValueError: ``directory`` already holds a checkpoint (it is never overwritten).
    """
    if latest_step(directory, local=local) is not None:
        raise ValueError(f"{directory!r} already holds a checkpoint; pick another dir")
    return _save(directory, step, meta, local=local, params=params)


def save_tree(directory: str, state: Any, meta: dict[str, Any], step: int) -> int:
    """Saves any state pytree (typed keys allowed) and ``meta`` under ``step``; read it back with
    :func:`restore_state` and :func:`read_meta` (the online phase's checkpoints).

    Returns:
        The step written.
    """
    return _save(directory, step, meta, state=_fields(keys_to_data(state)))


def _on_host(tree: Any) -> Any:
    """``tree`` with every array this process holds whole as a numpy copy, the others (sharded
    over processes) as they are: orbax writes numpy arrays faster (a tiny train state's 138
    arrays: 0.10 s against 0.20 s per save, measured), and restores them alike."""

    def host(x):
        return np.asarray(x) if isinstance(x, jax.Array) and x.is_fully_addressable else x

    return jax.tree.map(host, tree)


def _save(
    directory: str, step: int, meta: dict[str, Any], local: bool = False, **items: Any
) -> int:
    """Writes ``items`` (pytrees by item name, through :func:`_on_host`) and ``meta`` (with the
    step as its ``iteration``) as ``step``, synchronously (``local``: see :func:`save_params`)."""
    items = {name: ocp.args.StandardSave(_on_host(tree)) for name, tree in items.items()}
    meta_item = ocp.args.JsonSave({**meta, "iteration": step})
    with _manager(directory, local=local) as manager:
        manager.save(step, args=ocp.args.Composite(**items, meta=meta_item), force=True)
        manager.wait_until_finished()
    return step


def checkpoints_in(directory: str) -> str:
    """``directory/checkpoints`` where it exists (a ``pretrain --out`` dir), else ``directory``."""
    nested = os.path.join(directory, "checkpoints")
    return nested if os.path.isdir(nested) else directory


def latest_step(directory: str, *, local: bool = False) -> int | None:
    """The newest step in ``directory``, or None when it holds no checkpoint (``local``: asked
    by this process alone, see :func:`save_params`)."""
    if not os.path.isdir(directory):
        return None
    with _manager(directory, local=local) as manager:
        return manager.latest_step()


def _restore(directory: str, step: int, args: ocp.args.Composite) -> Any:
    """``manager.restore`` with orbax's assorted errors on a damaged checkpoint as a ValueError
    naming the step and the files read."""
    with _manager(directory) as manager:
        try:
            return manager.restore(step, args=args)
        except (KeyError, OSError, ValueError) as error:
            files = ", ".join(
                os.path.join(directory, str(step), item, "metadata" if item == "meta" else "")
                for item in args.keys()
            )  # fmt: skip
            raise ValueError(
                f"checkpoint {directory!r} step {step} is unreadable or incomplete (reading "
                f"{files}: {type(error).__name__}: {error})"
            ) from error


DAMAGED_PREFIX = "damaged-"  # a step set aside by restore_newest; orbax ignores the name


def restore_newest(directory: str, restore: Any) -> tuple[Any, int, list[tuple[int, str]]]:
    """``restore(step)`` for the newest step it succeeds on, newest first.

    A step whose restore raises ValueError (a damaged or incomplete checkpoint: a crash during a
    save, a truncated file) is moved aside to ``DAMAGED_PREFIX + step`` in ``directory``, never
    deleted, so that a later save of the same step can go through; the next older step is tried.

    Args:
        directory: checkpoint root.
        restore: ``restore(step) -> T``, raising ValueError when the step cannot be read.

    Returns:
        ``(restore(step), step, skipped)``, ``skipped`` holding ``(step, reason)`` of each step
        set aside, newest first.

    Raises:
        ValueError: no step in ``directory`` could be restored (each reason named).
    """
    with _manager(directory) as manager:
        steps = sorted(manager.all_steps(), reverse=True)
    skipped: list[tuple[int, str]] = []
    for step in steps:
        try:
            return restore(step), step, skipped
        except ValueError as error:
            if "unreadable or incomplete" not in str(error):
                raise  # not damage (e.g. saved without its replay): the caller's error
            skipped.append((step, str(error)))
            aside = os.path.join(directory, f"{DAMAGED_PREFIX}{step}")
            suffix = 0
            while os.path.exists(aside + (f".{suffix}" if suffix else "")):
                suffix += 1
            os.rename(os.path.join(directory, str(step)), aside + (f".{suffix}" if suffix else ""))
    reasons = "; ".join(reason for _, reason in skipped) or "it holds no checkpoint"
    raise ValueError(f"no readable checkpoint in {directory!r}: {reasons}")


def _step_or_latest(directory: str, step: int | None) -> int:
    """``step``, or with None the newest step in ``directory``.

    Raises:
        ValueError: ``step`` is None and ``directory`` holds no checkpoint.
    """
    step = latest_step(directory) if step is None else step
    if step is None:
        raise ValueError(f"checkpoint directory {directory!r} holds no checkpoint")
    return step


def restore_state(
    directory: str,
    template: Any,
    step: int | None = None,
    *,
    without_replay: bool = False,
    sharding: Any = None,
) -> Any:
    """Restores a full TrainState shaped like ``template`` (e.g. ``jax.eval_shape(init, key)``).

    Args:
        directory: checkpoint root.
        template: the state's shapes.
        step: the step (default: the newest).
        without_replay: accept a checkpoint saved without its replay (``save(..., replay=False)``);
            its state then has ``replay=None``.
        sharding: a ``jax.sharding.Sharding`` every leaf is restored with (e.g. a sweep's
            members split over devices and processes); None: host-local arrays.

    Raises:
        ValueError: ``directory`` holds no checkpoint, or it is damaged, or it was saved without
            its replay and ``without_replay`` is False.
    """
    step = _step_or_latest(directory, step)
    if read_meta(directory, step).get("without_replay"):
        if not without_replay:
            raise ValueError(
                f"checkpoint {directory!r} step {step} was saved without its replay buffer, so it "
                "cannot be resumed exactly: branch from it (--init-from), which refills the replay"
            )
        template = template.replace(replay=None)
    shapes = jax.eval_shape(keys_to_data, template)
    abstract = jax.tree.map(
        lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=sharding), shapes
    )
    restored = _restore(
        directory, step, ocp.args.Composite(state=ocp.args.StandardRestore(_fields(abstract)))
    )
    state = restored["state"]
    if dataclasses.is_dataclass(abstract):
        state = dataclasses.replace(abstract, **state)
    return data_to_keys(state, template) if sharding is None else wrap_keys(state, template)


def read_meta(directory: str, step: int | None = None) -> dict[str, Any]:
    """The ``meta`` item of ``step`` (default: the newest).

    Raises:
        ValueError: ``directory`` holds no checkpoint, or it is damaged.
    """
    step = _step_or_latest(directory, step)
    return dict(_restore(directory, step, ocp.args.Composite(meta=ocp.args.JsonRestore()))["meta"])


def restore_params(directory: str, step: int | None = None) -> tuple[Any, dict[str, Any]]:
    """Restores ``(params, meta)`` without a template (params as nested dicts of arrays).

    Raises:
        ValueError: ``directory`` holds no checkpoint, or it is damaged.
    """
    step = _step_or_latest(directory, step)
    restored = _restore(
        directory,
        step,
        ocp.args.Composite(params=ocp.args.StandardRestore(), meta=ocp.args.JsonRestore()),
    )
    params = jax.tree.map(lambda x: jnp.asarray(np.asarray(x)), restored["params"])
    return params, dict(restored["meta"])
