"""One camera's SLAM: the robots' VO and place codes, then the map server's loops and pose graph.

``dslam slam --sequence DIR --out OUT`` (:func:`run_slam`) is what one robot and the server do
together, offline, for a user with one camera:

1. **Odometry**: the robots' keyframe VO (:func:`dslam.vo.robot.run_robot_vo`, the same code as
   ``dslam vo run``): pose net (shipped int8 by default), de-rotation of turning pairs, keyframe
   tracking with the depth net's depth; unreadable frames are bridged.
2. **Place codes** where a robot would send them: the pipeline makes a code every
   ``code_period`` frames (the robots' largest NetVLAD period, which they run at on a loaded
   machine), and the robots' :class:`~dslam.comm.policy.CodeGate` keeps those taken at least
   ``min_distance_m`` or ``min_rotation_deg`` (by the VO; ``dslam slam --code-distance /
   --code-rotation``, default the robots') from the last code kept. Only those frames are described, with the
   shipped NetVLAD through the robots' int8 encoder (:func:`dslam.runtime.models.load_place_describer`).
3. **Loops and the map**: :func:`dslam.server.merge.merge_offline` replays odometry and codes
   through the :class:`~dslam.server.merge.MapServer` with intra-robot loops, which asks for the
   candidates' images, verifies them with the pose CNN (each answer refined by direct alignment
   with the depth net's depth, and checked photometrically, as ``dslam merge`` does) and
   optimises the GTSAM pose graph (once more at the end, from the odometry and the loops).

Files in ``OUT``: ``vo.txt`` (the raw VO, KITTI poses), ``slam.txt`` (every frame after the
pose graph; the raw VO when no loop was verified), ``loops.json`` (every candidate with its fate
and, with ground truth, its true distance), ``codes.npy`` with ``codes.frames.npy`` (the place codes
the gate let through, as ``dslam place describe`` writes them: ``dslam merge --trajectories
r0=OUT/vo.txt --codes r0=OUT/codes.npy --sequences r0=SEQ`` replays the back end alone), ``slam.json`` (the figures below) and ``slam.png``
(top-down: ground truth, raw VO and SLAM, each SE(3)-aligned; with ground truth only).

``slam.json``: ``frames``, ``path_length_m`` (VO; ``path_length_true_m`` with ground truth),
``keyframes``, ``bridged``, ``codes`` / ``codes_skipped`` (by the gate, ``code_gate``), ``candidates``,
``loops_verified``, ``loops_rejected`` (verification or GNC) and ``rejection_reasons``, the
server's ``summary``; with ground truth (``poses.txt``): ``ate_raw_m`` and ``ate_slam_m`` (SE(3)
alignment, :func:`dslam.eval.trajectory.ate`), ``kitti_raw`` / ``kitti_slam`` (t_err %, r_err
deg/100 m, :func:`dslam.eval.odometry.kitti_odometry_error`; None on a path shorter than 100 m),
``false_loops_accepted`` (verified loops whose frames are more than 10 m apart in truth) and the
loop metrics of :mod:`dslam.eval.loops` (``loop_segments_closed``, ``candidate_precision``, ...).
"""
from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from dslam.comm.policy import CodeGate, CodeGateConfig
from dslam.server.merge import ServerConfig
from dslam.vo import DEFAULT_REFINE_ABOVE_DEG

__all__ = ["DEFAULT_CODE_PERIOD", "ROBOT", "SlamConfig", "gated_code_frames", "pipeline_code_frames", "run_slam"]

#: The pipeline's NetVLAD period N offline: the robots' largest (``AgentConfig.n_max``), the one
#: they ran at in the KITTI 00 demo on this machine (``agent.json``: N = 6).
DEFAULT_CODE_PERIOD = 6

#: The robot's name in the map server and in ``loops.json``.
ROBOT = "r0"


