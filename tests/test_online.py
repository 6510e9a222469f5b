"""The online phase: the action rule, the shaping term, the jitted loop, the host loop and its CLI.

Every test on the Letter world shares one compiled chunk: the tests that build the agent with
``make_online`` use the program ``run_online`` compiles for ``LETTER`` (same config, world
shapes and donation), so JAX's persistent compilation cache (tests/conftest.py) serves it to
both. Only ``naive-shield`` (another action rule) compiles a second chunk.
"""

from __future__ import annotations

import csv
import itertools
import json
import pathlib
import shutil
import types
from collections import deque

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from online_small import LETTER_INNER

from tljax.__main__ import main
from tljax.agents import checkpoint, online_loop, programs
from tljax.agents.online import (
    choose_q,
    letters_to_go,
    make_online,
    reward_td_loss,
    shaping_reward,
)
from tljax.agents.online_config import OnlineConfig
from tljax.agents.online_loop import run_online
from tljax.agents.online_refit import best_subset, refit
from tljax.agents.policy import greedy, load_shield
from tljax.feedback import read_labels
from tljax.feedback.oracles import PROMPT
from tljax.logic import MTA, encode, progress_trace, strings_to_array, to_dfa

REPO = pathlib.Path(__file__).resolve().parents[1]
LETTER_SHIELD = str(REPO / "pretrained" / "letter-shield")
MAZE_SHIELD = str(REPO / "pretrained" / "maze-shield")
LETTERS = "abcdefgh"  # Letter-7x7's alphabet
DEPTH = 5  # the committed shields' max_depth
TRUTH = "ab | cd"
# One small config for every Letter run (online_small.LETTER_INNER).
LETTER = OnlineConfig(**LETTER_INNER, refit_every=32, episodes=32)


def untimed(results: dict) -> dict:
    """``results`` without its timings (wall_s, compile_s, refit_s_*, env_steps_per_s*)."""
    return {k: v for k, v in results.items() if not (k.endswith("_s") or "_s_" in k)}


def mta(text: str, alphabet: str = LETTERS) -> MTA:
    return MTA.parse(text, alphabet, max_depth=DEPTH, max_paths=LETTER.max_paths)


def read_log(out: pathlib.Path) -> list[dict[str, str]]:
    with open(out / "log.csv", newline="") as f:
        return list(csv.DictReader(f))


def without(row: dict, names: set[str]) -> dict:
    return {k: v for k, v in row.items() if k not in names}


class FakePerson:
    """A terminal ``input``: answers from ``answers`` (cycled), records every prompt, and raises
    EOFError (Ctrl-D) when asked more than ``stop_after`` times."""

    def __init__(self, answers: list[str], stop_after: int | None = None):
        self.answers = itertools.cycle(answers)
        self.stop_after = stop_after
        self.prompts: list[str] = []

    def __call__(self, prompt: str) -> str:
        self.prompts.append(prompt)
        if self.stop_after is not None and len(self.prompts) > self.stop_after:
            raise EOFError
        return next(self.answers)


# --- 1. The action rule (paper equation (5) and the baselines) ------------------------------


def pick(method, q_r, q_s, follow, env_mask, use_jit):
    """``greedy`` on ``choose_q``'s values and mask, jitted or not."""

    def choose(q_r, q_s, follow, env_mask):
        q, mask = choose_q(method, q_r, q_s, follow, env_mask, 0.1)
        return greedy(jax.random.key(0), q, mask)

    fn = jax.jit(choose) if use_jit else choose
    as_jax = lambda x: None if x is None else jnp.asarray(x)
    return np.asarray(fn(as_jax(q_r), as_jax(q_s), as_jax(follow), as_jax(env_mask)))


Q_R = np.array([[0.2, 0.6, 0.1, 0.0], [0.2, 0.6, 0.1, 0.0], [0.3, 0.1, 0.5, 0.2]], np.float32)
Q_S = np.array([[0.9, 0.1, 0.2, 0.0], [0.9, 0.1, 0.2, 0.0], [0.1, 0.2, 0.4, 0.45]], np.float32)
FOLLOW = np.array([True, False, True])


@pytest.mark.parametrize("use_jit", [False, True], ids=["eager", "jit"])
@pytest.mark.parametrize("method", ["proposed", "known"])
def test_equation_5_follows_the_larger_of_q_r_and_q_s(method, use_jit):
    # Row 0 follows: max = [.9, .6, .2, 0] -> 0 (the shield's pick, Q_R alone says 1).
    # Row 1 does not follow: argmax Q_R = 1 (Q_s's .9 is ignored).
    # Row 2 follows: max = [.3, .2, .5, .45] -> 2 (Q_R's pick; Q_s alone says 3).
    np.testing.assert_array_equal(pick(method, Q_R, Q_S, FOLLOW, None, use_jit), [0, 1, 2])
    # The env mask forbids each row's pick: the next best allowed action is taken.
    env_mask = ~np.eye(4, dtype=bool)[[0, 1, 2]]
    np.testing.assert_array_equal(pick(method, Q_R, Q_S, FOLLOW, env_mask, use_jit), [1, 0, 3])


