"""`dslam eval`: trajectory and place-recognition figures from files.

``dslam eval odometry --gt GT.txt|SEQ --est EST.txt [--align none|origin|se3|sim3]``
    KITTI t_err / r_err (the official devkit metric), ATE and RPE (evo). Files are KITTI (12 numbers
    a line, or 13 with a leading frame index) or TUM. ``--gt`` may also be a sequence folder of any
    layout (:func:`dslam.data.sequence.open_sequence`; e.g. EuRoC, whose ground truth the reader
    interpolates to the image times): its poses, one per frame, with the frames' times; an estimate
    of ``dslam vo run`` (one row per frame, possibly fewer with ``--max-frames``) pairs row by row,
    a TUM one by time. ``--align`` (default ``se3``, the usual choice
    for ATE) is applied to the estimate before every metric. A rigid alignment (none, origin,
    se3) does not change the KITTI metric, which is then computed on the estimate as given,
    exactly as the devkit does; ``sim3`` also corrects the scale, and the KITTI metric is then
    computed on the scale-corrected estimate. The output says which (``kitti_alignment``).

``dslam eval place --descriptors D.npy --poses P.txt [--radius 6] [--exclude 50] [--pairs F]``
    Loop-closure PR figures (see :mod:`dslam.eval.place` for the protocol). ``D.npy`` is (M, D)
    float; row k is frame ``D.frames.npy[k]`` when that file exists beside it, else frame k.
    Ground truth: poses within ``--radius`` metres, or the pair list given by ``--pairs``.

``dslam eval depth --sequence DIR [--depth-model NET] [--no-garg-crop] [--max-depth 80]``
    The depth net against a sequence's ground-truth depth (KITTI raw's projected lidar, the
    simulator's depth maps): Eigen et al.'s abs_rel, sq_rel, RMSE, RMSE log and delta < 1.25^k,
    at the net's own metric scale and median-scaled per frame (:mod:`dslam.eval.depth`).

``dslam eval relative-pose --sequence DIR [--model POSENET] [--distances 1 2 ... 8]``
    The pose CNN on frame pairs a chosen distance apart (both orders), errors against the ground
    truth per displacement (see :mod:`dslam.eval.relative_pose`): the wide baselines the server meets.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

ALIGNMENTS = ("none", "origin", "se3", "sim3")

ODOMETRY_DESCRIPTION = (
    "KITTI t_err/r_err (the official devkit metric), ATE and RPE (evo) of an estimated trajectory. "
    "--align (default se3) is applied to the estimate before every metric; rigid alignments leave the "
    "KITTI metric as the devkit computes it, sim3 also corrects the scale first (kitti_alignment in the output)."
)
PLACE_DESCRIPTION = (
    "Loop-closure PR curve, AUC (step-wise), recall at 100% precision, max F1 and recall@1. Each query "
    "retrieves its best frame among earlier frames outside the exclusion window; see dslam.eval.place."
)


def register(subparsers) -> None:
    parser = subparsers.add_parser("eval", help="evaluate trajectories (KITTI metric, ATE, RPE) and place recognition")
    sub = parser.add_subparsers(dest="eval_command", required=True, metavar="WHAT")

    odo = sub.add_parser(
        "odometry",
        help="KITTI t_err/r_err, ATE and RPE of an estimated trajectory",
        description=ODOMETRY_DESCRIPTION,
    )
    odo.add_argument("--gt", required=True, type=Path,
                     help="ground-truth trajectory (KITTI or TUM), or a sequence folder whose poses are the ground truth "
                          "(any layout: KITTI, EuRoC, KITTI raw with oxts)")
    odo.add_argument("--layout", choices=("auto", "kitti", "euroc", "kitti-raw"), default="auto",
                     help="layout of a --gt sequence folder (default auto: detected)")
    odo.add_argument("--est", required=True, type=Path, help="estimated trajectory (KITTI, KITTI with index, or TUM)")
    odo.add_argument(
        "--align",
        choices=ALIGNMENTS,
        default="se3",
        help="alignment of the estimate before all metrics (default se3; sim3 for monocular scale)",
    )
    odo.add_argument("--rpe-delta", type=float, default=1, help="RPE pair spacing (default 1)")
    odo.add_argument("--rpe-unit", choices=("frames", "m"), default="frames", help="unit of --rpe-delta")
    odo.add_argument(
        "--max-time-diff", type=float, default=0.01, help="seconds; pairing tolerance of TUM timestamps"
    )
    odo.add_argument("--json", action="store_true", help="print one JSON object")
    odo.add_argument("--plot", type=Path, metavar="DIR", help="write figures (PNG + JSON) and the aligned estimate here")
    odo.set_defaults(func=run_odometry)

    place = sub.add_parser(
        "place",
        help="place-recognition PR curve, AUC, recall@100%% precision, max F1, recall@1",
        description=PLACE_DESCRIPTION,
    )
    place.add_argument("--descriptors", required=True, type=Path, help="(M, D) float .npy; frames in D.frames.npy")
    place.add_argument("--poses", required=True, type=Path, help="poses of the sequence (KITTI or TUM)")
    place.add_argument("--radius", type=float, default=6.0, help="metres; same place within this distance")
    place.add_argument("--exclude", type=int, default=50, help="recent frames a query may not match (default 50)")
    place.add_argument("--pairs", type=Path, help="loop pair list ('query ref' a line) instead of --radius")
    place.add_argument("--metric", choices=("cosine", "l2"), default="cosine", help="descriptor similarity")
    place.add_argument("--json", action="store_true", help="print one JSON object")
    place.add_argument("--plot", type=Path, metavar="DIR", help="write the PR figure (PNG + JSON) here")
    place.set_defaults(func=run_place)

    _register_relative(sub)
    depth = sub.add_parser("depth", help="depth-net errors against ground-truth depth (Eigen et al.'s metrics)",
                           description="Eigen et al.'s depth metrics of the depth net on the frames of a sequence with "
                                       "ground-truth depth, at the net's native metric scale and median-scaled per frame; "
                                       "see dslam.eval.depth for the protocol.")
    depth.add_argument("--sequence", required=True, type=Path,
                       help="sequence with depth: a KITTI raw drive (proj_depth/), or a KITTI-layout folder with depth/")
    depth.add_argument("--layout", choices=("auto", "kitti", "euroc", "kitti-raw"), default="auto",
                       help="layout of --sequence (default auto: detected)")
    depth.add_argument("--depth-model", type=Path, help="depth net (.pt or int8 .onnx; default: the shipped depthnet.pt)")
    depth.add_argument("--min-depth", type=float, default=1e-3, help="metres; ground truth at or below is ignored")
    depth.add_argument("--max-depth", type=float, default=80.0, help="metres; ground truth beyond is ignored (default 80)")
    depth.add_argument("--no-garg-crop", action="store_true",
                       help="score every pixel with a ground truth, not only Garg et al.'s box (the KITTI standard)")
    depth.add_argument("--max-frames", type=int, help="the first N frames only")
    depth.add_argument("--no-calibration", action="store_true",
                       help="the net's raw depth, without its card's calibration (depth_scale, depth_calibration curve)")
    depth.add_argument("--json", action="store_true", help="print one JSON object")
    depth.set_defaults(func=run_depth)
    loops = sub.add_parser("loops", help="loop metrics of a demo run: revisit stretches closed, candidate "
                                         "precision / recall, pooled raw-VO ATE (dslam.eval.loops)")
    loops.add_argument("--run", required=True, type=Path, help="a dslam demo output folder (scene/, agents/, server/)")
    loops.add_argument("--pairs", type=Path, help="loop pair list in the route's frame numbers (default: the KITTI "
                                                  "route's loop_pairs_NN.txt when found, else 6 m from the positions)")
    loops.add_argument("--json", action="store_true", help="print one JSON object (the stretches included)")
    loops.set_defaults(func=run_loops)


def run_loops(args: argparse.Namespace) -> int:
    import json

    from dslam.eval.loops import demo_run_files, run_loop_metrics

    metrics = run_loop_metrics(demo_run_files(args.run), args.pairs)
    if args.json:
        print(json.dumps(metrics))
        return 0
    segments = metrics["loop_segments"]

    def share(value):
        return "n/a" if value is None else f"{value:.0%}"

    print(f"loop metrics of {args.run} (revisits from {segments['revisits_from']})")
    print(f"  raw VO ATE pooled over the robots (each SE(3)-aligned on its own): {metrics['ate_pooled_single_m']:.2f} m")
    print(f"  revisit stretches closed: {metrics['loop_segments_closed_count']} of {metrics['loop_segments_total']} "
          f"({share(metrics['loop_segments_closed'])}); candidates {segments['candidates']}, precision "
          f"{share(metrics['candidate_precision'])}, stretches with a candidate {share(metrics['candidate_recall'])}")
    for stretch in segments["stretches"]:
        print(f"  {stretch['robot_query']} {stretch['query_frames'][0]}-{stretch['query_frames'][1]} on "
              f"{stretch['robot_ref']} {stretch['ref_frames'][0]}-{stretch['ref_frames'][1]}: "
              + (f"closed by loops {stretch['verified_loops']}" if stretch["closed"] else "open"))
    return 0


RELATIVE_DESCRIPTION = (
    "Run the pose CNN on frame pairs of one sequence whose camera centres are a chosen distance apart "
    "(forward and backward), and report translation and rotation errors against the displacement."
)


def _register_relative(sub) -> None:
    rel = sub.add_parser("relative-pose", help="pose-CNN errors against displacement (wide baselines)",
                         description=RELATIVE_DESCRIPTION)
    rel.add_argument("--sequence", required=True, type=Path, help="sequence folder (KITTI layout, with poses)")
    rel.add_argument("--model", type=Path, help="pose-net file (default: the shipped weights)")
    rel.add_argument("--distances", type=float, nargs="+", default=[1, 2, 3, 4, 5, 6, 7, 8], metavar="M",
                     help="displacements in metres to draw pairs at (default 1..8)")
    rel.add_argument("--per-distance", type=int, default=40, help="pairs per displacement (default 40)")
    rel.add_argument("--tolerance", type=float, default=0.25, help="metres around each displacement (default 0.25)")
    rel.add_argument("--seed", type=int, default=0, help="seed of the pair draw (default 0)")
    rel.add_argument("--refine-rotation", type=float, metavar="DEG",
                     help="refine pairs turning more than DEG degrees by de-rotation, as `dslam vo run` does "
                          "(default: the net's first answers)")
    rel.add_argument("--direct", action="store_true",
                     help="refine each answer by direct image alignment with the depth net's depth of the first "
                          "frame, as `dslam vo run` does (dslam.vo.direct)")
    rel.add_argument("--depth-model", type=Path, help="depth net for --direct (default: the shipped depthnet.pt)")
    rel.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    rel.add_argument("--json", action="store_true", help="print one JSON object")
    rel.set_defaults(func=run_relative_pose)


def run_relative_pose(args: argparse.Namespace) -> int:
    import numpy as np
    import torch

    from dslam.eval.relative_pose import pairs_by_displacement, relative_pose_errors, summarise_by_displacement
    from dslam.vo.cnn import load_pose_net, open_sequence_for, pose_between, refining

    if args.depth_model is not None and not args.direct:
        raise ValueError("--depth-model applies with --direct only")
    torch.set_num_threads(args.threads)
    net = load_pose_net(args.model)
    sequence = open_sequence_for(net, args.sequence)
    if sequence.poses is None:
        raise ValueError(f"{args.sequence}: no ground-truth poses to compare with")
    pairs = pairs_by_displacement(sequence.poses, args.distances, args.per_distance, args.tolerance, seed=args.seed)
    if len(pairs) == 0:
        raise ValueError(f"{args.sequence}: no frame pairs at displacements {args.distances} m")
    cache: dict[int, np.ndarray] = {}

    def image(index: int) -> np.ndarray:
        if index not in cache:
            cache[index] = sequence.frame(index).left
        return cache[index]

    estimate = lambda image_a, image_b: pose_between(net, image_a, image_b)  # noqa: E731
    if args.refine_rotation is not None:
        estimate = refining(estimate, sequence.camera, args.refine_rotation)
    kept: list[bool] = []
    if args.direct:
        from dslam.vo.direct import DirectRefiner

        refiner = DirectRefiner.load(sequence.camera, args.depth_model)
        first = estimate

        def estimate(image_a: np.ndarray, image_b: np.ndarray) -> np.ndarray:
            result = refiner(image_a, image_b, first(image_a, image_b))
            kept.append(result.accepted)
            return result.a_from_b
    errors = relative_pose_errors(sequence.poses, pairs, lambda i, j: estimate(image(i), image(j)))
    half = float(np.median(np.diff(sorted(args.distances)))) / 2 if len(args.distances) > 1 else 0.5
    edges = [d - half for d in sorted(args.distances)] + [sorted(args.distances)[-1] + half]
    by_direction = {d: summarise_by_displacement(errors, edges, d) for d in ("both", "forward", "backward")}
    report = {"sequence": str(args.sequence), "model": str(args.model or "shipped"), "pairs": int(len(pairs)),
              "refine_above_deg": args.refine_rotation, "direct": bool(args.direct),
              "direct_kept_pairs": int(sum(kept)) if args.direct else None,
              "bins": [b.to_dict() for b in by_direction["both"]],
              "forward_bins": [b.to_dict() for b in by_direction["forward"]],
              "backward_bins": [b.to_dict() for b in by_direction["backward"]]}
    if args.json:
        print(json.dumps(report, allow_nan=False))
        return 0
    for direction, bins in by_direction.items():
        label = {"both": "forward and backward", "forward": "forward only (second frame later)",
                 "backward": "backward only (second frame earlier)"}[direction]
        print(f"{args.sequence}: {sum(b.pairs for b in bins)} pairs, {label}")
        print(f"  {'displacement m':>15} {'pairs':>5} {'t err m':>8} {'t err %':>8} {'p90 %':>6} {'r err deg':>9} {'p90 deg':>7}")
        for b in bins:
            print(f"  {b.low_m:6.2f}-{b.high_m:<6.2f}  {b.pairs:5d} {b.median_translation_error_m:8.3f} "
                  f"{100 * b.median_relative_translation_error:8.1f} {100 * b.p90_relative_translation_error:6.1f} "
                  f"{b.median_rotation_error_deg:9.2f} {b.p90_rotation_error_deg:7.2f}")
    return 0


def run_depth(args: argparse.Namespace) -> int:
    from dslam.data.kitti import NETWORK_INPUT_SIZE
    from dslam.data.sequence import open_sequence
    from dslam.data.view import network_view
    from dslam.eval.depth import evaluate_depth
    from dslam.vo.depth_calibration import DepthCalibration
    from dslam.vo.direct import DirectRefiner

    sequence = open_sequence(args.sequence, layout=args.layout, load_right=False, load_depth=True)
    options = {"calibration": DepthCalibration()} if args.no_calibration else {}
    refiner = DirectRefiner.load(network_view(sequence.native_camera, NETWORK_INPUT_SIZE).camera, args.depth_model,
                                 **options)
    calibration = refiner.calibration
    calibrated = ("none" if calibration.identity else
                  ", ".join(part for part in (f"x{calibration.scale:g}" if calibration.scale != 1.0 else "",
                                              f"curve of {len(calibration.knots_m)} knots" if calibration.knots_m else "")
                            if part))
    result = evaluate_depth(sequence, refiner.depth, NETWORK_INPUT_SIZE, min_depth_m=args.min_depth,
                            max_depth_m=args.max_depth, garg_crop=not args.no_garg_crop, max_frames=args.max_frames)
    report = {"sequence": str(args.sequence), "layout": sequence.layout, "depth_model": str(args.depth_model or "shipped"),
              "depth_size": list(refiner.depth_size), "calibration": calibrated, **result.to_dict()}
    if args.json:
        print(json.dumps(report, allow_nan=False))
        return 0
    print(f"{args.sequence}: depth net ({report['depth_model']}, {refiner.depth_size[0]}x{refiner.depth_size[1]}, "
          f"calibration: {calibrated}) on "
          f"{result.native.frames} frames, {result.native.pixels} ground-truth pixels in ({args.min_depth:g}, "
          f"{args.max_depth:g}] m{', Garg crop' if result.garg_crop else ''}; mean over frames")
    print(f"  {'':15s} {'abs_rel':>8s} {'sq_rel':>8s} {'rmse m':>8s} {'rmse log':>9s} {'d<1.25':>7s} {'d<1.25^2':>9s} "
          f"{'d<1.25^3':>9s}")
    for name, metrics in (("native scale", result.native), ("median-scaled", result.median_scaled)):
        print(f"  {name:15s} {metrics.abs_rel:8.3f} {metrics.sq_rel:8.3f} {metrics.rmse_m:8.3f} {metrics.rmse_log:9.3f} "
              f"{metrics.delta1:7.3f} {metrics.delta2:9.3f} {metrics.delta3:9.3f}")
    print(f"  per-frame scale median(truth) / median(net): median {report['scale_ratio_median']:.3f} "
          f"(mean {report['scale_ratio_mean']:.3f} +- {report['scale_ratio_std']:.3f})")
    return 0


def _print_table(title: str, rows: list[tuple[str, str]]) -> None:
    print(title)
    width = max(len(name) for name, _ in rows)
    for name, value in rows:
        print(f"  {name:<{width}}  {value}")


def _sequence_ground_truth(folder: Path, layout: str):
    """``(Trajectory of the sequence's poses with its frame times, notes)`` of a sequence folder."""
    from dslam.data.sequence import open_sequence
    from dslam.data.trajectory import Trajectory

    sequence = open_sequence(folder, layout=layout, load_right=False)
    if sequence.poses is None:
        raise ValueError(f"{folder}: this {sequence.layout} sequence has no ground-truth poses")
    notes = {"sequence": str(folder), "layout": sequence.layout, "frames": len(sequence), "notes": list(sequence.notes)}
    return Trajectory(sequence.poses, timestamps=sequence.timestamps_s), notes


def run_odometry(args: argparse.Namespace) -> int:
    from dslam.data.trajectory import Trajectory, read_trajectory, write_kitti_poses, write_tum
    from dslam.eval.odometry import NoSegmentsError, kitti_odometry_error
    from dslam.eval.trajectory import Alignment, align_poses, ate, match_trajectories, rpe

    ground_truth_notes = None
    if args.gt.is_dir():
        gt, ground_truth_notes = _sequence_ground_truth(args.gt, args.layout)
    else:
        gt = read_trajectory(args.gt)
    est = read_trajectory(args.est)
    if ground_truth_notes is not None and est.frame_indices is None and est.timestamps is None and len(est) < len(gt):
        gt = Trajectory(gt.poses[: len(est)], gt.timestamps[: len(est)])  # a run with --max-frames
    matched = match_trajectories(gt, est, max_time_diff_s=args.max_time_diff)
    alignment = Alignment(args.align)
    aligned = align_poses(matched.gt_poses, matched.est_poses, alignment)

    # Rigid alignments leave the KITTI metric unchanged: use the estimate as given, like the devkit.
    kitti_alignment = "sim3" if alignment is Alignment.SIM3 else "none"
    kitti_est = aligned.est_poses_aligned if alignment is Alignment.SIM3 else matched.est_poses
    try:
        kitti = kitti_odometry_error(matched.gt_poses, kitti_est)
        kitti_note = None
    except NoSegmentsError as err:
        kitti, kitti_note = None, str(err)
    ate_result = ate(matched.gt_poses, matched.est_poses, alignment)
    rpe_result = rpe(matched.gt_poses, matched.est_poses, args.rpe_delta, args.rpe_unit, alignment)

    report = {
        "gt": str(args.gt),
        "est": str(args.est),
        "poses": int(len(matched.gt_poses)),
        "pairing": matched.method,
        "alignment": alignment.value,
        "alignment_scale": aligned.scale,
        "kitti_alignment": kitti_alignment,
        "t_err_pct": kitti.t_err_pct if kitti else None,
        "r_err_deg_per_100m": kitti.r_err_deg_per_100m if kitti else None,
        "segments": kitti.segments if kitti else 0,
        "per_length": [row.to_dict() for row in kitti.per_length] if kitti else [],
        "ate_m": ate_result.rmse_m,
        "ate": ate_result.to_dict(),
        "rpe": rpe_result.to_dict(),
    }
    if ground_truth_notes is not None:
        report["ground_truth"] = ground_truth_notes
    if kitti_note:
        report["kitti_note"] = kitti_note
    if matched.method != "rows":
        report["pairing_note"] = (
            f"poses paired by {matched.method.replace('_', ' ')}; KITTI segments start every 10 paired rows"
        )

    if args.plot:
        from dslam.eval.plots import save_json, save_per_length_figure, save_trajectory_figure

        out = Path(args.plot)
        label = f"estimate ({alignment.value})"
        files = {"trajectory": save_trajectory_figure(out / "trajectory.png", {label: aligned.est_poses_aligned}, matched.gt_poses)}
        if kitti:
            files["per_length"] = save_per_length_figure(
                out / "per_length_errors.png", {"estimate": kitti}, title=f"KITTI errors (alignment {kitti_alignment})"
            )
        if est.timestamps is not None:
            files["est_aligned"] = write_tum(out / "est_aligned.txt", aligned.est_poses_aligned, est.timestamps[matched.est_rows])
        else:
            files["est_aligned"] = write_kitti_poses(out / "est_aligned.txt", aligned.est_poses_aligned, est.frame_indices)
        report["files"] = {key: str(path) for key, path in files.items()}
        save_json(out / "odometry.json", report)

    if args.json:
        print(json.dumps(report, allow_nan=False))
        return 0
    rows = []
    if kitti:
        rows += [
            ("KITTI t_err", f"{kitti.t_err_pct:.3f} %  ({kitti.segments} segments, alignment {kitti_alignment})"),
            ("KITTI r_err", f"{kitti.r_err_deg_per_100m:.3f} deg/100 m"),
        ]
    else:
        rows.append(("KITTI t_err/r_err", f"n/a: {kitti_note}"))
    rows += [
        ("ATE rmse", f"{ate_result.rmse_m:.3f} m  (mean {ate_result.stats_m.mean:.3f}, max {ate_result.stats_m.max:.3f})"),
        (
            "RPE trans rmse",
            f"{rpe_result.trans_m.rmse:.4f} m  (delta {rpe_result.delta:g} {rpe_result.delta_unit}, {rpe_result.pairs} pairs)",
        ),
        ("RPE rot rmse", f"{rpe_result.rot_deg.rmse:.4f} deg"),
    ]
    for note in (ground_truth_notes or {}).get("notes", []):
        print(f"ground truth: {note}")
    _print_table(
        f"{args.est} vs {args.gt}: {report['poses']} poses paired by {matched.method}, "
        f"alignment {alignment.value} (scale {aligned.scale:.4f})",
        rows,
    )
    if kitti:
        print("  per length:  length_m  segments  t_err_%  r_err_deg/100m")
        for row in kitti.per_length:
            print(f"              {row.length_m:8.0f}  {row.segments:8d}  {row.t_err_pct:7.3f}  {row.r_err_deg_per_100m:14.3f}")
    return 0


def _load_descriptors(path: Path):
    import numpy as np

    if not path.is_file():
        raise FileNotFoundError(f"descriptor file not found: {path}")
    try:
        descriptors = np.load(path, allow_pickle=False)
    except ValueError as err:
        raise ValueError(f"{path}: not a numpy .npy array ({err})") from None
    if descriptors.ndim != 2 or 0 in descriptors.shape:
        raise ValueError(f"{path}: descriptors must be a non-empty (M, D) array, got shape {descriptors.shape}")
    if not np.issubdtype(descriptors.dtype, np.floating):
        raise ValueError(f"{path}: descriptors must be floating point, got {descriptors.dtype}")
    finite = np.isfinite(descriptors).all(axis=1)
    if not finite.all():
        raise ValueError(f"{path}: descriptor row {int(np.flatnonzero(~finite)[0])} contains NaN or inf")

    frames_path = path.with_suffix(".frames.npy")
    if not frames_path.is_file():
        return descriptors, np.arange(len(descriptors)), None
    try:
        frames = np.load(frames_path, allow_pickle=False)
    except ValueError as err:
        raise ValueError(f"{frames_path}: not a numpy .npy array ({err})") from None
    if frames.shape != (len(descriptors),):
        raise ValueError(
            f"{frames_path}: {len(descriptors)} descriptors in {path.name} but frame indices of shape {frames.shape}"
        )
    if not np.issubdtype(frames.dtype, np.integer):
        raise ValueError(f"{frames_path}: frame indices must be integers, got {frames.dtype}")
    return descriptors, frames.astype(np.int64), frames_path


def run_place(args: argparse.Namespace) -> int:
    import numpy as np

    from dslam.data.trajectory import read_trajectory
    from dslam.eval.place import (
        LoopGroundTruth,
        evaluate_place_recognition,
        loop_ground_truth_from_positions,
        read_loop_pairs,
    )

    descriptors, frames, frames_path = _load_descriptors(args.descriptors)
    poses = read_trajectory(args.poses)
    frame_ids = poses.frame_indices if poses.frame_indices is not None else np.arange(len(poses))
    if np.any(np.diff(frame_ids) <= 0):
        raise ValueError(f"{args.poses}: frame indices must increase from line to line")
    known = np.isin(frames, frame_ids)
    if not known.all():
        bad = int(frames[~known][0])
        raise ValueError(
            f"{frames_path or args.descriptors}: frame {bad} is not among the {len(poses)} poses of {args.poses} "
            f"(frames {int(frame_ids[0])}..{int(frame_ids[-1])})"
        )
    if args.pairs:
        truth = read_loop_pairs(args.pairs)
    else:
        by_row = loop_ground_truth_from_positions(poses.positions_xyz, radius_m=args.radius)
        truth = LoopGroundTruth.from_pairs(frame_ids[by_row.pairs], source=by_row.source)
    result = evaluate_place_recognition(descriptors, frames, truth, exclude_frames=args.exclude, metric=args.metric)

    report = {
        "descriptors": str(args.descriptors),
        "frames": str(frames_path) if frames_path else "rows are frames 0..M-1",
        "poses": str(args.poses),
        "descriptor_count": int(len(descriptors)),
        "descriptor_dim": int(descriptors.shape[1]),
        **result.to_dict(),
    }
    if args.plot:
        from dslam.eval.plots import save_pr_figure

        label = args.descriptors.stem
        report["files"] = {"pr_curve": str(save_pr_figure(Path(args.plot) / "pr_curve.png", {label: result}))}

    if args.json:
        print(json.dumps(report, allow_nan=False))
        return 0
    _print_table(
        f"{args.descriptors}: {result.queries} queries, {result.positives} with a true loop "
        f"(ground truth: {result.ground_truth}; exclusion {result.exclude_frames} frames; {result.metric})",
        [
            ("AUC (step-wise)", f"{result.auc:.4f}"),
            ("recall @ 100% precision", f"{result.recall_at_100_precision:.4f}"),
            ("max F1", f"{result.max_f1:.4f}"),
            ("recall@1", f"{result.recall_at_1:.4f}"),
        ],
    )
    return 0
