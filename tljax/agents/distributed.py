"""Multi-process runs on JAX's own runtime (``jax.distributed``): joining a job, the devices a
run spans, and what the host loop of every process must agree on.

In a job of ``P`` processes each runs the same command; ``jax.devices()`` lists the devices of
all of them, and an array sharded over those is split across processes. Every process then
calls the same jitted functions and the same orbax saves in the same order; the host decisions
that could differ between processes (a wall-clock budget) are taken by process 0 and broadcast.
With one process every helper here is the plain single-process operation.
"""

from __future__ import annotations

import os
from typing import Any

import jax
import numpy as np

# The environment variables read when the flags are not given.
ENV_VARS = ("JAX_COORDINATOR_ADDRESS", "JAX_NUM_PROCESSES", "JAX_PROCESS_ID")


def initialize(
    coordinator: str | None = None,
    num_processes: int | None = None,
    process_id: int | None = None,
) -> bool:
    """Joins a multi-process job (``jax.distributed.initialize``) when a coordinator is given
    (or ``JAX_COORDINATOR_ADDRESS`` is set, with ``JAX_NUM_PROCESSES`` and ``JAX_PROCESS_ID``);
    CPU processes talk through gloo. Returns whether a job was joined. Call before anything
    else touches JAX's devices.

    Raises:
        ValueError: a coordinator without the process count and id, or an id out of range.
    """
    env = os.environ
    coordinator = coordinator or env.get(ENV_VARS[0])
    if coordinator is None:
        return False
    if num_processes is None and ENV_VARS[1] in env:
        num_processes = int(env[ENV_VARS[1]])
    if process_id is None and ENV_VARS[2] in env:
        process_id = int(env[ENV_VARS[2]])
    if num_processes is None or process_id is None:
        raise ValueError("--coordinator needs --num-processes and --process-id (or JAX_* vars)")
    if not 0 <= process_id < num_processes:
        raise ValueError(f"--process-id must be in 0..{num_processes - 1}, got {process_id}")
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    jax.distributed.initialize(coordinator, num_processes, process_id)
    return True


def first_devices(devices: int) -> list:
    """The first ``devices`` devices JAX sees (those of every process in a job), the devices a
    run's one-axis mesh spans.

    Raises:
        ValueError: ``devices`` outside ``1..jax.device_count()``, named as the ``--devices``
            flag it comes from.
    """
    available = jax.devices()
    if not 1 <= devices <= len(available):
        raise ValueError(
            f"--devices must be in 1..{len(available)} (the devices JAX sees), got {devices}"
        )
    return available[:devices]


def is_primary() -> bool:
    """Whether this process writes the job's files (process 0)."""
    return jax.process_index() == 0


def host_value(tree: Any) -> Any:
    """Every leaf's whole value as numpy on this host (gathered over processes when the array
    spans several)."""
    if jax.process_count() == 1:
        return jax.device_get(tree)
    from jax.experimental import multihost_utils

    return multihost_utils.process_allgather(tree, tiled=True)


def from_primary(value: float) -> float:
    """Process 0's ``value`` (a number) on every process."""
    if jax.process_count() == 1:
        return value
    from jax.experimental import multihost_utils

    return float(multihost_utils.broadcast_one_to_all(np.float64(value)))


def agree(flag: bool) -> bool:
    """Process 0's ``flag`` on every process."""
    return bool(from_primary(float(flag)))


def barrier(name: str) -> None:
    """Waits until every process gets here."""
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        multihost_utils.sync_global_devices(name)
