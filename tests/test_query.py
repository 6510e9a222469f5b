"""``--query uncertain``: an episode is asked only when the answers so far do not settle it."""

import argparse
import itertools
import json
import os

import jax.numpy as jnp
import numpy as np
import pytest
from online_small import LETTER_INNER

from tljax.agents.online_config import OnlineConfig
from tljax.agents.online_loop import run_online
from tljax.feedback import SETTLED, VersionSpace, read_labels, subsequence_vector
from tljax.learn.features import node_values
from tljax.logic import MTA

ALPHABET = "ab"


def indices(trace: str, alphabet: str = ALPHABET) -> np.ndarray:
    return np.array([alphabet.index(c) for c in trace], np.int64)


def test_subsequence_vector_equals_the_tlnn_node_values():
    rng = np.random.default_rng(0)
    traces = rng.integers(-1, 4, size=(50, 12))
    expected = np.asarray(node_values(jnp.asarray(traces), num_letters=4, depth=3))
    got = np.stack([subsequence_vector(t, 4, 3) for t in traces])
    np.testing.assert_array_equal(got, expected)


def all_hypotheses(alphabet: str, depth: int) -> list[MTA]:
    paths = ["".join(p) for n in range(1, depth + 1) for p in itertools.product(alphabet, repeat=n)]
    return [
        MTA.from_paths(chosen, alphabet, max_paths=len(paths))
        for r in range(1, len(paths) + 1)
        for chosen in itertools.combinations(paths, r)
    ]


@pytest.mark.parametrize("truth", ["ab", "b | aa", "ba"])
def test_settled_is_exactly_what_every_consistent_hypothesis_agrees_on(truth):
    """Against brute force over every MTA of paths up to 2 letters over "ab" (63 of them; not
    the empty one: a constraint is satisfiable)."""
    truth = MTA.parse(truth, ALPHABET)
    hypotheses = all_hypotheses(ALPHABET, 2)
    rng = np.random.default_rng(1)
    space = VersionSpace(num_letters=2, depth=2)
    answers: list[tuple[str, bool]] = []
    asked = settled = 0
    for _ in range(40):
        trace = "".join(rng.choice(list(ALPHABET), size=rng.integers(0, 5)))
        consistent = [h for h in hypotheses if all(h.satisfied_by(t) == y for t, y in answers)]
        verdicts = {h.satisfied_by(trace) for h in consistent}
        expected = verdicts.pop() if len(verdicts) == 1 else None
        assert space.settled(indices(trace)) == expected, (trace, answers)
        if expected is None:
            asked += 1
            label = truth.satisfied_by(trace)
            answers.append((trace, label))
            space.add(indices(trace), label)
        else:
            settled += 1
            assert expected == truth.satisfied_by(trace)  # clean answers: the truth is consistent
    assert asked > 0 and settled > 0


def test_a_trace_holding_a_forced_path_is_settled_and_one_two_hypotheses_split_is_asked():
    space = VersionSpace(num_letters=3, depth=2)
    for trace, label in [("ab", True), ("a", False), ("b", False), ("ccc", False)]:
        space.add(indices(trace, "abc"), label)
    # The safe "ab" forces the path ab (a, b are forbidden): every trace holding ab is safe.
    assert space.settled(indices("cacb", "abc")) is True
    # "ab" and "ab | ba" are both consistent and disagree on "ba": asked.
    assert space.settled(indices("ba", "abc")) is None
    assert space.settled(indices("", "abc")) is False  # the empty trace holds no path
    assert space.settled(indices("cc", "abc")) is False  # every path of it is forbidden


def test_with_a_margin_one_unsafe_answer_does_not_forbid_a_path():
    strict, lenient = VersionSpace(2, 2, margin=1), VersionSpace(2, 2, margin=2)
    for space in (strict, lenient):
        space.add(indices("ab"), False)  # a flipped label, say
    assert strict.settled(indices("ab")) is False
    assert lenient.settled(indices("ab")) is None
    lenient.add(indices("ab"), False)
    assert lenient.settled(indices("ab")) is False


TIMING = {"wall_s", "env_steps_per_s", "env_steps_per_s_inner", "refit_s_total",
          "refit_s_median", "compile_s", "shield"}  # fmt: skip


SHIELD = "pretrained/letter-shield"


def whole_run(base, config: OnlineConfig) -> tuple:
    """One run of ``config`` whole, in ``base/whole``: ``(base, results)``."""
    return base, run_online(config, SHIELD, "ab | cd", str(base / "whole"), progress=False)


