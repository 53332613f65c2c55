"""`dslam vo run`: visual odometry over a sequence folder, written as a KITTI poses file.

The folder may be of any layout :func:`dslam.data.sequence.open_sequence` reads (KITTI odometry /
``dslam sim`` output, EuRoC / ASL, KITTI raw), detected from its files or named by ``--layout``.

``dslam vo run --sequence DIR --out EST.txt [--method cnn|classical] [--model PATH]``
    ``cnn`` (default): the Depth-VO-Feat pose net, monocular (left images only, resized to the
    net's input), metric from stereo training. ``classical``: ORB + essential matrix with the
    scale from *stereo* triangulation (it reads the right images too; see
    :mod:`dslam.vo.classical`). Both write camera-0 poses, the first the identity, one line per
    frame; ``dslam eval odometry --gt DIR/poses.txt --est EST.txt`` scores them. ``cnn`` refines
    turning pairs by de-rotation (unless ``--no-refine``) and, with ``--vo keyframe`` (the
    default, what the robots run), tracks every frame against a keyframe by direct alignment with
    the depth net's depth (:mod:`dslam.vo.keyframe`); ``--vo posenet`` keeps the net's answers.
    Frames that cannot be read or tracked are bridged and listed (``--json``: ``bridged``).
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

from dslam.vo import DEFAULT_REFINE_ABOVE_DEG, POSENET_REFINE_ABOVE_DEG, default_refine_above_deg

RUN_DESCRIPTION = (
    "Run visual odometry over a sequence folder (KITTI odometry layout, EuRoC / ASL or KITTI raw, detected "
    "or named by --layout) and write the trajectory (camera-0 poses, KITTI format, first pose the identity). "
    "--method cnn (default) runs the pose CNN on the left images only; --method classical runs the ORB "
    "baseline, which uses the stereo pair for its scale."
)


def register(subparsers) -> None:
    parser = subparsers.add_parser("vo", help="visual odometry over a sequence (pose CNN or the classical baseline)")
    sub = parser.add_subparsers(dest="vo_command", required=True, metavar="WHAT")
    run = sub.add_parser("run", help="run VO over a sequence, write a KITTI trajectory", description=RUN_DESCRIPTION)
    run.add_argument("--sequence", required=True, type=Path,
                     help="sequence folder: KITTI layout (calib.txt, image_2 or image_0, ...), EuRoC / ASL (mav0/) "
                          "or a KITTI raw drive (DATE/DATE_drive_XXXX_sync)")
    run.add_argument("--layout", choices=("auto", "kitti", "euroc", "kitti-raw"), default="auto",
                     help="layout of --sequence (default auto: detected from its files)")
    run.add_argument("--out", required=True, type=Path, help="trajectory file to write (KITTI format, 12 numbers a line)")
    run.add_argument(
        "--method",
        choices=("cnn", "classical"),
        default="cnn",
        help="cnn: pose net on the left images (monocular); classical: ORB VO scaled by the stereo pair (default cnn)",
    )
    run.add_argument(
        "--model",
        type=Path,
        help="pose net for --method cnn: a .pt file (training checkpoint or posenet.pt, run in torch, fp32) or an "
             ".onnx file (ONNX Runtime, int8 or fp32 as exported); default: the shipped ONNX model of --precision",
    )
    run.add_argument("--precision", choices=("int8", "fp32"),
                     help="with the shipped model: int8 (default) or fp32, both through ONNX Runtime; "
                          "with a .pt --model: fp32 only (torch)")
    run.add_argument("--camera", choices=("auto", "color", "gray"), default="auto", help="which stereo pair to read (default auto: colour if present)")
    run.add_argument("--both-orders", action="store_true",
                     help="--method cnn: also run each pair reversed and average the two motions (twice the net time; "
                          "cancels a bias the net has in both orders)")
    run.add_argument("--refine-rotation", type=float, default=None, metavar="DEG",
                     help="--method cnn: estimate a pair again on a de-rotated second image when it turns more than "
                          f"DEG degrees (default {DEFAULT_REFINE_ABOVE_DEG:g} with --vo keyframe, {POSENET_REFINE_ABOVE_DEG:g} with "
                          "--vo posenet, chosen on validation; see docs/vo.md and docs/training.md)")
    run.add_argument("--no-refine", action="store_true", help="--method cnn: never refine by de-rotation")
    run.add_argument("--vo", choices=("keyframe", "posenet"), default="keyframe",
                     help="--method cnn: keyframe (default, as the robots run it): every frame tracked against a keyframe "
                          "by direct alignment with the depth net's depth, bad frames bridged; posenet: the pose net's "
                          "answers alone, for comparison")
    run.add_argument("--depth-model", type=Path,
                     help="--vo keyframe: depth net of the keyframes (default: the shipped depthnet.pt)")
    run.add_argument("--camera-height", default="auto", metavar="M|auto|none",
                     help="--vo keyframe: " + "the camera's height above the road in metres, for the keyframe VO's metric scale from the road plane (docs/vo.md, 'Metric scale from the road'): auto (default) takes what the sequence states (dslam sim writes it; other layouts state none and run without), none turns it off; 1.65 on KITTI's car")
    run.add_argument("--max-frames", type=int, help="process only the first N frames")
    run.add_argument("--threads", type=int, default=1, help="torch threads for the pose net (default 1)")
    run.add_argument("--json", action="store_true", help="print one JSON object instead of a summary")
    run.set_defaults(func=run_vo)


def run_vo(args: argparse.Namespace) -> int:
    import numpy as np

    from dslam.data.sequence import open_sequence
    from dslam.data.trajectory import write_kitti_poses

    if args.max_frames is not None and args.max_frames < 2:
        raise ValueError(f"--max-frames must be at least 2, got {args.max_frames}")
    if args.threads < 1:
        raise ValueError(f"--threads must be at least 1, got {args.threads}")
    if args.no_refine and args.refine_rotation is not None:
        raise ValueError("--refine-rotation and --no-refine exclude each other")
    if args.vo == "posenet" and args.depth_model is not None:
        raise ValueError("--depth-model applies to --vo keyframe only")
    from dslam.vo.robot import parse_camera_height

    camera_height = parse_camera_height(args.camera_height)
    if camera_height != "auto" and (args.vo != "keyframe" or args.method != "cnn"):
        raise ValueError("--camera-height applies to --method cnn --vo keyframe only")
    refine = None
    keyframe = None
    if args.method == "cnn":
        import torch

        from dslam.vo.cnn import run_cnn_vo, run_runner_vo
        from dslam.vo.robot import load_pose_estimator, open_for_pose, run_robot_vo

        refine = None if args.no_refine else (default_refine_above_deg(args.vo) if args.refine_rotation is None
                                              else args.refine_rotation)
        torch.set_num_threads(args.threads)
        pose = load_pose_estimator(args.model, args.precision, threads=args.threads)
        model, timing = pose.source, pose.runtime
        if args.vo == "keyframe":
            if args.both_orders:
                raise ValueError("--both-orders applies to --vo posenet only")
            run = run_robot_vo(args.sequence, pose, camera=args.camera, refine_above_deg=refine,
                               depth_model=args.depth_model, max_frames=args.max_frames, layout=args.layout,
                               camera_height=camera_height)
            sequence, keyframe, depth_net = run.sequence, run.result, run.depth
            poses, times_ms = keyframe.world_from_cam, keyframe.time_ms[1:]
            timing = f"keyframe VO per frame: pose net ({timing}), keyframe depth, alignment"
        else:
            sequence = open_for_pose(args.sequence, pose, camera=args.camera, layout=args.layout)
            if pose.net is not None:
                result = run_cnn_vo(sequence, pose.net, max_frames=args.max_frames, both_orders=args.both_orders,
                                    refine_above_deg=refine)
            else:
                result = run_runner_vo(sequence, pose.runner, max_frames=args.max_frames, both_orders=args.both_orders,
                                       refine_above_deg=refine)
            poses, times_ms = result.world_from_cam, result.pair_time_ms
            timing = f"pose net per frame pair ({timing})"
    else:
        if (args.model is not None or args.precision is not None or args.both_orders or args.no_refine
                or args.refine_rotation is not None or args.vo != "keyframe" or args.depth_model is not None):
            raise ValueError("--model, --precision, --both-orders, --refine-rotation, --no-refine, --vo and "
                             "--depth-model apply to --method cnn only")
        from dslam.vo.classical import run_classical_vo

        sequence = open_sequence(args.sequence, layout=args.layout, camera=args.camera, load_right=True)
        result = run_classical_vo(sequence, max_frames=args.max_frames)
        poses, times_ms, model = result.world_from_cam, result.step_time_ms, None
        timing = "classical step per frame (stereo features included)"
    written = write_kitti_poses(args.out, poses)

    def median(values):
        return float(np.median(values)) if len(values) else None

    report = {
        "sequence": str(args.sequence),
        "layout": sequence.layout,
        "notes": list(sequence.notes),
        "method": args.method,
        "vo": args.vo if args.method == "cnn" else None,
        "model": model,
        "frames": int(len(poses)),
        "image_size": list(sequence.size) if sequence.size else [sequence.camera.width, sequence.camera.height],
        "time_ms_median": median(times_ms),
        "time_ms_p95": float(np.percentile(times_ms, 95)) if len(times_ms) else None,
        "time_ms_mean": float(np.mean(times_ms)) if len(times_ms) else None,
        "timing": timing,
        "time_ms_amortised_median": median(keyframe.amortised_time_ms[1:]) if keyframe is not None else None,
        "time_ms_amortised_p95": (float(np.percentile(keyframe.amortised_time_ms[1:], 95))
                                  if keyframe is not None and len(keyframe.amortised_time_ms) > 1 else None),
        "time_ms_amortised_mean": (float(np.mean(keyframe.amortised_time_ms[1:]))
                                   if keyframe is not None and len(keyframe.amortised_time_ms) > 1 else None),
        "both_orders": bool(args.both_orders) if args.method == "cnn" else None,
        "refine_above_deg": refine,
        "refined_pairs": int(result.refined.sum()) if args.method == "cnn" and keyframe is None else None,
        "keyframes": int(keyframe.keyframe.sum()) if keyframe is not None else None,
        "tracked_frames": keyframe.status.count("tracked") if keyframe is not None else None,
        "bridged": [{"frame": frame, "reason": reason} for frame, reason in keyframe.bridged] if keyframe is not None else None,
        "pose_ms_median": median(keyframe.pose_time_ms[1:]) if keyframe is not None else None,
        "depth_ms_per_keyframe_median": (median(keyframe.depth_time_ms[keyframe.keyframe])
                                         if keyframe is not None else None),
        "align_ms_median": median(keyframe.align_time_ms[1:]) if keyframe is not None else None,
        "ground": keyframe.ground if keyframe is not None else None,
        "out": str(written),
    }
    if args.json:
        print(json.dumps(report))
        return 0
    print(f"{args.method} VO over {report['frames']} frames of {args.sequence} ({sequence.layout} layout) at "
          f"{report['image_size'][0]}x{report['image_size'][1]}")
    for note in sequence.notes:
        print(f"  {note}")
    if report["time_ms_median"] is not None:
        print(f"  {timing}: median {report['time_ms_median']:.2f} ms, p95 {report['time_ms_p95']:.2f} ms")
    if report["time_ms_amortised_median"] is not None:
        print(f"  with the depth net spread over the frames: median {report['time_ms_amortised_median']:.2f} ms, "
              f"p95 {report['time_ms_amortised_p95']:.2f} ms")
    if keyframe is not None:
        print(f"  {report['keyframes']} keyframes ({keyframe.keyframe_rate:.0%} of the frames), {report['tracked_frames']} "
              f"frames tracked; depth net {report['depth_ms_per_keyframe_median']:.1f} ms a keyframe "
              f"({depth_net.backend}, {depth_net.depth_size[0]}x{depth_net.depth_size[1]}), alignment median "
              f"{report['align_ms_median']:.1f} ms")
        for frame, reason in keyframe.bridged:
            print(f"  frame {frame} bridged: {reason}")
    elif refine is not None and report["refined_pairs"] is not None:
        print(f"  {report['refined_pairs']} pairs turning more than {refine:g} deg refined by de-rotation")
    print(f"  wrote {written}")
    if sequence.poses is not None:
        truth = sequence.path / "poses.txt" if (sequence.path / "poses.txt").is_file() else args.sequence
        print(f"  score it: dslam eval odometry --gt {truth} --est {written}")
    return 0
