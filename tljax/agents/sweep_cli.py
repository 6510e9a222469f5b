"""Subcommand ``sweep`` of ``python -m tljax``: many pre-training runs in one compiled program.

``python -m tljax sweep --spec sweep.json --out runs/sweep`` trains every member of the spec
(:mod:`tljax.agents.sweep_spec`) together (:mod:`tljax.agents.sweep`), split over all devices
JAX sees (``--devices N`` for fewer), and writes what :mod:`tljax.agents.sweep_runner` lists.
On several hosts, the same command on each with ``--coordinator HOST:PORT --num-processes P
--process-id I`` joins them with ``jax.distributed.initialize``.
"""

from __future__ import annotations

import argparse
import json
import sys


def register(subparsers) -> None:
    """Adds ``sweep`` to an argparse subparsers."""
    s = subparsers.add_parser("sweep", help="train a hyperparameter sweep's members in one jit")
    s.add_argument("--spec", required=True, metavar="FILE",
                   help='JSON: {"env", "preset", "base": {...}, "grid": {field: [values]}, '
                        '"zip": {field: [values]}}')
    s.add_argument("--out", default="runs/sweep", help="output dir (default runs/sweep)")
    s.add_argument("--resume", action="store_true", help="continue from the newest checkpoint")
    s.add_argument("--total-iterations", type=int, default=None)
    s.add_argument("--minutes", type=float, default=None, help="training wall-clock budget")
    s.add_argument("--devices", type=int, default=None,
                   help="split the members over this many devices (default: all JAX sees)")
    s.add_argument("--cpu-devices", type=int, default=None, metavar="N",
                   help="on a CPU backend, present its cores as N devices (jax_num_cpu_devices), "
                        "so that --devices can split the members over them")
    s.add_argument("--final-episodes", type=int, default=500)
    s.add_argument("--no-progress", action="store_true", help="hide the tqdm bar")
    job = s.add_argument_group(
        "several processes (jax.distributed; default: JAX_COORDINATOR_ADDRESS, "
        "JAX_NUM_PROCESSES, JAX_PROCESS_ID)"
    )
    job.add_argument("--coordinator", metavar="HOST:PORT", default=None,
                     help="process 0's address; the same on every process")
    job.add_argument("--num-processes", type=int, default=None)
    job.add_argument("--process-id", type=int, default=None)
    s.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Runs ``sweep``; prints the results JSON (one line) after the summary table."""
    from tljax.agents import distributed
    from tljax.agents.sweep_runner import run_sweep
    from tljax.agents.sweep_spec import read_spec

    if args.cpu_devices is not None:
        if args.cpu_devices < 1:
            print(f"sweep: --cpu-devices must be >= 1, got {args.cpu_devices}", file=sys.stderr)
            return 2
        import jax

        jax.config.update("jax_num_cpu_devices", args.cpu_devices)  # before any device is used
    overrides = {}
    if args.total_iterations is not None:
        overrides["total_iterations"] = args.total_iterations
    if args.minutes is not None:
        overrides["minutes"] = args.minutes
    try:
        spec = read_spec(args.spec, overrides)  # before joining a job: a bad spec fails alone
        distributed.initialize(args.coordinator, args.num_processes, args.process_id)
        results = run_sweep(
            spec, args.out, resume=args.resume, devices=args.devices,
            progress=not args.no_progress, final_episodes=args.final_episodes,
        )  # fmt: skip
    except (ValueError, OSError) as error:
        print(f"sweep: {error}", file=sys.stderr)
        return 2
    print(json.dumps(results))
    return 0
