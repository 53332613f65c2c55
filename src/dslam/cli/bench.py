"""``dslam bench models``: fp32 against int8 latency of the CNNs in ONNX Runtime, side by side.

``dslam bench models --json [--threads 1 2] [--runs 30]`` prints, for the pose net and each place
encoder, ``fp32_ms``, ``int8_ms`` (medians) and ``ratio`` at each thread count, measured in one
run (:func:`dslam.quant.bench.benchmark_models`). Shipped ONNX files are used when present,
random-init models otherwise (the JSON says which).
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

MODELS_DESCRIPTION = (
    "Latency of the pose net and the place encoders in ONNX Runtime, fp32 and int8 run alternately on the same "
    "input (batch 1, 608x160), median of --runs after --warmup, at each --threads count. Uses the shipped "
    "<model>.fp32.onnx / .int8.onnx in the weights folder, else random-init models (noted in the output)."
)


def register(subparsers) -> None:
    parser = subparsers.add_parser("bench", help="measure the CNNs' latency (fp32 against int8) and the per-robot pipeline")
    sub = parser.add_subparsers(dest="bench_command", required=True, metavar="WHAT")
    models = sub.add_parser("models", help="fp32 and int8 latency of each model in ONNX Runtime",
                            description=MODELS_DESCRIPTION)
    models.add_argument("--json", action="store_true", help="print one JSON object instead of a table")
    models.add_argument("--threads", type=int, nargs="+", default=[1, 2], metavar="N",
                        help="intra-op thread counts to measure (default: 1 2)")
    models.add_argument("--runs", type=int, default=30, help="timed runs per model and precision (default 30)")
    models.add_argument("--warmup", type=int, default=5, help="untimed runs first (default 5)")
    models.add_argument("--models", nargs="+", default=None, metavar="NAME",
                        help="which models (default all: posenet netvlad_light netvlad_vgg16)")
    models.add_argument("--weights-dir", type=Path, default=None,
                        help="folder of the ONNX files (default: the package's weights folder)")
    models.add_argument("--spin", action="store_true", help="let ONNX Runtime's pool threads spin while idle")
    models.set_defaults(func=run_bench_models)

    from dslam.cli import bench_pipeline

    bench_pipeline.register(sub)


def run_bench_models(args: argparse.Namespace) -> int:
    from dslam.quant.bench import BENCH_MODELS, benchmark_models, format_table

    if args.runs < 1 or args.warmup < 0:
        raise ValueError(f"--runs must be >= 1 and --warmup >= 0, got {args.runs} and {args.warmup}")
    report = benchmark_models(args.models or BENCH_MODELS, threads=args.threads, runs=args.runs,
                              warmup=args.warmup, weights_dir=args.weights_dir, spin=args.spin)
    print(json.dumps(report, indent=2) if args.json else format_table(report))
    return 0
