"""The temporal logic neural network (paper section 4.1.1): flax model and jitted training.

The model's node layers (equation (4)) are in :mod:`tljax.learn.features`; this module holds the
trainable part, the output layer: a weighted soft disjunction (equation (1)) over the final
values of all prefix nodes,

    y(e) = 1 - P(prod_s (1 - V(e, T-1, s) * w_s + ε)),   P(v) = -1 / (-1 + log v),

with ``w_s = sigmoid(θ_s)``. The activation is computed straight from the log of the product,
``S = Σ_s log(1 - V_s w_s + ε)``, ``y = 1 + 1 / (S - 1)``: taking ``exp`` and then ``log`` would
underflow (DESIGN.md). Terms with ``V_s = 0`` are taken as exactly ``log 1 = 0`` (ε only guards
the log at ``w_s = 1``). Training minimises the cross-entropy against the labels plus an Occam
penalty ``λ Σ_s w_s |s|`` with optax Adam, full batch, inside one ``lax.scan``. The learned MTA is
the set of prefixes with ``w_s > 0.5``.
"""

from __future__ import annotations

import functools

import chex
import jax
import jax.numpy as jnp
import optax
from flax import linen as nn
from flax import struct

DEFAULT_EPSILON = 1e-10
DEFAULT_INIT_LOGIT = -6.0  # sigmoid(-6) ~ 0.0025: first predictions are "negative" (DESIGN.md)


class SparseNodeValues(struct.PyTreeNode):
    """Binary node values ``V(e, T-1, s)`` as the coordinates of their ones.

    On the paper's data (traces <= 10 letters, depth 5) fewer than 1% of the 1024 x 9330 values
    are ones, so a gather plus ``segment_sum`` over the ones is ~100x less work per Adam step
    than the dense product; long RL traces hold most short prefixes, and there dense wins.

    Attributes:
        rows: int32[nnz], trace index of each one; padding entries hold ``num_traces`` (out of
            range, so ``segment_sum`` drops them).
        columns: int32[nnz], prefix column of each one (0 for padding).
        num_traces: N, the number of rows of the dense matrix.
    """

    rows: jax.Array
    columns: jax.Array
    # WARN: pytree_node=False, so you CAN NOT vmap on it: it fixes the output shape.
    num_traces: int = struct.field(pytree_node=False)


NodeValues = jax.Array | SparseNodeValues


def log_disjunction_sum(node_values: NodeValues, logits: jax.Array, epsilon: float) -> jax.Array:
    """``S = Σ_s V_s log(1 - w_s + ε)`` for binary node values, ``w = sigmoid(logits)``.

    Args:
        node_values: float[N, P] 0/1 values ``V(e, T-1, s)``, or the same as
            :class:`SparseNodeValues`.
        logits: float[P], the output weights' logits θ.
        epsilon: ε of equation (1).

    Returns:
        float[N], ``S <= 0``.
    """
    # 1 - sigmoid(θ) = sigmoid(-θ) keeps precision as w -> 1.
    log_terms = jnp.log(jax.nn.sigmoid(-logits) + epsilon)
    if isinstance(node_values, SparseNodeValues):
        return jax.ops.segment_sum(
            log_terms[node_values.columns], node_values.rows, num_segments=node_values.num_traces
        )
    return node_values @ log_terms


def disjunction_from_log(log_sum: jax.Array) -> jax.Array:
    """The soft disjunction ``1 - P(exp S) = 1 + 1 / (S - 1)``, float[...] in [0, 1)."""
    return 1.0 + 1.0 / (log_sum - 1.0)


class TLNN(nn.Module):
    """Output layer of the TLNN: a trainable soft disjunction over ``num_prefixes`` nodes.

    Attributes:
        num_prefixes: P, the number of prefix nodes (all prefixes up to the depth).
        init_logit: initial θ of every output weight.
        epsilon: ε of equation (1).
    """

    num_prefixes: int
    init_logit: float = DEFAULT_INIT_LOGIT
    epsilon: float = DEFAULT_EPSILON

    @nn.compact
    def __call__(self, node_values: NodeValues) -> jax.Array:
        """Log-sum ``S`` of the output disjunction.

        Args:
            node_values: float[N, P] final node values ``V(e, T-1, s)``, or
                :class:`SparseNodeValues`.

        Returns:
            float[N], ``S``; the prediction is ``disjunction_from_log(S)`` and the label is
            positive iff ``S < -1`` (prediction > 0.5).
        """
        logits = self.param(
            "output_logits",
            nn.initializers.constant(self.init_logit),
            (self.num_prefixes,),
            jnp.float32,
        )
        return log_disjunction_sum(node_values, logits, self.epsilon)


