"""Shield Q-network: shapes, range, per-graph independence of the batched jraph GNN, task value."""

import chex
import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tljax.networks import (
    ObservationCNN,
    PatchConv,
    PathGCN,
    PathGNN,
    PathLSTM,
    ShieldEnsemble,
    ShieldQNetwork,
    suffix_graphs,
    task_value,
)

SUFFIXES = jnp.array(
    [[[0, 1, 2, -1, -1], [3, -1, -1, -1, -1]], [[2, 1, 0, 3, 3], [-1, -1, -1, -1, -1]]], jnp.int8
)


@pytest.mark.parametrize("task_planes", [0, 3])
@pytest.mark.parametrize("encoder", ["gnn"])  # the encoders alone are tested per graph below
def test_shield_q_shapes_and_range(encoder, task_planes):
    net = ShieldQNetwork(num_actions=4, num_letters=4, path_encoder=encoder, features=8, hidden=16,
                         obs_features=16, task_planes=task_planes)  # fmt: skip
    obs = jax.random.bernoulli(jax.random.key(0), 0.2, (2, 7, 7, 6)).astype(jnp.uint8)
    params = jax.jit(net.init)(jax.random.key(1), obs, SUFFIXES)
    q = jax.jit(net.apply)(params, obs, SUFFIXES)
    chex.assert_shape(q, (2, 2, 4))
    chex.assert_tree_all_finite(q)
    assert bool(jnp.all((q > 0) & (q < 1)))
    # Different paths get different values for the same observation.
    assert not np.allclose(q[0, 0], q[0, 1])


def test_shield_ensemble_is_the_mean_of_its_members():
    net = ShieldQNetwork(num_actions=4, num_letters=4, features=8, hidden=16, obs_features=16)
    ensemble = ShieldEnsemble(net, 3)
    obs = jax.random.bernoulli(jax.random.key(0), 0.2, (2, 7, 7, 6)).astype(jnp.uint8)
    params = jax.jit(ensemble.init)(jax.random.key(1), obs, SUFFIXES)
    members = [jax.tree.map(lambda x, i=i: x[i], params) for i in range(3)]
    q = jax.jit(ensemble.apply)(params, obs, SUFFIXES)
    chex.assert_shape(q, (2, 2, 4))
    member_apply = jax.jit(net.apply)
    expected = sum(member_apply(m, obs, SUFFIXES) for m in members) / 3
    np.testing.assert_allclose(q, expected, rtol=1e-5, atol=1e-6)
    kernels = [m["params"]["head_out"]["kernel"] for m in members]
    assert not np.allclose(kernels[0], kernels[1])  # each member from its own key
    assert not np.allclose(q, member_apply(members[0], obs, SUFFIXES), atol=1e-4)


@pytest.mark.parametrize("module", [PathGNN(5, 8), PathGCN(5, 8), PathLSTM(5, 8)])
def test_path_encoders_are_per_graph(module):
    """Batching graphs in one GraphsTuple must not leak messages between them."""
    flat = SUFFIXES.reshape(-1, 5)
    params = jax.jit(module.init)(jax.random.key(0), flat)
    apply = jax.jit(module.apply)
    together = apply(params, flat)
    alone = jnp.stack([apply(params, flat[i : i + 1])[0] for i in range(flat.shape[0])])
    np.testing.assert_allclose(together, alone, rtol=1e-5, atol=1e-6)
    # The order of letters matters ("ab" != "ba").
    ab = apply(params, jnp.array([[0, 1, -1, -1, -1], [1, 0, -1, -1, -1], *flat[2:]], jnp.int8))
    assert not np.allclose(ab[0], ab[1])


def test_suffix_graph_masks_padding():
    graph, mask = suffix_graphs(jnp.array([[0, 1, -1]], jnp.int8), 2, bidirectional=True)
    np.testing.assert_array_equal(mask, [True, True, False])
    chex.assert_shape(graph.nodes, (3, 2 + 3))
    live = np.asarray(graph.edges.sum(-1))
    senders, receivers = np.asarray(graph.senders), np.asarray(graph.receivers)
    for s, r, e in zip(senders, receivers, live, strict=True):
        assert e == (1.0 if s < 2 and r < 2 else 0.0)
    assert graph.nodes[2].sum() == 0  # the padding node carries no features


def test_task_value_max_over_valid_paths():
    path_q = jnp.array([[[0.1, 0.9], [0.5, 0.2], [0.99, 0.99]]])
    valid = jnp.array([[True, True, False]])
    np.testing.assert_allclose(task_value(path_q, valid), [[0.5, 0.9]])
    np.testing.assert_allclose(task_value(path_q, jnp.zeros_like(valid)), [[0.0, 0.0]])


def test_unknown_encoder_raises():
    net = ShieldQNetwork(num_actions=4, num_letters=4, path_encoder="mlp")
    with pytest.raises(ValueError, match="path_encoder"):
        net.init(jax.random.key(0), jnp.zeros((1, 7, 7, 6)), SUFFIXES[:1])


