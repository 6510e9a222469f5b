"""Host loop of a sweep: one jitted chunk for all members, tqdm, a CSV log with a ``member``
column, orbax checkpoints with exact ``--resume``, each member's final evaluation and shield.

``out_dir`` receives ``log.csv``, ``results.json``, ``summary.md`` (the table printed at the end),
``curves.png`` (with matplotlib installed), ``checkpoints/`` and ``members/<i>/``: member ``i``'s
shield, which ``evaluate-shield`` and the online phase read like a ``pretrain`` run's.
"""

from __future__ import annotations

import csv
import json
import os
import shutil
import sys
import time
from types import SimpleNamespace
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from tljax.agents import checkpoint, distributed, sweep
from tljax.agents.records import shield_params
from tljax.agents.run_log import CSV_FIELDS, trim_log
from tljax.agents.runner import chunk_row, target_reached, target_scores
from tljax.agents.sweep_spec import SweepSpec

SWEEP_FIELDS = ("member", *CSV_FIELDS)


def _spec_meta(spec: SweepSpec) -> dict[str, Any]:
    return {"config": spec.base.to_dict(), "axes": list(spec.axes),
            "members": [list(m) for m in spec.members]}  # fmt: skip


def _check_resumable(spec: SweepSpec, meta: dict[str, Any]) -> None:
    """Raises ValueError naming what differs between ``spec`` and a checkpoint's sweep."""
    from tljax.agents.provenance import config_diff

    diff = config_diff(spec.base, meta)
    if diff:
        raise ValueError(f"--resume: checkpoint config differs in field(s) {', '.join(diff)}")
    saved = meta.get("sweep", {})
    if saved.get("axes") != list(spec.axes) or saved.get("members") != [
        list(m) for m in spec.members
    ]:
        raise ValueError("--resume: the checkpoint's sweep has other axes or member values")


def _member_rows(metrics, counters: dict, wall: float, chunk_wall: float, spec: SweepSpec):
    """One ``log.csv`` row per member (:func:`tljax.agents.runner.chunk_row` of its slice of
    the host ``metrics`` ``[size, M]`` and ``counters``)."""
    rows = []
    for i, config in enumerate(spec.configs):
        state = SimpleNamespace(**{name: value[i] for name, value in counters.items()})
        member = jax.tree.map(lambda x, i=i: x[:, i], metrics)
        rows.append({"member": i, **chunk_row(member, state, wall, chunk_wall, config)})
    return rows