def cut_and_resumed(base, config: OnlineConfig) -> dict:
    """One run of ``config`` cut at 48 episodes and resumed, in ``base/cut``: its results."""
    run_online(config.replace(episodes=48), SHIELD, "ab | cd", str(base / "cut"), progress=False)
    return run_online(config, SHIELD, "ab | cd", str(base / "cut"), progress=False, resume=True)


def assert_resumed_like_whole(base, whole: dict, resumed: dict) -> None:
    """The results (timings aside) and the labels files of the two runs are equal."""
    assert {k: v for k, v in whole.items() if k not in TIMING} == {
        k: v for k, v in resumed.items() if k not in TIMING
    }
    with open(base / "whole" / "labels.jsonl") as a, open(base / "cut" / "labels.jsonl") as b:
        assert [json.loads(x) for x in a] == [json.loads(x) for x in b]


UNCERTAIN = OnlineConfig(
    **LETTER_INNER, episodes=96, refit_every=16, query="uncertain", label_budget=40,
    checkpoint_every=1,
)  # fmt: skip


@pytest.fixture(scope="module")
def uncertain_run(tmp_path_factory):
    return whole_run(tmp_path_factory.mktemp("query"), UNCERTAIN)


def test_the_budget_is_never_exceeded_and_the_file_says_which_episodes_were_settled(
    uncertain_run,
):
    base, whole = uncertain_run
    assert whole["labels"] <= 40
    records = read_labels(os.path.join(base, "whole", "labels.jsonl"), "abcdefgh")
    answers = [r for r in records if r.source != SETTLED]
    settled = [r for r in records if r.source == SETTLED]
    assert len([r for r in answers if r.label is not None]) == whole["labels"]
    assert len(settled) == whole["settled"] > 0
    truth = MTA.parse("ab | cd", "abcdefgh")
    assert all(r.label == truth.satisfied_by(r.trace) for r in settled)  # clean: exact
    assert len({r.episode for r in records}) == len(records)  # each episode once


@pytest.mark.slow
def test_resume_keeps_the_query_state(uncertain_run):
    base, whole = uncertain_run
    assert_resumed_like_whole(base, whole, cut_and_resumed(base, UNCERTAIN))


@pytest.mark.slow
def test_resume_keeps_the_committee_state(tmp_path):
    """The vote, the audits (their harmonic schedule), phi_hat's vote and the implied labels
    all resume exactly."""
    config = OnlineConfig(
        num_envs=8, chunk_iterations=32, episodes=96, refit_every=16, query="committee",
        audit=0.3, audit_schedule="harmonic", learn_implied=True, checkpoint_every=1,
    )  # fmt: skip
    _, whole = whole_run(tmp_path, config)
    assert whole["settled"] > 0 and whole["audited"] > 0
    assert_resumed_like_whole(tmp_path, whole, cut_and_resumed(tmp_path, config))


# --- --query occam: the cheapest consistent MTA decides, with a cost margin -------------------


def cheapest(hypotheses, answers):
    """The least total path length of a hypothesis consistent with ``answers`` (inf if none)."""
    costs = [cost for cost, h in hypotheses if all(h.satisfied_by(t) == y for t, y in answers)]
    return min(costs, default=float("inf"))


def check_settling(space: VersionSpace, settle, expect, truth: MTA, seed: int) -> None:
    """Draws 40 traces over "ab": each must get ``expect(answers, trace)`` (None before any safe
    answer) from ``settle``, and one left open is answered by ``truth`` and added to ``space``.
    All three outcomes (None, True, False) must occur."""
    rng = np.random.default_rng(seed)
    answers: list[tuple[str, bool]] = []
    outcomes = set()
    for _ in range(40):
        trace = "".join(rng.choice(list(ALPHABET), size=rng.integers(0, 5)))
        expected = expect(answers, trace) if any(y for _, y in answers) else None
        assert settle(indices(trace)) == expected, (trace, answers)
        outcomes.add(expected)
        if expected is None:
            label = truth.satisfied_by(trace)
            answers.append((trace, label))
            space.add(indices(trace), label)
    assert outcomes == {None, True, False}


