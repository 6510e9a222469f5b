"""Tests of the TLNN's node layers (equation (4)) and its output layer and training."""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tljax.learn import TLNNConfig, fit_mta
from tljax.learn.features import node_values, prefix_table
from tljax.learn.tlnn import (
    TLNN,
    SoftTLNN,
    SparseNodeValues,
    disjunction_from_log,
    log_disjunction_sum,
    soft_conjunction,
    soft_disjunction,
    soft_node_values,
    tlnn_loss,
    train_tlnn,
)
from tljax.logic import is_subsequence, strings_to_array


def test_prefix_table_layout():
    table = prefix_table(3, 3)
    assert table.num_prefixes == 3 + 9 + 27
    assert table.columns_up_to(1) == 3 and table.columns_up_to(2) == 12
    strings = table.strings("xyz")
    assert strings[:4] == ["x", "y", "z", "xx"]
    assert len(set(strings)) == table.num_prefixes
    for column, word in enumerate(strings):
        parent = table.parents[column]
        assert (parent == -1) == (len(word) == 1)
        if parent >= 0:
            assert strings[parent] == word[:-1]
        assert "xyz"[table.last_letters[column]] == word[-1]
        assert table.lengths[column] == len(word)


def test_node_values_are_subsequence_indicators():
    alphabet = "abcd"
    rng = np.random.default_rng(0)
    traces = ["", "a", "aa", "abab", "dcba", "abcdabcd"] + [
        "".join(rng.choice(list(alphabet), rng.integers(1, 9))) for _ in range(30)
    ]
    array = strings_to_array(traces, alphabet, max_len=10)  # trailing -1 padding
    values = np.asarray(node_values(jnp.asarray(array), num_letters=4, depth=3))
    strings = prefix_table(4, 3).strings(alphabet)
    chex.assert_shape(values, (len(traces), len(strings)))
    expected = np.array([[is_subsequence(s, t) for s in strings] for t in traces])
    np.testing.assert_array_equal(values, expected)


def test_node_values_one_letter_matches_one_position():
    # "aa" needs two a's: V(e, t-1, "a") is read before step t updates it.
    values = np.asarray(node_values(jnp.asarray([[0, -1, -1], [0, 0, -1]], jnp.int8),
                                    num_letters=1, depth=3))
    np.testing.assert_array_equal(values, [[True, False, False], [True, True, False]])


def test_disjunction_matches_equation_one():
    rng = np.random.default_rng(1)
    values = (rng.random((5, 7)) < 0.4).astype(np.float32)
    logits = rng.normal(size=7).astype(np.float32)
    epsilon = 1e-10
    weights = 1 / (1 + np.exp(-logits.astype(np.float64)))
    product = np.prod(1 - values * weights + epsilon * values, axis=1)
    expected = 1 - (-1 / (-1 + np.log(product)))
    log_sum = log_disjunction_sum(jnp.asarray(values), jnp.asarray(logits), epsilon)
    np.testing.assert_allclose(disjunction_from_log(log_sum), expected, rtol=1e-5, atol=1e-6)


def test_sparse_equals_dense():
    rng = np.random.default_rng(2)
    values = rng.random((6, 11)) < 0.3
    logits = jnp.asarray(rng.normal(size=11), jnp.float32)
    rows, columns = np.nonzero(values)
    pad = 5
    sparse = SparseNodeValues(
        rows=jnp.asarray(np.concatenate([rows, np.full(pad, 6)]), jnp.int32),
        columns=jnp.asarray(np.concatenate([columns, np.zeros(pad)]), jnp.int32),
        num_traces=6,
    )
    dense = log_disjunction_sum(jnp.asarray(values, jnp.float32), logits, 1e-10)
    np.testing.assert_allclose(log_disjunction_sum(sparse, logits, 1e-10), dense, rtol=1e-6)
    jitted = jax.jit(log_disjunction_sum, static_argnums=2)
    np.testing.assert_allclose(jitted(sparse, logits, 1e-10), dense, rtol=1e-6)


def test_gradients_finite_where_the_product_underflows():
    # 9330 nodes all true: prod(1 - w) underflows in float32, the log-domain form does not.
    values = jnp.ones((4, 9330), jnp.float32)
    model = TLNN(num_prefixes=9330)
    params = model.init(jax.random.key(0), values)
    logits = params["params"]["output_logits"]
    np.testing.assert_allclose(logits, -6.0)

    def loss(p):
        log_sum = model.apply(p, values)
        weights = jax.nn.sigmoid(p["params"]["output_logits"])
        return tlnn_loss(log_sum, jnp.array([1.0, 0.0, 1.0, 0.0]), jnp.ones(4), weights,
                         jnp.ones(9330), jnp.float32(1e-3))

    grads = jax.grad(loss)(params)
    chex.assert_tree_all_finite(grads)
    chex.assert_tree_all_finite(loss(params))