def run_sweep(
    spec: SweepSpec,
    out_dir: str,
    *,
    resume: bool = False,
    devices: int | None = None,
    progress: bool = True,
    final_episodes: int = 500,
) -> dict[str, Any]:
    """Trains every member of ``spec`` together, checkpointing into ``out_dir`` every
    ``checkpoint_every`` chunks of the base config and after the last.

    The budget is the base config's (``total_iterations``, ``minutes``), shared by all members.
    With ``target_success`` set, the sweep ends once every member has reached it (members that
    reach it first go on training; ``results.json`` gives each member's first iteration at the
    target).

    Args:
        spec: the parsed sweep.
        out_dir: output dir (see the module docstring).
        resume: continue from the newest checkpoint in ``out_dir`` (same spec but for the host
            fields: the budget may change).
        devices: how many devices to split the members over (default: all JAX sees).
        progress: show a tqdm bar (the best and worst member's last evaluation).
        final_episodes: episodes per level of each member's final evaluation.

    Returns:
        The results dict also written to ``results.json``.

    Raises:
        ValueError: ``final_episodes < 1``; a fresh sweep into an ``out_dir`` holding
            checkpoints; ``resume`` with a checkpoint of another sweep; a device count that does
            not divide the members.
    """
    from tqdm import tqdm

    if final_episodes < 1:
        raise ValueError(f"--final-episodes must be >= 1, got {final_episodes}")
    base, num_members = spec.base, len(spec.members)
    primary = distributed.is_primary()
    ckpt_dir = os.path.join(out_dir, "checkpoints")
    distributed.barrier("sweep:start")  # every process sees the dir as it was before the run
    saved = checkpoint.latest_step(ckpt_dir)
    if not resume and saved is not None:
        raise ValueError(
            f"{out_dir} already holds a sweep's checkpoints: pass --resume to continue it, or "
            "choose another --out"
        )
    mesh = sweep.member_mesh(num_members, devices)
    parts = sweep.prepare(spec)
    setup, pools, pool_axes = parts.setup, parts.pools, parts.pool_axes
    resuming = resume and saved is not None
    if resuming:
        template = parts.template()
        sharding = None if mesh is None else sweep.member_sharding(mesh)

        def restore(step: int):
            _check_resumable(spec, checkpoint.read_meta(ckpt_dir, step))
            return checkpoint.restore_state(ckpt_dir, template, step, sharding=sharding)

        state, _, skipped = checkpoint.restore_newest(ckpt_dir, restore)
        for step, reason in skipped:
            print(f"sweep: --resume skipped step {step}: {reason}", file=sys.stderr)
    else:
        state = sweep.place(parts.init(), mesh)
    pools = sweep.place(pools, mesh, pool_axes)
    log_path = os.path.join(out_dir, "log.csv")
    iteration = int(distributed.host_value(state.train.iteration)[0])
    new_log = not (resuming and os.path.exists(log_path))
    wall_before = 0.0
    if primary:
        os.makedirs(out_dir, exist_ok=True)
        wall_before = 0.0 if new_log else trim_log(log_path, iteration, SWEEP_FIELDS)
        if new_log:
            _append_rows(log_path, [], header=True)
    wall_before = distributed.from_primary(wall_before)
    scores, first_at_target = _targets_so_far(log_path, spec, new_log)
    k, total = base.chunk_iterations, base.total_iterations
    t0 = time.perf_counter()
    chunk = (
        jax.jit(sweep.make_sweep_chunk(setup, k, pool_axes, mesh), donate_argnums=0)
        .lower(state, pools, jnp.int32(k))
        .compile()
    )
    compile_s = time.perf_counter() - t0
    timed = base.minutes is not None
    bar = tqdm(
        total=round(60 * base.minutes) if timed else total, initial=0 if timed else iteration,
        disable=not (progress and primary), unit="s" if timed else "it", dynamic_ncols=True,
    )  # fmt: skip

    def all_reached() -> bool:
        return base.target_success is not None and all(i is not None for i in first_at_target)

    start = time.perf_counter()
    chunks = 0
    while iteration < total and not all_reached():
        c0 = time.perf_counter()
        n = min(k, total - iteration)
        state, metrics = chunk(state, pools, jnp.int32(n))
        jax.block_until_ready(state)
        now = time.perf_counter()
        metrics, counters = distributed.host_value((metrics, _counters(state.train)))
        rows = _member_rows(metrics, counters, wall_before + now - start, now - c0, spec)
        iteration = int(counters["iteration"][0])
        if primary:
            _append_rows(log_path, rows)
        for i, row in enumerate(rows):
            scores[i] += target_scores([row], spec.configs[i])
            if first_at_target[i] is None and target_reached(scores[i], spec.configs[i]):
                first_at_target[i] = iteration
        over_budget = distributed.agree(timed and now - start > 60.0 * base.minutes)
        chunks += 1
        last = over_budget or all_reached() or iteration >= total
        if last or chunks % base.checkpoint_every == 0:  # every process saves its shards
            meta = {"config": base.to_dict(), "sweep": _spec_meta(spec)}
            checkpoint.save_tree(ckpt_dir, state, meta, iteration)
        bar.update(min(round(now - start), bar.total) - bar.n if timed else n)
        evals, levels = counters["last_eval"], counters["level"]
        bar.set_postfix(
            best=f"{evals.max():.2f}@{levels[evals.argmax()]}",
            worst=f"{evals.min():.2f}@{levels[evals.argmin()]}",
            steps_s=f"{sum(r['env_steps_per_s'] for r in rows):.0f}",
            **({"it": f"{iteration}/{total}"} if timed else {}),
        )  # fmt: skip
        if over_budget:
            break
    bar.close()
    train_s = time.perf_counter() - start
    results = _finish(spec, setup, state, out_dir, final_episodes, first_at_target)
    results.update(
        train_wall_s=round(wall_before + train_s, 1), train_wall_s_this_call=round(train_s, 1),
        compile_s=round(compile_s, 1), devices=1 if mesh is None else mesh.size,
        processes=jax.process_count(), stopped_early=all_reached(), checkpoint=ckpt_dir,
    )  # fmt: skip
    if primary:
        with open(os.path.join(out_dir, "results.json"), "w") as f:
            json.dump(results, f, indent=2)
    distributed.barrier("sweep:end")  # no process leaves before the files are written
    return results


def _counters(train) -> dict[str, jax.Array]:
    """The per-member counters the host loop reads, ``[M]`` each."""
    return {"iteration": train.iteration, "updates": train.updates, "level": train.level,
            "last_eval": train.last_eval}  # fmt: skip


def _append_rows(log_path: str, rows: list[dict], header: bool = False) -> None:
    with open(log_path, "w" if header else "a", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=SWEEP_FIELDS)
        if header:
            writer.writeheader()
        writer.writerows(rows)