@pytest.mark.parametrize(("truth", "cost_ratio"), [("ab", 1), ("ab", 2), ("b | aa", 1.5)])
def test_occam_settles_exactly_when_the_opposite_label_costs_the_ratio_more(truth, cost_ratio):
    """Against brute force over every MTA of paths up to 2 letters over "ab", by total length."""
    truth = MTA.parse(truth, ALPHABET)
    paths = ["".join(p) for n in (1, 2) for p in itertools.product(ALPHABET, repeat=n)]
    hypotheses = [
        (sum(map(len, chosen)), MTA.from_paths(chosen, ALPHABET, max_paths=len(paths)))
        for r in range(1, len(paths) + 1)
        for chosen in itertools.combinations(paths, r)
    ]
    space = VersionSpace(num_letters=2, depth=2, cost_ratio=cost_ratio)

    def expect(answers, trace):
        base = cheapest(hypotheses, answers)
        for label in (True, False):
            if cheapest(hypotheses, [*answers, (trace, not label)]) > cost_ratio * base:
                return label
        return None

    check_settling(space, space.occam_settled, expect, truth, seed=2)


def test_occam_settles_what_the_exact_test_leaves_open():
    def answered(cost_ratio: float) -> VersionSpace:
        space = VersionSpace(num_letters=4, depth=2, cost_ratio=cost_ratio)
        for trace, label in [("ab", True), ("abd", True), ("a", False), ("b", False),
                             ("c", False), ("d", False)]:  # fmt: skip
            space.add(indices(trace, "abcd"), label)
        return space

    space = answered(1.5)
    # "ab" is the cheapest consistent MTA (cost 2); "cd" may still be safe ("ab | cd" is
    # consistent), so the exact test asks, but calling it safe costs the path cd: 4 letters in
    # all, more than 1.5 times 2.
    assert space.settled(indices("cd", "abcd")) is None
    assert space.occam_settled(indices("cd", "abcd")) is False
    assert space.occam_settled(indices("cab", "abcd")) is True
    # With the default ratio 2, "ab | cd" (4 = 2 x 2) stays in play: "cd" is asked.
    assert answered(2).occam_settled(indices("cd", "abcd")) is None
    assert answered(2).occam_settled(indices("cab", "abcd")) is True  # calling it unsafe: inf
    # Before any safe answer the cheapest MTA is false: nothing is settled this way.
    assert VersionSpace(4, 2).occam_settled(indices("cd", "abcd")) is None


# --- --query occam audits a share of what it settles ------------------------------------------

OCCAM_ALPHABET = "abcd"
# After these answers the cheapest consistent MTA is "a" (cost 1). The truth "a | cd" makes "cd"
# safe, but calling it safe costs "a | cd" (3 letters, over twice 1), so occam settles it unsafe:
# wrongly, and the exact tests leave it open.
OCCAM_ANSWERS = [("ab", True), ("b", False), ("c", False), ("d", False)]


def occam_labeller(tmp_path, audit: float, name: str = "labels.jsonl",
                   schedule: str = "fixed"):
    from tljax.agents.online_labels import Labeller
    from tljax.agents.online_loop import HostState
    from tljax.feedback import LabelRecord, LabelsWriter, SimulatedOracle

    config = OnlineConfig(query="occam", audit=audit, learner_max_depth=2, refit_every=2,
                          audit_schedule=schedule)  # fmt: skip
    truth = MTA.parse("a | cd", OCCAM_ALPHABET)
    records = [LabelRecord(e, t, y, "simulated") for e, (t, y) in enumerate(OCCAM_ANSWERS)]
    writer = LabelsWriter(tmp_path / name)
    labeller = Labeller(config, SimulatedOracle(truth), records, len(records), OCCAM_ALPHABET,
                        writer)  # fmt: skip
    return labeller, HostState(episodes=len(records), answers=len(records)), writer


def test_occam_settles_wrongly_without_an_audit(tmp_path):
    from tljax.feedback import Episode

    labeller, host, writer = occam_labeller(tmp_path, audit=0.0)
    space = labeller.space
    assert space.settled(indices("cd", OCCAM_ALPHABET)) is None
    assert labeller.label(Episode(4, "cd"), host, may_ask=True) == (False, "0")
    assert (host.settled, host.audited, host.answers) == (1, 0, 4)
    writer.close()


def test_an_audit_that_contradicts_occam_turns_it_off_for_the_next_open_episodes(tmp_path):
    from tljax.feedback import Episode

    labeller, host, writer = occam_labeller(tmp_path, audit=1.0)
    assert labeller.label(Episode(4, "cd"), host, may_ask=True) == (True, "1")  # audited
    assert (host.audited, host.contradicted, host.distrust) == (1, 1, 2)
    assert labeller.labels[-1] is True and host.answers == 5  # an answer like any other
    writer.close()