@pytest.mark.parametrize("shape", [(11, 11, 14), (7, 7, 10), (6, 6, 16), (4, 4, 16), (5, 8, 3)])
@pytest.mark.parametrize("strides", [(1, 1), (2, 2), (2, 1)])
def test_patch_conv_equals_flax_conv(shape, strides):
    x = jax.random.normal(jax.random.key(0), (3, *shape))
    reference = nn.Conv(8, (3, 3), strides=strides, padding="SAME")
    params = jax.jit(reference.init)(jax.random.key(1), x)
    expected = jax.jit(reference.apply)(params, x)
    patch = PatchConv(8, (3, 3), strides=strides)
    got = jax.jit(patch.apply)(params, x)  # the same parameter tree
    assert got.shape == expected.shape
    np.testing.assert_allclose(got, expected, rtol=1e-5, atol=1e-5)
    grads = [jax.jit(jax.grad(lambda p, m=m: (m.apply(p, x) ** 2).sum()))(params)
             for m in (reference, patch)]  # fmt: skip
    chex.assert_trees_all_close(grads[0], grads[1], rtol=1e-4, atol=1e-4)


@pytest.mark.parametrize("strides", [(1, 2), (2, 2)])
def test_cnn_with_extra_planes_equals_cnn_of_the_concatenation(strides):
    """Early fusion computes the observation's share of the first layer once: the same values
    and gradients as running the CNN on each [observation, planes] concatenation."""
    obs = jax.random.bernoulli(jax.random.key(0), 0.3, (3, 11, 11, 5)).astype(jnp.float32)
    planes = jax.random.normal(jax.random.key(1), (3, 2, 11, 11, 4))
    joint = jnp.concatenate([jnp.broadcast_to(obs[:, None], (3, 2, 11, 11, 5)), planes], -1)
    cnn = ObservationCNN(features=8, channels=(4, 6), strides=strides)
    params = jax.jit(cnn.init)(jax.random.key(2), joint.reshape(6, 11, 11, 9))
    fused = jax.eval_shape(cnn.init, jax.random.key(2), obs, planes)
    assert fused["params"].keys() == params["params"].keys()
    chex.assert_trees_all_equal_shapes(fused, params)

    def split(p, planes):
        return cnn.apply(p, obs, planes)

    def reference(p, planes):
        concat = jnp.concatenate([jnp.broadcast_to(obs[:, None], planes.shape[:-1] + (5,)),
                                  planes], -1)  # fmt: skip
        return cnn.apply(p, concat.reshape(-1, 11, 11, 9)).reshape(3, 2, -1)

    got, expected = jax.jit(split)(params, planes), jax.jit(reference)(params, planes)
    chex.assert_shape(got, (3, 2, 8))
    np.testing.assert_allclose(got, expected, rtol=1e-5, atol=1e-5)
    grads = [jax.jit(jax.grad(lambda p, pl, f=f: (f(p, pl) ** 2).sum(), argnums=(0, 1)))(
             params, planes) for f in (split, reference)]  # fmt: skip
    chex.assert_trees_all_close(grads[0], grads[1], rtol=1e-4, atol=1e-4)


def test_task_planes_make_the_cnn_see_each_path():
    """With early fusion the CNN input depends on the path: its gradient wrt the plane kernel is
    nonzero, and one path's Q does not change when another path of the batch row changes."""
    net = ShieldQNetwork(num_actions=4, num_letters=4, features=8, hidden=16, obs_features=16,
                         task_planes=2)  # fmt: skip
    obs = jax.random.bernoulli(jax.random.key(0), 0.2, (2, 7, 7, 6)).astype(jnp.uint8)
    params = jax.jit(net.init)(jax.random.key(1), obs, SUFFIXES)
    grads = jax.jit(jax.grad(lambda p: net.apply(p, obs, SUFFIXES).sum()))(params)
    assert float(jnp.abs(grads["params"]["plane_encoder"]["kernel"]["kernel"]).sum()) > 0
    other = SUFFIXES.at[:, 1].set(jnp.array([1, 2, -1, -1, -1], jnp.int8))
    apply = jax.jit(net.apply)
    q, q_other = apply(params, obs, SUFFIXES), apply(params, obs, other)
    np.testing.assert_allclose(q[:, 0], q_other[:, 0], rtol=1e-6)
    assert not np.allclose(q[:, 1], q_other[:, 1])


@pytest.mark.parametrize("strides, cells", [((2, 2), 3 * 3), ((1, 2), 6 * 6)])
def test_observation_cnn_strides(strides, cells):
    obs = jnp.zeros((2, 11, 11, 5), jnp.uint8)
    cnn = ObservationCNN(features=8, channels=(4, 6), strides=strides)
    params = jax.jit(cnn.init)(jax.random.key(0), obs)
    chex.assert_shape(params["params"]["Dense_0"]["kernel"], (cells * 6, 8))
    chex.assert_shape(jax.jit(cnn.apply)(params, obs), (2, 8))
    with pytest.raises(ValueError, match="strides"):
        ObservationCNN(strides=(1, 2, 2)).init(jax.random.key(0), obs)


def test_path_gnn_of_one_letter_paths():
    """``max_depth`` 1: the chain graphs have no edges, and the GNN still encodes each letter."""
    suffixes = jnp.array([[[0], [-1]], [[2], [1]]], jnp.int8)
    net = PathGNN(4, 8, 2)
    out = jax.jit(net.apply)(jax.jit(net.init)(jax.random.key(0), suffixes), suffixes)
    chex.assert_shape(out, (2, 2, 16))
    chex.assert_tree_all_finite(out)
    assert not np.allclose(out[0, 0], out[1, 0])  # different letters, different embeddings