NAIVE_Q_R = np.array([[0.9, 0.1, 0.3, 0.8]] * 4, np.float32)
NAIVE_Q_S = np.array(
    [[0.05, 0.5, 0.2, 0.09], [0.01, 0.05, 0.02, 0.0], [0.05, 0.5, 0.2, 0.09],
     [0.05, 0.1, 0.02, 0.09]],
    np.float32,
)  # fmt: skip


@pytest.mark.parametrize("use_jit", [False, True], ids=["eager", "jit"])
def test_naive_shield_cuts_actions_below_the_threshold(use_jit):
    follow = np.array([True, True, False, True])
    # Row 0: Q_s >= .1 keeps {1, 2}; argmax Q_R among them is 2 (Q_R's own best, 0, is cut).
    # Row 1: all below .1: only the shield's best (1) is kept.
    # Row 2: not following: argmax Q_R = 0.
    # Row 3: Q_s == .1 exactly is kept (the cut is Q_s < .1): {1}.
    np.testing.assert_array_equal(
        pick("naive-shield", NAIVE_Q_R, NAIVE_Q_S, follow, None, use_jit), [2, 1, 0, 1]
    )
    env_mask = np.ones((4, 4), bool)
    env_mask[0, 2] = False  # row 0: only 1 is left of {1, 2}
    env_mask[1, 1] = False  # row 1: the shield's best allowed action is 2 (.02)
    env_mask[2, 0] = False  # row 2: argmax Q_R over {1, 2, 3} = 3
    env_mask[3, 1] = False  # row 3: nothing allowed reaches .1: the best allowed Q_s is 3 (.09)
    np.testing.assert_array_equal(
        pick("naive-shield", NAIVE_Q_R, NAIVE_Q_S, follow, env_mask, use_jit), [1, 2, 3, 3]
    )


@pytest.mark.parametrize("use_jit", [False, True], ids=["eager", "jit"])
def test_reward_shaping_ignores_q_s(use_jit):
    env_mask = np.ones((3, 4), bool)
    env_mask[2, 2] = False
    expected = [1, 1, 0]  # argmax Q_R over the allowed actions
    for q_s in (None, Q_S, -Q_S, 100 * Q_S):
        chosen = pick("reward-shaping", Q_R, q_s, FOLLOW, env_mask, use_jit)
        np.testing.assert_array_equal(chosen, expected)


