"""Sweeps (``python -m tljax sweep``): the spec and its refusals, members equal to their single
runs, no retrace across chunks, the layout pools, the host loop's outputs and exact resume, and
the members split over two forced CPU devices."""

import csv
import json
import os
import subprocess
import sys
import textwrap

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from json_strategies import json_values
from shield_tiny import CHUNK, TINY

from tljax.agents import checkpoint, sweep
from tljax.agents.config import PretrainConfig
from tljax.agents.pretrain import make_train
from tljax.agents.sweep_runner import run_sweep
from tljax.agents.sweep_spec import SWEEPABLE, parse_spec
from tljax.agents.train_setup import build_setup

# Member 0 is TINY itself; member 1 differs in the seed, the learning rate and the discount.
SPEC = {
    "env": TINY.env,
    "base": TINY.to_dict(),
    "zip": {"seed": [0, 1], "learning_rate": [TINY.learning_rate, 1e-3], "gamma": [0.95, 0.9]},
}


def test_spec_members_are_the_grid_times_the_zip():
    spec = parse_spec({
        "base": TINY.to_dict(),
        "grid": {"learning_rate": [1e-3, 2e-3], "seed": [0, 1, 2]},
        "zip": {"gamma": [0.9, 0.99], "target_tau": [0.1, 0.2]},
    })  # fmt: skip
    assert spec.axes == ("learning_rate", "seed", "gamma", "target_tau")
    assert len(spec.members) == 2 * 3 * 2
    assert spec.members[0] == (1e-3, 0, 0.9, 0.1)
    assert spec.members[1] == (1e-3, 0, 0.99, 0.2)  # the zip varies fastest
    assert spec.members[-1] == (2e-3, 2, 0.99, 0.2)
    assert spec.configs[5].seed == 2 and spec.configs[5].gamma == 0.99
    values = sweep.member_values(spec)
    assert values["seed"].dtype == np.int32 and values["gamma"].dtype == np.float32
    np.testing.assert_array_equal(values["seed"], [0, 0, 1, 1, 2, 2] * 2)
    # A float field given as a JSON integer stays a float (the field's type decides).
    floats = sweep.member_values(parse_spec({"base": {**TINY.to_dict(), "learning_rate": 1},
                                             "grid": {"learning_rate": [1, 0.5]}}))  # fmt: skip
    assert floats["learning_rate"].dtype == np.float32
    np.testing.assert_array_equal(floats["learning_rate"], [1.0, 0.5])
    single = parse_spec({"base": TINY.to_dict()})  # no axes: one member, the base
    assert single.members == ((),) and single.configs == (single.base,)


@pytest.mark.parametrize(
    ("spec", "message"),
    [
        ({"grid": {"num_envs": [8, 16]}}, "'num_envs' cannot be swept: it changes the train"),
        ({"grid": {"eval_every": [10, 20]}}, "'eval_every' cannot be swept: it is the schedule"),
        ({"zip": {"checkpoint_every": [1, 2]}}, "'checkpoint_every' cannot be swept: it is the"),
        ({"zip": {"loss": ["bce", "mse"]}}, "'loss' cannot be swept: it fixes the compiled"),
        ({"grid": {"learning_rat": [1e-3]}}, "unknown config field 'learning_rat'"),
        ({"grid": {"gamma": []}}, "'gamma' needs a non-empty list"),
        ({"grid": {"gamma": [0.9, "0.8"]}}, "'gamma' values must be numbers"),
        ({"zip": {"gamma": [0.9, 0.8], "seed": [1]}}, "'zip' lists must have one length"),
        ({"grid": {"gamma": [0.9, 1.5]}}, "sweep member 1 ({'gamma': 1.5}): config field 'gamma'"),
        ({"grid": {"ema_tau": [0.01, 0.02]}}, "'ema_tau' is None in the base config"),
        ({"grid": {"seed": [0]}, "zip": {"seed": [1]}}, "'seed' is set twice"),
        ({"grid": {"seed": [0]}, "bases": {}}, "unknown sweep spec key(s) bases"),
    ],
)
def test_spec_refusals_name_the_field(spec, message):
    with pytest.raises(ValueError) as error:
        parse_spec({"base": TINY.to_dict(), **spec})
    assert message in str(error.value)


