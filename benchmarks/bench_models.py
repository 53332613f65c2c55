"""fp32 against int8 latency of the pose net and the place encoders in ONNX Runtime, side by side.

The same measurement as ``dslam bench models`` (:func:`dslam.quant.bench.benchmark_models`): for
each model, the fp32 and the int8 session run the same 608x160 input alternately, batch 1; each
figure is the median of ``--runs`` runs after ``--warmup``, at each ``--threads`` count, with the
ratio fp32 / int8 and the fastest run. Shipped ONNX files (``src/dslam/weights/``) are used when
present, randomly initialised models otherwise (latency does not depend on the weights). The
1-minute load average before and after is printed: other processes on a shared machine inflate
the figures, and two-thread figures swing most.

Targets (issue 5): int8 >= 2x faster than fp32 for the place encoder on one core; the pose net
<= 4 ms per frame in int8 on one core.

    .venv/bin/python benchmarks/bench_models.py                       # table, 1 and 2 threads
    .venv/bin/python benchmarks/bench_models.py --json --threads 1    # one JSON object
"""
from __future__ import annotations

import argparse
import json

from dslam.quant.bench import BENCH_MODELS, benchmark_models, format_table

#: Issue 5's speed targets, checked against the one-thread rows.
PLACE_MIN_RATIO = 2.0
POSE_MAX_INT8_MS = 4.0


def check_targets(report: dict) -> list[str]:
    """One line per target met or missed, from the one-thread rows."""
    lines = []
    for row in report["models"]:
        if row["threads"] != 1:
            continue
        if row["model"] == "posenet":
            verdict = "met" if row["int8_ms"] <= POSE_MAX_INT8_MS else "missed"
            lines.append(f"target pose net int8 <= {POSE_MAX_INT8_MS} ms on one core: {row['int8_ms']:.2f} ms, {verdict}")
        else:
            verdict = "met" if row["ratio"] >= PLACE_MIN_RATIO else "missed"
            lines.append(f"target {row['model']} int8 >= {PLACE_MIN_RATIO}x faster on one core: {row['ratio']:.2f}x, {verdict}")
    return lines


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument("--threads", type=int, nargs="+", default=[1, 2], help="thread counts (default 1 2)")
    parser.add_argument("--runs", type=int, default=30, help="timed runs per model and precision (default 30)")
    parser.add_argument("--warmup", type=int, default=5, help="untimed runs first (default 5)")
    parser.add_argument("--models", nargs="+", default=list(BENCH_MODELS), help="models (default all)")
    args = parser.parse_args()
    report = benchmark_models(args.models, threads=args.threads, runs=args.runs, warmup=args.warmup)
    report["targets"] = check_targets(report)
    if args.json:
        print(json.dumps(report, indent=2))
    else:
        print(format_table(report))
        print("\n".join(report["targets"]))


if __name__ == "__main__":
    main()