def tlnn_loss(
    log_sum: jax.Array,
    labels: jax.Array,
    trace_mask: jax.Array,
    weights: jax.Array,
    prefix_lengths: jax.Array,
    occam: jax.Array,
) -> jax.Array:
    """Mean cross-entropy over real traces plus ``occam * Σ_s w_s |s|``.

    Args:
        log_sum: float[N], ``S`` from :class:`TLNN`.
        labels: float[N], 1 for positive traces.
        trace_mask: float[N], 1 for real traces, 0 for padding rows.
        weights: float[P], output weights ``w = sigmoid(θ)``.
        prefix_lengths: float[P], ``|s|``.
        occam: float[], the penalty coefficient λ.

    Returns:
        float[], the loss.
    """
    neg_log_sum = jnp.maximum(-log_sum, 1e-12)
    log_one_minus = -jnp.log1p(neg_log_sum)  # log(1 - y) = -log(1 - S)
    log_y = jnp.log(neg_log_sum) + log_one_minus  # log y = log(-S) - log(1 - S)
    cross_entropy = -(labels * log_y + (1.0 - labels) * log_one_minus)
    mean_ce = jnp.sum(cross_entropy * trace_mask) / jnp.maximum(jnp.sum(trace_mask), 1.0)
    return mean_ce + occam * jnp.sum(weights * prefix_lengths)


class TrainResult(struct.PyTreeNode):
    """What one TLNN training run returns.

    Attributes:
        logits: float32[P], trained output logits θ.
        final_loss: float32[], the loss after the last step.
    """

    logits: jax.Array
    final_loss: jax.Array


def _adam_steps(loss_fn, params: dict, optimizer, num_steps: int) -> dict:
    """``num_steps`` optimiser steps on ``loss_fn(params)`` inside one ``lax.scan``."""

    def step(carry: tuple, _: None) -> tuple[tuple, None]:
        params, opt_state = carry
        grads = jax.grad(loss_fn)(params)
        updates, opt_state = optimizer.update(grads, opt_state, params)
        return (optax.apply_updates(params, updates), opt_state), None

    (params, _), _ = jax.lax.scan(step, (params, optimizer.init(params)), None, length=num_steps)
    return params


@functools.partial(jax.jit, static_argnames=("num_steps",))
def train_tlnn(
    node_values: NodeValues,
    labels: jax.Array,
    trace_mask: jax.Array,
    prefix_lengths: jax.Array,
    *,
    num_steps: int,
    learning_rate: jax.Array,
    occam: jax.Array,
    init_logit: jax.Array,
) -> TrainResult:
    """Trains the TLNN output layer with Adam, full batch, ``num_steps`` steps in one scan.

    Compiles once per (N, P, num_steps) (and nnz when sparse); the learning rate, the Occam
    coefficient and the initial logits are traced arguments, so sweeping them does not
    recompile. The gradient is full-batch, so the run is a deterministic function of its inputs;
    the caller supplies any randomness through ``init_logit`` (fit_mta adds a small keyed jitter
    to the low initial value, DESIGN.md: ~sigmoid(-6)).

    Args:
        node_values: float32[N, P] 0/1 node values (padding rows arbitrary, masked out), or
            :class:`SparseNodeValues`.
        labels: float32[N], 1 = positive.
        trace_mask: float32[N], 1 for real traces.
        prefix_lengths: float32[P], ``|s|`` of each prefix node.
        num_steps: Adam steps.
        learning_rate: float[], Adam's step size.
        occam: float[], λ of the Occam penalty.
        init_logit: float[] or float[P], initial θ of the output weights.

    Returns:
        A :class:`TrainResult`.
    """
    chex.assert_rank(prefix_lengths, 1)
    num_prefixes = prefix_lengths.shape[0]
    model = TLNN(num_prefixes=num_prefixes)
    params = {"params": {"output_logits": jnp.full((num_prefixes,), init_logit, jnp.float32)}}
    optimizer = optax.adam(learning_rate)

    def loss_fn(params: dict) -> jax.Array:
        log_sum = model.apply(params, node_values)
        weights = jax.nn.sigmoid(params["params"]["output_logits"])
        return tlnn_loss(log_sum, labels, trace_mask, weights, prefix_lengths, occam)

    params = _adam_steps(loss_fn, params, optimizer, num_steps)
    return TrainResult(
        logits=params["params"]["output_logits"], final_loss=loss_fn(params)
    )


