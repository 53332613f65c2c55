"""`dslam data`: bring a user's recordings into the layouts the project reads.

``dslam data import --bag BAG --left TOPIC --right TOPIC --out SEQ``
    A ROS 1 ``.bag`` or ROS 2 bag folder (read with `rosbags`, no ROS install): the stereo image
    topics and their camera_info, written in KITTI layout (``image_2``, ``image_3``,
    ``calib.txt``, ``times.txt``, ``import.json``); see :mod:`dslam.data.rosbag`.

``dslam data info --sequence DIR``
    The layout detected, frames, rectified intrinsics, baseline, ground truth and the reader's
    notes of a sequence folder (KITTI, EuRoC / ASL, KITTI raw).
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path


def register(subparsers) -> None:
    parser = subparsers.add_parser("data", help="import ROS bags; describe a sequence folder of any layout")
    sub = parser.add_subparsers(dest="data_command", required=True, metavar="WHAT")
    imp = sub.add_parser("import", help="a ROS 1 / ROS 2 bag's stereo topics to a KITTI-layout sequence",
                         description="Write the stereo pair of a ROS 1 or ROS 2 bag (sensor_msgs/Image or "
                                     "CompressedImage + CameraInfo) as a KITTI-layout sequence folder.")
    imp.add_argument("--bag", required=True, type=Path, help="a ROS 1 .bag file or a ROS 2 bag folder")
    imp.add_argument("--left", required=True, help="left image topic")
    imp.add_argument("--right", required=True, help="right image topic")
    imp.add_argument("--out", required=True, type=Path, help="sequence folder to write (new or empty)")
    imp.add_argument("--left-info", help="left camera_info topic (default: beside --left, e.g. /cam0/camera_info)")
    imp.add_argument("--right-info", help="right camera_info topic (default: beside --right)")
    imp.add_argument("--max-pair-dt", type=float, default=1e-3, metavar="S",
                     help="seconds between the header stamps of a left and right image of one pair (default 0.001)")
    imp.add_argument("--rectify", choices=("auto", "yes", "no"), default="auto",
                     help="undistort and rectify with the camera_info (default auto: when it has distortion or a "
                          "rotation and the topic is not a *rect* one)")
    imp.add_argument("--json", action="store_true", help="print one JSON object")
    imp.set_defaults(func=run_import)

    info = sub.add_parser("info", help="what a sequence folder holds, as the readers see it")
    info.add_argument("--sequence", required=True, type=Path, help="sequence folder (KITTI, EuRoC / ASL, KITTI raw)")
    info.add_argument("--layout", choices=("auto", "kitti", "euroc", "kitti-raw"), default="auto",
                      help="layout of --sequence (default auto: detected from its files)")
    info.add_argument("--json", action="store_true", help="print one JSON object")
    info.set_defaults(func=run_info)


def run_import(args: argparse.Namespace) -> int:
    from dslam.data.rosbag import import_bag

    result = import_bag(args.bag, args.left, args.right, args.out, args.left_info, args.right_info,
                        max_pair_dt_s=args.max_pair_dt, rectify=args.rectify)
    report = json.loads((result.out / "import.json").read_text())
    if args.json:
        print(json.dumps(report))
        return 0
    print(f"{args.bag}: {result.frames} stereo pairs written to {result.out} (KITTI layout)"
          f"{', rectified with the camera_info' if result.rectified else ''}; {result.unpaired} images without a partner")
    print(f"  run it: dslam vo run --sequence {result.out} --out {result.out / 'vo.txt'}")
    return 0


def run_info(args: argparse.Namespace) -> int:
    from dslam.data.sequence import open_sequence

    sequence = open_sequence(args.sequence, layout=args.layout, load_right=False)
    camera = sequence.camera
    report = {"sequence": str(args.sequence), "layout": sequence.layout, "frames": len(sequence),
              "camera": {"fx": camera.fx, "fy": camera.fy, "cx": camera.cx, "cy": camera.cy,
                         "width": camera.width, "height": camera.height},
              "baseline_m": sequence.baseline_m, "ground_truth": sequence.poses is not None,
              "duration_s": float(sequence.timestamps_s[-1] - sequence.timestamps_s[0]), "notes": list(sequence.notes)}
    if args.json:
        print(json.dumps(report))
        return 0
    print(f"{args.sequence}: {sequence.layout} layout, {len(sequence)} frames over {report['duration_s']:.2f} s")
    print(f"  left camera {camera.width}x{camera.height}: fx {camera.fx:.2f} fy {camera.fy:.2f} cx {camera.cx:.2f} "
          f"cy {camera.cy:.2f}; baseline {sequence.baseline_m:.4f} m; ground truth: "
          f"{'yes' if report['ground_truth'] else 'no'}")
    for note in sequence.notes:
        print(f"  {note}")
    return 0
