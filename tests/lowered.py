"""``lowered()``: the names of the programs JAX lowers to MLIR inside a ``with`` block.

JAX reports each lowering as a ``jax.monitoring`` event; its lowering cache sits above the
event, so a program lowered before with the same types (a jit cache hit) is not reported. Its
trace event is no such signal: it is reported on a cache hit as well.
"""

import contextlib

import jax

LOWERING_EVENT = "/jax/core/compile/jaxpr_to_mlir_module_duration"


@contextlib.contextmanager
def lowered():
    """Yields a list that collects the module name (``jit(chunk)``) of every lowering."""
    names = []

    def listen(event, duration, **kwargs):
        if event == LOWERING_EVENT:
            names.append(kwargs.get("fun_name"))

    jax.monitoring.register_event_duration_secs_listener(listen)
    try:
        yield names
    finally:
        jax.monitoring.unregister_event_duration_listener(listen)