# ---------------------------------------------------------------------------------------------
# Soft inner nodes (TLNNConfig(inner="soft")): equation (4) with equation (1)'s operators.
# ---------------------------------------------------------------------------------------------

DEFAULT_INNER_INIT_LOGIT = 20.0  # sigmoid(20) ~ 1 - 2e-9: inner operators start near crisp


def _soft_activation_from_log(log_product: jax.Array) -> jax.Array:
    """``P(exp S) = -1 / (-1 + S) = 1 / (1 - S)`` for ``S <= 0``, float[...] in (0, 1]."""
    return 1.0 / (1.0 - log_product)


def soft_conjunction(
    inputs: jax.Array, logits: jax.Array, epsilon: float = DEFAULT_EPSILON
) -> jax.Array:
    """Equation (1)'s weighted conjunction ``P(prod_j (1 - w_j (1 - x_j) + ε))``.

    Args:
        inputs: float[..., n] values ``x`` in [0, 1].
        logits: float[..., n] (broadcastable) logits of ``w = sigmoid(logits)``.
        epsilon: ε of equation (1).

    Returns:
        float[...], computed from the log of the product (DESIGN.md); ``1 - w (1 - x)`` is
        written ``sigmoid(-θ) + w x`` so that it keeps precision as ``w -> 1``.
    """
    weights = jax.nn.sigmoid(logits)
    terms = jax.nn.sigmoid(-logits) + weights * inputs
    return _soft_activation_from_log(jnp.sum(jnp.log(terms + epsilon), axis=-1))


def soft_disjunction(
    inputs: jax.Array, logits: jax.Array, epsilon: float = DEFAULT_EPSILON
) -> jax.Array:
    """Equation (1)'s weighted disjunction ``1 - P(prod_j (1 - x_j w_j + ε))``.

    Args:
        inputs: float[..., n] values ``x`` in [0, 1].
        logits: float[..., n] (broadcastable) logits of ``w = sigmoid(logits)``.
        epsilon: ε of equation (1).

    Returns:
        float[...]; ``1 - x w`` is written ``(1 - x) + x sigmoid(-θ)``.
    """
    terms = (1.0 - inputs) + inputs * jax.nn.sigmoid(-logits)
    return disjunction_from_log(jnp.sum(jnp.log(terms + epsilon), axis=-1))