def test_training_reduces_loss_and_finds_the_path():
    # Node values for prefixes a, b, ab of four traces; the label is "contains ab".
    values = jnp.asarray([[1, 1, 1], [1, 1, 0], [1, 0, 0], [0, 1, 0]], jnp.float32)
    labels = jnp.asarray([1, 0, 0, 0], jnp.float32)
    lengths = jnp.asarray([1, 1, 2], jnp.float32)
    init = jnp.full((3,), -6.0, jnp.float32)
    result = train_tlnn(values, labels, jnp.ones(4), lengths, num_steps=200,
                        learning_rate=jnp.float32(0.2), occam=jnp.float32(1e-3), init_logit=init)
    chex.assert_tree_all_finite(result)
    weights = np.asarray(jax.nn.sigmoid(result.logits))
    assert weights[2] > 0.5 and weights[0] < 0.5 and weights[1] < 0.5
    untrained = train_tlnn(values, labels, jnp.ones(4), lengths, num_steps=0,
                           learning_rate=jnp.float32(0.2), occam=jnp.float32(1e-3),
                           init_logit=init)
    assert float(result.final_loss) < float(untrained.final_loss)


@pytest.mark.parametrize("masked_row", [0, 3])
def test_masked_rows_do_not_count(masked_row):
    log_sum = jnp.asarray([-5.0, -0.1, -3.0, -0.2])
    labels = jnp.asarray([1.0, 0.0, 1.0, 0.0])
    mask = jnp.ones(4).at[masked_row].set(0.0)
    flipped = labels.at[masked_row].set(1.0 - labels[masked_row])
    zero = jnp.zeros(1)
    a = tlnn_loss(log_sum, labels, mask, zero, zero, jnp.float32(0.0))
    b = tlnn_loss(log_sum, flipped, mask, zero, zero, jnp.float32(0.0))
    np.testing.assert_allclose(a, b)


def test_soft_operators_match_equation_one():
    rng = np.random.default_rng(0)
    x = rng.random((5, 3)).astype(np.float32)
    logits = rng.normal(size=(5, 3)).astype(np.float32)
    w, eps = 1.0 / (1.0 + np.exp(-logits)), 1e-10
    activation = lambda v: -1.0 / (-1.0 + np.log(v))  # noqa: E731
    conj = activation(np.prod(1.0 - w * (1.0 - x) + eps, axis=-1))
    disj = 1.0 - activation(np.prod(1.0 - x * w + eps, axis=-1))
    np.testing.assert_allclose(soft_conjunction(x, logits), conj, rtol=1e-5)
    np.testing.assert_allclose(soft_disjunction(x, logits), disj, rtol=1e-5)


def test_soft_node_values_rank_matched_prefixes_higher_and_skip_padding():
    traces = jnp.asarray(strings_to_array(["ab", "ba"], "ab", max_len=4))  # padded with -1
    inner = jnp.full((6, 2), 20.0)
    values = np.asarray(soft_node_values(traces, inner, inner, num_letters=2, depth=2))
    assert values.shape == (2, 6) and np.all((values >= 0) & (values <= 1))
    # Columns a, b, aa, ab, ba, bb: in "ab" the prefix ab is matched, ba and aa are not.
    assert values[0, 3] > values[0, 4] and values[0, 3] > values[0, 2]
    assert values[1, 4] > values[1, 3]
    short = jnp.asarray(strings_to_array(["ab", "ba"], "ab"))  # the same without padding
    np.testing.assert_allclose(
        soft_node_values(short, inner, inner, num_letters=2, depth=2), values, rtol=1e-6
    )


def test_soft_inner_weights_get_gradients():
    traces = jnp.asarray(strings_to_array(["ab", "ba", "a"], "ab"))
    model = SoftTLNN(num_letters=2, depth=2, inner_init_logit=3.0)
    params = model.init(jax.random.key(0), traces)

    def loss(params):
        weights = jax.nn.sigmoid(params["params"]["output_logits"])
        return tlnn_loss(model.apply(params, traces), jnp.array([1.0, 0.0, 0.0]), jnp.ones(3),
                         weights, jnp.asarray([1, 1, 2, 2, 2, 2], jnp.float32), jnp.float32(0.0))

    grads = jax.jit(jax.grad(loss))(params)["params"]
    chex.assert_tree_all_finite(grads)
    assert float(jnp.abs(grads["conj_logits"]).max()) > 0.0
    assert float(jnp.abs(grads["disj_logits"]).max()) > 0.0


def test_soft_inner_fit_extracts_the_path_by_itself():
    alphabet, rng = "abc", np.random.default_rng(10)
    traces = ["".join(rng.choice(list(alphabet), rng.integers(1, 7))) for _ in range(256)]
    labels = np.asarray(["a" in t and "b" in t[t.index("a") + 1:] for t in traces])  # "ab"
    # No prune/grow: the MTA is the soft network's own thresholded output weights.
    config = TLNNConfig(inner="soft", prune=False, grow=False)
    result = fit_mta(traces, labels, alphabet, max_depth=2, config=config)
    assert str(result.mta) == "ab" and result.train_accuracy == 1.0


def test_bad_inner_mode_raises():
    with pytest.raises(ValueError, match="config.inner"):
        fit_mta(["ab"], [True], "ab", config=TLNNConfig(inner="fuzzy"))
