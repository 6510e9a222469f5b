"""Pre-training with its envs and update batches split over two forced CPU devices trains as on
one device, and resumes there; bad device counts are ValueErrors naming them."""

import csv
import json
import os
import subprocess
import sys
import textwrap

import chex
import jax
import numpy as np
import pytest
from shield_tiny import TINY

from tljax.agents import checkpoint
from tljax.agents.env_sharding import env_mesh
from tljax.agents.pretrain import make_train

RUNS = r"""
import json, math, re, sys
import jax
sys.path.insert(0, {tests!r})
from shield_tiny import TINY
from tljax.__main__ import main
from tljax.agents.runner import pretrain
flags = ["--config", {config!r}, "--out", {two!r}, "--devices", "2", "--cpu-devices", "2",
         "--no-progress", "--final-episodes", "32"]
assert main(["pretrain", *flags, "--total-iterations", "100"]) == 0
assert jax.device_count() == 2, jax.devices()
assert main(["pretrain", *flags, "--total-iterations", "150", "--resume"]) == 0
pretrain(TINY.replace(total_iterations=150), {one!r}, progress=False, final_episodes=32)
# What the runner compiles: the envs split over both devices, gradients summed across them.
import jax.numpy as jnp
from tljax.agents.env_sharding import data_parallel, env_mesh
from tljax.agents.pretrain import make_train
trainer = make_train(TINY)
mesh = env_mesh(TINY.num_envs, 2, TINY.batch_size)
state, jit_kwargs, traced_under = data_parallel(jax.jit(trainer.init)(jax.random.key(0)), mesh)
with traced_under:
    chunk = jax.jit(trainer.make_chunk(4), **jit_kwargs)
    text = chunk.lower(state, jnp.int32(4), jnp.int32(0)).compile().as_text()
    state, _ = chunk(state, jnp.int32(4), jnp.int32(0))
obs = state.envs.obs
# Floats summed across devices (all-reduce results): without the batch split only a metric
# is, with it every gradient is (and some activations), so at least as many as there are params.
summed = 0
for line in text.splitlines():
    if " all-reduce(" in line and " = " in line:
        result = line.split(" = ", 1)[1].split(" all-reduce(")[0]
        for dims in re.findall(r"f32\[([0-9,]*)\]", result):
            summed += math.prod(int(d) for d in dims.split(",") if d)
params = sum(x.size for x in jax.tree.leaves(state.params))
print(json.dumps({{"obs_shards": [s.data.shape[0] for s in obs.addressable_shards],
                   "grad_sums": summed >= params}}))
"""

TIMING = ("wall_s", "env_steps_per_s", "updates_per_s")
NETWORK_FLOATS = ("loss", "q_mean")  # means of the network's outputs: to float rounding


def _leaves(state) -> list[np.ndarray]:
    def data(x):
        return jax.random.key_data(x) if jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key) else x

    return [np.asarray(x) for x in jax.tree.leaves(jax.tree.map(data, state))]


@pytest.mark.slow
def test_two_devices_train_as_one_and_resume(tmp_path):
    """The envs, replay, keys and counters end equal bit for bit, and so do the log's scores,
    levels and counts and the final scores; the networks, the optimiser and the log's loss and
    mean Q to float rounding: each device takes the gradient of its half of the batch and the
    halves are summed across devices, so the float sums run in another order (about 2e-6 apart
    after 200 iterations)."""
    one, two = str(tmp_path / "one"), str(tmp_path / "two")
    tests = os.path.dirname(os.path.abspath(__file__))
    config = tmp_path / "tiny.json"
    config.write_text(json.dumps(TINY.to_dict()))
    script = RUNS.format(tests=tests, config=str(config), one=one, two=two)
    done = subprocess.run([sys.executable, "-c", textwrap.dedent(script)], capture_output=True,
                          text=True, timeout=900)  # fmt: skip
    assert done.returncode == 0, done.stderr[-3000:]
    compiled = json.loads(done.stdout.strip().splitlines()[-1])
    assert compiled == {"obs_shards": [TINY.num_envs // 2] * 2, "grad_sums": True}
    results = {}
    for name, out in (("one", one), ("two", two)):
        with open(os.path.join(out, "results.json")) as f:
            results[name] = json.load(f)
    assert (results["one"]["devices"], results["two"]["devices"]) == (1, 2)
    for key in ("iterations", "updates", "level", "success_per_level"):
        assert results["one"][key] == results["two"][key], key
    assert results["two"]["iterations"] == 150
    rows = []
    for out in (one, two):
        with open(os.path.join(out, "log.csv"), newline="") as f:
            rows.append(list(csv.DictReader(f)))
    assert len(rows[0]) == len(rows[1]) == 3
    for row_one, row_two in zip(*rows, strict=True):
        for k in row_one:
            if k in NETWORK_FLOATS:
                np.testing.assert_allclose(float(row_one[k]), float(row_two[k]), rtol=1e-4)
            elif k not in TIMING:
                assert row_one[k] == row_two[k], k
    template = jax.eval_shape(make_train(TINY).init, jax.random.key(TINY.seed))
    a, b = (checkpoint.restore_state(os.path.join(o, "checkpoints"), template) for o in (one, two))
    for part in ("replay", "envs", "key", "iteration", "updates", "level", "episodes"):
        for x, y in zip(_leaves(getattr(a, part)), _leaves(getattr(b, part)), strict=True):
            np.testing.assert_array_equal(x, y, err_msg=part)
    chex.assert_trees_all_close(
        (a.params, a.target_params, a.opt_state), (b.params, b.target_params, b.opt_state),
        atol=1e-5,
    )  # fmt: skip


def test_bad_device_flags_end_the_command_naming_them(tmp_path, capsys):
    from tljax.__main__ import main

    out = tmp_path / "run"
    assert main(["pretrain", "--out", str(out), "--devices", "5"]) == 2
    assert "--devices must be in 1.." in capsys.readouterr().err
    assert main(["pretrain", "--out", str(out), "--cpu-devices", "0"]) == 2
    assert "--cpu-devices must be >= 1" in capsys.readouterr().err
    assert not out.exists()


def test_bad_device_counts_are_value_errors():
    with pytest.raises(ValueError, match="--devices must be in 1.."):
        env_mesh(8, 0)
    with pytest.raises(ValueError, match="--devices must be in 1.."):
        env_mesh(8, jax.device_count() + 1)
    assert env_mesh(8, 1) is None


def test_num_envs_that_do_not_split_are_named(monkeypatch):
    monkeypatch.setattr(jax, "devices", lambda: [object()] * 3)
    with pytest.raises(ValueError, match="num_envs=8 does not split evenly over 3 devices"):
        env_mesh(8, 3)


def test_a_batch_that_does_not_split_is_named(monkeypatch):
    monkeypatch.setattr(jax, "devices", lambda: [object()] * 2)
    with pytest.raises(ValueError, match="batch_size=33 does not split evenly over 2 devices"):
        env_mesh(8, 2, batch_size=33)
