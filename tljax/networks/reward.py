"""``Q_R``: the online agent's Q-network on the env reward (paper section 4.2.2)."""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

from tljax.networks.encoders import ObservationCNN


class RewardQNetwork(nn.Module):
    """A small DQN head over the observation CNN and a vector of extra inputs.

    The extra inputs make the state Markov where the observation alone is not: whether this
    episode's reward was paid (the Maze view does not show it) and, for the reward-shaping
    baseline, the state of the learned constraint's automaton.

    Attributes:
        num_actions: number of discrete actions.
        obs_features: width of the observation embedding.
        hidden: width of the hidden layer.
        conv_strides: strides of the CNN's two conv layers.
    """

    num_actions: int
    obs_features: int = 64
    hidden: int = 64
    conv_strides: tuple[int, ...] = (2, 2)

    @nn.compact
    def __call__(self, obs: jax.Array, extra: jax.Array) -> jax.Array:
        """Q-values ``float32[B, A]`` of ``obs [B, H, W, C]`` with ``extra float32[B, E]``."""
        x = ObservationCNN(features=self.obs_features, strides=tuple(self.conv_strides))(obs)
        x = jnp.concatenate([x, extra.astype(jnp.float32)], axis=-1)
        x = nn.relu(nn.Dense(self.hidden)(x))
        return nn.Dense(self.num_actions)(x)
