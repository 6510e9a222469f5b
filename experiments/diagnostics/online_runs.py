"""What the online-phase diagnostics share: their common flags, the run dirs that
``experiments/online.py`` makes (``WORK/TAG/ENV/proposed/<constraint>/seed<N>``), and the
cheapest MTA consistent with a version space's answers."""

from __future__ import annotations

import argparse
import glob
import os
from collections.abc import Iterator

import numpy as np

from tljax.feedback import VersionSpace
from tljax.learn.features import prefix_table
from tljax.logic import MTA


def parser(doc: str) -> argparse.ArgumentParser:
    """A parser described by ``doc``'s first line, with ``--tags``, ``--env``, ``--work`` and
    ``--alphabet``."""
    p = argparse.ArgumentParser(description=doc.splitlines()[0])
    p.add_argument("--tags", nargs="+", required=True)
    p.add_argument("--env", default="Letter-7x7")
    p.add_argument("--work", default="runs/online-experiment")
    p.add_argument("--alphabet", default="abcdefgh", help="the env's letters (Letter-7x7's)")
    return p


def run_dirs(args: argparse.Namespace) -> Iterator[tuple[str, str]]:
    """``(tag, run dir)`` of every ``proposed`` run of ``args.tags``, in order.

    Raises:
        ValueError: a tag with no run (a typo, or another ``--work`` or ``--env``), before any
            run is yielded.
    """
    runs = {}
    for tag in args.tags:
        pattern = os.path.join(args.work, tag, args.env, "proposed", "*", "seed*")
        runs[tag] = sorted(glob.glob(pattern))
        if not runs[tag]:
            raise ValueError(f"no runs of tag {tag!r}: nothing matches {pattern}")
    for tag in args.tags:
        for run in runs[tag]:
            yield tag, run


def cheapest(space: VersionSpace, alphabet: str, depth: int) -> MTA | None:
    """The cheapest MTA consistent with ``space``'s answers (None: no path, or none consistent)."""
    columns, cost = space.optimum()
    if not (np.isfinite(cost) and len(columns)):
        return None
    paths = prefix_table(len(alphabet), depth).strings(alphabet, np.asarray(columns))
    return MTA.from_paths(paths, alphabet, max_paths=len(paths))
