"""Crash-proof pre-training: SIGKILL ``python -m tljax pretrain`` at random moments, resume each
time, and check that the final parameters equal an uninterrupted run's, bit for bit.

    python experiments/crash_resume.py --kills 5 --work runs/crash-resume

A tiny config (a 4x4 toy grid, 400 iterations in chunks of 25) runs once uninterrupted, then
again as a chain of subprocesses: each is killed with SIGKILL at a random moment (half of the
kills land while a checkpoint is being written, when orbax's temporary folder exists; the
others at a random time in a chunk) and the next one starts with ``--resume``, until one
finishes. Prints one JSON line: kills made, kills during a save, damaged checkpoints the resume
set aside, and whether the final parameters equal the uninterrupted run's.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import shutil
import signal
import subprocess
import sys
import time

import numpy as np

TINY = {
    "env": "Toy-4x4-3", "num_envs": 8, "max_episode_steps": 6, "layout_pool_size": 0,
    "max_paths": 2, "max_depth": 3, "max_num_paths": 1, "top_level": 2,
    "buffer_capacity": 2048, "batch_size": 32, "learning_starts": 64, "learning_rate": 2e-3,
    "epsilon_decay_iterations": 300, "her_episodes_per_iteration": 2, "features": 16,
    "obs_features": 32, "hidden": 32, "eval_every": 50, "eval_episodes": 64,
    "lower_level_fraction": 0.0, "total_iterations": 400, "chunk_iterations": 25,
    "checkpoint_every": 1, "minutes": None,  # a save after every chunk: the kills aim at saves
}  # fmt: skip


def _command(config: str, out: str, resume: bool) -> list[str]:
    command = [sys.executable, "-m", "tljax", "pretrain", "--config", config, "--out", out,
               "--no-progress", "--final-episodes", "8"]  # fmt: skip
    return [*command, "--resume"] if resume else command


def _steps(ckpt: str) -> tuple[set[int], bool]:
    """The finished steps in ``ckpt`` and whether a save is under way (a temporary folder)."""
    try:
        names = os.listdir(ckpt)
    except FileNotFoundError:
        return set(), False
    saving = any("tmp" in name for name in names)
    return {int(name) for name in names if name.isdigit()}, saving


def _killed_run(config: str, out: str, resume: bool, rng: random.Random, timeout_s: float
                ) -> tuple[bool, bool]:
    """Starts a run and SIGKILLs it at a random moment after its next checkpoint begins.

    Returns:
        ``(killed, during_save)``; ``killed`` is False when the run finished first.
    """
    ckpt = os.path.join(out, "checkpoints")
    before, _ = _steps(ckpt)
    during_save = rng.random() < 0.5
    process = subprocess.Popen(_command(config, out, resume), stdout=subprocess.DEVNULL,
                               stderr=subprocess.PIPE, text=True)  # fmt: skip
    deadline = time.monotonic() + timeout_s
    delay = None
    while process.poll() is None and time.monotonic() < deadline:
        steps, saving = _steps(ckpt)
        if during_save and saving and steps - before:
            break  # a second save or later: kill it while it writes
        if not during_save and steps - before and delay is None:
            delay = time.monotonic() + rng.uniform(0.0, 1.5)  # somewhere in the next chunk
        if delay is not None and time.monotonic() >= delay:
            break
        time.sleep(0.002)
    if process.poll() is not None:
        return False, False
    process.send_signal(signal.SIGKILL)
    process.wait()
    return True, during_save


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--kills", type=int, default=5)
    parser.add_argument("--seed", type=int, default=0, help="seeds the kill moments")
    parser.add_argument("--work", default="runs/crash-resume")
    parser.add_argument("--timeout-s", type=float, default=600.0)
    args = parser.parse_args(argv)

    import jax

    from tljax.agents import checkpoint

    shutil.rmtree(args.work, ignore_errors=True)
    os.makedirs(args.work)
    config = os.path.join(args.work, "tiny.json")
    with open(config, "w") as f:
        json.dump(TINY, f)
    reference = os.path.join(args.work, "uninterrupted")
    subprocess.run(_command(config, reference, False), check=True, stdout=subprocess.DEVNULL)
    crashed = os.path.join(args.work, "crashed")
    rng = random.Random(args.seed)
    kills = saves_hit = 0
    resume = False
    while kills < args.kills:
        killed, during_save = _killed_run(config, crashed, resume, rng, args.timeout_s)
        if not killed:
            break  # it finished before the kill: nothing left to interrupt
        kills += 1
        saves_hit += int(during_save)
        resume = True
    finish = subprocess.run(_command(config, crashed, resume), capture_output=True, text=True)
    if finish.returncode != 0:
        print(finish.stderr, file=sys.stderr)
        return 1
    ckpt = os.path.join(crashed, "checkpoints")
    damaged = sorted(n for n in os.listdir(ckpt) if n.startswith(checkpoint.DAMAGED_PREFIX))
    a, meta_a = checkpoint.restore_params(os.path.join(reference, "checkpoints"))
    b, meta_b = checkpoint.restore_params(ckpt)
    leaves_a, leaves_b = ([np.asarray(x) for x in jax.tree.leaves(t)] for t in (a, b))
    equal = meta_a["iteration"] == meta_b["iteration"] and all(
        x.dtype == y.dtype and np.array_equal(x, y) for x, y in zip(leaves_a, leaves_b, strict=True)
    )
    print(json.dumps({
        "kills": kills, "kills_during_save": saves_hit, "damaged_set_aside": len(damaged),
        "iterations": meta_b["iteration"], "final_params_equal": bool(equal),
    }))  # fmt: skip
    return 0 if equal else 1


if __name__ == "__main__":
    raise SystemExit(main())
