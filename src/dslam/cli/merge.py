"""`dslam merge`: merge several robots' runs offline into one map, the server's code path.

``dslam merge --trajectories R0=est0.txt R1=est1.txt --codes R0=c0.npy R1=c1.npy
--sequences R0=DIR0 R1=DIR1 --out DIR``: replays each robot's odometry (KITTI poses,
``dslam vo run``) and place codes (``dslam place describe``: ``D.npy`` + ``D.frames.npy``)
through :class:`dslam.server.MapServer`, which asks for the images of its loop candidates
(read from the KITTI-layout sequence folders), estimates their relative pose with the pose CNN,
verifies it and optimises the pose graph. Writes ``DIR/<robot>.txt`` (KITTI poses in the common
frame, the first robot's origin), ``DIR/loops.json``, ``DIR/merge.json`` and ``DIR/merged.png``.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

DESCRIPTION = (
    "Merge robots' trajectories into one map offline: loop candidates from their place codes, relative "
    "poses from the pose CNN on the two images, verification, and a robust (GNC) pose graph; the same "
    "code the live server runs. Robots are named by the NAME= prefixes (the first is the common frame)."
)


def _named_paths(text: str) -> tuple[str, Path]:
    name, sep, path = text.partition("=")
    if not sep or not name or not path:
        raise argparse.ArgumentTypeError(f"expected NAME=PATH (e.g. R0=est0.txt), got {text!r}")
    return name, Path(path)


def _to_dict(pairs: list[tuple[str, Path]], option: str) -> dict[str, Path]:
    out: dict[str, Path] = {}
    for name, path in pairs:
        if name in out:
            raise ValueError(f"{option}: robot {name} given twice")
        out[name] = path
    return out


def register(subparsers) -> None:
    parser = subparsers.add_parser("merge", help="merge robots' trajectories offline (loops, verification, pose graph)", description=DESCRIPTION)
    parser.add_argument("--trajectories", nargs="+", required=True, type=_named_paths, metavar="NAME=EST.txt", help="each robot's odometry, KITTI poses (dslam vo run output)")
    parser.add_argument("--codes", nargs="+", required=True, type=_named_paths, metavar="NAME=D.npy", help="each robot's place codes (dslam place describe: D.npy with D.frames.npy)")
    parser.add_argument("--sequences", nargs="+", required=True, type=_named_paths, metavar="NAME=DIR", help="each robot's KITTI-layout sequence folder (images sent on request; poses.txt, if present, for the ATE)")
    parser.add_argument("--out", required=True, type=Path, help="output folder (merged trajectories, loops.json, merge.json, merged.png)")
    parser.add_argument("--model", type=Path, help="pose-net file for the relative poses (default: the shipped weights)")
    parser.add_argument("--depth-model", type=Path,
                        help="depth net that refines and checks each loop by direct alignment (default: the shipped one)")
    parser.add_argument("--no-depth", action="store_true",
                        help="verify loops with the pose net's answers alone (no refinement, no photometric check)")
    parser.add_argument("--camera", choices=("auto", "color", "gray"), default="auto", help="which left camera to read (default auto: colour if present)")
    parser.add_argument("--max-distance", type=float, default=0.3, help="cosine distance under which two place codes match (default 0.3)")
    parser.add_argument("--min-support", type=int, default=2, help="consistent neighbouring matches a candidate needs (default 2)")
    parser.add_argument("--exclusion-frames", type=int, default=100, help="a robot's frames closer than this never form a loop with each other (default 100)")
    parser.add_argument("--no-intra", action="store_true", help="look for inter-robot loops only")
    parser.add_argument("--threads", type=int, default=1, help="torch threads for the networks (default 1)")
    parser.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from dataclasses import replace

    import torch

    from dslam.server.merge import ServerConfig, run_merge

    if args.threads < 1:
        raise ValueError(f"--threads must be at least 1, got {args.threads}")
    torch.set_num_threads(args.threads)
    base = ServerConfig()
    candidates = replace(
        base.candidates,
        max_distance=args.max_distance,
        min_support=args.min_support,
        exclusion_frames=args.exclusion_frames,
        intra_robot=not args.no_intra,
    )
    summary = run_merge(
        _to_dict(args.trajectories, "--trajectories"),
        _to_dict(args.codes, "--codes"),
        _to_dict(args.sequences, "--sequences"),
        args.out,
        pose_net_path=args.model,
        depth_net_path=args.depth_model,
        use_depth=not args.no_depth,
        config=replace(base, candidates=candidates),
        camera_kind=args.camera,
    )
    if args.json:
        print(json.dumps(summary, default=lambda value: value.tolist() if hasattr(value, "tolist") else str(value)))
        return 0
    statuses = summary["loops_by_status"]
    print(f"merged {len(summary['robots'])} robots ({', '.join(map(str, summary['robots']))}) into {args.out}")
    print(f"  {summary['codes']} place codes, {summary['candidates']} loop candidates ({summary['inter_robot_candidates']} inter-robot)")
    print("  loops: " + ", ".join(f"{count} {status}" for status, count in statuses.items() if count))
    print(f"  in the common frame: {', '.join(map(str, summary['joined'])) or 'only the first robot (no verified inter-robot loop)'}")
    if "ate_merged_m" in summary:
        singles = ", ".join(f"{name} {value:.2f} m" for name, value in summary["ate_single_m"].items())
        print(f"  ATE merged {summary['ate_merged_m']:.2f} m (one SE(3) alignment); raw VO on its own: {singles}")
    return 0