def test_an_audit_that_agrees_only_counts(tmp_path):
    from tljax.feedback import Episode

    labeller, host, writer = occam_labeller(tmp_path, audit=1.0)
    # "bd" lacks "a" and "cd": occam says unsafe (the exact tests leave it open), so does the
    # truth.
    assert labeller.space.settled(indices("bd", OCCAM_ALPHABET)) is None
    assert labeller.space.occam_settled(indices("bd", OCCAM_ALPHABET)) is False
    assert labeller.label(Episode(4, "bd"), host, may_ask=True) == (True, "0")
    assert (host.audited, host.contradicted, host.distrust) == (1, 0, 0)
    writer.close()


def test_the_harmonic_schedule_thins_audits_while_they_agree_and_resets_at_a_contradiction(
    tmp_path,
):
    from tljax.agents.online_labels import audit_draw, audit_share
    from tljax.agents.online_loop import HostState
    from tljax.feedback import Episode

    labeller, host, writer = occam_labeller(tmp_path, audit=1.0, schedule="harmonic")
    config = labeller.config
    assert audit_share(config, host) == 1.0
    assert labeller.label(Episode(4, "bd"), host, may_ask=True) == (True, "0")  # agrees
    assert (host.audited, host.audits_agreed) == (1, 1) and audit_share(config, host) == 0.5
    # "cd" is open and occam settles it (wrongly): audited only where the draw is under 1/2.
    settled_at = next(e for e in range(5, 50) if audit_draw(config.seed, e) >= 0.5)
    assert labeller.label(Episode(settled_at, "cd"), host, may_ask=True) == (False, "0")
    audited_at = next(e for e in range(settled_at, 50) if audit_draw(config.seed, e) < 0.5)
    assert labeller.label(Episode(audited_at, "cd"), host, may_ask=True) == (True, "1")
    assert (host.audited, host.contradicted, host.audits_agreed) == (2, 1, 0)
    assert audit_share(config, host) == 1.0 and host.distrust == config.refit_every
    fixed = config.replace(audit_schedule="fixed", audit=0.3)
    assert audit_share(fixed, HostState(audits_agreed=5)) == 0.3  # fixed ignores k
    writer.close()


def test_harmonic_audits_of_n_agreeing_settles_number_about_sqrt_2_audit_n():
    """The count the config's comment states, with the real draws: audit share a = 0.1 of
    n = 4000 settled episodes asks a * n = 400 under the fixed schedule and about
    sqrt(2 * a * n) = 28 under the harmonic one, when every audit agrees."""
    from tljax.agents.online_labels import audit_draw, audit_share
    from tljax.agents.online_loop import HostState

    for seed in range(3):
        config = OnlineConfig(query="committee", audit=0.1, audit_schedule="harmonic", seed=seed)
        host = HostState()
        for episode in range(4000):
            if audit_draw(seed, episode) < audit_share(config, host):
                host.audited += 1
                host.audits_agreed += 1
        assert 0.6 * 28 <= host.audited <= 1.5 * 28
    with pytest.raises(ValueError, match="'audit_schedule' must be one of"):
        OnlineConfig(query="committee", audit_schedule="decaying")


def test_distrust_asks_what_occam_would_settle_but_not_what_the_exact_tests_settle(tmp_path):
    from tljax.feedback import Episode

    labeller, host, writer = occam_labeller(tmp_path, audit=0.0)
    host.distrust = 2
    assert labeller.label(Episode(4, "db"), host, may_ask=True) == (True, "0")  # occam: 0
    assert host.distrust == 1
    assert labeller.space.settled(indices("cab", OCCAM_ALPHABET)) is True
    assert labeller.label(Episode(5, "cab"), host, may_ask=True) == (False, "1")
    assert host.distrust == 1
    assert labeller.label(Episode(6, "dc"), host, may_ask=True) == (True, "0")
    assert host.distrust == 0
    assert labeller.label(Episode(7, "bb"), host, may_ask=True) == (False, "0")  # occam again
    assert (host.settled, host.audited) == (2, 0)
    writer.close()


# --- --query committee: a vote of cheap consistent MTAs ---------------------------------------