def test_a_swept_field_set_by_a_flag_is_refused():
    with pytest.raises(ValueError, match="'seed' is set twice"):
        parse_spec({"base": TINY.to_dict(), "grid": {"seed": [0, 1]}}, {"seed": 3})


@pytest.mark.slow
def test_members_follow_their_single_runs(whole, trained):
    """Each member of the vmapped sweep (``whole``, restored from its checkpoint after two
    chunks) follows the single run of its own config: member 0 is TINY's run (the ``trained``
    fixture), member 1 a run of another seed, rate and discount. Equal keys, counters, levels
    and evaluation scores; parameters to float rounding (a swept value is an f32 array where
    the single run folds a Python float into the program)."""
    _, out = whole
    spec = _spec_with(2 * CHUNK)
    parts = sweep.prepare(spec)
    state = checkpoint.restore_state(os.path.join(out, "checkpoints"), parts.template(), 2 * CHUNK)
    other = make_train(spec.configs[1])
    single = jax.jit(other.init)(jax.random.key(1))
    single_chunk = jax.jit(other.make_chunk(CHUNK))
    for _ in range(2):
        single, single_metrics = single_chunk(single, jnp.int32(CHUNK))
    states, metrics = trained
    evals = (metrics.eval_success[CHUNK : 2 * CHUNK], single_metrics.eval_success)
    rows = [row for row in _log_rows(out) if int(row["iteration"]) == 2 * CHUNK]
    assert [int(row["member"]) for row in rows] == [0, 1]
    for i, reference in enumerate((states[2], single)):
        got = jax.tree.map(lambda x, i=i: x[i], state.train)
        chex.assert_trees_all_equal(
            jax.random.key_data(got.key), jax.random.key_data(reference.key)
        )
        assert int(got.iteration) == int(reference.iteration) == 2 * CHUNK
        assert int(got.updates) == int(reference.updates)
        assert int(got.level) == int(reference.level)
        chex.assert_trees_all_equal(got.replay.size, reference.replay.size)
        chex.assert_trees_all_close(got.params, reference.params, rtol=1e-4, atol=1e-5)
        scores = np.asarray(evals[i])
        assert (scores >= 0).sum() == 1  # one evaluation per chunk of 50 iterations
        assert float(rows[i]["eval_success"]) == pytest.approx(scores[scores >= 0][0], abs=1e-6)
    # The members really differ (seed, rate): their parameters are not the same.
    kernel = state.train.params["params"]["head_out"]["kernel"]
    assert not np.allclose(kernel[0], kernel[1])


def test_member_pools_stack_only_what_differs():
    config = PretrainConfig(env="Letter-7x7", layout_pool_size=16, minutes=None)
    setup = build_setup(config)
    shared, shared_axes = sweep.member_pools(setup, [0, 0, 0])
    assert all(a is None for a in jax.tree.leaves(shared_axes, is_leaf=lambda x: x is None))
    pools, axes = sweep.member_pools(setup, [0, 1, 0])
    flat_axes = jax.tree.leaves(axes, is_leaf=lambda x: x is None)
    stacked = [p for p, a in zip(jax.tree.leaves(pools), flat_axes, strict=True) if a == 0]
    assert stacked and all(p.shape[:2] == (3, 16) for p in stacked)  # [members, pool, ...]
    member_pool = jax.tree.map(lambda p, a: p[2] if a == 0 else p, pools, axes)
    chex.assert_trees_all_equal(member_pool, shared)  # member 2's seed is 0 again