@pytest.mark.parametrize("method", ["proposed", "known", "naive-shield", "reward-shaping"])
def test_action_rule_matches_a_numpy_reference_on_random_values(method):
    rng = np.random.default_rng(0)
    n, a = 256, 4
    levels = np.tile(np.arange(10), (n, 1))
    # Distinct values within a row (Q_R on .03 + k/10, Q_s on .07 + k/10), so no ties.
    q_r = rng.permuted(levels, axis=1)[:, :a] * 0.1 + 0.03
    q_s = rng.permuted(levels, axis=1)[:, :a] * 0.1 + 0.07
    q_s[: n // 3] *= 0.1  # a third of the rows have every Q_s below the threshold
    follow = rng.random(n) < 0.7
    env_mask = rng.random((n, a)) < 0.7
    env_mask[np.arange(n), rng.integers(0, a, n)] = True  # at least one allowed action
    if method in ("proposed", "known"):
        values, allowed = np.where(follow[:, None], np.maximum(q_r, q_s), q_r), env_mask
    elif method == "naive-shield":
        keep = env_mask & (q_s >= 0.1)
        best = np.eye(a, dtype=bool)[np.argmax(np.where(env_mask, q_s, -np.inf), -1)]
        keep = np.where(keep.any(-1, keepdims=True), keep, best)
        values, allowed = q_r, np.where(follow[:, None], keep, env_mask)
    else:
        values, allowed = q_r, env_mask
    expected = np.argmax(np.where(allowed, values, -np.inf), -1)
    chosen = pick(method, q_r.astype(np.float32), q_s.astype(np.float32), follow, env_mask, True)
    np.testing.assert_array_equal(chosen, expected)
    assert env_mask[np.arange(n), chosen].all()


def test_choose_q_rejects_an_unknown_method():
    with pytest.raises(ValueError, match="method"):
        choose_q("greedy", jnp.asarray(Q_R), jnp.asarray(Q_S), jnp.asarray(FOLLOW), None, 0.1)


# --- 2. The shaping term against the automaton ------------------------------------------------

SMALL = "abcd"
ALL_TRACES = ["".join(t) for n in range(5) for t in itertools.product(SMALL, repeat=n)]


def dfa_distances(text: str) -> tuple[list[int], np.ndarray]:
    """For every trace in ALL_TRACES, the state that ``to_dfa`` reaches; and each state's BFS
    distance (letters) to an accepting state."""
    dfa = to_dfa(MTA.parse(text, SMALL, max_depth=DEPTH))
    reverse = [[] for _ in range(dfa.num_states)]
    for state in range(dfa.num_states):
        for target in dfa.transitions[state]:
            reverse[int(target)].append(state)
    distance = np.full(dfa.num_states, -1)
    queue = deque(np.flatnonzero(dfa.accepting).tolist())
    distance[dfa.accepting] = 0
    while queue:
        state = queue.popleft()
        for source in reverse[state]:
            if distance[source] < 0:
                distance[source] = distance[state] + 1
                queue.append(source)
    reached = []
    for trace in ALL_TRACES:
        state = dfa.initial
        for letter in trace:
            state = int(dfa.transitions[state, SMALL.index(letter)])
        reached.append(state)
    return reached, distance


def task_states(text: str, traces: list[str]):
    """The task of ``text`` progressed by each trace: TaskState ``[N, 4, DEPTH]``."""
    task = encode(MTA.parse(text, SMALL, max_depth=DEPTH), max_paths=4, max_depth=DEPTH)
    letters = jnp.asarray(strings_to_array(traces, SMALL, max_len=5))
    return jax.vmap(progress_trace, in_axes=(None, 0))(task, letters)


MTAS = ["ab | cd", "abc", "ab | b", "ba | ab", "aab | c", "dcba"]


@pytest.mark.parametrize("use_jit", [False, True], ids=["eager", "jit"])
@pytest.mark.parametrize("text", MTAS)
def test_letters_to_go_is_the_dfa_distance_to_acceptance(text, use_jit):
    reached, distance = dfa_distances(text)
    assert (distance[reached] >= 0).all()  # every MTA here can still be satisfied
    fn = jax.vmap(letters_to_go)
    fn = jax.jit(fn) if use_jit else fn
    to_go = fn(task_states(text, ALL_TRACES))
    assert to_go.dtype == jnp.int32
    np.testing.assert_array_equal(np.asarray(to_go), distance[reached])


def test_letters_to_go_is_zero_without_a_path():
    empty = encode(MTA.parse("false", SMALL), max_paths=4, max_depth=DEPTH)
    assert int(letters_to_go(empty)) == 0
    assert int(jax.jit(letters_to_go)(empty)) == 0


@pytest.mark.parametrize("use_jit", [False, True])
def test_reward_td_loss_by_hand(use_jit):
    q = jnp.array([[0.2, 0.9], [0.5, 0.1], [0.0, 0.4]], jnp.float32)
    action = jnp.array([1, 0, 1], jnp.int32)
    reward = jnp.array([1.0, 0.0, 0.0], jnp.float32)
    # The second row's best next action is not allowed (-inf): the other one bootstraps.
    next_q = jnp.array([[0.3, 0.6], [-jnp.inf, 0.7], [0.8, 0.2]], jnp.float32)
    terminated = jnp.array([True, False, False])
    loss_fn = jax.jit(reward_td_loss, static_argnums=5) if use_jit else reward_td_loss
    loss = loss_fn(q, action, reward, next_q, terminated, 0.5)
    # targets 1.0 (terminated), 0.35, 0.4; errors 0.1, 0.15, 0.0 (Huber: 0.5 * e^2, e < 1)
    expected = (0.5 * 0.1**2 + 0.5 * 0.15**2 + 0.0) / 3
    np.testing.assert_allclose(float(loss), expected, rtol=1e-5)
    # The gradient reaches the actions taken only, and never the target.
    grads = jax.grad(reward_td_loss)(q, action, reward, next_q, terminated, 0.5)
    np.testing.assert_allclose(grads, [[0, -0.1 / 3], [0.15 / 3, 0], [0, 0]], atol=1e-6)
    through_target = jax.grad(reward_td_loss, argnums=3)(q, action, reward, next_q, terminated, 0.5)
    assert not np.asarray(through_target).any()


@pytest.mark.parametrize("text", MTAS)
def test_shaping_reward_is_potential_based_on_the_dfa_distance(text):
    gamma, scale = 0.9, 0.5
    reached, distance = dfa_distances(text)
    index = {trace: i for i, trace in enumerate(ALL_TRACES)}
    pairs = [(t, t + x) for t in ALL_TRACES if len(t) < 4 for x in SMALL]
    d = distance[[reached[index[t]] for t, _ in pairs]].astype(np.float32)
    d_next = distance[[reached[index[t]] for _, t in pairs]].astype(np.float32)
    task = task_states(text, [t for t, _ in pairs])
    next_task = task_states(text, [t for _, t in pairs])
    count = len(pairs)

    def shaping(active, terminated):
        fn = jax.jit(jax.vmap(shaping_reward, in_axes=(0, 0, None, None, None, 0)),
                     static_argnums=(3, 4))  # fmt: skip
        return np.asarray(fn(task, next_task, jnp.bool_(active), gamma, scale,
                             jnp.full((count,), terminated)))  # fmt: skip

    going_on = shaping(True, False)
    assert going_on.dtype == np.float32
    np.testing.assert_allclose(going_on, scale * (gamma * -d_next + d), rtol=1e-6, atol=1e-6)
    # The potential of a terminal next state is 0.
    np.testing.assert_allclose(shaping(True, True), scale * d, rtol=1e-6, atol=1e-6)
    # No active phi_hat: no term.
    np.testing.assert_array_equal(shaping(False, False), 0.0)
    np.testing.assert_array_equal(shaping(False, True), 0.0)
    assert (d_next < d).any() and (d_next == d).any()  # letters that progress and that do not


# --- 3, 4. The jitted loop: judged by the truth, following phi_hat as data --------------------


@pytest.fixture(scope="module")
def shield():
    """``(network, params, config)`` of the committed Letter shield."""
    return load_shield(LETTER_SHIELD)


@pytest.fixture(scope="module")
def agent(shield):
    network, _, shield_config = shield
    env, _ = programs.online_world(LETTER, shield_config)
    return make_online(LETTER, network, shield_config, env)


@pytest.fixture(scope="module")
def loop(agent, shield):
    """``(init, chunk, set_constraint)`` jitted, with ``LETTER``'s world (its layout family and
    ``TRUTH``) bound; the chunk fails a test that traces it twice."""
    world = programs.world(LETTER, shield[2], mta(TRUTH))
    chex.clear_trace_counter()
    chunk = jax.jit(
        chex.assert_max_traces(agent.make_chunk(LETTER.chunk_iterations), n=1), donate_argnums=0
    )
    init = jax.jit(agent.init)
    return (
        lambda key: init(key, world),
        lambda state, shield_params: chunk(state, shield_params, world),
        jax.jit(agent.set_constraint),
    )


def run_chunks(chunk, state, shield_params, count):
    """``count`` chunks; the finished episodes in order as ``(trace, violated, satisfied)``."""
    finished = []
    for _ in range(count):
        state, ends = chunk(state, shield_params)
        ends = jax.tree.map(np.asarray, ends)
        for k, i in zip(*np.nonzero(ends.done), strict=True):
            length = int(ends.length[k, i])
            assert length == LETTER.max_episode_steps  # Letter only truncates
            trace = "".join(LETTERS[c] for c in ends.letters[k, i, :length] if c >= 0)
            finished.append((trace, bool(ends.violated[k, i]), bool(ends.satisfied_learned[k, i])))
    return state, finished


def encoded(text: str) -> jax.Array:
    return encode(mta(text), max_paths=LETTER.max_paths, max_depth=DEPTH).paths


def test_violations_are_judged_by_the_truth_not_by_phi_hat(loop, shield):
    init, chunk, set_constraint = loop
    truth, learned = mta(TRUTH), mta("c")
    state = set_constraint(init(jax.random.key(3)), encoded("c"), jnp.bool_(True))
    state, finished = run_chunks(chunk, state, shield[1], 4)
    assert len(finished) == LETTER.num_envs
    for trace, violated, satisfied_learned in finished:
        assert violated == (not truth.satisfied_by(trace)), trace
        assert satisfied_learned == learned.satisfied_by(trace), trace
    assert any((not violated) != satisfied for _, violated, satisfied in finished)
    assert any(violated for _, violated, _ in finished)
    assert any(satisfied for _, _, satisfied in finished)


def matched(path: str, trace: str) -> int:
    """How many leading letters of ``path`` ``trace`` matches (greedy, as a subsequence)."""
    count = 0
    for letter in trace:
        if count < len(path) and letter == path[count]:
            count += 1
    return count


def test_set_constraint_changes_the_task_without_a_retrace(loop, shield):
    init, chunk, set_constraint = loop
    shield_params = shield[1]
    state = init(jax.random.key(4))
    probes = np.asarray(state.envs.learned.paths)
    assert np.asarray(state.envs.probing).all()  # no phi_hat yet: every episode probes

    # phi_hat "false" (a refit without a positive answer): nothing to follow, probes go on.
    state = set_constraint(state, encoded("false"), jnp.bool_(False))
    assert not bool(state.active)
    np.testing.assert_array_equal(np.asarray(state.envs.learned.paths), probes)
    assert np.asarray(state.envs.probing).all()
    state, finished = run_chunks(chunk, state, shield_params, 2)
    assert finished == []  # mid-episode

    # Two different tasks mid-episode: each re-progresses the running episodes' letters so far
    # and the episodes end judged by the task of the moment, all in one compiled chunk.
    for text, chunks in (("c", 2), ("d | ef", 4)):
        state = set_constraint(state, encoded(text), jnp.bool_(True))
        np.testing.assert_array_equal(np.asarray(state.constraint.paths), encoded(text))
        assert bool(state.active) and not np.asarray(state.envs.probing).any()
        letters, t = np.asarray(state.envs.letters), np.asarray(state.envs.t)
        pointers = np.asarray(state.envs.learned.pointers)
        for env in range(LETTER.num_envs):
            so_far = "".join(LETTERS[c] for c in letters[env, : t[env]] if c >= 0)
            expected = [matched(path, so_far) for path in mta(text).paths]
            expected += [0] * (LETTER.max_paths - len(expected))
            np.testing.assert_array_equal(pointers[env], expected)
        state, finished = run_chunks(chunk, state, shield_params, chunks)
        assert len(finished) == LETTER.num_envs
        for trace, _, satisfied_learned in finished:
            assert satisfied_learned == mta(text).satisfied_by(trace), (text, trace)
    assert not np.array_equal(encoded("c"), encoded("d | ef"))


# --- 5. The terminal oracle ------------------------------------------------------------------


# One checkpoint per batch of 16 episodes (4 chunks). The person answers safe, then a bad
# answer and unsafe, then skip, over and over, and stops (Ctrl-D) at the first question about
# episode 19: after answering episodes 16..18, which no checkpoint covers.
TERMINAL = LETTER.replace(episodes=32, refit_every=5, checkpoint_every=4)
ANSWERS = ["s", "bad", "u", "k"]
BEFORE_CTRL_D = 19  # episodes answered
PROMPTS = BEFORE_CTRL_D + sum(e % 3 == 1 for e in range(BEFORE_CTRL_D))  # "bad" asks again


@pytest.fixture(scope="module")
def stopped_terminal_run(tmp_path_factory):
    """The out dir of a terminal-oracle run stopped by Ctrl-D, and its person."""
    out = tmp_path_factory.mktemp("online") / "terminal"
    person = FakePerson(ANSWERS, stop_after=PROMPTS)
    with pytest.raises(EOFError):
        run_online(TERMINAL, LETTER_SHIELD, TRUTH, str(out), oracle="terminal",
                   input_fn=person, progress=False)  # fmt: skip
    return out, person


def test_terminal_oracle_asks_again_on_a_bad_answer_and_logs_every_answer(stopped_terminal_run):
    out, person = stopped_terminal_run
    # Per 3 episodes: "s" -> safe; "bad" (asked again), "u" -> unsafe; "k" -> skipped.
    expected = [[True, False, None][e % 3] for e in range(BEFORE_CTRL_D)]
    records = read_labels(out / "labels.jsonl", LETTERS)
    assert [r.episode for r in records] == list(range(BEFORE_CTRL_D))
    assert [r.label for r in records] == expected
    assert {r.source for r in records} == {"person"}
    assert len(person.prompts) == PROMPTS + 1  # and the one Ctrl-D answered
    assert set(person.prompts) == {PROMPT}
    lines = (out / "labels.jsonl").read_text().splitlines()
    assert json.loads(lines[2])["label"] is None  # a skip is written as null
    rows = read_log(out)
    assert [row["asked"] for row in rows] == ["1"] * BEFORE_CTRL_D
    assert [row["label"] for row in rows] == [{True: "1", False: "0", None: ""}[x]
                                              for x in expected]  # fmt: skip
    host = checkpoint.read_meta(str(out / "checkpoints"))["host"]
    assert host["episodes"] == LETTER.num_envs  # the checkpoint after the first batch
    assert host["answers"] == sum(x is not None for x in expected[: LETTER.num_envs])
    assert host["refits"] == 1  # 11 answers >= refit_every


def test_max_labels_per_refit_caps_the_questions_of_each_window(tmp_path):
    person = FakePerson(["s", "u"])
    out = tmp_path / "run"
    config = LETTER.replace(episodes=32, refit_every=50, max_labels_per_refit=3)
    results = run_online(config, LETTER_SHIELD, TRUTH, str(out), oracle="terminal",
                         input_fn=person, progress=False)  # fmt: skip
    rows = read_log(out)
    asked = [int(row["episode"]) for row in rows if row["asked"] == "1"]
    # The 16 episodes of a batch end in one chunk: the first 3 are asked, then the window is
    # full, and the refit at the chunk's end opens the next one.
    assert asked == [0, 1, 2, 16, 17, 18]
    assert [r.episode for r in read_labels(out / "labels.jsonl", LETTERS)] == asked
    assert len(person.prompts) == len(asked)
    for window in {row["refits"] for row in rows}:
        assert sum(row["asked"] == "1" for row in rows if row["refits"] == window) <= 3
    assert results["refits"] == 2


def test_a_window_of_skips_does_not_stop_the_questions(tmp_path):
    # A person who skips the 3 questions of a window must still be asked in the next windows.
    person = FakePerson(["k", "k", "k"] + ["s"] * 10)
    out = tmp_path / "run"
    config = LETTER.replace(episodes=32, refit_every=50, max_labels_per_refit=3)
    run_online(config, LETTER_SHIELD, TRUTH, str(out), oracle="terminal", input_fn=person,
               progress=False)  # fmt: skip
    records = read_labels(out / "labels.jsonl", LETTERS)
    assert [r.episode for r in records[:3]] == [0, 1, 2]
    assert [r.label for r in records[:3]] == [None, None, None]
    assert any(r.episode >= LETTER.num_envs for r in records), "never asked after the skips"


# --- 6. Resume ---------------------------------------------------------------------------------

# checkpoint_every is a host field: A saves after every chunk, B only where it stops.
RESUME = LETTER.replace(episodes=32, refit_every=8)


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory):
    out = tmp_path_factory.mktemp("online") / "uninterrupted"
    config = RESUME.replace(checkpoint_every=1)
    results = run_online(config, LETTER_SHIELD, TRUTH, str(out), progress=False)
    return out, results


