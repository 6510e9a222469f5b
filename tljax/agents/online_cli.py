"""Subcommand ``online`` of ``python -m tljax``: the joint loop of constraint and policy learning.

``python -m tljax online --env Letter-7x7 --shield pretrained/letter-shield --constraint "ab | cd"
--method proposed --episodes 3000 --seed 0 --out runs/online`` runs it with the simulated oracle;
its last stdout line is one JSON object with the run's figures (:func:`run_online`).
"""

from __future__ import annotations

import argparse
import json
import os
import sys

from tljax.agents.online_config import (
    AUDIT_SCHEDULES,
    BIASED_MODES,
    LEARNERS,
    METHODS,
    QUERY_MODES,
    OnlineConfig,
)

# Flags that only some query modes read: their config field, and those modes.
MODE_FIELDS = {
    "audit": BIASED_MODES, "audit_schedule": BIASED_MODES, "committee_size": ("committee",),
    "committee_noise": ("committee",), "committee_quorum": ("committee",),
}  # fmt: skip


def _count(minimum: int):
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
        if value < minimum:
            raise argparse.ArgumentTypeError(f"must be >= {minimum}, got {value}")
        return value

    return parse


def _share(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not 0.0 <= value <= 1.0:
        raise argparse.ArgumentTypeError(f"must be in [0, 1], got {value}")
    return value


def _port(text: str) -> int:
    value = _count(0)(text)
    if value > 65535:
        raise argparse.ArgumentTypeError(f"must be <= 65535, got {value}")
    return value


def register(subparsers) -> None:
    """Adds ``online`` to an argparse subparsers."""
    p = subparsers.add_parser(
        "online", help="learn a hidden constraint from feedback while acting (paper Figure 1)"
    )
    p.add_argument("--env", default="Letter-7x7", help="the online world (the shield's env)")
    p.add_argument("--shield", default=None, metavar="DIR",
                   help="pre-trained shield (default pretrained/<letter|maze>-shield)")
    p.add_argument("--constraint", default=None,
                   help='the true constraint, known only to the oracle, e.g. "ab | cd" '
                        "(default: ab | cd on Letter, ab | cd on the Maze)")
    p.add_argument("--method", choices=METHODS, default="proposed")
    p.add_argument("--episodes", type=_count(1), default=3000)
    p.add_argument("--seed", type=_count(0), default=0)
    p.add_argument("--out", default=None, help="output dir (default runs/online-<method>)")
    p.add_argument("--oracle", default="simulated",
                   help="simulated (default), terminal (a person at the terminal), web (a person "
                        "at a local labelling page) or file:labels.jsonl")
    p.add_argument("--port", type=_port, default=8765,
                   help="the labelling page's port on 127.0.0.1 (--oracle web; 0: any free one)")
    p.add_argument("--label-noise", type=float, default=0.0,
                   help="the simulated oracle's flip rate (declared to the learner too)")
    p.add_argument("--refit-every", type=_count(1), default=None,
                   help="episodes answered (or settled, by a selective --query) per refit "
                        "(default 50 with --query all, 10 with a selective --query)")
    p.add_argument("--max-labels-per-refit", type=_count(1), default=None,
                   help="questions asked per refit window (default: every episode)")
    p.add_argument("--query", choices=QUERY_MODES, default="all",
                   help="all: ask about every episode; uncertain: only about episodes whose "
                        "label the answers so far do not settle; occam and committee "
                        "(experimental, see docs/online.md): also not about those the cheapest "
                        "consistent MTA labels by a wide margin (occam) or a committee of cheap "
                        "consistent MTAs agrees on (committee), auditing a share of them")
    p.add_argument("--audit", type=_share, default=None,
                   help="--query occam / committee: the share of the episodes it settles asked "
                        "anyway; a contradicting answer turns it off for --refit-every open "
                        "episodes (default 0.1; 0: never audit)")
    p.add_argument("--audit-schedule", choices=AUDIT_SCHEDULES, default=None,
                   help="--query occam / committee: fixed: audit that share throughout; "
                        "harmonic: audit --audit / (1 + k) after k audits in a row that agreed "
                        "(default fixed)")
    p.add_argument("--committee-size", type=_count(1), default=None,
                   help="--query committee: members besides the cheapest MTA (default 8)")
    p.add_argument("--committee-noise", type=float, default=None,
                   help="--query committee: spread of the members' log path costs (default 1)")
    p.add_argument("--committee-quorum", type=_count(1), default=None,
                   help="--query committee: dissenting members that make an episode asked "
                        "(default 2)")
    p.add_argument("--learn-implied", action="store_true",
                   help="a selective --query, clean labels: train the learner on the labels "
                        "the exact tests imply as well as on the answers")
    p.add_argument("--label-budget", type=_count(1), default=None,
                   help="most answers in the whole run (default: no limit)")
    p.add_argument("--learner", choices=LEARNERS, default="tlnn")
    p.add_argument("--learner-max-depth", type=_count(1), default=3)
    p.add_argument("--num-envs", type=_count(1), default=16)
    p.add_argument("--layouts", type=_count(0), default=1,
                   help="layouts in the online family, drawn from the seed (0: fresh ones)")
    p.add_argument("--max-episode-steps", type=_count(1), default=None,
                   help="episode time limit (default: the shield's training horizon)")
    p.add_argument("--chunk-iterations", type=_count(1), default=64)
    p.add_argument("--resume", action="store_true", help="continue from the newest checkpoint")
    p.add_argument("--no-progress", action="store_true", help="hide the tqdm bar")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Runs ``online``; the last stdout line is the results JSON."""
    from tljax.agents import checkpoint
    from tljax.agents.online_loop import run_online

    shield = args.shield or os.path.join(
        "pretrained", "maze-shield" if args.env.startswith("Maze") else "letter-shield"
    )
    constraint = "ab | cd" if args.constraint is None else args.constraint
    out = args.out or os.path.join("runs", f"online-{args.method}")
    overrides = {name: getattr(args, name) for name in MODE_FIELDS
                 if getattr(args, name) is not None}  # fmt: skip
    misplaced = [name for name in overrides if args.query not in MODE_FIELDS[name]]
    if misplaced:
        modes = MODE_FIELDS[misplaced[0]]
        flags = ", ".join("--" + name.replace("_", "-") for name in misplaced
                          if MODE_FIELDS[name] == modes)  # fmt: skip
        print(f"online: {flags} applies to --query {' or '.join(modes)} only, not {args.query}",
              file=sys.stderr)  # fmt: skip
        return 2
    try:
        shield_config = checkpoint.read_meta(checkpoint.checkpoints_in(shield))["config"]
        horizon = args.max_episode_steps or int(shield_config["max_episode_steps"])
        gamma = float(shield_config.get("gamma", 0.95))  # Q_R on the shield's scale
        config = OnlineConfig(
            env=args.env, method=args.method, seed=args.seed, num_envs=args.num_envs,
            layouts=args.layouts, max_episode_steps=horizon, gamma=gamma, episodes=args.episodes,
            refit_every=args.refit_every, learner=args.learner,
            learner_max_depth=args.learner_max_depth, label_noise=args.label_noise,
            max_labels_per_refit=args.max_labels_per_refit, query=args.query,
            label_budget=args.label_budget, learn_implied=args.learn_implied,
            chunk_iterations=args.chunk_iterations, **overrides,
        )  # fmt: skip
        results = run_online(
            config, shield, constraint, out, oracle=args.oracle, resume=args.resume,
            progress=not args.no_progress, port=args.port,
        )  # fmt: skip
    except ValueError as error:
        print(f"online: {error}", file=sys.stderr)
        return 2
    except (EOFError, KeyboardInterrupt):
        print(f"online: stopped; every answer is in {out}/labels.jsonl, continue with --resume",
              file=sys.stderr)
        return 130
    print(json.dumps(results))
    return 0