def _log_rows(out) -> list[dict]:
    with open(os.path.join(out, "log.csv"), newline="") as f:
        rows = list(csv.DictReader(f))
    timing = ("wall_s", "env_steps_per_s", "updates_per_s")
    return [{k: v for k, v in row.items() if k not in timing} for row in rows]


def _spec_with(total: int) -> object:
    return parse_spec(SPEC, {"total_iterations": total})


@pytest.fixture(scope="module")
def whole(tmp_path_factory):
    """``(results, out dir)`` of the one-process sweep of ``SPEC`` to 100 iterations, that the
    resumed and the multi-device runs are compared with."""
    out = str(tmp_path_factory.mktemp("sweep") / "whole")
    return run_sweep(_spec_with(2 * CHUNK), out, progress=False, final_episodes=32), out


@pytest.mark.slow
def test_sweep_outputs_and_exact_resume(whole, tmp_path):
    """One sweep of 100 iterations against 50 then ``--resume`` to 100: the same log, the same
    member shields bit for bit; every output is written and a member is a shield."""
    results, whole = whole
    broken = str(tmp_path / "broken")
    run_sweep(_spec_with(CHUNK), broken, progress=False, final_episodes=32)
    with pytest.raises(ValueError, match="already holds a sweep's checkpoints"):
        run_sweep(_spec_with(2 * CHUNK), broken, progress=False, final_episodes=32)
    with pytest.raises(ValueError, match="other axes or member values"):
        other = parse_spec({**SPEC, "zip": {"seed": [0, 2]}}, {"total_iterations": 2 * CHUNK})
        run_sweep(other, broken, resume=True, progress=False)
    resumed = run_sweep(_spec_with(2 * CHUNK), broken, resume=True, progress=False,
                        final_episodes=32)  # fmt: skip
    assert _log_rows(whole) == _log_rows(broken)
    assert [int(r["member"]) for r in _log_rows(whole)] == [0, 1, 0, 1]
    for i in range(2):
        a, meta = checkpoint.restore_params(os.path.join(whole, "members", str(i)))
        b, _ = checkpoint.restore_params(os.path.join(broken, "members", str(i)))
        chex.assert_trees_all_equal(a, b)
        assert meta["config"]["seed"] == i and meta["level"] == results["members"][i]["level"]
    for key in ("success_per_level", "level", "iterations", "updates"):
        assert [m[key] for m in results["members"]] == [m[key] for m in resumed["members"]]
    assert results["members"][1]["learning_rate"] == 1e-3
    assert results["members"][0]["iterations"] == 2 * CHUNK and results["devices"] == 1
    for name in ("results.json", "summary.md"):
        assert os.path.getsize(os.path.join(whole, name)) > 0
    with open(os.path.join(whole, "summary.md")) as f:
        table = f.read().splitlines()
    assert table[0].startswith("| member | seed | learning_rate | gamma | level |")
    assert len(table) == 2 + 2
    from tljax.agents.cli import evaluate_checkpoint

    scored = evaluate_checkpoint([os.path.join(whole, "members", "1")], env=None, level=1,
                                 episodes=16, seed=0, max_num_paths=None, epsilon=0.0)  # fmt: skip
    assert 0.0 <= scored["success_rate"] <= 1.0


@pytest.mark.parametrize(
    ("flags", "message"),
    [
        (["--devices", "3"], "--devices must be in 1..1"),
        (["--final-episodes", "0"], "--final-episodes must be >= 1"),
        (["--total-iterations", "0"], "'total_iterations' must be positive"),
        (["--minutes", "-1"], "'minutes' must be positive"),
    ],
)
def test_cli_refuses_bad_numbers_before_compiling(tmp_path, capsys, flags, message):
    from tljax.__main__ import main

    spec = tmp_path / "spec.json"
    spec.write_text(json.dumps(SPEC))
    assert main(["sweep", "--spec", str(spec), "--out", str(tmp_path / "out"), *flags]) == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_cli_refuses_a_shape_field_before_compiling(tmp_path, capsys):
    from tljax.__main__ import main

    spec = tmp_path / "spec.json"
    spec.write_text(json.dumps({"base": TINY.to_dict(), "grid": {"hidden": [16, 32]}}))
    assert main(["sweep", "--spec", str(spec), "--out", str(tmp_path / "out")]) == 2
    assert "field 'hidden' cannot be swept: it changes the train state's shapes" in (
        capsys.readouterr().err
    )
    assert not (tmp_path / "out").exists()