def _targets_so_far(
    log_path: str, spec: SweepSpec, new_log: bool
) -> tuple[list[list[float]], list[int | None]]:
    """Each member's early-stop scores in the log so far and its first iteration at the target
    (from the log, so that a resumed sweep judges as the unbroken one)."""
    scores: list[list[float]] = [[] for _ in spec.members]
    first_at_target: list[int | None] = [None] * len(spec.members)
    if new_log:
        return scores, first_at_target
    with open(log_path, newline="") as f:
        for row in csv.DictReader(f):
            i = int(row["member"])
            scores[i] += target_scores([row], spec.configs[i])
            if first_at_target[i] is None and target_reached(scores[i], spec.configs[i]):
                first_at_target[i] = int(row["iteration"])
    return scores, first_at_target


def _finish(
    spec: SweepSpec, setup, state, out_dir: str, final_episodes: int, first_at_target: list
) -> dict[str, Any]:
    """Each member's final evaluation (on every process, from the gathered params), and on
    process 0 its shield under ``members/<i>``, the summary table and the curves; the results
    dict (without the timings)."""
    params, counters = distributed.host_value((shield_params(state.train), _counters(state.train)))
    seeds = [config.seed for config in spec.configs]
    finals = sweep.evaluate_members(setup, params, seeds, final_episodes)
    primary = distributed.is_primary()
    members = []
    for i, config in enumerate(spec.configs):
        iterations = int(counters["iteration"][i])
        member = {
            "member": i, **spec.member_values(i), "iterations": iterations,
            "env_steps": iterations * config.num_envs, "updates": int(counters["updates"][i]),
            "level": int(counters["level"][i]), "first_at_target": first_at_target[i],
            **finals[i], "shield": os.path.join(out_dir, "members", str(i)),
        }  # fmt: skip
        members.append(member)
        if primary:
            shutil.rmtree(member["shield"], ignore_errors=True)  # derived from the state
            meta = {"config": config.to_dict(), "level": member["level"],
                    "sweep": {"out": os.path.basename(os.path.normpath(out_dir)), "member": i}}
            member_params = jax.tree.map(lambda x, i=i: x[i], params)
            checkpoint.save_params(member["shield"], member_params, meta, iterations,
                                   local=True)  # fmt: skip
    table = summary_table(spec, members)
    if primary:
        with open(os.path.join(out_dir, "summary.md"), "w") as f:
            f.write(table + "\n")
        print(table)
        plot_curves(os.path.join(out_dir, "log.csv"), os.path.join(out_dir, "curves.png"))
    return {"env": spec.base.env, "axes": list(spec.axes), "final_episodes": final_episodes,
            "members": members}  # fmt: skip


def summary_table(spec: SweepSpec, members: list[dict]) -> str:
    """A markdown table: one row per member, its swept values, level and final success."""
    levels = list(members[0]["success_per_level"]) if members else []
    head = ["member", *spec.axes, "level", "env_steps", *(f"L{lv}" for lv in levels), "mean"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for m in members:
        success = [m["success_per_level"][lv] for lv in levels]
        cells = [m["member"], *(m[a] for a in spec.axes), m["level"], m["env_steps"],
                 *(f"{s:.3f}" for s in success), f"{np.mean(success):.3f}"]  # fmt: skip
        lines.append("| " + " | ".join(str(c) for c in cells) + " |")
    return "\n".join(lines)


def plot_curves(log_path: str, png_path: str) -> bool:
    """Each member's in-loop evaluation and curriculum level against env steps, as a PNG;
    False (nothing written) without matplotlib (``pip install tljax[experiments]``)."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ModuleNotFoundError:
        print("sweep: matplotlib is not installed; no curves.png", file=sys.stderr)
        return False
    with open(log_path, newline="") as f:
        rows = list(csv.DictReader(f))
    fig, (ax_eval, ax_level) = plt.subplots(1, 2, figsize=(11, 4))
    for member in sorted({int(r["member"]) for r in rows}):
        mine = [r for r in rows if int(r["member"]) == member]
        evals = [(int(r["env_steps"]), float(r["eval_success"])) for r in mine
                 if float(r["eval_success"]) >= 0]  # fmt: skip
        if evals:
            ax_eval.plot(*zip(*evals, strict=True), label=f"member {member}")
        ax_level.plot([int(r["env_steps"]) for r in mine], [int(r["level"]) for r in mine])
    ax_eval.set(xlabel="env steps", ylabel="in-loop eval success", ylim=(0, 1.02))
    ax_level.set(xlabel="env steps", ylabel="curriculum level")
    if ax_eval.lines:  # no evaluation yet in a short sweep: nothing to label
        ax_eval.legend(fontsize="small")
    fig.tight_layout()
    fig.savefig(png_path, dpi=100)
    plt.close(fig)
    return True
