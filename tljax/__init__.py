"""tljax: reinforcement learning under learned temporal-logic constraints, in JAX end to end."""

__version__ = "0.1.0"