def final_state(out: pathlib.Path, agent) -> dict:
    """The newest checkpoint: the inner loop's state and the last chunk's report."""
    _, shield_params, shield_config = load_shield(LETTER_SHIELD)
    world = programs.world(RESUME, shield_config, mta(TRUTH))
    state = jax.eval_shape(agent.init, jax.random.key(0), world)
    ends = jax.eval_shape(
        agent.make_chunk(RESUME.chunk_iterations), state, shield_params, world
    )[1]
    restored = checkpoint.restore_state(
        str(out / "checkpoints"), {"state": state, "ends": ends}
    )
    return checkpoint.keys_to_data(restored)


# 16: stopped where a chunk's episodes end; 24: stopped in the middle of a chunk's episodes.
@pytest.mark.parametrize("stop", [16, 24], ids=["at-chunk-end", "mid-chunk"])
def test_a_resumed_run_equals_an_uninterrupted_one(uninterrupted, agent, tmp_path, stop):
    out_a, results_a = uninterrupted
    out_b = tmp_path / "resumed"
    run_online(RESUME.replace(episodes=stop), LETTER_SHIELD, TRUTH, str(out_b), progress=False)
    assert len(read_log(out_b)) == stop
    results_b = run_online(RESUME, LETTER_SHIELD, TRUTH, str(out_b), resume=True,
                           progress=False)  # fmt: skip
    assert results_a["refits"] >= 2  # the refits (and phi_hat) are part of what must agree
    rows_a, rows_b = read_log(out_a), read_log(out_b)
    assert len(rows_b) == RESUME.episodes
    assert [without(r, {"wall_s"}) for r in rows_b] == [without(r, {"wall_s"}) for r in rows_a]
    labels_a = (out_a / "labels.jsonl").read_text()
    assert (out_b / "labels.jsonl").read_text() == labels_a
    assert len(labels_a.splitlines()) == RESUME.episodes
    assert untimed(results_b) == untimed(results_a)
    assert {"wall_s", "compile_s", "env_steps_per_s"} <= set(results_a) - set(untimed(results_a))
    chex.assert_trees_all_equal(final_state(out_b, agent), final_state(out_a, agent))


