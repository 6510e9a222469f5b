"""The shield Q-network ``Q_s(s, a; tau)``: reachability in [0, 1] of each skeleton-path suffix.

``ShieldQNetwork`` embeds the observation once with a small CNN and each remaining suffix with a
path encoder (jraph GNN by default), then scores every (observation, suffix) pair with an MLP
whose sigmoid output is the reachability of finishing that suffix after taking each action. The
value of a whole task is the max over its valid (not yet finished) paths: ``task_value``.
``ShieldEnsemble`` averages the reachability of several such networks (an output ensemble).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp

from tljax.networks.encoders import ObservationCNN, PathGCN, PathGNN, PathLSTM

PATH_ENCODERS = ("gnn", "gcn", "lstm")
# Earlier names of the encoders: a config saved with one reads as the encoder it names now.
PATH_ENCODER_ALIASES = {"gnn2": "gcn"}


class TaskPlanes(nn.Module):
    """Path-conditioned 1x1 convolution: ``k`` planes per (observation, path) pair.

    Attributes:
        planes: ``k``, output planes per path.
    """

    planes: int

    @nn.compact
    def __call__(self, obs: jax.Array, path_emb: jax.Array) -> jax.Array:
        """``float32[B, P, H, W, k]`` from ``obs [B, H, W, C]`` and ``path_emb [B, P, E]``."""
        channels = obs.shape[-1]
        weights = nn.Dense(channels * self.planes, name="kernel")(path_emb)
        weights = weights.reshape(*path_emb.shape[:2], channels, self.planes)
        return jnp.einsum("bhwc,bpck->bphwk", obs, weights)


class ShieldQNetwork(nn.Module):
    """Per-path reachability Q-network.

    Attributes:
        num_actions: number of discrete actions.
        num_letters: alphabet size.
        path_encoder: ``"gnn"`` (proposed), ``"gcn"`` (GCN ablation) or ``"lstm"`` (ablation).
        features: width of the path encoders (their output is ``2 * features``).
        obs_features: width of the observation embedding.
        hidden: width of the head's hidden layer.
        gnn_rounds: message-passing rounds of the GNN encoders.
        task_planes: ``k > 0`` adds early fusion: each path's embedding sets the weights of a
            1x1 convolution over the observation channels, whose ``k`` output planes (a learned
            "where is what this path needs" map) are appended to the observation before the CNN.
            The CNN then runs once per (observation, path) pair, except the observation's share
            of the first layer, computed once (:class:`ObservationCNN` with ``extra``; on the
            Maze default config this took pre-training from 725-762 to 930-974 env steps/s,
            2-core CPU, same process layout, against concatenating the planes first).
            0 (default) is late fusion only: the CNN runs once per observation.
        conv_strides: stride of each of the CNN's two conv layers (:class:`ObservationCNN`).
    """

    num_actions: int
    num_letters: int
    path_encoder: str = "gnn"
    features: int = 32
    obs_features: int = 128
    hidden: int = 128
    gnn_rounds: int = 2
    task_planes: int = 0
    conv_strides: tuple[int, ...] = (2, 2)

    def setup(self):
        if self.path_encoder not in PATH_ENCODERS:
            raise ValueError(
                f"path_encoder must be one of {PATH_ENCODERS}, got {self.path_encoder!r}"
            )
        self.obs_encoder = ObservationCNN(
            features=self.obs_features, strides=tuple(self.conv_strides)
        )
        if self.path_encoder == "gnn":
            self.task_encoder = PathGNN(self.num_letters, self.features, self.gnn_rounds)
        elif self.path_encoder == "gcn":
            self.task_encoder = PathGCN(self.num_letters, self.features, self.gnn_rounds)
        else:
            self.task_encoder = PathLSTM(self.num_letters, self.features)
        self.path_gate = nn.Dense(self.obs_features)
        if self.task_planes > 0:
            self.plane_encoder = TaskPlanes(self.task_planes)
        self.head_hidden = nn.Dense(self.hidden)
        self.head_out = nn.Dense(self.num_actions)

    def __call__(self, obs: jax.Array, suffixes: jax.Array) -> jax.Array:
        """Reachability of every suffix under every action.

        Args:
            obs: ``[batch, height, width, channels]`` egocentric observations.
            suffixes: ``int8[batch, num_paths, max_depth]`` remaining suffixes, -1 padded.

        Returns:
            ``float32[batch, num_paths, num_actions]`` in (0, 1).
        """
        path_emb = self.task_encoder(suffixes)  # [B, P, 2F]
        if self.task_planes > 0:
            x = obs.astype(jnp.float32)  # [B, H, W, C]
            planes = self.plane_encoder(x, path_emb)  # [B, P, H, W, k]
            obs_b = self.obs_encoder(x, planes)  # [B, P, O]
        else:
            obs_emb = self.obs_encoder(obs)  # [B, O]
            obs_b = jnp.broadcast_to(obs_emb[:, None], (*path_emb.shape[:-1], obs_emb.shape[-1]))
        # Additive and multiplicative interaction: the path gates observation features (which
        # letter to look for), which a concat alone learns slowly.
        x = jnp.concatenate([obs_b, path_emb, obs_b * self.path_gate(path_emb)], -1)
        x = nn.relu(self.head_hidden(x))
        return jax.nn.sigmoid(self.head_out(x))


class ShieldEnsemble(NamedTuple):
    """The mean reachability of ``size`` networks of one shape, whose parameters are stacked on a
    leading ``[size]`` axis (e.g. shields saved by separate runs). It has a flax module's
    ``init`` and ``apply``, so :func:`tljax.agents.pretrain.make_train` uses it in place of one
    network (``ensemble``).

    Attributes:
        network: the members' network.
        size: number of members.
    """

    network: ShieldQNetwork
    size: int

    def init(self, key: jax.Array, obs: jax.Array, suffixes: jax.Array) -> Any:
        """Parameters of ``size`` members, each initialised from its own key."""
        keys = jax.random.split(key, self.size)
        return jax.vmap(self.network.init, in_axes=(0, None, None))(keys, obs, suffixes)

    def apply(self, params: Any, obs: jax.Array, suffixes: jax.Array) -> jax.Array:
        """``float32[batch, num_paths, num_actions]``: the members' mean of
        :meth:`ShieldQNetwork.__call__`."""
        q = jax.vmap(self.network.apply, in_axes=(0, None, None))(params, obs, suffixes)
        return q.mean(axis=0)


def stack_params(trees: Sequence[Any]) -> Any:
    """The parameters of ``k`` networks of one shape stacked leaf-wise on a leading ``[k]`` axis
    (what :class:`ShieldEnsemble` takes).

    Raises:
        ValueError: a tree differs from the first in structure or in a leaf's shape.
    """
    structure, shapes = jax.tree.structure(trees[0]), jax.tree.map(jnp.shape, trees[0])
    for i, tree in enumerate(trees[1:], 1):
        if jax.tree.structure(tree) != structure or jax.tree.map(jnp.shape, tree) != shapes:
            raise ValueError(f"network {i} differs from network 0 in structure or shape")
    return jax.tree.map(lambda *leaves: jnp.stack(leaves), *trees)


def task_value(path_q: jax.Array, path_valid: jax.Array) -> jax.Array:
    """Task Q-values: max over valid paths.

    Args:
        path_q: ``float[..., num_paths, num_actions]`` per-path reachability.
        path_valid: ``bool[..., num_paths]`` paths that exist and are not finished.

    Returns:
        ``float[..., num_actions]``; 0 where no path is valid.
    """
    masked = jnp.where(path_valid[..., None], path_q, 0.0)
    return masked.max(axis=-2)
