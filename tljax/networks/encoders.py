"""Encoders for the shield: a small CNN over the egocentric grid and skeleton-path encoders.

A skeleton-path suffix is an ``int8[max_depth]`` row of letter indices, left-aligned and padded with
-1 (what ``tljax.logic.remaining_suffixes`` returns). The path encoders turn a batch of such rows
into one embedding each:

* ``PathGNN`` (the proposed encoder): a jraph ``GraphNetwork`` over the suffix graph. Nodes are the
  letters of the suffix (one-hot letter plus one-hot order); edges join consecutive letters in
  both directions, each edge tagged with its direction; a few message-passing rounds; read out as
  the first node's embedding (the letter to reach next) concatenated with the masked node mean.
* ``PathGCN`` (ablation "gcn", the paper's "different structure of GNN"): jraph
  ``GraphConvolution`` rounds over forward edges only (plus self-loops), read out as the masked
  node mean.
* ``PathLSTM`` (ablation "lstm"): an LSTM over the letters in order, read out as the final carry.

All graphs share one static shape (``max_depth`` nodes, chain edges): padding nodes are masked out
of every message and of the readout, so a batch of graphs is one flat ``jraph.GraphsTuple`` whose
sender/receiver indices are computed from static offsets.
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp
import jraph
import numpy as np


class PatchConv(nn.Module):
    """A 2-D convolution computed as shifted strided slices and one matmul (im2col).

    Same parameters (``kernel [kh, kw, in, out]``, ``bias [out]``) and the same result, up to
    float rounding, as ``flax.linen.Conv`` with ``padding="SAME"``. It exists because XLA:CPU runs
    a convolution inside a ``while`` loop (every ``lax.scan``) several times slower than outside
    one (jax-ml/jax#12868); slices and a dot do not have that problem. Measured here (2-core CPU,
    batch 128, the shield's two layers, one gradient step inside a scan, ``python
    benchmarks/train.py --conv``): Maze 11x11x14 ``nn.Conv`` 18.3 ms, this 1.8 ms; Letter 7x7x10
    5.8 ms vs 0.8 ms; outside a scan both are 0.8-2.6 ms.

    Attributes:
        features: output channels.
        kernel_size: ``(kh, kw)``.
        strides: ``(sh, sw)``.
    """

    features: int
    kernel_size: tuple[int, int] = (3, 3)
    strides: tuple[int, int] = (1, 1)

    @nn.compact
    def __call__(self, x: jax.Array, extra: jax.Array | None = None) -> jax.Array:
        """Convolves ``x``, or ``x`` with each group of ``extra`` channels appended.

        With ``extra``, the result equals convolving ``concatenate([x broadcast over P, extra],
        -1)`` (the kernel has ``in + k`` input channels, ``x``'s first), but the ``x`` part is
        computed once for all ``P`` groups: the convolution is linear in its input channels.

        Args:
            x: ``float32[batch, height, width, in]``.
            extra: optional ``float32[batch, P, height, width, k]``.

        Returns:
            ``float32[batch, ceil(height / sh), ceil(width / sw), features]``, or with ``extra``
            ``float32[batch, P, ceil(height / sh), ceil(width / sw), features]``.
        """
        channels = x.shape[-1] + (0 if extra is None else extra.shape[-1])
        kh, kw = self.kernel_size
        kernel = self.param(
            "kernel", nn.initializers.lecun_normal(), (kh, kw, channels, self.features)
        )
        bias = self.param("bias", nn.initializers.zeros_init(), (self.features,))
        own = kernel[:, :, : x.shape[-1]].reshape(-1, self.features)
        out = self._patches(x) @ own + bias
        if extra is None:
            return out
        batch, groups = extra.shape[:2]
        added = kernel[:, :, x.shape[-1] :].reshape(-1, self.features)
        flat = extra.reshape(batch * groups, *extra.shape[2:])
        added = (self._patches(flat) @ added).reshape(batch, groups, *out.shape[1:])
        return out[:, None] + added

    def _patches(self, x: jax.Array) -> jax.Array:
        """``[B, out_h, out_w, kh * kw * in]``: the SAME-padded patches, kernel (i, j) order."""
        (kh, kw), (sh, sw) = self.kernel_size, self.strides
        pads = jax.lax.padtype_to_pads(x.shape[1:3], (kh, kw), (sh, sw), "SAME")
        x = jnp.pad(x, ((0, 0), *pads, (0, 0)))
        out_h = (x.shape[1] - kh) // sh + 1
        out_w = (x.shape[2] - kw) // sw + 1
        patches = [
            x[:, i : i + sh * (out_h - 1) + 1 : sh, j : j + sw * (out_w - 1) + 1 : sw]
            for i in range(kh)
            for j in range(kw)
        ]  # kh * kw of [B, out_h, out_w, in]
        return jnp.concatenate(patches, axis=-1)


class ObservationCNN(nn.Module):
    """Small CNN over an egocentric grid observation.

    Attributes:
        features: output embedding width.
        channels: conv channels per layer; every layer has a 3x3 kernel. The layers are
            :class:`PatchConv` (named ``Conv_<i>`` like ``nn.Conv`` layers, so parameters are
            interchangeable with ``nn.Conv``'s).
        strides: the stride of each layer (same length as ``channels``). ``(2, 2)`` takes an
            11x11 grid to 6x6 then 3x3; ``(1, 2)`` keeps 11x11 then 6x6, costs 2.5x more per
            env step in Maze pre-training on CPU, gave no measured gain on the Letter world and a
            large one on the Maze (``tljax.agents.config.default_config``).
    """

    features: int = 128
    channels: tuple[int, ...] = (16, 32)
    strides: tuple[int, ...] = (2, 2)

    @nn.compact
    def __call__(self, obs: jax.Array, extra: jax.Array | None = None) -> jax.Array:
        """Embeds a batch of observations, or each (observation, extra planes) pair.

        Args:
            obs: ``[batch, height, width, channels]`` uint8/bool/float grid.
            extra: optional ``float32[batch, P, height, width, k]``: ``P`` groups of planes,
                each appended to the observation's channels (early fusion,
                :class:`tljax.networks.shield.TaskPlanes`). The first layer computes the
                observation's share once (:class:`PatchConv`), the rest runs per pair.

        Returns:
            ``float32[batch, features]``, or with ``extra`` ``float32[batch, P, features]``.
        """
        if len(self.strides) != len(self.channels):
            raise ValueError(
                f"strides {self.strides} must have one entry per conv layer {self.channels}"
            )
        x = obs.astype(jnp.float32)
        lead = x.shape[:1] if extra is None else extra.shape[:2]
        for i, (ch, s) in enumerate(zip(self.channels, self.strides, strict=True)):
            conv = PatchConv(ch, (3, 3), strides=(s, s), name=f"Conv_{i}")
            x = nn.relu(conv(x, extra) if i == 0 else conv(x))
            x = x.reshape(-1, *x.shape[-3:])  # [B * P, ...] after the first layer
        x = x.reshape((*lead, -1))
        return nn.relu(nn.Dense(self.features)(x))


def suffix_graphs(
    suffixes: jax.Array, num_letters: int, *, bidirectional: bool, self_loops: bool = False
) -> tuple[jraph.GraphsTuple, jax.Array]:
    """Builds one flat padded ``GraphsTuple`` holding one chain graph per suffix.

    Args:
        suffixes: ``int[num_graphs, max_depth]`` letter indices, left-aligned, -1 padded.
        num_letters: alphabet size (width of the letter one-hot).
        bidirectional: add the backward edge of every chain edge (edge feature tells direction).
        self_loops: add an edge from every node to itself (for ``GraphConvolution``).

    Returns:
        ``(graph, node_mask)``: ``graph.nodes`` is ``float32[num_graphs * max_depth,
        num_letters + max_depth]``, ``graph.edges`` is ``float32[num_edges, 3]`` (forward,
        backward, self one-hot, times the edge mask), ``node_mask`` is ``bool[num_graphs *
        max_depth]``.
    """
    num_graphs, depth = suffixes.shape
    letters = suffixes.astype(jnp.int32)
    node_mask = letters >= 0  # [G, D]
    letter_1h = jax.nn.one_hot(jnp.maximum(letters, 0), num_letters, dtype=jnp.float32)
    order_1h = jnp.broadcast_to(jnp.eye(depth, dtype=jnp.float32), (num_graphs, depth, depth))
    nodes = jnp.concatenate([letter_1h, order_1h], axis=-1) * node_mask[..., None]

    # Static edge lists of one graph (numpy: shapes and indices are known at trace time).
    local_s, local_r, kind = [], [], []
    for i in range(depth - 1):
        local_s.append(i), local_r.append(i + 1), kind.append(0)
        if bidirectional:
            local_s.append(i + 1), local_r.append(i), kind.append(1)
    if self_loops:
        for i in range(depth):
            local_s.append(i), local_r.append(i), kind.append(2)
    # int64 also when a depth-1 graph has no edges (an empty list would be float64).
    local_s, local_r = np.asarray(local_s, np.int64), np.asarray(local_r, np.int64)
    kind = np.asarray(kind, np.int64)
    offsets = (np.arange(num_graphs) * depth)[:, None]
    senders = (offsets + local_s[None]).reshape(-1)
    receivers = (offsets + local_r[None]).reshape(-1)
    flat_mask = node_mask.reshape(-1)
    # An edge is live only when both its ends are real letters.
    edge_mask = flat_mask[senders] & flat_mask[receivers]
    edges = jnp.asarray(np.eye(3, dtype=np.float32)[np.tile(kind, num_graphs)])
    edges = edges * edge_mask[:, None]
    graph = jraph.GraphsTuple(
        nodes=nodes.reshape(num_graphs * depth, -1),
        edges=edges,
        senders=jnp.asarray(senders, jnp.int32),
        receivers=jnp.asarray(receivers, jnp.int32),
        n_node=jnp.full((num_graphs,), depth, jnp.int32),
        n_edge=jnp.full((num_graphs,), len(local_s), jnp.int32),
        globals=None,
    )
    return graph, flat_mask


def _masked_mean(x: jax.Array, mask: jax.Array) -> jax.Array:
    """Mean of ``x[..., d, f]`` over ``d`` where ``mask[..., d]``; zero when nothing is valid."""
    w = mask.astype(x.dtype)[..., None]
    return (x * w).sum(-2) / jnp.maximum(w.sum(-2), 1.0)


class PathGNN(nn.Module):
    """jraph ``GraphNetwork`` encoder of skeleton-path suffixes (the proposed model).

    Attributes:
        num_letters: alphabet size.
        features: hidden and output width.
        rounds: message-passing rounds (each its own parameters).
    """

    num_letters: int
    features: int = 64
    rounds: int = 2

    @nn.compact
    def __call__(self, suffixes: jax.Array) -> jax.Array:
        """Encodes suffixes.

        Args:
            suffixes: ``int[..., max_depth]`` letter indices, -1 padded.

        Returns:
            ``float32[..., 2 * features]``.
        """
        batch_shape, depth = suffixes.shape[:-1], suffixes.shape[-1]
        flat = suffixes.reshape(-1, depth)
        graph, node_mask = suffix_graphs(flat, self.num_letters, bidirectional=True)
        node_w = node_mask.astype(jnp.float32)[:, None]
        graph = graph._replace(nodes=nn.Dense(self.features, name="embed")(graph.nodes) * node_w)
        for r in range(self.rounds):
            edge_mlp = nn.Dense(self.features, name=f"edge_{r}")
            node_mlp = nn.Dense(self.features, name=f"node_{r}")

            def update_edge_fn(edges, sent, received, globals_, edge_mlp=edge_mlp):
                del globals_
                live = edges[:, :3].sum(-1, keepdims=True)  # 1 on live edges, 0 on padding
                msg = nn.relu(edge_mlp(jnp.concatenate([edges[:, :3], sent, received], -1)))
                return jnp.concatenate([edges[:, :3], msg * live], -1)

            def update_node_fn(nodes, sent, received, globals_, node_mlp=node_mlp):
                del globals_, sent
                # received[:, 3:] sums the messages of live incoming edges.
                out = nn.relu(node_mlp(jnp.concatenate([nodes, received[:, 3:]], -1)))
                return (nodes + out) * node_w  # residual, padding nodes stay zero

            net = jraph.GraphNetwork(update_edge_fn=update_edge_fn, update_node_fn=update_node_fn)
            graph = net(graph)
            graph = graph._replace(edges=graph.edges[:, :3])
        nodes = graph.nodes.reshape(flat.shape[0], depth, self.features)
        first = nodes[:, 0]
        mean = _masked_mean(nodes, node_mask.reshape(flat.shape[0], depth))
        out = jnp.concatenate([first, mean], -1)
        return out.reshape(*batch_shape, 2 * self.features)


class PathGCN(nn.Module):
    """Ablation "gcn": jraph ``GraphConvolution`` over forward edges with self-loops.

    Attributes:
        num_letters: alphabet size.
        features: hidden and output width.
        rounds: convolution rounds.
    """

    num_letters: int
    features: int = 64
    rounds: int = 2

    @nn.compact
    def __call__(self, suffixes: jax.Array) -> jax.Array:
        """Encodes suffixes.

        Args:
            suffixes: ``int[..., max_depth]`` letter indices, -1 padded.

        Returns:
            ``float32[..., 2 * features]`` (masked node mean, twice as wide by a final Dense).
        """
        batch_shape, depth = suffixes.shape[:-1], suffixes.shape[-1]
        flat = suffixes.reshape(-1, depth)
        graph, node_mask = suffix_graphs(
            flat, self.num_letters, bidirectional=False, self_loops=True
        )
        node_w = node_mask.astype(jnp.float32)[:, None]
        nodes = graph.nodes
        for r in range(self.rounds):
            dense = nn.Dense(self.features, name=f"gcn_{r}")
            # add_self_edges=False: self loops are already edges; symmetric normalisation off
            # because padding edges are dropped by zeroing the senders' features instead.
            conv = jraph.GraphConvolution(
                update_node_fn=lambda x, dense=dense: dense(x),
                add_self_edges=False,
                symmetric_normalization=False,
            )
            graph = conv(graph._replace(nodes=nodes * node_w))
            nodes = nn.relu(graph.nodes) * node_w
        nodes = nodes.reshape(flat.shape[0], depth, self.features)
        mean = _masked_mean(nodes, node_mask.reshape(flat.shape[0], depth))
        out = nn.relu(nn.Dense(2 * self.features, name="readout")(mean))
        return out.reshape(*batch_shape, 2 * self.features)


class PathLSTM(nn.Module):
    """Ablation "lstm": an LSTM over the suffix letters, read from the last real letter backwards.

    The sequence is fed reversed (last letter first) so that the final carry is taken right after
    the next letter to reach; padding steps leave the carry unchanged.

    Attributes:
        num_letters: alphabet size.
        features: hidden width; output is ``2 * features`` (cell and hidden state).
    """

    num_letters: int
    features: int = 64

    @nn.compact
    def __call__(self, suffixes: jax.Array) -> jax.Array:
        """Encodes suffixes.

        Args:
            suffixes: ``int[..., max_depth]`` letter indices, -1 padded.

        Returns:
            ``float32[..., 2 * features]``.
        """
        batch_shape, depth = suffixes.shape[:-1], suffixes.shape[-1]
        flat = suffixes.reshape(-1, depth).astype(jnp.int32)[:, ::-1]  # reversed order
        mask = flat >= 0
        x = jax.nn.one_hot(jnp.maximum(flat, 0), self.num_letters, dtype=jnp.float32)
        cell = nn.OptimizedLSTMCell(self.features)
        zeros = jnp.zeros((flat.shape[0], self.features), jnp.float32)
        carry = (zeros, zeros)  # (cell, hidden)
        for t in range(depth):  # depth is tiny (<= 5): unrolled
            new_carry, _ = cell(carry, x[:, t])
            keep = mask[:, t][:, None]
            carry = jax.tree.map(lambda n, o, keep=keep: jnp.where(keep, n, o), new_carry, carry)
        out = jnp.concatenate(carry, -1)
        return out.reshape(*batch_shape, 2 * self.features)