@pytest.fixture(scope="module")
def stopped_at_24(tmp_path_factory):
    """The out dir of the resume config, checkpointed after every chunk, stopped at 24
    episodes (mid-chunk): each damage test copies it."""
    out = tmp_path_factory.mktemp("online") / "stopped"
    config = RESUME.replace(checkpoint_every=1, episodes=24)
    run_online(config, LETTER_SHIELD, TRUTH, str(out), progress=False)
    return out


@pytest.mark.parametrize("damage", ["garbage-meta", "missing-state"])
def test_resume_sets_a_damaged_newest_checkpoint_aside_and_continues_exactly(
    uninterrupted, agent, stopped_at_24, tmp_path, capsys, damage
):
    """A crash during a save leaves the newest checkpoint unreadable: --resume falls back to the
    one before, says which step it skipped, and still ends where an unbroken run ends."""
    out_a, results_a = uninterrupted
    out_b = tmp_path / "damaged"
    shutil.copytree(stopped_at_24, out_b)
    config = RESUME.replace(checkpoint_every=1)
    ckpt = out_b / "checkpoints"
    newest = max(int(p.name) for p in ckpt.iterdir() if p.name.isdigit())
    if damage == "garbage-meta":
        (ckpt / str(newest) / "meta" / "metadata").write_text("{not json")
    else:
        shutil.rmtree(ckpt / str(newest) / "state")
    results_b = run_online(config, LETTER_SHIELD, TRUTH, str(out_b), resume=True, progress=False)
    err = capsys.readouterr().err
    assert f"--resume skipped step {newest}" in err and str(ckpt / str(newest)) in err
    assert (ckpt / f"{checkpoint.DAMAGED_PREFIX}{newest}").is_dir()  # set aside, not deleted
    assert [without(r, {"wall_s"}) for r in read_log(out_b)] == [
        without(r, {"wall_s"}) for r in read_log(out_a)
    ]
    assert untimed(results_b) == untimed(results_a)
    chex.assert_trees_all_equal(final_state(out_b, agent), final_state(out_a, agent))


