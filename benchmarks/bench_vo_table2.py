"""The paper's Table II on simulated test routes: classical stereo-scaled VO against the pose CNN.

For each sequence (KITTI layout, with ground truth; by default the simulated KITTI 09 and 10
routes in test worlds): KITTI t_err / r_err (the devkit metric, no alignment: both methods give
metric scale), ATE after an SE(3) fit, and the median milliseconds per frame (one thread; image
reading excluded), for the net's first answers, with de-rotation refinement of turning pairs
(``dslam.vo.cnn``), and for the keyframe VO the robots and `dslam vo run` run by default
(``dslam.vo.keyframe``: every frame tracked against a keyframe with the depth net's depth), with
the pose net in fp32 (torch) and in int8 (ONNX Runtime, as the robots run it; its ms/frame is the
whole time: pose net, keyframe depth, alignment). Writes the trajectory figure (the paper's fig. 7)
per sequence, the per-length errors, and ``table2.json`` into ``--out``.

Render the default sequences first (test worlds: seeds below 1000)::

    dslam sim --route ../shared/data/kitti_odometry_poses/09.txt --seed 9 --out RUNS/eval/kitti09_w9
    dslam sim --route ../shared/data/kitti_odometry_poses/10.txt --seed 10 --out RUNS/eval/kitti10_w10

Run: ``.venv/bin/python benchmarks/bench_vo_table2.py --sequences RUNS/eval/kitti09_w9
RUNS/eval/kitti10_w10 --out RUNS/table2 [--model POSENET] [--precision fp32]``.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import cv2
import numpy as np
import torch

from dslam.data.kitti import KittiSequence
from dslam.eval import Alignment, ate, kitti_odometry_error
from dslam.eval.plots import save_json, save_per_length_figure, save_trajectory_figure
from dslam.vo.classical import run_classical_vo
from dslam.vo.cnn import DEFAULT_REFINE_ABOVE_DEG, load_pose_net, open_sequence_for, run_cnn_vo

#: What the issue quotes of the published Depth-VO-Feat results on real KITTI 09/10 (not re-measured).
PUBLISHED = ("Published on real KITTI 09 / 10 (not re-measured; real KITTI is not available here): Depth-VO-Feat about "
             "11-12 % t_err and 3.5-3.9 deg/100 m; DF-VO 2.47 % / 0.30 and 1.96 % / 0.31 deg/100 m")


def evaluate(name: str, truth: np.ndarray, estimate: np.ndarray, ms: np.ndarray) -> dict:
    kitti = kitti_odometry_error(truth, estimate)
    fitted = ate(truth, estimate, Alignment.SE3)
    return {"method": name, "t_err_pct": kitti.t_err_pct, "r_err_deg_per_100m": kitti.r_err_deg_per_100m,
            "ate_se3_m": fitted.rmse_m, "ms_per_frame": float(np.median(ms)), "_kitti": kitti}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sequences", type=Path, nargs="+", required=True, help="sequence folders with poses")
    parser.add_argument("--out", type=Path, required=True, help="folder for table2.json and the figures")
    parser.add_argument("--model", type=Path, help="pose-net file (default: the shipped weights)")
    parser.add_argument("--no-classical", action="store_true", help="skip the classical baseline")
    parser.add_argument("--refine-rotation", type=float, default=DEFAULT_REFINE_ABOVE_DEG, metavar="DEG",
                        help="also run the CNN with de-rotation refinement above DEG degrees, as `dslam vo run` does "
                             f"by default ({DEFAULT_REFINE_ABOVE_DEG:g}); 0: skip that row")
    parser.add_argument("--no-keyframe", action="store_true",
                        help="skip the keyframe VO rows (dslam.vo.keyframe, the robots' and `dslam vo run`'s default)")
    parser.add_argument("--max-frames", type=int, help="only the first frames of each sequence (smoke runs)")
    args = parser.parse_args()
    torch.set_num_threads(1)
    cv2.setNumThreads(1)
    net = load_pose_net(args.model)
    args.out.mkdir(parents=True, exist_ok=True)
    table = []
    for folder in args.sequences:
        rows = []
        cnn_sequence = open_sequence_for(net, folder)
        truth = cnn_sequence.poses[: args.max_frames]
        cnn = run_cnn_vo(cnn_sequence, net, max_frames=args.max_frames)
        rows.append(evaluate("pose CNN (Depth-VO-Feat, ours)", truth, cnn.world_from_cam, cnn.pair_time_ms))
        trajectories = {"pose CNN": cnn.world_from_cam}
        if args.refine_rotation > 0:
            refined = run_cnn_vo(cnn_sequence, net, max_frames=args.max_frames, refine_above_deg=args.refine_rotation)
            row = evaluate(f"pose CNN, de-rotation refinement above {args.refine_rotation:g} deg", truth,
                           refined.world_from_cam, refined.pair_time_ms)
            row["refined_pairs"] = int(refined.refined.sum())
            rows.append(row)
            trajectories["pose CNN, refined"] = refined.world_from_cam
        if not args.no_keyframe:
            from dslam.geometry import se3_from_vec6
            from dslam.runtime.models import load_pose_runner
            from dslam.vo.cnn import pose_between, refining
            from dslam.vo.direct import DirectRefiner
            from dslam.vo.keyframe import KeyframeTracker, run_keyframe_vo

            depth_net = DirectRefiner.load(cnn_sequence.camera)
            runner = load_pose_runner("int8", threads=1)
            estimators = {"fp32": lambda a, b: pose_between(net, a, b),
                          "int8": lambda a, b: se3_from_vec6(np.asarray(runner(a, b), dtype=float))}
            for precision, estimate in estimators.items():
                if args.refine_rotation > 0:
                    estimate = refining(estimate, cnn_sequence.camera, args.refine_rotation)
                result = run_keyframe_vo(cnn_sequence, estimate, KeyframeTracker(cnn_sequence.camera, depth_net.depth),
                                         max_frames=args.max_frames)
                row = evaluate(f"keyframe VO (pose net {precision} + depth net keyframes + direct tracking)", truth,
                               result.world_from_cam, result.time_ms[1:])
                row.update(keyframes=int(result.keyframe.sum()), ms_p95=float(np.percentile(result.time_ms[1:], 95)),
                           pose_ms=float(np.median(result.pose_time_ms[1:])),
                           depth_ms_per_keyframe=float(np.median(result.depth_time_ms[result.keyframe])),
                           align_ms=float(np.median(result.align_time_ms[1:])))
                rows.append(row)
                trajectories[f"keyframe VO {precision}"] = result.world_from_cam
        if not args.no_classical:
            classical = run_classical_vo(KittiSequence.open(folder), max_frames=args.max_frames)
            rows.append(evaluate("classical (ORB + essential matrix, stereo scale)", truth, classical.world_from_cam,
                                 classical.step_time_ms[1:]))
            trajectories["classical"] = classical.world_from_cam
        stem = folder.name
        save_trajectory_figure(args.out / f"{stem}_trajectory.png", trajectories, truth, title=f"{stem}: top-down")
        save_per_length_figure(args.out / f"{stem}_per_length.png", {r["method"]: r["_kitti"] for r in rows}, title=stem)
        for row in rows:
            row.pop("_kitti")
            row["sequence"] = stem
            row["frames"] = len(truth)
        table.extend(rows)
    print(f"{'sequence':22s} {'method':72s} {'t_err %':>8s} {'r_err deg/100m':>15s} {'ATE m':>8s} {'ms/frame':>9s}")
    for row in table:
        print(f"{row['sequence']:22s} {row['method']:72s} {row['t_err_pct']:8.2f} {row['r_err_deg_per_100m']:15.2f} "
              f"{row['ate_se3_m']:8.2f} {row['ms_per_frame']:9.1f}")
    print(PUBLISHED)
    save_json(args.out / "table2.json", {"rows": table, "published": PUBLISHED})
    print(f"wrote {args.out / 'table2.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