def soft_node_values(
    traces: jax.Array,
    conj_logits: jax.Array,
    disj_logits: jax.Array,
    *,
    num_letters: int,
    depth: int,
    epsilon: float = DEFAULT_EPSILON,
) -> jax.Array:
    """Final node values of equation (4) with the soft operators of equation (1).

    ``V(e, t, s) = Disj([V(e, t-1, s), Conj([V(e, t-1, s[:-1]), e[s[-1], t]], wc_s)], wd_s)``,
    ``V(e, -1, s) = 0``, the empty prefix is 1; a padding step (letter -1) leaves every node as
    it was. Column order as in :func:`tljax.learn.features.prefix_table`.

    Args:
        traces: int[N, T] letter indices, -1 = no letter.
        conj_logits: float[P, 2] logits of each node's conjunction weights (parent, letter).
        disj_logits: float[P, 2] logits of each node's disjunction weights (previous value,
            conjunction).
        num_letters: K.
        depth: L; ``P = sum_{l<=L} K^l``.
        epsilon: ε.

    Returns:
        float32[N, P] in [0, 1].
    """
    num_traces = traces.shape[0]
    sizes = [num_letters**length for length in range(1, depth + 1)]
    chex.assert_shape((conj_logits, disj_logits), (sum(sizes), 2))
    starts = [sum(sizes[:i]) for i in range(depth)]
    conj = [conj_logits[a : a + n] for a, n in zip(starts, sizes, strict=True)]
    disj = [disj_logits[a : a + n] for a, n in zip(starts, sizes, strict=True)]
    initial = tuple(jnp.zeros((num_traces, n), jnp.float32) for n in sizes)
    letter_ids = jnp.arange(num_letters, dtype=jnp.int32)

    def step(layers: tuple, letters: jax.Array) -> tuple[tuple, None]:
        letters = letters.astype(jnp.int32)
        entered = (letters[:, None] == letter_ids[None, :]).astype(jnp.float32)  # [N, K]
        present = (letters >= 0)[:, None]
        updated = []
        for length in range(depth):
            if length == 0:
                parent = jnp.ones((num_traces, num_letters), jnp.float32)
            else:
                previous_layer = layers[length - 1]  # V(e, t-1, s[:-1])
                parent = jnp.repeat(previous_layer, num_letters, axis=1)
            letter = jnp.tile(entered, (1, sizes[length] // num_letters))
            both = jnp.stack([parent, letter], axis=-1)
            conjunction = soft_conjunction(both, conj[length], epsilon)
            value = soft_disjunction(
                jnp.stack([layers[length], conjunction], axis=-1), disj[length], epsilon
            )
            updated.append(jnp.where(present, value, layers[length]))
        return tuple(updated), None

    final, _ = jax.lax.scan(step, initial, jnp.swapaxes(traces, 0, 1))
    return jnp.concatenate(final, axis=1)


class SoftTLNN(nn.Module):
    """The whole TLNN with soft inner nodes: trainable conjunction, disjunction and output.

    Attributes:
        num_letters: K.
        depth: L.
        init_logit: initial output logit (low, DESIGN.md).
        inner_init_logit: initial logit of every inner weight.
        epsilon: ε of equation (1).
    """

    num_letters: int
    depth: int
    init_logit: float = DEFAULT_INIT_LOGIT
    inner_init_logit: float = DEFAULT_INNER_INIT_LOGIT
    epsilon: float = DEFAULT_EPSILON

    @nn.compact
    def __call__(self, traces: jax.Array) -> jax.Array:
        """Log-sum ``S`` of the output disjunction, float[N], for int[N, T] traces."""
        num_prefixes = sum(self.num_letters**length for length in range(1, self.depth + 1))
        inner = nn.initializers.constant(self.inner_init_logit)
        conj_logits = self.param("conj_logits", inner, (num_prefixes, 2), jnp.float32)
        disj_logits = self.param("disj_logits", inner, (num_prefixes, 2), jnp.float32)
        output_logits = self.param(
            "output_logits", nn.initializers.constant(self.init_logit), (num_prefixes,),
            jnp.float32,
        )
        values = soft_node_values(
            traces, conj_logits, disj_logits,
            num_letters=self.num_letters, depth=self.depth, epsilon=self.epsilon,
        )
        terms = (1.0 - values) + values * jax.nn.sigmoid(-output_logits)[None, :]
        return jnp.sum(jnp.log(terms + self.epsilon), axis=1)


@functools.partial(jax.jit, static_argnames=("num_letters", "depth", "num_steps"))
def train_soft_tlnn(
    traces: jax.Array,
    labels: jax.Array,
    trace_mask: jax.Array,
    prefix_lengths: jax.Array,
    *,
    num_letters: int,
    depth: int,
    num_steps: int,
    learning_rate: jax.Array,
    occam: jax.Array,
    init_logit: jax.Array,
    inner_init_logit: jax.Array,
) -> TrainResult:
    """Trains the soft TLNN (inner and output weights) with Adam, full batch, in one scan.

    Same loss as :func:`train_tlnn` (cross-entropy plus the Occam penalty on the output
    weights); the inner weights are trained too and carry no penalty.

    Args:
        traces: int8[N, T] letter indices, -1 = no letter.
        labels: float32[N].
        trace_mask: float32[N].
        prefix_lengths: float32[P].
        num_letters: K.
        depth: L, with ``P = sum_{l<=L} K^l``.
        num_steps: Adam steps.
        learning_rate: float[].
        occam: float[], λ.
        init_logit: float[] or float[P], initial output logits.
        inner_init_logit: float[], initial logit of every inner weight.

    Returns:
        A :class:`TrainResult` (``logits`` are the output logits).
    """
    chex.assert_rank(prefix_lengths, 1)
    num_prefixes = prefix_lengths.shape[0]
    model = SoftTLNN(num_letters=num_letters, depth=depth)
    inner = jnp.full((num_prefixes, 2), inner_init_logit, jnp.float32)
    params = {"params": {
        "conj_logits": inner, "disj_logits": inner,
        "output_logits": jnp.full((num_prefixes,), init_logit, jnp.float32),
    }}
    optimizer = optax.adam(learning_rate)

    def loss_fn(params: dict) -> jax.Array:
        log_sum = model.apply(params, traces)
        weights = jax.nn.sigmoid(params["params"]["output_logits"])
        return tlnn_loss(log_sum, labels, trace_mask, weights, prefix_lengths, occam)

    params = _adam_steps(loss_fn, params, optimizer, num_steps)
    return TrainResult(logits=params["params"]["output_logits"], final_loss=loss_fn(params))
