"""``dslam export``: a run's results in the formats of other tools.

``dslam export mcap --run OUT --out map.mcap``
    The merged trajectories, the loops and the traffic of a ``dslam demo`` run (or a ``dslam
    server --out`` folder) as one MCAP file: Foxglove schemas and ROS 2 ``nav_msgs/Path`` /
    ``geometry_msgs/PoseStamped`` (:mod:`dslam.eval.mcap_export`).
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path


def register(subparsers) -> None:
    parser = subparsers.add_parser("export", help="write a run's map in other tools' formats (MCAP for Foxglove / ROS 2)",
                                   description="Write a run's results in the formats other tools read.")
    formats = parser.add_subparsers(dest="format", required=True, metavar="FORMAT")
    mcap = formats.add_parser("mcap", help="merged trajectories, loops and traffic as one MCAP file",
                              description="Write the merged trajectories (foxglove.PosesInFrame / PoseInFrame and ROS 2 "
                                          "nav_msgs/Path / geometry_msgs/PoseStamped), the loops (foxglove.SceneUpdate) "
                                          "and the traffic per message type (JSON) of a run into one MCAP file; open it "
                                          "in Foxglove, or read it with the mcap tools (docs/live.md).")
    mcap.add_argument("--run", required=True, type=Path,
                      help="a dslam demo output folder (with server/ and agents/), or a dslam server --out folder")
    mcap.add_argument("--out", required=True, type=Path, help="the MCAP file to write (e.g. map.mcap)")
    mcap.add_argument("--fps", type=float, default=10.0,
                      help="frame rate for trajectories without times (KITTI files only; default 10)")
    mcap.set_defaults(func=_run_mcap)


def _run_mcap(args: argparse.Namespace) -> int:
    from dslam.eval.mcap_export import export_mcap

    if not args.fps > 0:
        raise ValueError(f"--fps must be positive, got {args.fps}")
    result = export_mcap(args.run, args.out, fps=args.fps)
    print(json.dumps(result.to_dict(), indent=1))
    return 0