@dataclass(frozen=True)
class SlamConfig:
    """What :func:`run_slam` runs with.

    ``pose_model`` / ``pose_precision``: the VO's pose net (:func:`dslam.vo.robot.load_pose_estimator`;
    default the shipped int8 model); ``depth_model``: the keyframes' depth net (default shipped);
    ``refine_above_deg``: de-rotation threshold (None: never); ``camera``: which left camera;
    ``camera_height``: the VO's road-plane scale (:func:`dslam.vo.robot.ground_config_for`).
    ``place_model`` / ``place_precision``: the NetVLAD recognizer (default shipped) and its
    encoder's precision. ``code_period``: the pipeline's NetVLAD period; ``code_gate``: the
    robots' gate. ``verify_model``: the server's pose net for the loops (float, default shipped);
    ``verify_depth``: refine and check each loop with the depth net (``depth_model``) by direct
    alignment and the photometric check, as ``dslam merge`` does (:mod:`dslam.server.verify`,
    steps 0 and 3); False: the pose net's answers alone. ``server``: the map server's thresholds
    (intra-robot loops on).
    ``max_frames``: the first N frames only. ``threads``: torch / ONNX Runtime threads.
    """

    pose_model: Path | None = None
    pose_precision: str | None = None
    depth_model: Path | None = None
    refine_above_deg: float | None = DEFAULT_REFINE_ABOVE_DEG
    camera: str = "auto"
    camera_height: str | float | None = "auto"
    place_model: Path | None = None
    place_precision: str = "int8"
    code_period: int = DEFAULT_CODE_PERIOD
    code_gate: CodeGateConfig = CodeGateConfig()
    verify_model: Path | None = None
    verify_depth: bool = True
    server: ServerConfig = ServerConfig()
    max_frames: int | None = None
    threads: int = 1

    def __post_init__(self) -> None:
        if self.code_period < 1:
            raise ValueError(f"code period must be at least 1 frame, got {self.code_period}")
        if self.max_frames is not None and self.max_frames < 2:
            raise ValueError(f"--max-frames must be at least 2, got {self.max_frames}")
        if self.threads < 1:
            raise ValueError(f"threads must be at least 1, got {self.threads}")
        if not self.server.candidates.intra_robot:
            raise ValueError("one robot's SLAM needs intra-robot loops (CandidateConfig.intra_robot)")


def pipeline_code_frames(frames: int, period: int, skip: set[int] | frozenset[int] = frozenset()) -> list[int]:
    """The frames the robots' pipeline describes with a fixed NetVLAD period: its own rule
    (:func:`dslam.runtime.pipeline.place_frame_due`: multiples of ``period``, never a gap of
    ``2 period`` processed frames) over the frames it processes (those in ``skip``, handed over as
    unusable, are not)."""
    from dslam.runtime.pipeline import place_frame_due

    out, since = [], 0
    for frame in range(frames):
        if frame in skip:
            continue
        if place_frame_due(frame, period, since):
            out.append(frame)
            since = 0
        else:
            since += 1
    return out


def gated_code_frames(world_from_cam: np.ndarray, code_frames: list[int],
                      config: CodeGateConfig = CodeGateConfig()) -> tuple[list[int], int]:
    """``(sent, skipped)``: which of ``code_frames`` the robots' :class:`~dslam.comm.policy.CodeGate`
    sends, fed the VO poses frame by frame as an agent feeds it (the pose of a frame, then its code)."""
    gate = CodeGate(config)
    wanted = set(int(frame) for frame in code_frames)
    sent: list[int] = []
    for frame, pose in enumerate(np.asarray(world_from_cam)):
        sent += [f for f, _ in gate.on_pose(frame, pose)]
        if frame in wanted:
            sent += [f for f, _ in gate.on_code(frame, frame)]
    sent += [f for f, _ in gate.flush()]
    return sent, gate.skipped


def _path_length_m(poses: np.ndarray) -> float:
    return float(np.linalg.norm(np.diff(np.asarray(poses)[:, :3, 3], axis=0), axis=1).sum()) if len(poses) > 1 else 0.0


def _kitti_errors(gt: np.ndarray, est: np.ndarray) -> dict | None:
    from dslam.eval.odometry import NoSegmentsError, kitti_odometry_error

    try:
        result = kitti_odometry_error(gt, est)
    except NoSegmentsError:
        return None
    return {"t_err_pct": result.t_err_pct, "r_err_deg_per_100m": result.r_err_deg_per_100m, "segments": result.segments}