@pytest.mark.parametrize("quorum", [1, 2])
def test_the_committee_settles_exactly_when_fewer_than_the_quorum_dissent(quorum):
    """Against brute force over every MTA of paths up to 2 letters over "ab": each member is the
    hypothesis of least cost under its own path costs, and a trace is asked exactly when at
    least ``quorum`` members label it otherwise than the cheapest MTA."""
    from tljax.learn.features import prefix_table

    table = prefix_table(len(ALPHABET), 2)
    paths = table.strings(ALPHABET, np.arange(table.num_prefixes))
    hypotheses = [
        (np.isin(np.arange(len(paths)), chosen), MTA.from_paths([paths[i] for i in chosen],
                                                                ALPHABET, max_paths=len(paths)))
        for r in range(1, len(paths) + 1)
        for chosen in itertools.combinations(range(len(paths)), r)
    ]  # fmt: skip
    truth = MTA.parse("b | aa", ALPHABET)
    space = VersionSpace(num_letters=2, depth=2, committee=6, noise=1.0, quorum=quorum, seed=5)

    def expect(answers, trace):
        consistent = [(used, h) for used, h in hypotheses
                      if all(h.satisfied_by(t) == y for t, y in answers)]  # fmt: skip
        columns, _ = space.optimum()
        cheapest_label = bool(space.vector(indices(trace))[columns].any())
        dissent = 0
        for costs in space.member_costs:
            _, best = min(consistent, key=lambda item: float(costs[item[0]].sum()))
            dissent += best.satisfied_by(trace) != cheapest_label
        return cheapest_label if dissent < quorum else None

    check_settling(space, space.committee_settled, expect, truth, seed=3)


def test_the_members_are_those_of_the_brute_force_minimum():
    from tljax.learn.features import prefix_table

    table = prefix_table(len(ALPHABET), 2)
    paths = table.strings(ALPHABET, np.arange(table.num_prefixes))
    answers = [("ab", True), ("bb", False), ("aab", True)]
    space = VersionSpace(num_letters=2, depth=2, committee=6, seed=1)
    for trace, label in answers:
        space.add(indices(trace), label)
    for costs, member in zip(space.member_costs, space.members(), strict=True):
        best = min(
            (chosen for r in range(1, len(paths) + 1)
             for chosen in itertools.combinations(range(len(paths)), r)
             if all(MTA.from_paths([paths[i] for i in chosen], ALPHABET,
                                   max_paths=len(paths)).satisfied_by(t) == y
                    for t, y in answers)),
            key=lambda chosen: float(costs[list(chosen)].sum()),
        )  # fmt: skip
        assert sorted(member.tolist()) == sorted(best)


def test_the_committee_splits_where_a_member_prefers_another_path():
    """Safe "ab", "acb"; unsafe "b", "c", "d": the cheapest MTA is "a" (1 letter); a member
    that finds "a" dear picks "ab". So "ca" (safe for "a", not for "ab") is asked, "cab" is
    settled safe and "dc" unsafe."""
    from tljax.learn.features import prefix_table

    space = VersionSpace(num_letters=4, depth=2, committee=2)
    dear_a = space.lengths * np.where(np.arange(len(space.lengths)) == 0, 100.0, 1.0)
    space.member_costs = np.stack([dear_a, dear_a])
    for trace, label in [("ab", True), ("acb", True), ("b", False), ("c", False), ("d", False)]:
        space.add(indices(trace, "abcd"), label)
    strings = prefix_table(4, 2).strings
    assert strings("abcd", np.asarray(space.optimum()[0])) == ["a"]
    assert [strings("abcd", np.asarray(m)) for m in space.members()] == [["ab"], ["ab"]]
    assert space.committee_settled(indices("ca", "abcd")) is None
    assert space.committee_settled(indices("cab", "abcd")) is True
    assert space.committee_settled(indices("dc", "abcd")) is False
    assert VersionSpace(4, 2).committee_settled(indices("ab", "abcd")) is None  # no answers


def test_the_members_costs_are_fixed_by_the_seed_and_spread_by_the_noise():
    a, b = VersionSpace(8, 3, seed=3), VersionSpace(8, 3, seed=3)
    np.testing.assert_array_equal(a.member_costs, b.member_costs)
    assert not np.array_equal(a.member_costs, VersionSpace(8, 3, seed=4).member_costs)
    spread = np.log(VersionSpace(8, 3, noise=0.5).member_costs / a.lengths).std()
    assert abs(spread - 0.5) < 0.02
    with pytest.raises(ValueError, match="noise must be positive"):
        VersionSpace(8, 3, noise=0.0)
    with pytest.raises(ValueError, match="quorum must be >= 1"):
        VersionSpace(8, 3, committee=0)
    with pytest.raises(ValueError, match="quorum 5 exceeds the committee's 4 members"):
        VersionSpace(8, 3, committee=4, quorum=5)
    with pytest.raises(ValueError, match="'committee_quorum' \\(9\\) must be at most"):
        OnlineConfig(query="committee", committee_quorum=9)