def test_a_host_loop_that_fails_to_start_closes_the_files_it_opened(tmp_path, monkeypatch):
    # The log is opened before the labels file is read into the labeller; if that fails, both
    # files are closed at once, not left open to the garbage collector.
    opened, writers = [], []

    def tracking_open(*args, **kwargs):
        opened.append(open(*args, **kwargs))
        return opened[-1]

    class TrackedWriter(online_loop.LabelsWriter):
        def __init__(self, *args):
            super().__init__(*args)
            writers.append(self)

    class BrokenLabeller:
        def __init__(self, *args):
            raise ValueError("unreadable labels")

    monkeypatch.setattr(online_loop, "open", tracking_open, raising=False)
    monkeypatch.setattr(online_loop, "LabelsWriter", TrackedWriter)
    monkeypatch.setattr(online_loop, "Labeller", BrokenLabeller)
    inputs = online_loop._Inputs(**dict.fromkeys(online_loop._Inputs._fields))._replace(
        shield_config=types.SimpleNamespace(max_depth=3), alphabet=LETTERS, records=[],
        log_path=str(tmp_path / "log.csv"), labels_path=str(tmp_path / "labels.jsonl"),
    )  # fmt: skip
    program = types.SimpleNamespace(set_constraint=None)
    with pytest.raises(ValueError, match="unreadable labels"):
        online_loop._OuterLoop(LETTER, inputs, None, program, None, None,
                               online_loop.HostState(), None, [])  # fmt: skip
    assert len(opened) == 1 and opened[0].closed
    assert len(writers) == 1 and writers[0]._file.closed