def run_slam(sequence_dir: str | Path, out_dir: str | Path, config: SlamConfig = SlamConfig(),
             log: Callable[[str], None] | None = None, progress: bool = False) -> dict:
    """``dslam slam``: run the three steps of the module docstring over ``sequence_dir`` (KITTI
    layout) and write the files into ``out_dir``; returns what ``slam.json`` holds.

    Raises ``FileNotFoundError`` / ``ValueError`` naming the path for a missing or malformed
    sequence (no folder, no ``calib.txt``, no images, counts that disagree). ``log``: called with
    one line per step.
    """
    import torch

    from dslam.data.trajectory import write_kitti_poses
    from dslam.eval.plots import save_json
    from dslam.place.describe import describe_sequence, save_descriptors
    from dslam.runtime.models import load_place_describer
    from dslam.server.merge import RobotInput, merge_offline
    from dslam.server.verify import estimator_from_pose_net
    from dslam.vo.cnn import load_pose_net
    from dslam.vo.robot import load_pose_estimator, open_for_pose, run_robot_vo

    say = log or (lambda line: None)
    sequence_dir, out = Path(sequence_dir), Path(out_dir)
    times: dict[str, float] = {}
    torch.set_num_threads(config.threads)
    pose = load_pose_estimator(config.pose_model, config.pose_precision, threads=config.threads)
    open_for_pose(sequence_dir, pose, config.camera)  # fail on a bad sequence before loading more models
    describer = load_place_describer(config.place_precision, config.place_model, threads=config.threads)
    verify_net = load_pose_net(config.verify_model)
    out.mkdir(parents=True, exist_ok=True)

    start = time.perf_counter()
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(desc=f"VO {sequence_dir.name}", unit="frame")
    vo = run_robot_vo(sequence_dir, pose, camera=config.camera, refine_above_deg=config.refine_above_deg,
                      depth_model=config.depth_model, max_frames=config.max_frames,
                      on_frame=None if bar is None else (lambda _: bar.update(1)), camera_height=config.camera_height)
    if bar is not None:
        bar.close()
    times["vo_s"] = time.perf_counter() - start
    sequence, result = vo.sequence, vo.result
    raw = result.world_from_cam
    frames = len(raw)
    say(f"VO: {frames} frames, {int(result.keyframe.sum())} keyframes, {len(result.bridged)} bridged "
        f"({times['vo_s']:.0f} s)")

    start = time.perf_counter()
    bridged = {frame for frame, _ in result.bridged}
    made = pipeline_code_frames(frames, config.code_period, bridged)
    sent, skipped = gated_code_frames(raw, made, config.code_gate)
    codes, code_frames = describe_sequence(sequence_dir, describer, camera=config.camera, frames=np.asarray(sent))
    times["codes_s"] = time.perf_counter() - start
    say(f"place codes: {len(made)} made (every {config.code_period} frames), {len(sent)} sent by the gate "
        f"({times['codes_s']:.0f} s)")

    start = time.perf_counter()
    from dslam.data.sequence import open_sequence

    verify_size = (verify_net.config.width, verify_net.config.height)
    images = open_sequence(sequence_dir, camera=config.camera, size=verify_size, load_right=False)
    # the VO's depth net (at its own size) refines and checks each loop, as in dslam merge
    depth = vo.depth.depth if config.verify_depth else None
    server_config = replace(config.server, code_dim=codes.shape[1], anchor=ROBOT)
    robot = RobotInput(raw, codes, code_frames, sequence.timestamps_s[:frames])
    server = merge_offline({ROBOT: robot}, lambda _robot, frame: images.frame(frame).left,
                           estimator_from_pose_net(verify_net), server_config, depth=depth, camera=images.camera)
    times["server_s"] = time.perf_counter() - start
    slam = server.common_trajectory(ROBOT)
    closed = slam is not None
    slam = raw if slam is None else slam
    summary = server.summary()
    statuses = summary["loops_by_status"]
    say(f"map server: {summary['candidates']} candidates, {statuses['verified']} verified, "
        f"{statuses['rejected'] + statuses['outlier']} rejected ({times['server_s']:.0f} s)")

    write_kitti_poses(out / "vo.txt", raw)
    write_kitti_poses(out / "slam.txt", slam)
    save_descriptors(out / "codes.npy", codes, code_frames)
    records = [record.to_dict() for record in server.loops]
    report: dict = {
        "sequence": str(sequence_dir),
        "frames": frames,
        "path_length_m": _path_length_m(raw),
        "keyframes": int(result.keyframe.sum()),
        "bridged": [{"frame": frame, "reason": reason} for frame, reason in result.bridged],
        "code_period": config.code_period,
        "code_gate": {"min_distance_m": config.code_gate.min_distance_m,
                      "min_rotation_deg": config.code_gate.min_rotation_deg},
        "codes_made": len(made),
        "codes": len(sent),
        "codes_skipped": skipped,
        "candidates": summary["candidates"],
        "loops_verified": statuses["verified"],
        "loops_rejected": statuses["rejected"] + statuses["outlier"],
        "loops_by_status": statuses,
        "rejection_reasons": summary["rejection_reasons"],
        "pose_graph_optimised": closed,
        "optimisations": summary["optimisations"],
        "vo_ground_scale": result.ground,
        "models": {"vo_pose_net": f"{pose.source} ({pose.runtime})", "depth_net": vo.depth.backend,
                   "place": f"{config.place_model or 'shipped netvlad.pt'} ({config.place_precision} encoder)",
                   "verify_pose_net": str(config.verify_model or "shipped posenet.pt (torch, fp32)"),
                   "verify_with_depth": config.verify_depth},
        "server_config": {"max_distance": config.server.candidates.max_distance,
                          "min_support": config.server.candidates.min_support,
                          "exclusion_frames": config.server.candidates.exclusion_frames},
        "files": {"vo": "vo.txt", "slam": "slam.txt", "loops": "loops.json"},
        "time_s": times,
    }
    if sequence.poses is not None:
        report.update(_with_ground_truth(sequence, raw, slam, records, out))
    save_json(out / "loops.json", {"loops": records})
    save_json(out / "slam.json", report)
    return report


