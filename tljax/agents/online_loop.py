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

import contextlib
import csv
import dataclasses
import json
import os
import sys
import time
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from tljax.agents import checkpoint, programs
from tljax.agents.online_config import BIASED_MODES, ONLINE_HOST_FIELDS, OnlineConfig
from tljax.agents.online_labels import PERSON_ORACLES, Labeller, make_oracle, parse_oracle
from tljax.agents.online_refit import parse_constraint, refit
from tljax.agents.online_types import OnlineWorld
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



class _Inputs(NamedTuple):
    """A run's inputs, checked before anything is compiled or written (:func:`_check_inputs`).

    Attributes:
        shield_params: the frozen shield's parameters.
        shield_config: the config it was trained with.
        env: the online env.
        env_params: its layout family.
        alphabet: the env's letters.
        truth: the true constraint (the oracle's).
        oracle: the oracle, None for the web oracle (its server starts once the inputs pass).
        records: the labels file's records so far.
        run_meta: what a resumed run must share with its checkpoints (config, shield,
            constraint, oracle).
        resuming: whether the run continues from a checkpoint.
        skipped: ``(step, reason)`` of damaged checkpoints the checks set aside.
        ckpt_dir: where the run's orbax checkpoints go.
        labels_path: its labels file (``labels.jsonl``).
        log_path: its log (``log.csv``, one row per episode).
    """

    shield_params: Any
    shield_config: Any
    env: Any
    env_params: Any
    alphabet: str
    truth: MTA
    oracle: Any
    records: list
    run_meta: dict[str, Any]
    resuming: bool
    skipped: list[tuple[int, str]]
    ckpt_dir: str
    labels_path: str
    log_path: str


def _check_inputs(config: OnlineConfig, shield_dir: str, constraint: str, out_dir: str,
                  oracle: str, resume: bool, input_fn: Callable[[str], str] | None) -> _Inputs:
    """Loads the shield and checks everything :func:`run_online` is given (ValueError)."""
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
    skipped: list[tuple[int, str]] = []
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
    return _Inputs(
        shield_params=shield_params, shield_config=shield_config, env=env, env_params=env_params,
        alphabet=alphabet, truth=truth, oracle=oracle_impl, records=records, run_meta=run_meta,
        resuming=resuming, skipped=skipped, ckpt_dir=ckpt_dir, labels_path=labels_path,
        log_path=os.path.join(out_dir, "log.csv"),
    )  # fmt: skip


def _start(config: OnlineConfig, inputs: _Inputs, program: programs.OnlineProgram,
           world: OnlineWorld, out_dir: str) -> tuple[Any, HostState, Any, list[dict]]:
    """``(state, host, ends, log rows)``: those of the newest checkpoint, or a fresh run's
    (``ends`` None, no rows)."""
    key = jax.random.key(config.seed)
    state_shapes = jax.eval_shape(program.agent.init, key, world)
    # When the state's types match these shapes (a fresh run), the compile of the chunk reuses
    # this trace.
    ends_shapes = jax.eval_shape(program.chunk, state_shapes, inputs.shield_params, world)[1]
    template = {"state": state_shapes, "ends": ends_shapes}
    if not inputs.resuming:
        os.makedirs(out_dir, exist_ok=True)
        if os.path.exists(inputs.log_path):
            os.remove(inputs.log_path)  # the log is remade from the episodes; answers never are
        return program.init(key, world), HostState(), None, []
    ckpt_dir = inputs.ckpt_dir
    (meta, restored), _, more = checkpoint.restore_newest(ckpt_dir, lambda step: (
        checkpoint.read_meta(ckpt_dir, step), checkpoint.restore_state(ckpt_dir, template, step)
    ))  # fmt: skip
    for step, reason in inputs.skipped + more:
        print(f"online: --resume skipped step {step}, set aside as "
              f"{checkpoint.DAMAGED_PREFIX}{step}: {reason}", file=sys.stderr)  # fmt: skip
    host = HostState(**meta["host"])
    rows, _ = _read_log(inputs.log_path, host.episodes)
    return restored["state"], host, jax.tree.map(np.asarray, restored["ends"]), rows