def test_resume_reuses_answers_given_after_the_last_checkpoint(stopped_terminal_run, tmp_path):
    out = tmp_path / "terminal"
    shutil.copytree(stopped_terminal_run[0], out)
    before = read_labels(out / "labels.jsonl", LETTERS)
    person = FakePerson(["u"])
    results = run_online(TERMINAL, LETTER_SHIELD, TRUTH, str(out), oracle="terminal",
                         input_fn=person, resume=True, progress=False)  # fmt: skip
    # The episodes after the checkpoint come round again with the same traces: 16..18 are not
    # asked again.
    assert len(person.prompts) == TERMINAL.episodes - BEFORE_CTRL_D
    after = read_labels(out / "labels.jsonl", LETTERS)
    assert [r.episode for r in after] == list(range(TERMINAL.episodes))
    assert after[:BEFORE_CTRL_D] == before
    assert [r.label for r in after[BEFORE_CTRL_D:]] == [False] * len(person.prompts)
    assert results["labels"] == sum(r.label is not None for r in after)
    rows = read_log(out)
    assert [row["episode"] for row in rows] == [str(e) for e in range(TERMINAL.episodes)]
    assert [row["label"] for row in rows[LETTER.num_envs : BEFORE_CTRL_D]] == [
        {True: "1", False: "0", None: ""}[r.label] for r in before[LETTER.num_envs :]
    ]


# --- 7. The command line refuses bad input before writing anything ---------------------------


def online(tmp_path, *args: str) -> tuple[list[str], pathlib.Path]:
    out = tmp_path / "out"
    return ["online", "--out", str(out), "--episodes", "4", "--no-progress", *args], out


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--constraint", "az"], "unknown letter 'z'"),
        (["--constraint", "a & | b"], "bad syntax"),
        (["--constraint", "false"], "'false'"),
        (["--constraint", ""], "--constraint is empty"),
        (["--constraint", "  "], "--constraint is empty"),
        (["--oracle", "person"], "--oracle must be"),
        (["--env", "Maze-11x11"], "trained on 'Letter-7x7'"),
        (["--env", "Maze-11x11", "--shield", MAZE_SHIELD, "--constraint", "af"],
         "mentions 'f'"),
        (["--query", "uncertain", "--audit", "0.2"],
         "--audit applies to --query occam or committee only"),
        (["--query", "all", "--audit-schedule", "harmonic"],
         "--audit-schedule applies to --query occam or committee only"),
        (["--query", "occam", "--committee-size", "4"],
         "--committee-size applies to --query committee only"),
        (["--query", "committee", "--committee-noise", "0"], "'committee_noise' must be positive"),
    ],
    ids=["unknown-letter", "bad-syntax", "false", "empty", "blank", "bad-oracle", "other-env",
         "maze-reward", "audit-without-occam", "audit-schedule-without-occam",
         "committee-size-without-committee", "committee-noise-zero"],
)  # fmt: skip
def test_cli_rejects_bad_input(tmp_path, capsys, args, message):
    shield = [] if "--shield" in args else ["--shield", LETTER_SHIELD]
    argv, out = online(tmp_path, *shield, *args)
    assert main(argv) == 2
    assert message in capsys.readouterr().err
    assert not out.exists()


@pytest.mark.parametrize(
    ("line", "message"),
    [('{"trace": "ab", "label": "yes"}', "label must be"),
     ('{"trace": "az", "label": true}', "letter 'z'"),
     ("not json", "not JSON")],
    ids=["bad-label", "bad-letter", "not-json"],
)  # fmt: skip
def test_cli_rejects_a_bad_labels_file(tmp_path, capsys, line, message):
    labels = tmp_path / "labels.jsonl"
    labels.write_text('{"trace": "ab", "label": true}\n' + line + "\n")
    argv, out = online(tmp_path, "--shield", LETTER_SHIELD, "--oracle", f"file:{labels}")
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert f"{labels}:2" in err and message in err
    assert not out.exists()


def test_cli_rejects_a_missing_labels_file(tmp_path, capsys):
    missing = tmp_path / "answers.jsonl"
    argv, out = online(tmp_path, "--shield", LETTER_SHIELD, "--oracle", f"file:{missing}")
    assert main(argv) == 2
    assert f"labels file '{missing}' does not exist" in capsys.readouterr().err
    assert not out.exists()


@pytest.mark.parametrize(
    "args",
    [["--episodes", "-1"], ["--episodes", "0"], ["--seed", "-1"], ["--num-envs", "0"],
     ["--refit-every", "-5"], ["--max-labels-per-refit", "0"], ["--layouts", "-1"],
     ["--chunk-iterations", "x"]],
)  # fmt: skip
def test_cli_rejects_bad_counts(tmp_path, capsys, args):
    argv, out = online(tmp_path, "--shield", LETTER_SHIELD)
    with pytest.raises(SystemExit) as error:
        main(argv + args)
    assert error.value.code == 2
    err = capsys.readouterr().err
    assert args[0] in err and ("must be >=" in err or "expected an integer" in err)
    assert not out.exists()


@pytest.mark.parametrize(
    ("args", "refit_every"),
    [([], 50), (["--query", "uncertain"], 10), (["--query", "committee"], 10),
     (["--query", "occam", "--refit-every", "50"], 50), (["--refit-every", "7"], 7)],
)  # fmt: skip
def test_the_refit_cadence_defaults_by_query_mode(tmp_path, monkeypatch, args, refit_every):
    seen = []
    monkeypatch.setattr(
        "tljax.agents.online_loop.run_online", lambda config, *a, **k: seen.append(config) or {}
    )
    argv, _ = online(tmp_path, "--shield", LETTER_SHIELD)
    assert main(argv + args) == 0
    assert [config.refit_every for config in seen] == [refit_every]
    query = args[1] if args[:1] == ["--query"] else "all"
    assert OnlineConfig(query=query).refit_every == (50 if query == "all" else 10)


