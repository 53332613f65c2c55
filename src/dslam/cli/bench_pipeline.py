"""``dslam bench pipeline``: the per-robot pipeline at the camera rate, the paper's Table I measured.

This module adds the ``pipeline`` subcommand to the ``dslam bench`` group: the group's module
calls :func:`register` with its subparsers.
"""
from __future__ import annotations

import argparse
from pathlib import Path

from dslam.vo import DEFAULT_REFINE_ABOVE_DEG, POSENET_REFINE_ABOVE_DEG, default_refine_above_deg

DESCRIPTION = (
    "Play a sequence (by default a short simulated street-grid drive at 608x160, rendered once under --out "
    "and played again from the start as often as needed) through the four-thread pipeline at the camera "
    "rate. Prints Table I (T0 place CNN, T1 pose CNN, T2 host VO, T3 VLAD + PCA) beside the paper's "
    "(66, 3, 10, 354 ms, N = 8 at 20 fps), the N the scheduler chose, late frames, VO latency and CPU use "
    "per thread, and writes the timeline (a Gantt chart of the four threads) as a PNG."
)


def register(bench_subparsers) -> None:
    """Add ``pipeline`` to the ``dslam bench`` subparsers."""
    parser = bench_subparsers.add_parser(
        "pipeline", help="the four-thread pipeline at the camera rate: Table I, N, late frames, timeline",
        description=DESCRIPTION,
    )
    parser.add_argument("--encoder", choices=("default", "vgg16"), default="default",
                        help="place-CNN encoder: default (light VGG-like, 9 convs) or vgg16 (VGG-16 to conv5_3)")
    parser.add_argument("--fps", type=float, default=20.0, help="camera rate in frames per second (default 20)")
    parser.add_argument("--frames", type=int, default=1000, help="frames to play (default 1000)")
    parser.add_argument("--sequence", type=Path, default=None,
                        help="a KITTI-layout sequence folder to play (default: render a simulated drive)")
    parser.add_argument("--render-frames", type=int, default=200,
                        help="length of the simulated drive when no --sequence is given (default 200)")
    parser.add_argument("--out", type=Path, default=Path("out/bench_pipeline"),
                        help="folder for the rendered sequence and the timeline PNG (default out/bench_pipeline)")
    parser.add_argument("--backend", choices=("auto", "torch", "onnxruntime"), default="auto",
                        help="where the CNNs run: auto (ONNX Runtime when available, else torch), torch (fp32) or onnxruntime")
    parser.add_argument("--precision", choices=("int8", "fp32"), default="int8",
                        help="CNN precision with ONNX Runtime (default int8; torch always runs fp32)")
    parser.add_argument("--pose-model", type=Path, default=None,
                        help="pose-net file (default: the shipped weights, else random weights, flagged)")
    parser.add_argument("--place-model", type=Path, default=None,
                        help="NetVLAD recogniser .pt (default: the shipped one, else random weights, flagged)")
    parser.add_argument("--threads", type=int, default=1, help="torch intra-op threads during the run (default 1)")
    parser.add_argument("--margin", type=float, default=0.1,
                        help="safety margin of the schedule: each right-hand side of eqs. 2-4 times (1 + margin) (default 0.1)")
    parser.add_argument("--statistic", choices=("p95", "median"), default="p95",
                        help="which windowed stage-time statistic the scheduler plans with (default p95)")
    parser.add_argument("--max-in-flight", type=int, default=4,
                        help="frames the pipeline may hold before the camera must wait and frames count as late (default 4)")
    parser.add_argument("--refine-rotation", type=float, default=None, metavar="DEG",
                        help="the pose CNN's de-rotation refinement above DEG degrees, as the agents run it "
                             f"(default {DEFAULT_REFINE_ABOVE_DEG:g} with --vo keyframe, {POSENET_REFINE_ABOVE_DEG:g} "
                             "with --vo posenet)")
    parser.add_argument("--no-refine", action="store_true", help="no de-rotation refinement of the pose CNN's answers")
    parser.add_argument("--vo", choices=("keyframe", "posenet"), default="keyframe",
                        help="the agents' VO: keyframe (default; the depth net on keyframes in the accelerator, the "
                             "alignment in host VO) or posenet (the pose net alone)")
    parser.add_argument("--camera-height", default="auto", metavar="M|auto|none",
                        help="--vo keyframe: the camera's height above the road for the VO's road-plane scale, as "
                             "the agents run it (default auto: what the sequence states; none: off)")
    parser.add_argument("--segments", choices=("auto", "pool", "conv", "none"), default="auto",
                        help="run the place CNN on the accelerator in segments, pose jobs first between them: auto "
                             "(at its pools when it is long: VGG-16, not the default encoder), pool, conv, or none "
                             "(one job); ONNX Runtime only")
    parser.add_argument("--place-threads", type=int, default=None,
                        help="ONNX Runtime intra-op threads of the place CNN (default 1, as the pose CNN)")
    parser.add_argument("--periods", type=int, default=3, help="NetVLAD periods drawn in the timeline (default 3)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the simulated drive and of random weights (default 0)")
    parser.add_argument("--json", action="store_true", help="print one JSON object instead of the table")
    parser.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    import json
    import warnings

    from dslam.vo.robot import parse_camera_height

    from dslam.runtime.bench import PipelineBenchConfig, format_table, run_pipeline_benchmark

    config = PipelineBenchConfig(
        encoder=args.encoder, fps=args.fps, frames=args.frames, sequence=args.sequence, out_dir=args.out,
        render_frames=args.render_frames, backend=args.backend, precision=args.precision,
        pose_model=args.pose_model, place_model=args.place_model, threads=args.threads, margin=args.margin,
        statistic=args.statistic, seed=args.seed, timeline_periods=args.periods,
        max_in_flight=args.max_in_flight,
        refine_above_deg=None if args.no_refine else (default_refine_above_deg(args.vo) if args.refine_rotation is None
                                                      else args.refine_rotation),
        vo=args.vo, segments=args.segments, place_threads=args.place_threads,
        camera_height=parse_camera_height(args.camera_height),
    )
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # random weights are reported in the output itself
        result = run_pipeline_benchmark(config)
    if args.json:
        print(json.dumps(result.to_dict()))
    else:
        print(format_table(result))
    return 0
