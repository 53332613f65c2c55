"""``dslam demo``: the multi-robot system end to end on the embedded simulator (see :mod:`dslam.demo`)."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from dslam.cli._args import frame_range, image_size


def register(subparsers) -> None:
    parser = subparsers.add_parser(
        "demo",
        help="run the multi-robot demo on the embedded simulator (scene, server + agents, evaluation, report)",
        description=(
            "Render a multi-robot scene in the simulator (or reuse one rendered with the same settings), start the map "
            "server and one agent per robot as separate processes on a free loopback port, wait for them, then "
            "evaluate the merged map, the loops and the traffic against the exact ground truth and write figures, "
            "metrics.json and report.html into --out. Logs of the processes go to OUT/logs/."
        ),
    )
    parser.add_argument("--out", type=Path, default=Path("out/demo"), help="output folder (default: out/demo)")
    parser.add_argument("--quick", action="store_true", help="a short scene (120 frames per robot) for a fast check")
    parser.add_argument("--robots", type=int, default=2, help="number of robots, one agent process each (default: 2)")
    parser.add_argument(
        "--frames-per-robot", type=int, default=None,
        help="frames per robot on the grid route (default: 120 with --quick, else 600)",
    )
    parser.add_argument(
        "--overlap", type=float, default=0.3, help="fraction of each robot's grid path shared with another (default: 0.3)"
    )
    parser.add_argument(
        "--route", type=Path, default=None,
        help="a KITTI poses file (e.g. ../shared/data/kitti_odometry_poses/00.txt) to split among the robots "
        "instead of the procedural grid",
    )
    parser.add_argument("--frames", type=frame_range, default=None, help="with --route: use poses A to B-1 only (A:B)")
    parser.add_argument("--size", type=image_size, default=(608, 160),
                        help="rendered image size WIDTHxHEIGHT (default: 608x160; the agents resize to 608x160)")
    parser.add_argument("--seed", type=int, default=7, help="world and route seed (default: 7)")
    parser.add_argument("--threads", type=int, default=None, help="renderer threads (default: all cores)")
    parser.add_argument("--fps", type=float, default=20.0, help="the agents' camera rate in frames per second (default: 20)")
    parser.add_argument("--offline", action="store_true", help="agents run as fast as they can instead of at --fps")
    parser.add_argument("--precision", choices=("int8", "fp32"), default="int8", help="the agents' CNN precision (default: int8)")
    parser.add_argument("--backend", choices=("onnxruntime", "torch"), default="onnxruntime",
                        help="how the agents run their CNNs (default: onnxruntime; torch runs fp32 only)")
    parser.add_argument("--allow-random-weights", action="store_true",
                        help="run with random networks when no trained weights ship (tests plumbing and timing only)")
    parser.add_argument("--n", type=int, dest="fixed_n", default=None,
                        help="fixed NetVLAD period N for every agent (default: each chooses N online, eqs. 2-4)")
    parser.add_argument("--code-distance", type=float, default=None, metavar="M",
                        help="the agents' code gate: send a code after this many metres (default: dslam agent's)")
    parser.add_argument("--code-rotation", type=float, default=None, metavar="DEG",
                        help="the agents' code gate: or after this many degrees (default: dslam agent's)")
    parser.add_argument("--camera-height", default=None, metavar="M|auto|none",
                        help="the agents' --camera-height (default: theirs, auto: the scene's stated height, for the "
                             "VO's metric scale from the road; none: the depth net's scale alone)")
    parser.add_argument("--image-format", choices=("jpeg", "webp"), default="webp",
                        help="image compression the server asks the robots for (default: webp)")
    parser.add_argument("--image-quality", type=int, default=20,
                        help="image quality 1-100 (default: 20; WebP 20 is 3.3 kB an image and verifies loops as uncompressed "
                             "images do, benchmarks/bench_loop_images.py)")
    parser.add_argument("--timeout", type=float, default=None,
                        help="seconds the server and agents may take (default: 300 + 10 x frames / fps)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")
    parser.add_argument("--rerun", nargs="?", type=Path, const=True, default=None, metavar="FILE.rrd",
                        help="the server records the map live to a Rerun file (default OUT/live.rrd; open it with "
                             "'rerun OUT/live.rrd'; docs/live.md)")
    parser.add_argument("--rerun-serve", type=int, nargs="?", const=9876, metavar="PORT",
                        help="the server also serves the live map to Rerun viewers on 127.0.0.1:PORT (default 9876)")
    parser.add_argument("--rerun-interval", type=float, default=None, metavar="S",
                        help="with --rerun / --rerun-serve: the server's live view every S seconds (default: the "
                             "server's, 5; 2 suits a short demo such as --quick)")
    parser.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    from dslam.demo import DemoConfig, DemoProcessError, run_demo

    if args.robots < 1:
        raise ValueError(f"--robots must be at least 1, got {args.robots}")
    if args.route is not None and not args.route.is_file():
        raise FileNotFoundError(f"--route: no such poses file: {args.route}")
    if args.backend == "torch" and args.precision != "fp32":
        raise ValueError("--backend torch runs fp32 only: add --precision fp32")
    code_gate = None
    if args.code_distance is not None or args.code_rotation is not None:
        from dslam.comm.policy import CodeGateConfig

        default = CodeGateConfig()
        code_gate = CodeGateConfig(
            min_distance_m=default.min_distance_m if args.code_distance is None else args.code_distance,
            min_rotation_deg=default.min_rotation_deg if args.code_rotation is None else args.code_rotation)
    config = DemoConfig(
        out_dir=args.out, quick=args.quick, robots=args.robots, frames_per_robot=args.frames_per_robot,
        overlap=args.overlap, route=args.route, frames=args.frames, size=args.size, seed=args.seed,
        threads=args.threads, fps=args.fps, realtime=not args.offline, backend=args.backend,
        precision=args.precision, allow_random_weights=args.allow_random_weights, fixed_n=args.fixed_n,
        code_gate=code_gate, camera_height=args.camera_height, image_format=args.image_format,
        image_quality=args.image_quality, timeout_s=args.timeout, progress=not args.no_progress,
        rerun=(args.out / "live.rrd") if args.rerun is True else args.rerun, rerun_serve=args.rerun_serve,
        rerun_interval=args.rerun_interval,
    )
    try:
        metrics = run_demo(config)
    except DemoProcessError as err:
        print(f"dslam demo: failed: {err}", file=sys.stderr)
        return 1
    print(f"demo written to {args.out}/report.html ({metrics['time_s']['total']:.0f} s)")
    if config.rerun is not None:
        print(f"  Rerun recording of the server: {config.rerun} (open it with: rerun {config.rerun})")
    if metrics["weights"]["random_weights"]:
        print(f"  RANDOM weights for {', '.join(metrics['weights']['random_weights'])}: the numbers test the plumbing only")
    merged = "n/a (no robot joined)" if metrics["ate_merged_m"] is None else f"{metrics['ate_merged_m']:.2f} m"
    single = ", ".join(f"{r} {v:.2f} m" for r, v in metrics["ate_single_m"].items())
    print(f"  ATE merged map {merged}; raw VO per robot {single}")
    print(f"  inter-robot loops: {metrics['inter_robot_loops_verified']} verified, "
          f"{metrics['inter_robot_loops_rejected']} rejected, {metrics['false_loops_accepted']} false accepted")
    print(f"  traffic {metrics['bytes']['total'] / 1e3:.1f} kB; N per robot {metrics['N']}")
    return 0
