"""``dslam demo``: the main job on the embedded simulator (see :mod:`dslam.demo`)."""
from __future__ import annotations

import argparse
from pathlib import Path

from dslam.cli._args import frame_range, image_size


def register(subparsers) -> None:
    parser = subparsers.add_parser(
        "demo",
        help="run the demo on the embedded simulator (render, odometry, evaluation, report)",
        description=(
            "Render a multi-robot scene in the simulator (or reuse one rendered with the same settings), "
            "run each robot's odometry, evaluate it against the exact ground truth and write figures, "
            "metrics.json and report.html into --out."
        ),
    )
    parser.add_argument("--out", type=Path, default=Path("out/demo"), help="output folder (default: out/demo)")
    parser.add_argument("--quick", action="store_true", help="a short scene (120 frames per robot) for a fast check")
    parser.add_argument("--robots", type=int, default=2, help="number of robots (default: 2)")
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
    parser.add_argument("--size", type=image_size, default=(608, 160), help="image size WIDTHxHEIGHT (default: 608x160)")
    parser.add_argument("--seed", type=int, default=7, help="world and route seed (default: 7)")
    parser.add_argument("--threads", type=int, default=None, help="renderer threads (default: all cores)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")
    parser.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    from dslam.demo import DemoConfig, run_demo

    if args.robots < 1:
        raise ValueError(f"--robots must be at least 1, got {args.robots}")
    if args.route is not None and not args.route.is_file():
        raise FileNotFoundError(f"--route: no such poses file: {args.route}")
    config = DemoConfig(
        out_dir=args.out,
        quick=args.quick,
        robots=args.robots,
        frames_per_robot=args.frames_per_robot,
        overlap=args.overlap,
        route=args.route,
        frames=args.frames,
        size=args.size,
        seed=args.seed,
        threads=args.threads,
        progress=not args.no_progress,
    )
    metrics = run_demo(config)
    print(f"demo written to {args.out}/report.html ({metrics['time_s']['total']:.0f} s)")
    for robot in metrics["robots"]:
        kitti = robot["kitti"]
        kitti_text = (
            f"t_err {kitti['t_err_pct']:.2f} %, r_err {kitti['r_err_deg_per_100m']:.2f} deg/100 m"
            if kitti else "KITTI metric n/a (< 100 m)"
        )
        print(f"  robot {robot['robot']}: {robot['frames']} frames, {robot['path_length_m']:.0f} m, "
              f"ATE {robot['ate_m']:.2f} m, {kitti_text}")
    return 0
