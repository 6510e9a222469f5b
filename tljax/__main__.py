"""Command line: ``python -m tljax COMMAND ...`` (learn, pretrain, evaluate-shield, ..., online).

The commands: learn, pretrain, evaluate-shield, export-state, final-eval, average-shields, sweep,
online.

Each subcommand lives with the part of tljax it drives; this module only dispatches, after
turning on the persistent compilation cache (:mod:`tljax.compile_cache`).
"""

from __future__ import annotations

import argparse
import importlib
import sys

from tljax import compile_cache

# (module, what it provides). A module exposes ``register(subparsers)``, which adds its
# subcommands with ``set_defaults(func=run)``, where ``run(args) -> int``.
SUBCOMMAND_MODULES = (
    ("tljax.learn.cli", "learn"),
    ("tljax.agents.cli", "pretrain, evaluate-shield, export-state, final-eval, average-shields"),
    ("tljax.agents.sweep_cli", "sweep"),
    ("tljax.agents.online_cli", "online"),
)


def build_parser() -> argparse.ArgumentParser:
    """The argument parser with every subcommand whose module is present."""
    parser = argparse.ArgumentParser(prog="python -m tljax", description=__doc__.splitlines()[0])
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND")
    for module_name, provides in SUBCOMMAND_MODULES:
        try:
            module = importlib.import_module(module_name)
        except ModuleNotFoundError as error:
            if error.name is None or not module_name.startswith(error.name):
                raise
            for command in provides.split(", "):
                stub = subparsers.add_parser(command, help=f"({module_name} is not built yet)")
                stub.set_defaults(func=_not_built(command, module_name))
            continue
        module.register(subparsers)
    return parser


def _not_built(command: str, module_name: str):
    def run(args: argparse.Namespace) -> int:
        print(f"tljax {command}: not built yet ({module_name} does not exist).", file=sys.stderr)
        return 2

    return run


POSITIONALS = ("run_dir", "run_dirs")  # the subcommands' positional arguments


def _empty_argument(args: argparse.Namespace) -> str | None:
    """The first argument given as a blank string (``--out ""``), named as on the command
    line, or None. No argument of any command means anything when blank, and a blank path
    would write into the working directory or fall back silently to a default."""
    for name, value in vars(args).items():
        values = value if isinstance(value, list) else [value]
        if any(isinstance(v, str) and not v.strip() for v in values):
            return name if name in POSITIONALS else "--" + name.replace("_", "-")
    return None


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 2
    empty = _empty_argument(args)
    if empty is not None:
        print(f"tljax {args.command}: {empty} is empty", file=sys.stderr)
        return 2
    try:
        compile_cache.enable()  # compiled programs kept across runs (tljax/compile_cache.py)
    except ValueError as error:
        print(f"tljax: {error}", file=sys.stderr)
        return 2
    return int(args.func(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