def test_a_committee_labeller_settles_by_the_vote_audits_and_rebuilds_it_on_resume(tmp_path):
    from tljax.agents.online_labels import Labeller
    from tljax.agents.online_loop import HostState
    from tljax.feedback import Episode, LabelRecord, LabelsWriter, SimulatedOracle

    config = OnlineConfig(query="committee", audit=0.0, learner_max_depth=2, seed=7,
                          committee_size=4)  # fmt: skip
    truth = MTA.parse("a | cd", OCCAM_ALPHABET)
    records = [LabelRecord(e, t, y, "simulated") for e, (t, y) in enumerate(OCCAM_ANSWERS)]
    writer = LabelsWriter(tmp_path / "labels.jsonl")
    labeller = Labeller(config, SimulatedOracle(truth), records, len(records), OCCAM_ALPHABET,
                        writer)  # fmt: skip
    space = labeller.space
    assert space.member_costs.shape[0] == 4
    fresh = VersionSpace(4, 2, committee=4, seed=7)
    for trace, label in OCCAM_ANSWERS:
        fresh.add(indices(trace, OCCAM_ALPHABET), label)
    assert [m.tolist() for m in space.members()] == [m.tolist() for m in fresh.members()]
    host = HostState(episodes=len(records), answers=len(records))
    rng = np.random.default_rng(0)
    decisions = set()
    for episode in range(len(records), len(records) + 30):
        trace = "".join(rng.choice(list(OCCAM_ALPHABET), size=rng.integers(1, 5)))
        exact = space.settled(indices(trace, OCCAM_ALPHABET))
        vote = space.committee_settled(indices(trace, OCCAM_ALPHABET))
        asked, text = labeller.label(Episode(episode, trace), host, may_ask=True)
        expected = exact if exact is not None else vote
        assert asked == (expected is None), trace
        if not asked:
            assert text == str(int(expected))
        decisions.add((asked, exact is None))
    assert (True, True) in decisions and (False, True) in decisions  # the vote asked and settled
    writer.close()
    audited = Labeller(config.replace(audit=1.0), SimulatedOracle(truth), records, len(records),
                       OCCAM_ALPHABET, LabelsWriter(tmp_path / "audited.jsonl"))  # fmt: skip
    audit_host = HostState(episodes=len(records), answers=len(records))
    for episode, trace in enumerate(["ab", "ba", "bd", "cab", "db"], start=len(records)):
        if audited.space.settled(indices(trace, OCCAM_ALPHABET)) is None and (
            audited.space.committee_settled(indices(trace, OCCAM_ALPHABET)) is not None
        ):
            assert audited.label(Episode(episode, trace), audit_host, may_ask=True)[0]
            break
    else:
        pytest.fail("no trace the vote settles")
    assert audit_host.audited == 1


def test_under_committee_a_dissenting_phi_hat_alone_makes_an_episode_asked(tmp_path):
    """The learner trains on answers only, so an episode the vote would settle against the
    ``phi_hat`` the agent follows is asked; one where ``phi_hat`` agrees is settled."""
    from tljax.agents.online_labels import Labeller
    from tljax.agents.online_loop import HostState
    from tljax.feedback import Episode, LabelRecord, LabelsWriter, SimulatedOracle

    config = OnlineConfig(query="committee", audit=0.0, learner_max_depth=2, seed=7)
    truth = MTA.parse("a | cd", OCCAM_ALPHABET)
    records = [LabelRecord(e, t, y, "simulated") for e, (t, y) in enumerate(OCCAM_ANSWERS)]
    writer = LabelsWriter(tmp_path / "labels.jsonl")
    labeller = Labeller(config, SimulatedOracle(truth), records, len(records), OCCAM_ALPHABET,
                        writer)  # fmt: skip
    host = HostState(episodes=len(records), answers=len(records))
    space = labeller.space
    strings = ["".join(p) for n in (1, 2, 3) for p in itertools.product(OCCAM_ALPHABET, repeat=n)]
    trace = next(t for t in strings if space.settled(indices(t, OCCAM_ALPHABET)) is None
                 and space.committee_settled(indices(t, OCCAM_ALPHABET)) is not None)  # fmt: skip
    vote = space.committee_settled(indices(trace, OCCAM_ALPHABET))

    def phi_hat(label: bool) -> MTA:  # a one-path hypothesis giving ``trace`` this label
        return next(MTA.parse(p, OCCAM_ALPHABET) for p in strings
                    if MTA.parse(p, OCCAM_ALPHABET).satisfied_by(trace) == label)  # fmt: skip

    n = len(records)
    assert labeller.label(Episode(n, trace), host, True, phi_hat(vote)) == (False, str(int(vote)))
    assert labeller.label(Episode(n + 1, trace), host, True, None) == (False, str(int(vote)))
    assert labeller.label(Episode(n + 2, trace), host, True, phi_hat(not vote)) == (
        True, str(int(truth.satisfied_by(trace))))  # fmt: skip
    assert (host.settled, host.answers) == (2, n + 1)
    writer.close()