class _OuterLoop:
    """The host side of one online run: it labels and logs each finished episode, refits
    ``phi_hat`` between chunks and saves checkpoints (:func:`run_online` drives it).

    It owns the run's open files (the log and the labels writer) and its oracle until
    :meth:`close`. ``state`` is the inner loop's state and ``ends`` the last chunk's report
    (numpy), of which the first ``host.chunk_done`` episodes are processed.
    """

    def __init__(self, config: OnlineConfig, inputs: _Inputs, oracle: Any,
                 program: programs.OnlineProgram, world: OnlineWorld, state: Any,
                 host: HostState, ends: Any, rows: list[dict]):
        self.config, self.inputs, self.oracle = config, inputs, oracle
        self.set_constraint, self.world = program.set_constraint, world
        self.state, self.host, self.ends = state, host, ends
        self.violations = [row["violation"] == "1" for row in rows]
        self.returns = [float(row["return"]) for row in rows]
        self.discounted = [float(row["discounted_return"]) for row in rows]
        self.uses_labels = config.method != "known"
        self.cap = config.max_labels_per_refit
        self.threshold = config.refit_every if self.cap is None else min(
            config.refit_every, self.cap
        )
        alphabet, depth = inputs.alphabet, inputs.shield_config.max_depth
        self.learned = None if host.learned is None else MTA.parse(
            host.learned, alphabet, max_depth=depth, max_paths=config.max_paths
        )
        if config.method == "known":
            self.learned = inputs.truth
            host.learned = str(inputs.truth)
            host.first_equivalent_episode = 0
        # The open files: closed by close(), or here at once if the start fails after opening them.
        self.files = contextlib.ExitStack()
        try:
            self.log_file = self.files.enter_context(open(inputs.log_path, "a", newline=""))
            self.log = csv.DictWriter(self.log_file, fieldnames=LOG_FIELDS)
            if not rows:
                self.log.writeheader()
            self.labels_out = self.files.enter_context(LabelsWriter(inputs.labels_path))
            self.labeller = Labeller(
                config, oracle, inputs.records, host.episodes, alphabet, self.labels_out
            )
        except BaseException:
            self.files.close()
            raise
        self.start, self.wall_before = time.perf_counter(), host.wall_s

    def close(self) -> None:
        self.oracle.close()
        self.files.close()

    def wall_s(self) -> float:
        """Seconds of the loop so far, over every call of the run."""
        return self.wall_before + time.perf_counter() - self.start

    def equivalent_now(self) -> bool:
        """Whether ``phi_hat`` is language-equivalent to the truth."""
        return self.learned is not None and equivalent(self.learned, self.inputs.truth)[0]

    def observe(self, finished: bool = False) -> None:
        """Shows the run's progress to an oracle that watches it (the labelling page)."""
        if self.oracle.observes:
            self.oracle.observe(run_progress(
                self.host, self.config, self.violations, self.returns, self.threshold,
                self.inputs.alphabet, self.inputs.shield_config.max_depth, finished,
            ))  # fmt: skip

    def run_chunk(self, chunk: Any) -> None:
        """One chunk of the inner loop under the current ``phi_hat``."""
        c0 = time.perf_counter()
        self.state, ends = chunk(self.state, self.inputs.shield_params, self.world)
        self.ends = jax.tree.map(np.asarray, ends)
        self.host.chunk_s += time.perf_counter() - c0
        self.host.chunks += 1
        self.host.chunk_done = 0

    def process_chunk(self) -> None:
        """Labels and logs the chunk's finished episodes in the order they finished (by
        iteration, then by env) up to the episode budget, and refits once the whole chunk is
        done and a refit is due (refits happen between chunks only)."""
        host, config = self.host, self.config
        finished = list(zip(*np.nonzero(self.ends.done), strict=True))
        equivalent_now = self.equivalent_now()
        while host.chunk_done < len(finished) and host.episodes < config.episodes:
            self.log_episode(*(int(x) for x in finished[host.chunk_done]), equivalent_now)
            host.chunk_done += 1
        self.log_file.flush()
        if host.chunk_done < len(finished) or not self.uses_labels:
            return
        window_full = self.cap is not None and host.asked_in_window >= self.cap
        due = decided_since_refit(host) >= self.threshold or window_full
        if host.answers > host.answers_at_refit and due:
            self.refit()
        elif window_full:  # a window of skips: nothing to refit on, ask on
            host.asked_in_window = 0

    def log_episode(self, k: int, i: int, equivalent_now: bool) -> None:
        """Labels, records and logs the finished episode ``[k, i]`` of the chunk."""
        ends, host, config = self.ends, self.host, self.config
        env, env_params, alphabet = self.inputs.env, self.inputs.env_params, self.inputs.alphabet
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
        may_ask = self.uses_labels and (self.cap is None or host.asked_in_window < self.cap)
        asked, label = self.labeller.label(episode, host, may_ask, self.learned)
        violated = bool(ends.violated[k, i])
        self.violations.append(violated)
        self.returns.append(float(ends.ep_return[k, i]))
        self.discounted.append(float(ends.ep_discounted[k, i]))
        host.episodes += 1
        self.log.writerow({
            "episode": e, "env_steps": host.chunks * config.chunk_iterations * config.num_envs,
            "return": round(float(ends.ep_return[k, i]), 4),
            "discounted_return": round(float(ends.ep_discounted[k, i]), 4),
            "violation": int(violated), "satisfied_learned": int(ends.satisfied_learned[k, i]),
            "asked": int(asked), "label": label if asked else "",
            "settled": "" if asked else label, "labels": host.answers, "refits": host.refits,
            "learned": host.learned or "", "equivalent": int(equivalent_now),
            "wall_s": round(self.wall_s(), 2),
        })  # fmt: skip
        if asked:
            self.observe()

    def refit(self) -> None:
        """Refits ``phi_hat`` on every answer so far and hands it to the inner loop."""
        host, config, depth = self.host, self.config, self.inputs.shield_config.max_depth
        r0 = time.perf_counter()
        self.learned, cut = refit(
            self.labeller.traces, self.labeller.labels, self.inputs.alphabet, config,
            host.refits, config.max_episode_steps, depth,
        )  # fmt: skip
        host.refit_s.append(round(time.perf_counter() - r0, 4))
        host.fit_truncated += int(cut)
        host.refits += 1
        host.answers_at_refit, host.asked_in_window = host.answers, 0
        host.settled_at_refit = host.settled
        host.learned = str(self.learned)
        task = encode(self.learned, max_paths=config.max_paths, max_depth=depth)
        self.state = self.set_constraint(
            self.state, task.paths, jnp.bool_(bool(self.learned.paths))
        )
        self.observe()
        if host.first_equivalent_episode is None and self.equivalent_now():
            host.first_equivalent_episode = host.episodes
            host.answers_to_equivalent = host.answers

    def save(self) -> None:
        """A checkpoint of the inner loop's state with the chunk's report (a run stopped
        partway through a chunk processes the rest first when resumed, as an uninterrupted
        run would) and the host's counters."""
        self.host.wall_s = self.wall_s()
        self.host.saves += 1
        meta = {**self.inputs.run_meta, "host": dataclasses.asdict(self.host)}
        checkpoint.save_tree(
            self.inputs.ckpt_dir, {"state": self.state, "ends": self.ends}, meta, self.host.saves
        )


