"""Probe: the Maze default config with a stride-1 first conv layer in the shield's CNN.

Not a config option yet: this script swaps ``tljax.networks.shield.ObservationCNN`` for a copy
whose first layer has stride 1 (11x11 -> 11x11 -> 6x6 on the Maze, instead of 11x11 -> 6x6 ->
3x3), then runs the normal pre-training host loop. Compare its ``log.csv`` with others by env
steps: ``python experiments/maze_probes.py NAME=log.csv ...``.

Usage: python experiments/maze_stride1_probe.py OUT_DIR MINUTES
"""

from __future__ import annotations

import json
import sys

import flax.linen as nn
import jax.numpy as jnp

import tljax.networks.shield as shield
from tljax.agents.config import default_config
from tljax.agents.runner import pretrain
from tljax.networks.encoders import PatchConv


class Stride1CNN(nn.Module):
    """``ObservationCNN`` with strides (1, 2) instead of (2, 2)."""

    features: int = 128
    channels: tuple[int, ...] = (16, 32)

    @nn.compact
    def __call__(self, obs: jnp.ndarray) -> jnp.ndarray:
        x = obs.astype(jnp.float32)
        for i, (ch, stride) in enumerate(zip(self.channels, (1, 2), strict=True)):
            x = nn.relu(PatchConv(ch, (3, 3), strides=(stride, stride), name=f"Conv_{i}")(x))
        x = x.reshape((x.shape[0], -1))
        return nn.relu(nn.Dense(self.features)(x))


def main() -> None:
    if len(sys.argv) != 3:
        raise SystemExit(__doc__.strip().splitlines()[-1])
    shield.ObservationCNN = Stride1CNN
    config = default_config("Maze-11x11").replace(minutes=float(sys.argv[2]))
    print(json.dumps(pretrain(config, sys.argv[1], progress=False, final_episodes=200)))


if __name__ == "__main__":
    main()