def test_learn_implied_trains_on_what_the_exact_tests_settle_and_replays_it_on_resume(tmp_path):
    """With ``learn_implied`` the learner's data holds the exactly settled labels too, in episode
    order, never the committee's; a labeller rebuilt from the file holds the same data."""
    from tljax.agents.online_labels import Labeller
    from tljax.agents.online_loop import HostState
    from tljax.feedback import Episode, LabelRecord, LabelsWriter, SimulatedOracle

    config = OnlineConfig(query="committee", audit=0.0, learner_max_depth=2, seed=7,
                          learn_implied=True)  # fmt: skip
    truth = MTA.parse("a | cd", OCCAM_ALPHABET)
    records = [LabelRecord(e, t, y, "simulated") for e, (t, y) in enumerate(OCCAM_ANSWERS)]
    path = tmp_path / "labels.jsonl"
    writer = LabelsWriter(path)
    for record in records:
        writer.append(record)
    labeller = Labeller(config, SimulatedOracle(truth), records, len(records), OCCAM_ALPHABET,
                        writer)  # fmt: skip
    host = HostState(episodes=len(records), answers=len(records))
    rng = np.random.default_rng(1)
    kinds = []
    for episode in range(len(records), len(records) + 40):
        trace = "".join(rng.choice(list(OCCAM_ALPHABET), size=rng.integers(1, 5)))
        exact = labeller.space.settled(indices(trace, OCCAM_ALPHABET))
        before = len(labeller.traces)
        asked, _ = labeller.label(Episode(episode, trace), host, may_ask=True)
        kind = "asked" if asked else "implied" if exact is not None else "voted"
        assert len(labeller.traces) == before + (kind != "voted"), (trace, kind)
        if kind == "implied":
            assert labeller.labels[-1] == exact == truth.satisfied_by(trace)
        kinds.append(kind)
    assert {"asked", "implied", "voted"} <= set(kinds)
    writer.close()
    done = len(records) + 40
    resumed = Labeller(config, SimulatedOracle(truth), read_labels(path, OCCAM_ALPHABET), done,
                       OCCAM_ALPHABET, LabelsWriter(tmp_path / "other.jsonl"))  # fmt: skip
    assert (resumed.traces, resumed.labels) == (labeller.traces, labeller.labels)
    plain = Labeller(config.replace(learn_implied=False), SimulatedOracle(truth),
                     read_labels(path, OCCAM_ALPHABET), done, OCCAM_ALPHABET,
                     LabelsWriter(tmp_path / "plain.jsonl"))  # fmt: skip
    assert len(plain.traces) == host.answers < len(labeller.traces)
    for bad in ({"query": "all"}, {"label_noise": 0.02}):
        with pytest.raises(ValueError, match="'learn_implied' needs a selective 'query'"):
            config.replace(**bad)


def test_the_audit_draws_are_fixed_by_seed_and_episode_and_have_the_share():
    from tljax.agents.online_labels import audit_draw

    draws = np.array([audit_draw(0, e) for e in range(4000)])
    assert np.array_equal(draws, [audit_draw(0, e) for e in range(4000)])
    assert abs((draws < 0.1).mean() - 0.1) < 0.02
    assert not np.array_equal(draws[:100], [audit_draw(1, e) for e in range(100)])


def test_the_optimum_is_the_cheapest_consistent_mta():
    from tljax.learn.features import prefix_table

    space = VersionSpace(num_letters=4, depth=2)
    assert space.optimum()[1] == np.inf  # before any safe answer
    for trace, label in OCCAM_ANSWERS:
        space.add(indices(trace, OCCAM_ALPHABET), label)
    columns, cost = space.optimum()
    assert cost == 1
    assert prefix_table(4, 2).strings(OCCAM_ALPHABET, np.asarray(columns)) == ["a"]
    space.add(indices("a", OCCAM_ALPHABET), False)  # now "a" alone is forbidden: "ab"
    columns, cost = space.optimum()
    assert cost == 2
    assert prefix_table(4, 2).strings(OCCAM_ALPHABET, np.asarray(columns)) == ["ab"]