def _assert_members_match(out: str, whole) -> dict:
    """The sweep in ``out`` ends as the one-process ``whole`` does: each member's scores, level,
    iterations and updates, and its shield to float rounding. Returns its ``results.json``."""
    single, single_dir = whole
    with open(os.path.join(out, "results.json")) as f:
        job = json.load(f)
    for key in ("success_per_level", "level", "iterations", "updates"):
        assert [m[key] for m in job["members"]] == [m[key] for m in single["members"]], key
    for i in range(2):
        a, _ = checkpoint.restore_params(os.path.join(out, "members", str(i)))
        b, _ = checkpoint.restore_params(os.path.join(single_dir, "members", str(i)))
        chex.assert_trees_all_close(a, b, atol=1e-5)
    return job


TWO_DEVICES = """
import json
import jax
from tljax.agents.sweep_runner import run_sweep
from tljax.agents.sweep_spec import parse_spec
assert jax.device_count() == 2, jax.devices()
spec = parse_spec(json.loads({spec!r}), {{"total_iterations": 100}})
run_sweep(spec, {out!r}, devices=2, progress=False, final_episodes=32)
"""


@pytest.mark.slow
def test_two_forced_devices_match_one(whole, tmp_path):
    """The members split over two CPU devices (``shard_map``) train as on one: the same levels
    and final scores, parameters equal to float rounding (each device vectorises its half of
    the members, one device all of them, so XLA may order a reduction differently)."""
    single, _ = whole
    env = {**os.environ, "XLA_FLAGS": os.environ.get("XLA_FLAGS", "")
           + " --xla_force_host_platform_device_count=2"}  # fmt: skip
    out = str(tmp_path / "two")
    script = TWO_DEVICES.format(spec=json.dumps(SPEC), out=out)
    done = subprocess.run([sys.executable, "-c", textwrap.dedent(script)], env=env,
                          capture_output=True, text=True, timeout=600)  # fmt: skip
    assert done.returncode == 0, done.stderr[-3000:]
    two = _assert_members_match(out, whole)
    assert (single["devices"], two["devices"]) == (1, 2)


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _two_processes(args: list[str], tmp_path) -> None:
    """``python -m tljax sweep ARGS`` as a 2-process job on 127.0.0.1 (one CPU device each)."""
    port = _free_port()
    env = {k: v for k, v in os.environ.items() if not k.startswith("JAX_COORDINATOR")}
    procs = [
        subprocess.Popen(
            [sys.executable, "-m", "tljax", "sweep", *args, "--coordinator",
             f"127.0.0.1:{port}", "--num-processes", "2", "--process-id", str(i),
             "--no-progress"],
            env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        )  # fmt: skip
        for i in range(2)
    ]
    for proc in procs:
        out, err = proc.communicate(timeout=600)
        assert proc.returncode == 0, err[-3000:]


def _assert_matches_one_process(out: str, whole) -> None:
    """The 2-process job in ``out`` gives the one-process sweep's levels and scores, its log's
    members, and its shields to float rounding."""
    job = _assert_members_match(out, whole)
    assert job["processes"] == 2 and job["devices"] == 2
    assert [int(r["member"]) for r in _log_rows(out)] == [0, 1, 0, 1]