def _with_ground_truth(sequence, raw: np.ndarray, slam: np.ndarray, records: list[dict], out: Path) -> dict:
    """The figures against ``poses.txt``; adds each loop record's ``truth`` and draws ``slam.png``."""
    from dslam.eval.loops import loop_metrics, scene_revisit_pairs
    from dslam.eval.plots import save_trajectory_figure
    from dslam.eval.report import FALSE_LOOP_DISTANCE_M, check_loops
    from dslam.eval.trajectory import ate

    truth = sequence.poses[: len(raw)]
    raw_ate, slam_ate = ate(truth, raw, "se3"), ate(truth, slam, "se3")
    checks = check_loops(records, {ROBOT: truth}).checks
    for record, check in zip(records, checks):
        record["truth"] = {"true_distance_m": check.true_distance_m, "false": check.false,
                           "translation_error_m": check.translation_error_m,
                           "rotation_error_deg": check.rotation_error_deg}
    pairs = scene_revisit_pairs({ROBOT: sequence.path}, {ROBOT: truth})
    metrics = loop_metrics(pairs, checks, {ROBOT: truth}, {ROBOT: raw})
    save_trajectory_figure(
        out / "slam.png",
        {f"raw VO (ATE {raw_ate.rmse_m:.2f} m)": raw_ate.alignment.est_poses_aligned,
         f"SLAM (ATE {slam_ate.rmse_m:.2f} m)": slam_ate.alignment.est_poses_aligned},
        truth,
        title=f"{sequence.name}: {sum(c.accepted for c in checks)} loops verified, each trajectory SE(3)-aligned",
    )
    return {
        "path_length_true_m": _path_length_m(truth),
        "ate_raw_m": raw_ate.rmse_m,
        "ate_slam_m": slam_ate.rmse_m,
        "ate_alignment": "SE(3) (rotation and translation, no scale), each trajectory on its own",
        "kitti_raw": _kitti_errors(truth, raw),
        "kitti_slam": _kitti_errors(truth, slam),
        "false_loops_accepted": sum(c.false and c.accepted for c in checks),
        "false_distance_m": FALSE_LOOP_DISTANCE_M,
        **metrics,
        "figure": "slam.png",
    }
