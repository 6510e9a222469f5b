"""The online phase's host loop (paper Figure 1): jitted chunks, labels, refits, log, checkpoints.

The host repeats: run one chunk of the inner loop (:mod:`tljax.agents.online`); take the episodes
that finished in it in order (iteration, then env); ask the oracle about each (appending every
answer to ``labels.jsonl`` at once, flushed and fsync'd); log it; and once ``refit_every`` new
answers have come in (or ``max_labels_per_refit`` questions were asked), refit ``phi_hat`` on all
answers so far and hand it to the inner loop as data. Checkpoints hold the inner loop's state and
the host's counters; the labels file is the learner's data, so ``--resume`` continues exactly: a
resumed run equals an uninterrupted one (simulated oracle), and answers a person gave after the
last checkpoint are reused, not asked again, when their episodes come round again.

Refits happen at chunk boundaries: a chunk's episodes all run under the ``phi_hat`` of its start.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import os
import sys
import time
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from tljax.agents import checkpoint, programs
from tljax.agents.online_config import BIASED_MODES, ONLINE_HOST_FIELDS, OnlineConfig
from tljax.agents.online_labels import PERSON_ORACLES, Labeller, make_oracle, parse_oracle
from tljax.agents.online_refit import parse_constraint, refit
from tljax.agents.policy import load_shield
from tljax.feedback import (
    Episode,
    LabelsWriter,
    WebOracle,
    ascii_episode,
    episode_frames,
    read_labels,
)
from tljax.logic import MTA, encode, equivalent

ALPHABET = "abcdefghijklmnopqrstuvwxyz"
LOG_FIELDS = (
    "episode", "env_steps", "return", "discounted_return", "violation", "satisfied_learned",
    "asked", "label", "settled", "labels", "refits", "learned", "equivalent", "wall_s",
)  # fmt: skip


@dataclasses.dataclass
class HostState:
    """The outer loop's counters (saved in each checkpoint's meta).

    Attributes:
        episodes: episodes finished and processed.
        chunks: chunks run.
        chunk_done: episodes of the last chunk processed (fewer than it finished when the run
            stopped at its episode budget partway through it).
        saves: checkpoints written (the orbax step of the newest).
        answers: labels given (skips not counted).
        asked: questions asked (skips counted).
        settled: episodes not asked because the answers before them settled their label.
        audited: episodes ``--query occam`` or ``committee`` would have settled, asked anyway
            (``audit``).
        contradicted: audited episodes whose answer was not the label it would have given.
        distrust: open episodes still to be asked, that settling off, after a contradiction.
        audits_agreed: audits in a row whose answer agreed with the settled label (the
            ``harmonic`` audit schedule's ``k``).
        refits: refits done.
        answers_at_refit: ``answers`` at the last refit.
        settled_at_refit: ``settled`` at the last refit.
        asked_in_window: questions asked since the last refit.
        learned: ``phi_hat`` as text, None before the first refit.
        first_equivalent_episode: the first episode played under a ``phi_hat`` equivalent to the
            truth, None until then.
        answers_to_equivalent: ``answers`` at that refit.
        fit_truncated: refits whose MTA did not fit the encoding and was cut to its best subset.
        refit_s: seconds of each refit.
        wall_s: seconds of the loop (compile excluded), summed over calls.
        chunk_s: seconds inside the jitted chunks.
    """

    episodes: int = 0
    chunks: int = 0
    chunk_done: int = 0
    saves: int = 0
    answers: int = 0
    asked: int = 0
    settled: int = 0
    audited: int = 0
    contradicted: int = 0
    distrust: int = 0
    audits_agreed: int = 0
    refits: int = 0
    answers_at_refit: int = 0
    settled_at_refit: int = 0
    asked_in_window: int = 0
    learned: str | None = None
    first_equivalent_episode: int | None = None
    answers_to_equivalent: int | None = None
    fit_truncated: int = 0
    refit_s: list[float] = dataclasses.field(default_factory=list)
    wall_s: float = 0.0
    chunk_s: float = 0.0


def online_config_diff(config: OnlineConfig, saved: dict[str, Any]) -> list[str]:
    """The fields (host-only ones aside) in which ``config`` differs from a checkpoint's.

    ``audit`` and ``audit_schedule`` count only under ``--query occam`` or ``committee``, and a
    run saved before a field existed made no audits (0), audited a fixed share, nor learned from
    implied labels; the committee's fields count only under ``--query committee``. Any other
    field missing from the saved config differs.
    """
    saved = {"audit": 0.0, "audit_schedule": "fixed", "learn_implied": False, **saved}
    ours = config.to_dict()
    skip = set(ONLINE_HOST_FIELDS)
    if config.query not in BIASED_MODES:
        skip |= {"audit", "audit_schedule"}
    if config.query != "committee":
        skip |= {"committee_size", "committee_noise", "committee_quorum"}
    return sorted(k for k in ours if k not in skip and saved.get(k) != ours[k])


def decided_since_refit(host: HostState) -> int:
    """Episodes answered or settled since the last refit: a refit is due after ``refit_every``
    of them (and needs a new answer). With ``--query all`` nothing is settled, so this counts
    answers; with the selective modes, settled episodes count too, so that refits stay as
    frequent in episodes while answers grow rare."""
    return host.answers - host.answers_at_refit + host.settled - host.settled_at_refit


def run_progress(host: HostState, config: OnlineConfig, violations: list[bool],
                 returns: list[float], threshold: int, alphabet: str, depth: int,
                 finished: bool = False, max_points: int = 300) -> dict[str, Any]:
    """The run's progress as the labelling page shows it (JSON-ready).

    ``curves`` holds at most ``max_points`` episodes: the cumulative violations and the mean
    return of the last 100 episodes at each.
    """
    count = len(violations)
    picks = np.unique(np.linspace(0, count - 1, min(count, max_points)).astype(int))
    cumulative = np.cumsum(np.asarray(violations, np.int64))
    sums = np.concatenate([[0.0], np.cumsum(np.asarray(returns, np.float64))])
    window = np.minimum(picks + 1, 100)
    recent = (sums[picks + 1] - sums[picks + 1 - window]) / np.maximum(window, 1)
    return {
        "episodes": host.episodes, "total": config.episodes, "answers": host.answers,
        "asked": host.asked, "settled": host.settled, "refits": host.refits,
        "learned": host.learned, "alphabet": alphabet, "depth": depth,
        "next_refit_in": max(threshold - decided_since_refit(host), 0),
        "violations": int(cumulative[-1]) if count else 0, "finished": finished,
        "curves": {"episode": picks.tolist(), "violations": cumulative[picks].tolist(),
                   "return": np.round(recent, 4).tolist()},
    }  # fmt: skip


def _read_log(path: str, episodes: int) -> tuple[list[dict], float]:
    """The first ``episodes`` rows of a log (rewritten without the rest) and its last wall_s."""
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))[:episodes]
    with open(path, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=LOG_FIELDS)
        writer.writeheader()
        writer.writerows(rows)
    return rows, float(rows[-1]["wall_s"]) if rows else 0.0


def run_online(
    config: OnlineConfig,
    shield_dir: str,
    constraint: str,
    out_dir: str,
    *,
    oracle: str = "simulated",
    resume: bool = False,
    progress: bool = True,
    input_fn: Callable[[str], str] | None = None,
    port: int = 8765,
) -> dict[str, Any]:
    """Runs the joint loop of the paper's Figure 1 for ``config.episodes`` episodes.

    Args:
        config: the online config (its ``env`` must be the shield's).
        shield_dir: the pre-trained shield (``pretrained/letter-shield``, a pretrain out dir).
        constraint: the true constraint as text (``"ab | cd"``), known only to the oracle.
        out_dir: where ``log.csv`` (one row per episode), ``labels.jsonl``, ``results.json``
            and the orbax checkpoints go.
        oracle: ``simulated`` (labels against ``constraint``, flipped at ``label_noise``),
            ``terminal`` (a person at the terminal), ``web`` (a person at the labelling page,
            :class:`~tljax.feedback.WebOracle`) or ``file:PATH`` (a labels file).
        resume: continue from the newest checkpoint in ``out_dir``.
        progress: show a tqdm bar.
        input_fn: the terminal oracle's ``input`` (tests drive it).
        port: the web oracle's port on 127.0.0.1 (0: any free one).

    Returns:
        The results dict (also written to ``results.json``).

    Raises:
        ValueError: bad input (the constraint, the shield, the oracle spec or labels file, the
            config), a fresh run into a dir holding checkpoints, or a resume whose config,
            shield, constraint or oracle differs; all before anything is compiled or written.
    """
    from tqdm import tqdm

    kind, oracle_path = parse_oracle(oracle)
    _, shield_params, shield_config = load_shield(shield_dir)
    if config.env != shield_config.env:
        raise ValueError(
            f"--shield {shield_dir!r} was trained on {shield_config.env!r}, not on {config.env!r}"
        )
    if config.learner_max_depth > shield_config.max_depth:
        raise ValueError(
            f"config field 'learner_max_depth' ({config.learner_max_depth}) exceeds the shield's "
            f"max_depth ({shield_config.max_depth})"
        )
    env, env_params = programs.online_world(config, shield_config)
    alphabet = ALPHABET[: int(env.num_letters)]
    truth = parse_constraint(
        constraint, alphabet, config.max_paths, shield_config.max_depth, env, env_params
    )
    # A bad labels file is a ValueError here, before anything is written; the web oracle's
    # server starts only once the run's input has been checked.
    oracle_impl = None
    if kind != "web":
        oracle_impl = make_oracle(kind, oracle_path, truth, config, alphabet, input_fn)
    ckpt_dir = os.path.join(out_dir, "checkpoints")
    labels_path = os.path.join(out_dir, "labels.jsonl")
    log_path = os.path.join(out_dir, "log.csv")
    has_checkpoint = checkpoint.latest_step(ckpt_dir) is not None
    if not resume and (has_checkpoint or os.path.exists(labels_path)):
        raise ValueError(
            f"{out_dir} already holds an online run (checkpoints or labels.jsonl): pass --resume "
            "to continue it and reuse its answers, or choose another --out"
        )
    records = read_labels(labels_path, alphabet)  # [] without a file; bad lines: ValueError
    run_meta = {
        "config": config.to_dict(), "shield": os.path.normpath(shield_dir),
        "constraint": str(truth), "oracle": oracle,
    }  # fmt: skip
    resuming = resume and has_checkpoint
    if resuming:  # a damaged newest checkpoint is set aside; the checks read the next one
        meta, _, skipped = checkpoint.restore_newest(
            ckpt_dir, lambda step: checkpoint.read_meta(ckpt_dir, step)
        )
        for field in ("shield", "constraint", "oracle"):
            same_person = field == "oracle" and {meta[field], oracle} <= set(PERSON_ORACLES)
            if meta[field] != run_meta[field] and not same_person:
                raise ValueError(
                    f"--resume: the run in {out_dir} has {field} {meta[field]!r}, not "
                    f"{run_meta[field]!r}"
                )
        diff = online_config_diff(config, meta["config"])
        if diff:
            raise ValueError(f"--resume: checkpoint config differs in field(s) {', '.join(diff)}")

    # The same functions as an earlier run's of this inner loop in this process (any seed,
    # layout family or truth of the same shapes: they are the world argument): traced once.
    program = programs.online_program(config, shield_config)
    agent, chunk_fn = program.agent, program.chunk
    world = programs.world(config, shield_config, truth)
    key = jax.random.key(config.seed)
    state_shapes = jax.eval_shape(agent.init, key, world)
    # When the state's types match these shapes (a fresh run), the compile below reuses the
    # chunk's trace.
    ends_shapes = jax.eval_shape(chunk_fn, state_shapes, shield_params, world)[1]
    template = {"state": state_shapes, "ends": ends_shapes}
    ends = None  # the last chunk's report (numpy), whose first host.chunk_done are processed
    if resuming:
        (meta, restored), _, more = checkpoint.restore_newest(ckpt_dir, lambda step: (
            checkpoint.read_meta(ckpt_dir, step), checkpoint.restore_state(ckpt_dir, template, step)
        ))  # fmt: skip
        for step, reason in skipped + more:
            print(f"online: --resume skipped step {step}, set aside as "
                  f"{checkpoint.DAMAGED_PREFIX}{step}: {reason}", file=sys.stderr)  # fmt: skip
        host = HostState(**meta["host"])
        state, ends = restored["state"], jax.tree.map(np.asarray, restored["ends"])
        rows, _ = _read_log(log_path, host.episodes)
    else:
        host, rows = HostState(), []
        state = program.init(key, world)
        os.makedirs(out_dir, exist_ok=True)
        if os.path.exists(log_path):
            os.remove(log_path)  # the log is remade from the episodes; answers are never removed
    # The labels file is append-only: the last record of an episode is its answer. Answers of
    # episodes after the checkpoint were given before a crash: they are reused, not asked again,
    # when their episodes come round again (the same traces: the inner loop is deterministic).
    history_violation = [row["violation"] == "1" for row in rows]
    history_return = [float(row["return"]) for row in rows]
    history_discounted = [float(row["discounted_return"]) for row in rows]

    horizon = config.max_episode_steps
    uses_labels = config.method != "known"
    cap = config.max_labels_per_refit
    threshold = config.refit_every if cap is None else min(config.refit_every, cap)
    if oracle_impl is None:  # the page is served while the chunk compiles; every exit closes it
        oracle_impl = WebOracle(port=port)

    def observe(finished: bool = False) -> None:
        if oracle_impl.observes:
            oracle_impl.observe(run_progress(
                host, config, history_violation, history_return, threshold, alphabet,
                shield_config.max_depth, finished,
            ))  # fmt: skip

    t0 = time.perf_counter()
    try:
        chunk = chunk_fn.lower(state, shield_params, world).compile()
    except BaseException:
        oracle_impl.close()
        raise
    set_constraint = program.set_constraint
    compile_s = time.perf_counter() - t0
    learned_mta = None if host.learned is None else MTA.parse(
        host.learned, alphabet, max_depth=shield_config.max_depth, max_paths=config.max_paths
    )
    if config.method == "known":
        learned_mta = truth
        host.learned = str(truth)
        host.first_equivalent_episode = 0

    bar = tqdm(total=config.episodes, initial=host.episodes, disable=not progress, unit="ep",
               dynamic_ncols=True)  # fmt: skip
    writer_file = open(log_path, "a", newline="")  # noqa: SIM115 (closed in finally)
    log = csv.DictWriter(writer_file, fieldnames=LOG_FIELDS)
    if not rows:
        log.writeheader()
    labels_out = LabelsWriter(labels_path)
    labeller = Labeller(config, oracle_impl, records, host.episodes, alphabet, labels_out)
    observe()
    start = time.perf_counter()
    wall_before = host.wall_s
    def log_episode(ends: Any, k: int, i: int, equivalent_now: bool) -> None:
        """Labels, records and logs the finished episode ``[k, i]`` of a chunk."""
        e = host.episodes
        length = int(ends.length[k, i])
        trace = "".join(alphabet[c] for c in ends.letters[k, i, :length] if c >= 0)
        start_state = jax.tree.map(lambda x: x[k, i], ends.start)
        episode_actions = ends.actions[k, i, :length].astype(int).tolist()
        episode = Episode(
            episode=e, trace=trace, env_return=float(ends.ep_return[k, i]),
            picture=lambda: ascii_episode(env, env_params, start_state, episode_actions),
            frames=lambda: episode_frames(env, env_params, start_state, episode_actions),
        )  # fmt: skip
        may_ask = uses_labels and (cap is None or host.asked_in_window < cap)
        asked, label = labeller.label(episode, host, may_ask, learned_mta)
        violated = bool(ends.violated[k, i])
        history_violation.append(violated)
        history_return.append(float(ends.ep_return[k, i]))
        history_discounted.append(float(ends.ep_discounted[k, i]))
        host.episodes += 1
        log.writerow({
            "episode": e, "env_steps": host.chunks * config.chunk_iterations * config.num_envs,
            "return": round(float(ends.ep_return[k, i]), 4),
            "discounted_return": round(float(ends.ep_discounted[k, i]), 4),
            "violation": int(violated), "satisfied_learned": int(ends.satisfied_learned[k, i]),
            "asked": int(asked), "label": label if asked else "",
            "settled": "" if asked else label, "labels": host.answers, "refits": host.refits,
            "learned": host.learned or "", "equivalent": int(equivalent_now),
            "wall_s": round(wall_before + time.perf_counter() - start, 2),
        })  # fmt: skip
        if asked:
            observe()

    def refit_now() -> None:
        """Refits ``phi_hat`` on every answer so far and hands it to the inner loop."""
        nonlocal learned_mta, state
        r0 = time.perf_counter()
        learned_mta, cut = refit(
            labeller.traces, labeller.labels, alphabet, config, host.refits, horizon,
            shield_config.max_depth,
        )  # fmt: skip
        host.refit_s.append(round(time.perf_counter() - r0, 4))
        host.fit_truncated += int(cut)
        host.refits += 1
        host.answers_at_refit, host.asked_in_window = host.answers, 0
        host.settled_at_refit = host.settled
        host.learned = str(learned_mta)
        task = encode(learned_mta, max_paths=config.max_paths, max_depth=shield_config.max_depth)
        state = set_constraint(state, task.paths, jnp.bool_(bool(learned_mta.paths)))
        observe()
        if host.first_equivalent_episode is None and equivalent(learned_mta, truth)[0]:
            host.first_equivalent_episode = host.episodes
            host.answers_to_equivalent = host.answers

    try:
        while True:
            if ends is None or host.chunk_done >= int(ends.done.sum()):
                if host.episodes >= config.episodes:
                    break
                c0 = time.perf_counter()
                state, ends = chunk(state, shield_params, world)
                ends = jax.tree.map(np.asarray, ends)
                host.chunk_s += time.perf_counter() - c0
                host.chunks += 1
                host.chunk_done = 0
            # Episodes in the order they finished: by iteration, then by env.
            finished = list(zip(*np.nonzero(ends.done), strict=True))
            equivalent_now = learned_mta is not None and equivalent(learned_mta, truth)[0]
            while host.chunk_done < len(finished) and host.episodes < config.episodes:
                log_episode(ends, *(int(x) for x in finished[host.chunk_done]), equivalent_now)
                host.chunk_done += 1
            writer_file.flush()
            complete = host.chunk_done == len(finished)
            if complete and uses_labels:  # refits happen between chunks only
                new_answers = host.answers - host.answers_at_refit
                window_full = cap is not None and host.asked_in_window >= cap
                due = decided_since_refit(host) >= threshold or window_full
                if new_answers > 0 and due:
                    refit_now()
                elif window_full:  # a window of skips: nothing to refit on, ask on
                    host.asked_in_window = 0
            observe()
            bar.update(host.episodes - bar.n)
            recent = history_return[-100:]
            bar.set_postfix(
                violations=sum(history_violation),
                ret=f"{np.mean(recent):.2f}" if recent else "-",
                phi=host.learned or "-", refresh=False,
            )  # fmt: skip
            stopping = host.episodes >= config.episodes
            if stopping or host.chunks % config.checkpoint_every == 0:
                # The chunk's report goes with the state: a run stopped partway through it
                # processes the rest first when resumed, as an uninterrupted run would.
                host.wall_s = wall_before + time.perf_counter() - start
                host.saves += 1
                meta = {**run_meta, "host": dataclasses.asdict(host)}
                checkpoint.save_tree(ckpt_dir, {"state": state, "ends": ends}, meta, host.saves)
            if stopping:
                break
    finally:
        bar.close()
        oracle_impl.close()
        writer_file.close()
        labels_out.close()
    host.wall_s = wall_before + time.perf_counter() - start
    env_steps = host.chunks * config.chunk_iterations * config.num_envs
    last = slice(-1000, None)
    results = {
        "method": config.method, "env": config.env, "constraint": str(truth),
        "episodes": host.episodes, "violations": int(sum(history_violation)),
        "violations_last_1000": int(sum(history_violation[last])),
        "return_mean": round(float(np.mean(history_return)), 4),
        "return_last_1000": round(float(np.mean(history_return[last])), 4),
        "discounted_return_mean": round(float(np.mean(history_discounted)), 4),
        "discounted_return_last_1000": round(float(np.mean(history_discounted[last])), 4),
        "labels": host.answers, "asked": host.asked, "settled": host.settled,
        "audited": host.audited, "contradicted": host.contradicted, "query": config.query,
        "audit": config.audit if config.query in BIASED_MODES else None,
        "audit_schedule": config.audit_schedule if config.query in BIASED_MODES else None,
        "committee_size": config.committee_size if config.query == "committee" else None,
        "learn_implied": config.learn_implied,
        "label_budget": config.label_budget,
        "refits": host.refits, "learned": host.learned or "false",
        "learned_equivalent": bool(learned_mta is not None and equivalent(learned_mta, truth)[0]),
        "first_equivalent_episode": host.first_equivalent_episode,
        "labels_to_equivalent": host.answers_to_equivalent,
        "env_steps": env_steps,
        "env_steps_per_s": round(env_steps / max(host.wall_s, 1e-9), 1),
        "env_steps_per_s_inner": round(env_steps / max(host.chunk_s, 1e-9), 1),
        "refit_s_total": round(float(sum(host.refit_s)), 3),
        "refit_s_median": round(float(np.median(host.refit_s)), 4) if host.refit_s else None,
        "fit_truncated": host.fit_truncated, "compile_s": round(compile_s, 2),
        "wall_s": round(host.wall_s, 2), "seed": config.seed, "learner": config.learner,
        "label_noise": config.label_noise, "oracle": oracle,
        "shield": os.path.normpath(shield_dir),
    }  # fmt: skip
    with open(os.path.join(out_dir, "results.json"), "w") as f:
        json.dump(results, f, indent=2)
    return results