@pytest.mark.slow
def test_two_processes_match_one(whole, tmp_path):
    """A 2-process job (jax.distributed, gloo on CPU, members split across the processes,
    orbax checkpoints written by both) run to 100 iterations gives the one-process sweep's
    levels and scores, and its shields to float rounding."""
    spec_file = tmp_path / "spec.json"
    spec_file.write_text(json.dumps(SPEC))
    out = str(tmp_path / "job")
    _two_processes(["--spec", str(spec_file), "--out", out, "--final-episodes", "32",
                    "--total-iterations", str(2 * CHUNK)], tmp_path)  # fmt: skip
    _assert_matches_one_process(out, whole)


@pytest.mark.slow
def test_two_processes_resume_and_match_one(whole, tmp_path):
    """The same job run to 50 iterations and resumed to 100 (each process restoring its
    members from the multi-process checkpoint) ends as the one-process sweep does."""
    spec_file = tmp_path / "spec.json"
    spec_file.write_text(json.dumps(SPEC))
    out = str(tmp_path / "job")
    common = ["--spec", str(spec_file), "--out", out, "--final-episodes", "32"]
    _two_processes([*common, "--total-iterations", str(CHUNK)], tmp_path)
    _two_processes([*common, "--total-iterations", str(2 * CHUNK), "--resume"], tmp_path)
    _assert_matches_one_process(out, whole)


@pytest.mark.slow
def test_a_sweep_saves_every_checkpoint_every_chunks_and_after_the_last(whole, tmp_path):
    """With ``checkpoint_every`` 3, a sweep of two chunks saves after the second alone, and its
    log and member shields are those of the sweep that saved after each chunk."""
    _, whole = whole
    out = str(tmp_path / "sparse")
    spec = parse_spec(SPEC, {"total_iterations": 2 * CHUNK, "checkpoint_every": 3})
    run_sweep(spec, out, progress=False, final_episodes=32)
    steps = sorted(int(n) for n in os.listdir(os.path.join(out, "checkpoints")) if n.isdigit())
    assert steps == [2 * CHUNK]
    assert _log_rows(out) == _log_rows(whole)
    for i in range(2):
        a, _ = checkpoint.restore_params(os.path.join(whole, "members", str(i)))
        b, _ = checkpoint.restore_params(os.path.join(out, "members", str(i)))
        chex.assert_trees_all_equal(a, b)


def test_shipped_sweep_specs_parse():
    """The specs ``make sweep`` and the docs name are valid sweeps."""
    folder = os.path.join(os.path.dirname(__file__), "..", "experiments", "sweeps")
    names = sorted(n for n in os.listdir(folder) if n.endswith(".json"))
    assert names
    for name in names:
        with open(os.path.join(folder, name)) as f:
            spec = parse_spec(json.load(f))
        assert len(spec.members) >= 2, name


@pytest.mark.slow
def test_the_sweep_ends_once_every_member_reached_its_target(tmp_path):
    """With ``target_success``, the sweep stops after the chunk in which the last member first
    reaches it, read independently from the log (the members start in the mixed phase, where
    the early stop judges, with a target any success passes), and not at the budget."""
    base = {**TINY.to_dict(), "start_level": TINY.top_level + 1, "target_success": 1e-6,
            "target_window": 1, "total_iterations": 8 * CHUNK}  # fmt: skip
    spec = parse_spec({"base": base, "grid": {"seed": [0, 1]}})
    out = str(tmp_path / "out")
    results = run_sweep(spec, out, progress=False, final_episodes=16)
    first = {}
    for row in _log_rows(out):
        judged = int(row["eval_level"]) == TINY.top_level and float(row["eval_success"]) > 0
        if judged and int(row["member"]) not in first:
            first[int(row["member"])] = int(row["iteration"])
    assert sorted(first) == [0, 1]
    assert results["stopped_early"]
    assert [m["first_at_target"] for m in results["members"]] == [first[0], first[1]]
    last = max(first.values())
    assert last < 8 * CHUNK
    assert [m["iterations"] for m in results["members"]] == [last, last]