def test_a_run_saved_before_audits_resumes_as_one_without_them():
    from tljax.agents.online_loop import online_config_diff

    before = {k: v for k, v in OnlineConfig(query="occam").to_dict().items() if k != "audit"}
    assert online_config_diff(OnlineConfig(query="occam"), before) == ["audit"]
    assert online_config_diff(OnlineConfig(query="occam", audit=0.0), before) == []
    uncertain = {**before, "query": "uncertain"}
    assert online_config_diff(OnlineConfig(query="uncertain"), uncertain) == []  # no effect
    assert online_config_diff(OnlineConfig(query="uncertain", seed=1), uncertain) == ["seed"]


def test_the_committee_fields_count_on_resume_only_under_query_committee():
    from tljax.agents.online_loop import online_config_diff

    committee = OnlineConfig(query="committee").to_dict()
    no_schedule = {k: v for k, v in committee.items() if k != "audit_schedule"}
    assert online_config_diff(OnlineConfig(query="committee"), no_schedule) == []  # fixed then
    assert online_config_diff(OnlineConfig(query="committee", audit_schedule="harmonic"),
                              no_schedule) == ["audit_schedule"]  # fmt: skip
    plain = OnlineConfig().to_dict()
    assert online_config_diff(OnlineConfig(audit_schedule="harmonic"), plain) == []  # all: none
    assert online_config_diff(OnlineConfig(query="committee", committee_size=4), committee) == [
        "committee_size"
    ]
    assert online_config_diff(OnlineConfig(query="committee", audit=0.0), committee) == ["audit"]
    older = {k: v for k, v in OnlineConfig().to_dict().items() if not k.startswith("committee")}
    assert online_config_diff(OnlineConfig(), older) == []  # saved before the fields existed


@pytest.fixture
def query_replay(monkeypatch):
    """``experiments/diagnostics/query_replay.py``, imported as its own directory's module."""
    diagnostics = os.path.join(os.path.dirname(__file__), os.pardir, "experiments", "diagnostics")
    monkeypatch.syspath_prepend(diagnostics)
    import query_replay

    return query_replay


def random_traces(count: int, alphabet: str, seed: int) -> list[str]:
    rng = np.random.default_rng(seed)
    return ["".join(rng.choice(list(alphabet), rng.integers(4, 12))) for _ in range(count)]


def test_the_replay_of_all_asks_every_trace_and_counts_answers_at_chunk_ends(query_replay):
    truth = MTA.parse("ab | cd", "abcdefgh")
    row = query_replay.replay(random_traces(48, "abcdefgh", 0), truth, "all", None, 3, 16)
    assert row["asked"] == 48 and row["wrong_settles"] == 0 and row["equivalent"]
    assert row["answers_to_equivalent"] in (16, 32, 48)


def test_the_pool_replay_asks_the_most_dissented_trace_and_stops_below_the_quorum(
    query_replay, monkeypatch
):
    truth = MTA.parse("ab | cd", "abcdefgh")
    traces = random_traces(48, "abcdefgh", 1)
    asks = []  # (dissent of the asked trace, the most dissent among the chunk's open traces)
    original = query_replay.Replay.ask

    def ask(self, trace):
        if self.rule == "pool":
            open_traces = [t for t in self.chunk_traces if t not in self.asked_traces
                           and self.space.settled(self.letters(t)) is None]  # fmt: skip
            asks.append((self.dissent(trace), max(self.dissent(t) for t in open_traces)))
            self.asked_traces.append(trace)
        original(self, trace)

    def chunk(self, chunk_traces):
        self.chunk_traces, self.asked_traces = chunk_traces, []
        self.pool(chunk_traces)
        for t in chunk_traces:  # what is left unasked is settled, or fewer than quorum dissent
            if t not in self.asked_traces and self.space.settled(self.letters(t)) is None:
                assert self.dissent(t) < self.quorum

    monkeypatch.setattr(query_replay.Replay, "ask", ask)
    monkeypatch.setattr(query_replay.Replay, "chunk", chunk)
    row = query_replay.replay(traces, truth, "pool", 2, 3, 16)
    assert asks and len(asks) == row["asked"] < len(traces)
    assert all(dissent == most >= 2 for dissent, most in asks)  # 2: the quorum


def test_the_diagnostics_refuse_a_tag_with_no_runs(query_replay, tmp_path):
    import online_runs  # beside query_replay

    run = tmp_path / "real" / "Letter-7x7" / "proposed" / "ab" / "seed0"
    run.mkdir(parents=True)
    args = argparse.Namespace(tags=["real", "typo"], work=str(tmp_path), env="Letter-7x7")
    with pytest.raises(ValueError, match="no runs of tag 'typo'"):
        next(online_runs.run_dirs(args))
    assert list(online_runs.run_dirs(argparse.Namespace(**{**vars(args), "tags": ["real"]}))) == [
        ("real", str(run))
    ]
