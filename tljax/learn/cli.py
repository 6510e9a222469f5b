"""``python -m tljax learn``: fit an MTA to labelled traces from a JSON-lines file.

Each input line is ``{"trace": "agfbde", "label": true}``. The output is one JSON object with the
canonical text (``"adc | ade | bdc | bde"``), the paths, the LTL-style form and fit details.
"""

from __future__ import annotations

import argparse
import json
import sys

from tljax.learn.fit import DEFAULT_MAX_TRACE_LEN, METHODS, fit_mta


def register(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Adds the ``learn`` subcommand to a ``tljax`` argument parser; returns its parser."""
    parser = subparsers.add_parser(
        "learn", help="learn a constraint's MTA from labelled traces (TLNN or exact ILP)",
        description=__doc__.splitlines()[0],
    )
    parser.add_argument("--traces", required=True, help="JSON-lines file ('-' = stdin)")
    parser.add_argument("--alphabet", required=True, help="the letters, e.g. abcdef")
    parser.add_argument("--out", default="-", help="output JSON file ('-' = stdout)")
    parser.add_argument("--method", choices=METHODS, default="tlnn")
    parser.add_argument("--max-depth", type=int, default=5, help="longest path (TLNN layers)")
    parser.add_argument("--noise", type=float, default=0.0, help="expected wrong-label rate")
    parser.add_argument("--key", type=int, default=0, help="seed (TLNN)")
    parser.add_argument(
        "--error-cost", type=float, default=None,
        help="with --noise > 0: path letters per wrong label, for both methods (default: "
        "derived from --noise, tljax.learn.fit.mdl_error_cost)",
    )
    parser.add_argument("--max-trace-len", type=int, default=DEFAULT_MAX_TRACE_LEN)
    parser.set_defaults(func=run)
    return parser


def read_labelled(lines: list[str]) -> tuple[list[str], list[bool]]:
    """Parses JSON lines ``{"trace": str, "label": bool}``; blank lines are skipped.

    Raises:
        ValueError: bad JSON, a missing or mistyped field, naming the 1-based line number.
    """
    traces, labels = [], []
    for number, line in enumerate(lines, start=1):
        if not line.strip():
            continue
        try:
            record = json.loads(line)
        except json.JSONDecodeError as error:
            raise ValueError(f"line {number}: not JSON ({error.msg})") from None
        if not isinstance(record, dict) or "trace" not in record or "label" not in record:
            raise ValueError(f'line {number}: expected {{"trace": ..., "label": ...}}')
        if not isinstance(record["trace"], str):
            raise ValueError(f"line {number}: trace must be a string, got {record['trace']!r}")
        if not isinstance(record["label"], bool):
            raise ValueError(f"line {number}: label must be true or false, got {record['label']!r}")
        traces.append(record["trace"])
        labels.append(record["label"])
    return traces, labels


def run(args: argparse.Namespace) -> int:
    """Runs ``learn``; returns the exit code (0 ok, 2 bad input)."""
    try:
        if args.traces == "-":
            lines = sys.stdin.read().splitlines()
        else:
            with open(args.traces) as handle:
                lines = handle.read().splitlines()
        traces, labels = read_labelled(lines)
        result = fit_mta(
            traces, labels, args.alphabet, max_depth=args.max_depth, method=args.method,
            noise=args.noise, key=args.key, max_trace_len=args.max_trace_len,
            error_cost=args.error_cost,
        )
    except (ValueError, OSError) as error:
        print(f"tljax learn: error: {error}", file=sys.stderr)
        return 2
    output = {
        "mta": str(result.mta),
        "paths": list(result.mta.paths),
        "ltl": result.mta.to_ltl(),
        "alphabet": args.alphabet,
        "method": result.method,
        "depth": result.depth,
        "train_accuracy": result.train_accuracy,
        "num_traces": len(traces),
        "fit_s": result.fit_s,
        "compile_s": result.compile_s,
    }
    text = json.dumps(output, indent=1)
    if args.out == "-":
        print(text)
    else:
        with open(args.out, "w") as handle:
            handle.write(text + "\n")
    return 0


def main(argv: list[str] | None = None) -> int:
    """Stand-alone entry: ``main(["learn", "--traces", ...])``."""
    parser = argparse.ArgumentParser(prog="tljax")
    register(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    raise SystemExit(main())