def test_cpu_devices_flag_presents_the_cores_as_devices(tmp_path):
    """``--cpu-devices 2`` gives JAX two CPU devices (set before any is used); 0 is refused."""
    spec = tmp_path / "spec.json"
    spec.write_text(json.dumps({"base": TINY.to_dict(), "grid": {"hidden": [16, 32]}}))
    code = (
        "import jax; from tljax.__main__ import main; "
        f"rc = main(['sweep', '--spec', {str(spec)!r}, '--cpu-devices', '2']); "
        "print(rc, jax.device_count())"
    )
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    done = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                          timeout=300)  # fmt: skip
    assert done.stdout.split() == ["2", "2"], done.stderr[-2000:]
    from tljax.__main__ import main

    assert main(["sweep", "--spec", str(spec), "--cpu-devices", "0"]) == 2


_json = json_values()
_fields = st.sampled_from([*SWEEPABLE, "num_envs", "loss", "eval_every", "nope"])
_axes = st.dictionaries(_fields, st.lists(_json | st.floats(0.01, 0.99), max_size=3), max_size=2)
_specs = st.fixed_dictionaries({}, optional={
    "env": _json | st.sampled_from(["Letter-7x7", "Toy-4x4-3", "Maze-11x11"]),
    "preset": _json | st.sampled_from(["letter", "maze"]),
    "base": st.dictionaries(_fields, _json, max_size=3) | _json,
    "grid": _axes | _json,
    "zip": _axes | _json,
    "extra": _json,
})  # fmt: skip


@settings(max_examples=300, deadline=None)
@given(_specs)
def test_any_spec_parses_or_is_a_value_error(spec):
    """Whatever JSON a spec holds, parsing it succeeds or raises a ValueError (a message, not a
    TypeError or KeyError from inside)."""
    try:
        parsed = parse_spec(spec)
    except ValueError as error:
        assert str(error)
    else:
        assert len(parsed.configs) == len(parsed.members) >= 1


@pytest.mark.slow
def test_every_sweepable_field_traces():
    """All of SWEEPABLE swept at once (two members) run through init and two chunks (traced
    once), and each member keeps its own values."""
    values = {
        "seed": [0, 1], "learning_rate": [1e-3, 2e-3], "mixed_learning_rate": [1e-4, 2e-4],
        "max_grad_norm": [1.0, 5.0], "gamma": [0.9, 0.95], "target_tau": [0.01, 0.05],
        "ema_tau": [0.01, 0.1], "huber_delta": [1.0, 0.5], "epsilon_start": [1.0, 0.5],
        "epsilon_end": [0.05, 0.1], "epsilon_decay_iterations": [100, 200],
        "promote_threshold": [0.5, 0.9], "lower_level_fraction": [0.0, 0.3],
        "mixed_lower_fraction": [0.5, 0.2],
    }  # fmt: skip
    assert sorted(values) == sorted(SWEEPABLE)
    base = {**TINY.to_dict(), "loss": "huber", "ema_tau": 0.01, "mixed_learning_rate": 1e-4,
            "learning_starts": 8}  # fmt: skip
    parts = sweep.prepare(parse_spec({"base": base, "zip": values}))
    chex.clear_trace_counter()
    chunk = jax.jit(
        chex.assert_max_traces(sweep.make_sweep_chunk(parts.setup, 10, parts.pool_axes), n=1)
    )
    state, metrics = chunk(parts.init(), parts.pools, jnp.int32(10))
    state, _ = chunk(state, parts.pools, jnp.int32(10))  # no retrace across chunks
    chex.assert_tree_all_finite(state.train.params)
    chex.assert_tree_all_finite(state.train.ema_params)
    assert int(state.train.updates[0]) > 0
    np.testing.assert_allclose(metrics.epsilon[0], [1.0, 0.5])  # each member's own schedule
    np.testing.assert_array_equal(state.values["epsilon_decay_iterations"], [100, 200])
