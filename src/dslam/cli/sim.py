"""`dslam sim`: render a procedural KITTI-like city in the KITTI odometry layout.

Examples::

    dslam sim --route ../shared/data/kitti_odometry_poses/00.txt --frames 0:200 --size 608x160 --seed 3 --out DIR
    dslam sim --route grid --robots 3 --overlap 0.3 --frames-per-robot 300 --size 608x160 --seed 1 --out DIR
    dslam sim --route 00.txt --split 2 --overlap 0.1 --out DIR     # KITTI 00 shared by two agents
    dslam sim --route 05.txt --seed 13 --mono --out DIR            # left images only (place recognition)
"""
from __future__ import annotations

import argparse
from pathlib import Path

from dslam.cli._args import frame_range, image_size


def register(subparsers) -> None:
    parser = subparsers.add_parser(
        "sim",
        help="render a procedural KITTI-like city (stereo, poses, depth) in the KITTI odometry layout",
        description="Render stereo sequences of a procedural city built around a KITTI route or a street grid. "
        "Output: one KITTI sequence folder (image_2, image_3, calib.txt, times.txt, poses.txt, "
        "world_from_origin.txt, sim.json, optional depth/), or one folder per robot plus robots.json.",
    )
    parser.add_argument(
        "--route", required=True,
        help="a KITTI poses file (12 numbers a line) to build the city around, or 'grid' for procedural robots",
    )
    parser.add_argument("--out", required=True, type=Path, help="output folder")
    parser.add_argument("--size", type=image_size, default=(608, 160), help="image size WIDTHxHEIGHT (default 608x160)")
    parser.add_argument("--seed", type=int, default=0, help="world and appearance seed (default 0)")
    parser.add_argument(
        "--frames", type=frame_range, default=(None, None),
        help="KITTI route: render poses A to B-1, as A:B (default: all); the city is always built from the whole route",
    )
    parser.add_argument("--robots", type=int, default=2, help="grid route: number of robots (default 2)")
    parser.add_argument("--frames-per-robot", type=int, default=300, help="grid route: frames per robot (default 300)")
    parser.add_argument(
        "--overlap", type=float, default=None,
        help="grid: fraction of each robot's path shared with another robot (default 0.3); "
        "--split: fraction of each agent's frames shared with the next agent (default 0)",
    )
    parser.add_argument(
        "--split", type=int, default=None,
        help="KITTI route: split the frames among K agents, one folder per agent (robot_0, robot_1, ...)",
    )
    parser.add_argument("--depth", action="store_true", help="also write depth/NNNNNN.png (KITTI uint16, m*256)")
    parser.add_argument(
        "--mono", action="store_true",
        help="left images only (no image_3/): half the rendering time, enough for place recognition",
    )
    parser.add_argument(
        "--keep-heights", action="store_true",
        help="KITTI route: keep the poses' heights as given (default: level KITTI's height drift where the route meets itself)",
    )
    parser.add_argument("--threads", type=int, default=None, help="numba threads for rendering (default: all cores)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from dslam.sim import build_world, grid_routes, kitti_camera, kitti_route, render_robots, render_sequence, split_route

    width, height = args.size
    camera = kitti_camera(width, height)
    if args.threads is not None and args.threads < 1:
        raise ValueError(f"--threads must be at least 1, got {args.threads}")
    meta = {
        "route": args.route,
        "size": [width, height],
        "seed": args.seed,
        "depth": bool(args.depth),
    }
    if args.route != "grid":
        meta["keep_heights"] = bool(args.keep_heights)
    common = dict(depth=args.depth, threads=args.threads, progress=not args.no_progress, right=not args.mono)
    if args.route == "grid":
        if args.split is not None or args.frames != (None, None):
            raise ValueError("--split and --frames apply to a KITTI route, not to --route grid")
        overlap = 0.3 if args.overlap is None else args.overlap
        meta.update(robots=args.robots, frames_per_robot=args.frames_per_robot, overlap=overlap)
        routes = grid_routes(args.robots, args.frames_per_robot, overlap, seed=args.seed)
        world = build_world(routes, seed=args.seed)
        folders = render_robots(world, routes, args.out, camera, meta=meta, **common)
        print(f"wrote {len(folders)} robot sequences to {args.out}")
        return 0

    route = kitti_route(args.route, level_revisits=not args.keep_heights)
    world = build_world(route, seed=args.seed)  # the whole route, whatever the frame range
    start, stop = args.frames
    start = 0 if start is None else start
    stop = len(route) if stop is None else stop
    part = route.frames(start, stop)
    meta.update(frames=[start, stop])
    if args.split is not None:
        overlap = 0.0 if args.overlap is None else args.overlap
        meta.update(split=args.split, overlap=overlap)
        agents = split_route(part, args.split, overlap)
        folders = render_robots(world, agents, args.out, camera, meta=meta, **common)
        print(f"wrote {len(folders)} agent sequences to {args.out}")
        return 0
    if args.overlap is not None:
        raise ValueError("--overlap needs --route grid or --split")
    render_sequence(world, part, args.out, camera, meta=meta, **common)
    print(f"wrote {len(part)} frames to {args.out}")
    return 0