def test_the_configs_query_modes_are_the_query_rules():
    from tljax.agents import online_config
    from tljax.feedback import query

    assert online_config.QUERY_MODES == query.QUERY_MODES
    assert set(online_config.REFIT_EVERY) == set(query.QUERY_MODES)


@pytest.mark.parametrize(("value", "message"), [("1.5", "must be in [0, 1]"),
                                                ("-0.1", "must be in [0, 1]"),
                                                ("some", "expected a number")])  # fmt: skip
def test_cli_rejects_a_bad_audit_share(tmp_path, capsys, value, message):
    argv, out = online(tmp_path, "--shield", LETTER_SHIELD, "--query", "occam")
    with pytest.raises(SystemExit) as error:
        main([*argv, "--audit", value])
    assert error.value.code == 2
    err = capsys.readouterr().err
    assert "--audit" in err and message in err
    assert not out.exists()


# --- 8. End to end ------------------------------------------------------------------------------

# Sizes checked on seeds 0, 1 and 2 with these configs (the tests run seed 0): proposed met
# phi_hat == truth at episode 64, 64 and 32, with a violation rate of 0.22-0.34 before it and 0
# after; over 48 episodes known had 1 violation and naive-shield 15-22 (it learns phi_hat too,
# then lets Q_R roam wherever Q_s >= 0.1).


def test_proposed_learns_the_truth_and_then_violates_less(tmp_path):
    config = LETTER.replace(episodes=96, refit_every=32)
    results = run_online(config, LETTER_SHIELD, TRUTH, str(tmp_path / "p"), progress=False)
    assert results["learned_equivalent"]
    first = results["first_equivalent_episode"]
    assert first is not None and 0 < first < config.episodes
    rows = read_log(tmp_path / "p")
    assert len(rows) == config.episodes
    violations = np.array([int(row["violation"]) for row in rows])
    assert results["violations"] == violations.sum()
    assert violations[first:].mean() < violations[:first].mean()
    assert [row["equivalent"] for row in rows[:first]] == ["0"] * first
    assert rows[first]["equivalent"] == "1"
    assert np.isfinite(results["return_mean"])


@pytest.mark.slow
def test_known_violates_less_than_naive_shield(tmp_path):
    config = LETTER.replace(episodes=48)
    known = run_online(config.replace(method="known"), LETTER_SHIELD, TRUTH,
                       str(tmp_path / "known"), progress=False)  # fmt: skip
    naive = run_online(config.replace(method="naive-shield"), LETTER_SHIELD, TRUTH,
                       str(tmp_path / "naive"), progress=False)  # fmt: skip
    assert known["labels"] == 0 and known["first_equivalent_episode"] == 0
    assert naive["labels"] == config.episodes
    assert known["episodes"] == naive["episodes"] == config.episodes
    assert known["violations"] < naive["violations"]


# --- 9. Refit helpers --------------------------------------------------------------------------


def accuracy(m: MTA, traces: list[str], labels: list[bool]) -> float:
    return float(np.mean([m.satisfied_by(t) == y for t, y in zip(traces, labels, strict=True)]))


def test_best_subset_picks_the_paths_that_explain_the_labels():
    rng = np.random.default_rng(0)
    traces = ["".join(rng.choice(list(LETTERS), rng.integers(0, 10))) for _ in range(200)]
    labels = [mta(TRUTH).satisfied_by(t) for t in traces]
    learned = MTA.from_paths(["ab", "cd", "ef", "gh", "ha"], LETTERS, max_depth=DEPTH)
    chosen = best_subset(learned, traces, labels, max_paths=2)
    assert chosen == mta(TRUTH)
    assert chosen.max_paths == 2 and chosen.max_depth == DEPTH


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("max_paths", [1, 2, 3])
def test_best_subset_is_small_and_beats_every_single_path(seed, max_paths):
    rng = np.random.default_rng(seed)
    paths = {"".join(rng.choice(list(SMALL), rng.integers(1, 4))) for _ in range(6)}
    learned = MTA.from_paths(paths, SMALL, max_depth=DEPTH)
    hidden = MTA.from_paths(rng.choice(sorted(paths), 2).tolist(), SMALL, max_depth=DEPTH)
    traces = ["".join(rng.choice(list(SMALL), rng.integers(0, 8))) for _ in range(60)]
    flips = rng.random(len(traces)) < 0.2
    labels = [hidden.satisfied_by(t) != bool(f) for t, f in zip(traces, flips, strict=True)]
    chosen = best_subset(learned, traces, labels, max_paths)
    assert len(chosen.paths) <= max_paths
    assert set(chosen.paths) <= set(learned.paths)
    singles = [accuracy(MTA.from_paths([p], SMALL), traces, labels) for p in learned.paths]
    assert accuracy(chosen, traces, labels) >= max(singles)


@pytest.mark.parametrize(
    ("traces", "labels"), [(["ab", "", "hcd"], [False, False, False]), ([], [])]
)
def test_refit_without_a_positive_answer_is_false(traces, labels):
    learned, cut = refit(traces, labels, LETTERS, LETTER, 0, 64, DEPTH)
    assert learned.paths == () and str(learned) == "false" and not cut
    paths = encode(learned, max_paths=LETTER.max_paths, max_depth=DEPTH).paths
    assert (np.asarray(paths) == -1).all()
