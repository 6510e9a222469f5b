"""TLNN fit time against the number of traces (256..8192) and the depth (3..5), ILP alongside.

Data as in the paper's section 5.1 (6 letters, traces of uniform length 1..10, a random target
with 2..16 paths of length 2..5; in the depth sweep the TLNN runs every depth up to max_depth). Each
configuration is compiled first (compile time printed apart), then fitted ``--repeats`` times;
medians are printed. The exact ILP learner is timed on
the same data in the same run and the ratio ``ilp / tlnn`` is printed. One JSON dict per line.
Figures on a shared CPU are noisy; compare ratios, not absolute times, across runs.

    python benchmarks/tlnn.py [--repeats 3] [--quick] [--sweep all|traces|depth]
"""

from __future__ import annotations

import argparse
import json
import statistics

import jax

from tljax.learn import TLNNConfig, fit_mta
from tljax.logic import (
    MTA,
    array_to_strings,
    decode,
    encode,
    label_traces,
    random_traces,
    sample_task,
)

ALPHABET = "abcdef"
# The depth sweep makes deepening run through every depth 1..max_depth (tolerance -1: no depth
# is ever good enough), so it times the whole ladder, the worst case of a fit. (Random labels
# would do the same for the TLNN, but send the ILP's soft form to its 60 s time limit.)
FULL_LADDER = TLNNConfig(tolerance=-1.0)


def make_data(
    seed: int, num_traces: int, target: str | None = None
) -> tuple[list[str], list[bool], str]:
    """Section 5.1 traces labelled by a random target, or by ``target`` when given."""
    key_task, key_traces = jax.random.split(jax.random.key(seed))
    if target is None:
        task = sample_task(key_task, num_letters=6, max_paths=16, max_depth=5, min_length=2,
                           max_length=5, min_paths=2)
    else:
        task = encode(MTA.parse(target, ALPHABET))
    traces = random_traces(key_traces, num_traces, num_letters=6, max_len=10)
    labels = [bool(x) for x in label_traces(task, traces)]
    return array_to_strings(traces, ALPHABET), labels, str(decode(task, ALPHABET))


def time_fits(
    traces, labels, *, method: str, max_depth: int, repeats: int, config: TLNNConfig | None
) -> dict:
    def fit():
        return fit_mta(traces, labels, ALPHABET, method=method, max_depth=max_depth,
                       config=config)

    first = fit()
    runs = [fit() for _ in range(repeats)]
    return {
        "compile_s": first.compile_s,
        "median_fit_s": statistics.median(r.fit_s for r in runs),
        "depth": runs[0].depth,
        "train_accuracy": runs[0].train_accuracy,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--quick", action="store_true", help="256 and 1024 traces only")
    parser.add_argument("--sweep", choices=("all", "traces", "depth"), default="all")
    args = parser.parse_args()
    sizes = (256, 1024) if args.quick else (256, 512, 1024, 2048, 4096, 8192)
    sweeps = [("traces", n, 5, None) for n in sizes] + [
        ("depth", 1024, d, FULL_LADDER) for d in (3, 4, 5)
    ]
    if args.sweep != "all":
        sweeps = [sweep for sweep in sweeps if sweep[0] == args.sweep]
    for sweep, num_traces, max_depth, config in sweeps:
        traces, labels, target = make_data(args.seed, num_traces)
        tlnn = time_fits(traces, labels, method="tlnn", max_depth=max_depth,
                         repeats=args.repeats, config=config)
        ilp = time_fits(traces, labels, method="ilp", max_depth=max_depth,
                        repeats=args.repeats, config=None)
        print(json.dumps({
            "bench": "tlnn_fit", "sweep": sweep, "num_traces": num_traces,
            "max_depth": max_depth, "target": target, "repeats": args.repeats,
            "tlnn_median_fit_s": round(tlnn["median_fit_s"], 4),
            "tlnn_compile_s": round(tlnn["compile_s"], 3),
            "tlnn_stop_depth": tlnn["depth"], "tlnn_train_accuracy": tlnn["train_accuracy"],
            "ilp_median_fit_s": round(ilp["median_fit_s"], 4),
            "ilp_train_accuracy": ilp["train_accuracy"],
            "ilp_over_tlnn": round(ilp["median_fit_s"] / tlnn["median_fit_s"], 3),
        }), flush=True)


if __name__ == "__main__":
    main()