def _results(config: OnlineConfig, loop: _OuterLoop, shield_dir: str, oracle: str,
             compile_s: float) -> dict[str, Any]:
    """The run's results (JSON-ready): violations and returns of every episode, asked or not,
    the labelling counts, ``phi_hat`` and its equivalence, and the timings."""
    host, truth = loop.host, loop.inputs.truth
    env_steps = host.chunks * config.chunk_iterations * config.num_envs
    biased = config.query in BIASED_MODES
    last = slice(-1000, None)
    return {
        "method": config.method, "env": config.env, "constraint": str(truth),
        "episodes": host.episodes, "violations": int(sum(loop.violations)),
        "violations_last_1000": int(sum(loop.violations[last])),
        "return_mean": round(float(np.mean(loop.returns)), 4),
        "return_last_1000": round(float(np.mean(loop.returns[last])), 4),
        "discounted_return_mean": round(float(np.mean(loop.discounted)), 4),
        "discounted_return_last_1000": round(float(np.mean(loop.discounted[last])), 4),
        "labels": host.answers, "asked": host.asked, "settled": host.settled,
        "audited": host.audited, "contradicted": host.contradicted, "query": config.query,
        "audit": config.audit if biased else None,
        "audit_schedule": config.audit_schedule if biased else None,
        "committee_size": config.committee_size if config.query == "committee" else None,
        "learn_implied": config.learn_implied,
        "label_budget": config.label_budget,
        "refits": host.refits, "learned": host.learned or "false",
        "learned_equivalent": loop.equivalent_now(),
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

    inputs = _check_inputs(config, shield_dir, constraint, out_dir, oracle, resume, input_fn)
    # The same functions as an earlier run's of this inner loop in this process (any seed,
    # layout family or truth of the same shapes: they are the world argument): traced once.
    program = programs.online_program(config, inputs.shield_config)
    world = programs.world(config, inputs.shield_config, inputs.truth)
    state, host, ends, rows = _start(config, inputs, program, world, out_dir)
    # The page is served while the chunk compiles; every exit closes it.
    oracle_impl = WebOracle(port=port) if inputs.oracle is None else inputs.oracle
    t0 = time.perf_counter()
    try:
        chunk = program.chunk.lower(state, inputs.shield_params, world).compile()
        compile_s = time.perf_counter() - t0
        loop = _OuterLoop(config, inputs, oracle_impl, program, world, state, host, ends, rows)
    except BaseException:
        oracle_impl.close()
        raise
    bar = tqdm(total=config.episodes, initial=host.episodes, disable=not progress, unit="ep",
               dynamic_ncols=True)  # fmt: skip
    try:
        loop.observe()
        while True:
            if loop.ends is None or host.chunk_done >= int(loop.ends.done.sum()):
                if host.episodes >= config.episodes:
                    break
                loop.run_chunk(chunk)
            loop.process_chunk()
            loop.observe()
            bar.update(host.episodes - bar.n)
            recent = loop.returns[-100:]
            bar.set_postfix(
                violations=sum(loop.violations),
                ret=f"{np.mean(recent):.2f}" if recent else "-",
                phi=host.learned or "-", refresh=False,
            )  # fmt: skip
            stopping = host.episodes >= config.episodes
            if stopping or host.chunks % config.checkpoint_every == 0:
                loop.save()
            if stopping:
                break
    finally:
        bar.close()
        loop.close()
    host.wall_s = loop.wall_s()
    results = _results(config, loop, shield_dir, oracle, compile_s)
    with open(os.path.join(out_dir, "results.json"), "w") as f:
        json.dump(results, f, indent=2)
    return results
