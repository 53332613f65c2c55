"""`dslam slam`: one camera's SLAM over a KITTI-layout sequence (the robots' VO and codes, the map server).

``dslam slam --sequence DIR --out OUT [--max-frames N]`` runs :func:`dslam.slam.run_slam`:
the robots' keyframe VO, NetVLAD codes where the robots' gate would send them, intra-robot
loops verified by the pose CNN and the GTSAM pose graph, through the same ``MapServer`` as
``dslam server`` and ``dslam merge``. Writes ``OUT/vo.txt``, ``OUT/slam.txt``,
``OUT/loops.json``, ``OUT/slam.json`` and, with ``DIR/poses.txt``, ``OUT/slam.png``.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from dslam.comm.policy import CodeGateConfig
from dslam.vo import DEFAULT_REFINE_ABOVE_DEG

_GATE = CodeGateConfig()  # the robots' defaults

DESCRIPTION = (
    "SLAM for one camera: the robots' keyframe VO over a KITTI-layout sequence, NetVLAD place codes where "
    "the robots would send them, loops found and verified by the map server (pose CNN) and a robust GTSAM "
    "pose graph. Writes the raw VO and the SLAM trajectory (KITTI poses), loops.json and slam.json "
    "(with ground truth in poses.txt: ATE, KITTI errors and loop metrics of both) and slam.png."
)


def register(subparsers) -> None:
    parser = subparsers.add_parser("slam", help="one camera's SLAM: VO, place codes, loops, pose graph",
                                   description=DESCRIPTION)
    parser.add_argument("--sequence", required=True, type=Path, help="KITTI-layout sequence folder (calib.txt, image_2 or image_0, ...)")
    parser.add_argument("--out", required=True, type=Path, help="output folder (vo.txt, slam.txt, loops.json, slam.json, slam.png)")
    parser.add_argument("--max-frames", type=int, help="run only the first N frames (a quick run)")
    parser.add_argument("--camera", choices=("auto", "color", "gray"), default="auto", help="which left camera to read (default auto: colour if present)")
    parser.add_argument("--model", type=Path, help="the VO's pose net: .pt (torch) or .onnx; default the shipped ONNX model")
    parser.add_argument("--precision", choices=("int8", "fp32"), help="shipped VO pose net: int8 (default) or fp32")
    parser.add_argument("--depth-model", type=Path, help="depth net of the keyframe VO and of the loops' refinement "
                                                         "(default: the shipped one)")
    parser.add_argument("--camera-height", default="auto", metavar="M|auto|none", help="the camera's height above the road in metres, for the keyframe VO's metric scale from the road plane (docs/vo.md): auto (default) takes what the sequence states (dslam sim writes it), none turns it off")
    parser.add_argument("--no-refine", action="store_true", help="never refine turning pairs by de-rotation "
                        f"(default: above {DEFAULT_REFINE_ABOVE_DEG:g} degrees, as the robots)")
    parser.add_argument("--place-model", type=Path, help="NetVLAD recognizer (.pt; default the shipped netvlad.pt)")
    parser.add_argument("--place-precision", choices=("int8", "fp32"), default="int8",
                        help="its encoder through ONNX Runtime, as the robots run it (default int8)")
    parser.add_argument("--code-period", type=int, default=None,
                        help="the pipeline's NetVLAD period N in frames (default 6, the robots' largest); "
                             "the robots' gate then keeps the codes it would send (--code-distance, --code-rotation)")
    parser.add_argument("--code-distance", type=float, default=_GATE.min_distance_m, metavar="M",
                        help="send a place code only after moving M metres since the last code sent "
                             f"(default {_GATE.min_distance_m:g}, as dslam agent; 0 with --code-rotation 0: every code)")
    parser.add_argument("--code-rotation", type=float, default=_GATE.min_rotation_deg, metavar="DEG",
                        help=f"... or turning DEG degrees (default {_GATE.min_rotation_deg:g})")
    parser.add_argument("--verify-model", type=Path, help="the server's pose net for loops (.pt; default the shipped posenet.pt)")
    parser.add_argument("--no-depth", action="store_true",
                        help="verify loops with the pose net's answers alone (default: each refined by direct alignment "
                             "with the depth net's depth and checked photometrically, as dslam merge)")
    parser.add_argument("--max-distance", type=float, default=None, help="cosine distance under which two place codes match (default 0.3)")
    parser.add_argument("--min-support", type=int, default=None, help="consistent neighbouring matches a candidate needs (default 2)")
    parser.add_argument("--exclusion-frames", type=int, default=None, help="frames closer than this never form a loop (default 100)")
    parser.add_argument("--threads", type=int, default=1, help="torch / ONNX Runtime threads (default 1)")
    parser.add_argument("--progress", action="store_true", help="show a progress bar over the VO")
    parser.add_argument("--json", action="store_true", help="print slam.json's figures as one JSON object")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from dataclasses import replace

    from dslam.server.merge import ServerConfig
    from dslam.slam import DEFAULT_CODE_PERIOD, SlamConfig, run_slam
    from dslam.vo.robot import parse_camera_height

    base = ServerConfig()
    chosen = {"max_distance": args.max_distance, "min_support": args.min_support, "exclusion_frames": args.exclusion_frames}
    candidates = replace(base.candidates, **{key: value for key, value in chosen.items() if value is not None})
    config = SlamConfig(
        pose_model=args.model, pose_precision=args.precision, depth_model=args.depth_model,
        refine_above_deg=None if args.no_refine else DEFAULT_REFINE_ABOVE_DEG, camera=args.camera,
        place_model=args.place_model, place_precision=args.place_precision,
        code_period=DEFAULT_CODE_PERIOD if args.code_period is None else args.code_period,
        code_gate=CodeGateConfig(min_distance_m=args.code_distance, min_rotation_deg=args.code_rotation),
        verify_model=args.verify_model, verify_depth=not args.no_depth, server=replace(base, candidates=candidates),
        max_frames=args.max_frames, threads=args.threads, camera_height=parse_camera_height(args.camera_height),
    )
    log = None if args.json else (lambda line: print(f"  {line}", file=sys.stderr))
    report = run_slam(args.sequence, args.out, config, log=log, progress=args.progress)
    if args.json:
        brief = {key: value for key, value in report.items() if key != "loop_segments"}
        print(json.dumps(brief, default=lambda value: value.tolist() if hasattr(value, "tolist") else str(value)))
        return 0
    print(f"SLAM over {report['frames']} frames of {args.sequence} ({report['path_length_m']:.0f} m by the VO) into {args.out}")
    print(f"  {report['codes']} place codes, {report['candidates']} loop candidates: {report['loops_verified']} verified, "
          f"{report['loops_rejected']} rejected" + (f" ({report['rejection_reasons']})" if report["rejection_reasons"] else ""))
    if "ate_raw_m" in report:
        print(f"  ATE raw VO {report['ate_raw_m']:.2f} m, SLAM {report['ate_slam_m']:.2f} m (SE(3) alignment); "
              f"false loops accepted: {report['false_loops_accepted']}")
        closed = report["loop_segments_closed"]
        print(f"  revisit stretches closed: {report['loop_segments_closed_count']} of {report['loop_segments_total']}"
              + ("" if closed is None else f" ({closed:.0%})"))
    return 0
