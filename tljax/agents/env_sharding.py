"""Pre-training data-parallel over devices (``jax.sharding``): the envs and each update's batch
split over a one-axis mesh.

The running envs (``TrainState.envs``, every leaf ``[num_envs, ...]``) are split over the mesh's
:data:`DATA_AXIS`; the rest of the train state (networks, optimiser, replay, counters) is
replicated. The jitted chunk is the same program, traced under the mesh (``jax.set_mesh``): XLA's
SPMD partitioner splits acting, storing and resetting along the env axis, and
:func:`split_batch` splits each update's replay sample along its batch axis, so every device
takes the forward and backward pass of its share and the gradients are summed across devices.
"""

from __future__ import annotations

import contextlib
from typing import Any

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from tljax.agents.distributed import first_devices

DATA_AXIS = "data"  # the envs while acting, the sampled batch in an update


def env_mesh(num_envs: int, devices: int, batch_size: int | None = None) -> Mesh | None:
    """A one-axis mesh over the first ``devices`` devices JAX sees, or None for one device.

    Raises:
        ValueError: ``devices`` outside ``1..jax.device_count()``, or ``num_envs`` (or
            ``batch_size``) not a multiple of it.
    """
    chosen = first_devices(devices)
    if num_envs % devices:
        raise ValueError(f"num_envs={num_envs} does not split evenly over {devices} devices")
    if batch_size is not None and batch_size % devices:
        raise ValueError(f"batch_size={batch_size} does not split evenly over {devices} devices")
    if devices == 1:
        return None
    return Mesh(np.asarray(chosen), (DATA_AXIS,))


def state_shardings(state: Any, mesh: Mesh) -> Any:
    """Shardings shaped like ``state`` (a ``TrainState``): ``state.envs`` leaves split along
    their leading (env) axis, every other leaf replicated."""
    split = NamedSharding(mesh, PartitionSpec(DATA_AXIS))
    whole = replicated(mesh)
    return jax.tree.map(lambda _: whole, state).replace(
        envs=jax.tree.map(lambda _: split, state.envs)
    )


def split_batch(batch: Any) -> Any:
    """``batch`` (leaves ``[B, ...]``) split along its leading axis when traced under a mesh with
    :data:`DATA_AXIS` (``jax.set_mesh``); unchanged otherwise (one device, a sweep's members)."""
    if DATA_AXIS not in jax.sharding.get_abstract_mesh().axis_names:
        return batch
    return jax.lax.with_sharding_constraint(batch, PartitionSpec(DATA_AXIS))


def replicated(mesh: Mesh) -> NamedSharding:
    """The same value on every device of ``mesh``."""
    return NamedSharding(mesh, PartitionSpec())


def data_parallel(state: Any, mesh: Mesh | None) -> tuple[Any, dict, Any]:
    """What a chunk over ``mesh`` needs: ``(state placed on it, jax.jit keyword arguments, the
    context to trace the chunk in)``; with no mesh, the state as it is, none and a null context.

    The chunk is ``(state, ...) -> (state, metrics)``; its state keeps its shardings from chunk
    to chunk (so one compile serves them all) and its metrics come back replicated.
    """
    if mesh is None:
        return state, {}, contextlib.nullcontext()
    shardings = state_shardings(state, mesh)
    jit_kwargs = {"out_shardings": (shardings, replicated(mesh))}
    return jax.device_put(state, shardings), jit_kwargs, jax.set_mesh(mesh)
