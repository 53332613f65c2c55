"""Evaluation of a multi-robot run from the files its processes wrote, its figures and its report.

A run is what ``dslam demo`` (or ``dslam server`` + ``dslam agent`` by hand) leaves on disk:

* per robot, its **scene folder** (KITTI layout from :mod:`dslam.sim`): ``poses.txt`` (ground
  truth ``origin_from_cam``, first frame = identity) and ``world_from_origin.txt`` (where that
  origin sits in the simulator's world frame);
* per robot, its **agent folder** (:mod:`dslam.agent`): ``odometry.txt`` (its raw VO,
  ``origin_from_cam``), ``agent.json`` (``pipeline`` = Table I figures) and ``traffic.json``;
* the **server folder** (:mod:`dslam.server.node`): ``robot_<id>_merged.txt`` (the robot's
  trajectory in the common frame = the anchor robot's origin, only for robots that joined),
  ``loops.json`` (every loop candidate and its fate), ``traffic.json`` and ``summary.json``.

Everything here is a plain function on those files or on arrays:

* :func:`single_robot_ate`: a robot's raw VO against its ground truth, SE(3)-aligned on its own;
* :func:`merged_ate`: the joined robots' common-frame trajectories against their ground truth in
  the world frame (``world_from_origin @ poses``), with **one** SE(3) alignment for all of them;
* :func:`check_loops`: each loop candidate against the ground truth; a loop is *false* when its
  two frames are more than ``false_distance_m`` (10 m) apart in truth;
* :func:`summarise_traffic`: bytes per message type and per robot, over time, counted where they
  were sent (every process's ``sent`` records: together, everything put on the network once);
* :func:`loop_payloads`: the bytes spent on the relative pose of each verified inter-robot loop
  (the two :class:`~dslam.comm.ImageReply` messages), against Cieslewski et al.'s stereo DSLAM;
* :func:`bytes_per_robot_km`: the traffic per kilometre driven by one robot, in all and per type;
* :func:`check_map_view`: a robot's final map view (``map_update.json``, the keyframe poses the
  server sent it) against the server's final merged trajectory: the largest deviation, which
  the map deltas keep within their tolerance (5 cm, 0.1 degree, :mod:`dslam.comm.mapview`);
* :func:`table1`: the pipeline figures of every robot next to the paper's Table I;
* :func:`evaluate_run` does all of it; :func:`run_metrics` flattens it for ``metrics.json``;
  :func:`save_merged_map_figure` (fig. 9), :func:`save_traffic_figure` (fig. 10) and
  :func:`write_report_html` draw and write it.

Poses are 4x4 ``world_from_cam``-style matrices (``a_from_b``: maps b's coordinates into a's);
distances in metres, times in seconds unless a name says ``_ms``.
"""
from __future__ import annotations

import html
import json
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from dslam.comm.traffic import TrafficLog
from dslam.eval.plots import new_figure, save_figure, save_json
from dslam.eval.trajectory import AlignmentResult, ate
from dslam.geometry import rotation_angle, se3_inverse

__all__ = [
    "CIESLEWSKI_N_KP",
    "FALSE_LOOP_DISTANCE_M",
    "MESSAGE_KINDS",
    "PAPER_TABLE1",
    "PAYLOAD_TARGET_BYTES",
    "LoopCheck",
    "LoopPayload",
    "LoopSummary",
    "MapViewCheck",
    "MergedAte",
    "RobotFiles",
    "RunEvaluation",
    "RunFiles",
    "TrafficSummary",
    "check_loops",
    "bytes_per_robot_km",
    "check_map_view",
    "cieslewski_query_bytes",
    "evaluate_run",
    "image_message_bytes",
    "loop_payloads",
    "merged_ate",
    "plot_merged_map",
    "plot_traffic",
    "run_metrics",
    "save_merged_map_figure",
    "save_single_robot_figure",
    "save_traffic_figure",
    "single_robot_ate",
    "summarise_traffic",
    "table1",
    "write_report_html",
]

#: Two frames further apart than this in truth do not show the same place: a loop between them is false.
FALSE_LOOP_DISTANCE_M = 10.0

#: The message types of :mod:`dslam.comm`, as traffic logs label them, in the order reports list them.
MESSAGE_KINDS = ("odometry", "odometry_batch", "compact_odometry_batch", "place_code", "image_request", "image_reply", "map_update", "map_delta",
                 "map_request", "ack", "heartbeat")

#: Keypoints per frame assumed for Cieslewski et al.'s stereo DSLAM: ORB-SLAM2's setting for KITTI.
CIESLEWSKI_N_KP = 2000

#: The issue's target for the relative-pose payload of one verified loop (bytes).
PAYLOAD_TARGET_BYTES = 15_000

#: The paper's Table I (ms; N at 20 fps): T0 place CNN, T1 pose CNN, T2 host VO, T3 host NetVLAD.
PAPER_TABLE1 = {"T0_ms": 66.0, "T1_ms": 3.0, "T2_ms": 10.0, "T3_ms": 354.0, "N": 8, "fps": 20.0}


# ------------------------------------------------------------------------------------------
# Files of a run


@dataclass(frozen=True)
class RobotFiles:
    """Where one robot's files are: ``robot`` is its id on the wire (``"r0"``), ``sequence`` its
    scene folder (``poses.txt``, ``world_from_origin.txt``), ``agent_dir`` its agent's outputs."""

    robot: str
    sequence: Path
    agent_dir: Path


@dataclass(frozen=True)
class RunFiles:
    """All files of one run: the robots' and the server's output folder."""

    robots: tuple[RobotFiles, ...]
    server_dir: Path

    def __post_init__(self) -> None:
        object.__setattr__(self, "robots", tuple(self.robots))
        ids = [r.robot for r in self.robots]
        if not ids:
            raise ValueError("RunFiles: no robots")
        if len(set(ids)) != len(ids):
            raise ValueError(f"RunFiles: robot ids must be unique, got {ids}")


def _read_poses(path: Path, what: str) -> np.ndarray:
    from dslam.data.trajectory import read_kitti_poses

    if not path.is_file():
        raise FileNotFoundError(f"{what}: no such file {path}")
    return read_kitti_poses(path).poses


def _read_json(path: Path, what: str):
    if not path.is_file():
        raise FileNotFoundError(f"{what}: no such file {path}")
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise ValueError(f"{what}: {path} is not valid JSON ({err})") from None


def _ground_truth(sequence: Path) -> tuple[np.ndarray, np.ndarray]:
    """``(origin_from_cam (N, 4, 4), world_from_origin (4, 4))`` of a scene folder."""
    poses = _read_poses(sequence / "poses.txt", f"ground truth of {sequence}")
    origin_file = sequence / "world_from_origin.txt"
    world_from_origin = _read_poses(origin_file, "robot origin")[0] if origin_file.is_file() else np.eye(4)
    return poses, world_from_origin


# ------------------------------------------------------------------------------------------
# Trajectory errors


def _prefix_pair(gt: np.ndarray, est: np.ndarray, what: str) -> tuple[np.ndarray, np.ndarray]:
    """The first ``len(est)`` ground-truth poses with the estimate (a run may stop early, never run long)."""
    if len(est) > len(gt):
        raise ValueError(f"{what}: the estimate has {len(est)} poses but the ground truth only {len(gt)}")
    return gt[: len(est)], est


def single_robot_ate(gt_origin_from_cam: np.ndarray, est_origin_from_cam: np.ndarray) -> float:
    """ATE (RMSE of camera-centre distances, m) of one robot's raw VO, SE(3)-aligned on its own.

    ``gt_origin_from_cam`` (N, 4, 4) and ``est_origin_from_cam`` (M, 4, 4), M <= N: row f is frame
    f; the first M ground-truth poses are compared.
    """
    gt, est = _prefix_pair(np.asarray(gt_origin_from_cam), np.asarray(est_origin_from_cam), "single-robot ATE")
    return ate(gt, est, "se3").rmse_m


@dataclass(frozen=True, eq=False)
class MergedAte:
    """ATE of the merged map: all joined robots under one SE(3) alignment.

    ``rmse_m``: over every pose of every joined robot; ``per_robot_rmse_m``: the same alignment's
    errors split by robot. ``world_from_common``: the alignment (common frame -> world).
    ``excluded``: robots left out because they never joined the common frame. ``None`` values
    with a ``note`` when no robot joined.
    """

    rmse_m: float | None
    per_robot_rmse_m: dict[str, float]
    world_from_common: np.ndarray | None
    joined: tuple[str, ...]
    excluded: tuple[str, ...]
    note: str = ""
    aligned: dict[str, np.ndarray] = field(default_factory=dict)

    def to_dict(self) -> dict:
        return {
            "rmse_m": self.rmse_m,
            "per_robot_rmse_m": dict(self.per_robot_rmse_m),
            "joined": list(self.joined),
            "excluded": list(self.excluded),
            "alignment": "one SE(3) for all joined robots",
            "world_from_common": None if self.world_from_common is None else self.world_from_common.tolist(),
            "note": self.note,
        }


def merged_ate(
    world_from_cam_gt: Mapping[str, np.ndarray], common_from_cam_est: Mapping[str, np.ndarray | None]
) -> MergedAte:
    """ATE of the robots' merged trajectories with ONE SE(3) alignment for all of them.

    ``world_from_cam_gt``: per robot, (N, 4, 4) ground truth in the world frame.
    ``common_from_cam_est``: per robot, (M, 4, 4) merged trajectory in the common frame, or
    ``None`` for a robot that never joined it (excluded, listed in ``excluded``). The poses of
    all joined robots are stacked and aligned together (evo's Umeyama, no scale), so a robot
    placed wrongly in the common frame shows up as error, as it would in the map.
    """
    unknown = set(common_from_cam_est) - set(world_from_cam_gt)
    if unknown:
        raise ValueError(f"merged ATE: no ground truth for robots {sorted(unknown)}")
    joined = tuple(r for r, est in common_from_cam_est.items() if est is not None and len(est) > 0)
    excluded = tuple(r for r in common_from_cam_est if r not in joined)
    if not joined:
        return MergedAte(None, {}, None, joined, excluded, note="no robot joined the common frame (no verified loop)")
    pairs = {r: _prefix_pair(np.asarray(world_from_cam_gt[r]), np.asarray(common_from_cam_est[r]), f"robot {r}")
             for r in joined}
    gt = np.concatenate([pairs[r][0] for r in joined])
    est = np.concatenate([pairs[r][1] for r in joined])
    try:
        result = ate(gt, est, "se3")
    except ValueError as err:
        return MergedAte(None, {}, None, joined, excluded, note=f"alignment failed: {err}")
    per_robot: dict[str, float] = {}
    aligned: dict[str, np.ndarray] = {}
    start = 0
    for robot in joined:
        n = len(pairs[robot][1])
        errors = result.errors_m[start:start + n]
        per_robot[robot] = float(np.sqrt(np.mean(errors**2)))
        aligned[robot] = result.alignment.est_poses_aligned[start:start + n]
        start += n
    note = "" if not excluded else f"robots {', '.join(excluded)} never joined the common frame and are excluded"
    return MergedAte(result.rmse_m, per_robot, _world_from_common(result.alignment), joined, excluded, note, aligned)


def _world_from_common(alignment: AlignmentResult) -> np.ndarray:
    return np.asarray(alignment.ref_from_est, dtype=float)


# ------------------------------------------------------------------------------------------
# Loops


@dataclass(frozen=True)
class LoopCheck:
    """One loop candidate against the ground truth.

    ``true_distance_m``: distance between the two frames' camera centres in truth; ``false``:
    that distance exceeds the threshold. ``translation_error_m`` / ``rotation_error_deg``: the
    estimated ``a_from_b`` (the verification's pose) against the true one (None when the
    candidate was never verified).
    """

    number: int
    robot_a: str
    frame_a: int
    robot_b: str
    frame_b: int
    inter_robot: bool
    status: str
    reason: str
    true_distance_m: float
    false: bool
    translation_error_m: float | None
    rotation_error_deg: float | None

    @property
    def accepted(self) -> bool:
        return self.status == "verified"

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass(frozen=True)
class LoopSummary:
    """Inter-robot loop counts (the server's definitions: rejected = refused by verification or
    switched off by GNC) and every candidate's check."""

    checks: tuple[LoopCheck, ...]
    false_distance_m: float

    def _inter(self, *statuses: str) -> list[LoopCheck]:
        return [c for c in self.checks if c.inter_robot and (not statuses or c.status in statuses)]

    @property
    def detected(self) -> int:
        return len(self._inter())

    @property
    def verified(self) -> int:
        return len(self._inter("verified"))

    @property
    def rejected(self) -> int:
        return len(self._inter("rejected", "outlier"))

    @property
    def false_accepted(self) -> int:
        """Accepted inter-robot loops whose frames are in truth further apart than the threshold."""
        return sum(c.false for c in self._inter("verified"))

    @property
    def true_rejected(self) -> int:
        """Inter-robot candidates that were true places and were rejected anyway."""
        return sum(not c.false for c in self._inter("rejected", "outlier"))

    def to_dict(self) -> dict:
        counts = {status: len(self._inter(status)) for status in ("verified", "rejected", "outlier", "dropped", "pending")}
        return {
            "inter_robot_detected": self.detected,
            "inter_robot_verified": self.verified,
            "inter_robot_rejected": self.rejected,
            "inter_robot_by_status": counts,
            "false_loops_accepted": self.false_accepted,
            "true_loops_rejected": self.true_rejected,
            "intra_robot_false_loops_accepted": sum(c.false and c.accepted for c in self.checks if not c.inter_robot),
            "intra_robot_candidates": sum(not c.inter_robot for c in self.checks),
            "false_distance_m": self.false_distance_m,
            "loops": [c.to_dict() for c in self.checks],
        }


def check_loops(
    loops: Sequence[Mapping], world_from_cam_gt: Mapping[str, np.ndarray], false_distance_m: float = FALSE_LOOP_DISTANCE_M
) -> LoopSummary:
    """Check every loop record of ``loops.json`` against the ground truth.

    ``loops``: the server's records (``robot_a``, ``frame_a``, ``robot_b``, ``frame_b``,
    ``inter_robot``, ``status``, ``reason``, optional ``verification.a_from_b``).
    ``world_from_cam_gt``: per robot id, (N, 4, 4) ground truth in one world frame. The true
    relative pose is ``inv(world_from_a) @ world_from_b``.
    """
    checks = []
    for record in loops:
        robot_a, robot_b = str(record["robot_a"]), str(record["robot_b"])
        frame_a, frame_b = int(record["frame_a"]), int(record["frame_b"])
        for robot, frame in ((robot_a, frame_a), (robot_b, frame_b)):
            if robot not in world_from_cam_gt:
                raise ValueError(f"loop {record.get('number')}: no ground truth for robot {robot!r}")
            if not 0 <= frame < len(world_from_cam_gt[robot]):
                raise ValueError(f"loop {record.get('number')}: frame {frame} outside robot {robot}'s "
                                 f"{len(world_from_cam_gt[robot])} ground-truth poses")
        world_from_a = np.asarray(world_from_cam_gt[robot_a][frame_a])
        world_from_b = np.asarray(world_from_cam_gt[robot_b][frame_b])
        true_a_from_b = se3_inverse(world_from_a) @ world_from_b
        distance = float(np.linalg.norm(true_a_from_b[:3, 3]))
        translation_error = rotation_error = None
        verification = record.get("verification")
        if verification and verification.get("a_from_b") is not None:
            est_a_from_b = np.asarray(verification["a_from_b"], dtype=float)
            error = se3_inverse(true_a_from_b) @ est_a_from_b
            translation_error = float(np.linalg.norm(error[:3, 3]))
            rotation_error = float(np.degrees(rotation_angle(error[:3, :3])))
        checks.append(LoopCheck(
            number=int(record.get("number", len(checks))), robot_a=robot_a, frame_a=frame_a, robot_b=robot_b,
            frame_b=frame_b, inter_robot=bool(record.get("inter_robot", robot_a != robot_b)),
            status=str(record["status"]), reason=str(record.get("reason", "")), true_distance_m=distance,
            false=distance > false_distance_m, translation_error_m=translation_error, rotation_error_deg=rotation_error,
        ))
    return LoopSummary(tuple(checks), float(false_distance_m))


# ------------------------------------------------------------------------------------------
# Traffic


@dataclass(frozen=True, eq=False)
class TrafficSummary:
    """Bytes on the network, counted where they were sent.

    ``bytes_by_kind`` / ``messages_by_kind``: totals per message type (every kind of
    :data:`MESSAGE_KINDS`, zeros included, plus any other label seen, e.g. ``error_reply``).
    ``bytes_by_robot``: per robot id (the robot a message is about: for acks, map updates and
    image requests the robot they go to), per kind. ``bin_start_s`` (T,): seconds since the first
    record; ``bytes_per_bin`` per kind (T,) with bins of ``bin_s`` seconds.
    """

    bytes_by_kind: dict[str, int]
    messages_by_kind: dict[str, int]
    bytes_by_robot: dict[str, dict[str, int]]
    bin_s: float
    bin_start_s: np.ndarray
    bytes_per_bin: dict[str, np.ndarray]

    @property
    def total_bytes(self) -> int:
        return int(sum(self.bytes_by_kind.values()))

    @property
    def duration_s(self) -> float:
        return float(len(self.bin_start_s) * self.bin_s)

    def to_dict(self) -> dict:
        return {
            "counted": "bytes of the encoded messages (header included) as sent by every process; "
                       "Zenoh framing and TCP/IP headers not included",
            "total_bytes": self.total_bytes,
            "bytes_by_kind": dict(self.bytes_by_kind),
            "messages_by_kind": dict(self.messages_by_kind),
            "bytes_by_robot": {r: dict(k) for r, k in self.bytes_by_robot.items()},
            "duration_s": self.duration_s,
            "mean_bytes_per_s": self.total_bytes / self.duration_s if self.duration_s > 0 else None,
        }


def summarise_traffic(logs: Iterable[TrafficLog]) -> TrafficSummary:
    """Merge the processes' traffic logs and count what each one **sent**.

    Each message is sent by exactly one process (the agents: odometry, codes, heartbeats, image
    replies; the server: image requests, map updates, acks), so the ``sent`` records of all
    processes together count every message put on the network once; resends are included.
    """
    logs = list(logs)
    if not logs:
        raise ValueError("summarise_traffic: no traffic logs")
    bin_s = logs[0].bin_s
    merged = TrafficLog.merged(logs, bin_s=bin_s)
    totals = merged.totals()["sent"]
    kinds = list(MESSAGE_KINDS) + sorted(set(totals["by_kind"]) - set(MESSAGE_KINDS))
    bytes_by_kind = {k: int(totals["by_kind"].get(k, {}).get("bytes", 0)) for k in kinds}
    messages_by_kind = {k: int(totals["by_kind"].get(k, {}).get("messages", 0)) for k in kinds}
    by_robot = {
        robot: {k: merged.total("sent", k, robot).size_bytes for k in kinds}
        for robot in totals["by_robot"]
    }
    start, rows = merged.series("sent", by="kind")
    offset = start[0] if len(start) else 0.0
    per_bin = {k: rows.get(k, np.zeros(len(start), dtype=np.int64)) for k in kinds}
    return TrafficSummary(bytes_by_kind, messages_by_kind, by_robot, bin_s, start - offset, per_bin)


# ------------------------------------------------------------------------------------------
# Bytes for a relative pose, against the anchors


def bytes_per_robot_km(traffic: TrafficSummary, path_length_m: Mapping[str, float]) -> dict:
    """Bytes per robot-kilometre (what the run sent, over the kilometres all its robots drove
    together): ``total`` and one entry per message type, with ``robot_km`` itself; None
    values when the robots did not move."""
    robot_km = float(sum(path_length_m.values())) / 1e3
    per = {kind: (count / robot_km if robot_km > 0 else None) for kind, count in traffic.bytes_by_kind.items()}
    return {"robot_km": robot_km, "total": traffic.total_bytes / robot_km if robot_km > 0 else None, **per}


@dataclass(frozen=True)
class MapViewCheck:
    """A robot's final map view against the server's final map: ``keyframes`` held, the view's
    ``version``, and the largest position (m) and rotation (degrees) deviation over them."""

    robot: str
    keyframes: int
    version: int
    max_distance_m: float
    max_angle_deg: float

    def to_dict(self) -> dict:
        return asdict(self)


def check_map_view(robot: str, map_view_path: Path, merged_common_from_cam: np.ndarray) -> MapViewCheck:
    """Compare ``map_update.json`` (an agent's final map view, :mod:`dslam.agent`) with the server's
    merged trajectory of that robot (every frame, common frame, ``robot_<id>_merged.txt``).
    Frames of the view beyond the merged trajectory raise ``ValueError``."""
    from dslam.comm.mapview import pose_deviation

    view = _read_json(Path(map_view_path), f"map view of robot {robot}")
    frames = np.asarray(view.get("frames", []), dtype=np.int64)
    rows = np.asarray(view.get("world_from_cam", []), dtype=float).reshape(-1, 3, 4)
    if len(rows) != len(frames):
        raise ValueError(f"{map_view_path}: {len(frames)} frames but {len(rows)} poses")
    if frames.size and frames.max() >= len(merged_common_from_cam):
        raise ValueError(f"{map_view_path}: frame {int(frames.max())} beyond the {len(merged_common_from_cam)} merged poses")
    poses = np.tile(np.eye(4), (len(rows), 1, 1))
    poses[:, :3, :] = rows
    distance, angle = pose_deviation(poses, np.asarray(merged_common_from_cam)[frames])
    return MapViewCheck(robot, int(frames.size), int(view.get("version", 0)),
                        float(distance.max()) if frames.size else 0.0, float(angle.max()) if frames.size else 0.0)


def cieslewski_query_bytes(n_kp: int = CIESLEWSKI_N_KP, word_ids: bool = False) -> int:
    """Bytes of one relative-pose query of Cieslewski et al.'s stereo DSLAM (ICRA 2018):
    ``9 + n_kp * 44`` with full ORB descriptors, ``9 + n_kp * 14`` with visual-word ids."""
    if n_kp < 0:
        raise ValueError(f"n_kp must be >= 0, got {n_kp}")
    return 9 + n_kp * (14 if word_ids else 44)


def image_message_bytes(sequence, robot: str, frame: int, image_format: str = "jpeg",
                        quality: int = 75) -> tuple[int, int]:
    """``(request_bytes, reply_bytes)``: the encoded :class:`~dslam.comm.ImageRequest` and
    :class:`~dslam.comm.ImageReply` for ``frame`` of ``robot``, exactly as the agent answers it
    (its left image at the network size 608x160, compressed with ``image_format`` / ``quality``).

    ``sequence``: the robot's scene folder, or that folder already opened with
    ``KittiSequence.open(folder, load_right=False, size=NETWORK_INPUT_SIZE)``.
    """
    from dslam.comm import ImageFormat, ImageReply, ImageRequest, encode
    from dslam.data.kitti import NETWORK_INPUT_SIZE, KittiSequence

    if not isinstance(sequence, KittiSequence):
        sequence = KittiSequence.open(sequence, load_right=False, size=NETWORK_INPUT_SIZE)
    fmt = ImageFormat.WEBP if image_format.lower() == "webp" else ImageFormat.JPEG
    image = sequence.frame(frame).left
    request = ImageRequest(robot=robot, frame=frame, image_format=fmt, quality=quality)
    reply = ImageReply(robot=robot, frame=frame, image=image, image_format=fmt, quality=quality)
    return len(encode(request)), len(encode(reply))


@dataclass(frozen=True)
class LoopPayload:
    """Bytes spent on the relative pose of one verified loop: the two images (request + reply each)."""

    number: int
    reply_bytes: tuple[int, int]
    request_bytes: tuple[int, int]

    @property
    def reply_total_bytes(self) -> int:
        return int(sum(self.reply_bytes))

    @property
    def total_bytes(self) -> int:
        return int(sum(self.reply_bytes) + sum(self.request_bytes))

    def to_dict(self) -> dict:
        return {"number": self.number, "image_reply_bytes": list(self.reply_bytes),
                "image_request_bytes": list(self.request_bytes), "image_replies_total_bytes": self.reply_total_bytes,
                "total_bytes": self.total_bytes}


def loop_payloads(loops: LoopSummary, sequences: Mapping[str, Path], image_format: str = "jpeg",
                  quality: int = 75) -> list[LoopPayload]:
    """The relative-pose payload of every verified inter-robot loop, re-encoded from the scene
    exactly as the agents sent it (see :func:`image_message_bytes`)."""
    from dslam.data.kitti import NETWORK_INPUT_SIZE, KittiSequence

    opened: dict[str, KittiSequence] = {}

    def sequence_of(robot: str) -> KittiSequence:
        if robot not in opened:
            opened[robot] = KittiSequence.open(sequences[robot], load_right=False, size=NETWORK_INPUT_SIZE)
        return opened[robot]

    payloads = []
    for check in loops.checks:
        if not (check.inter_robot and check.accepted):
            continue
        a = image_message_bytes(sequence_of(check.robot_a), check.robot_a, check.frame_a, image_format, quality)
        b = image_message_bytes(sequence_of(check.robot_b), check.robot_b, check.frame_b, image_format, quality)
        payloads.append(LoopPayload(check.number, (a[1], b[1]), (a[0], b[0])))
    return payloads


def _payload_summary(payloads: list[LoopPayload], traffic: TrafficSummary, loops: LoopSummary,
                     image_format: str, quality: int, n_kp: int) -> dict:
    replies = [p.reply_total_bytes for p in payloads]
    image_bytes = traffic.bytes_by_kind.get("image_reply", 0) + traffic.bytes_by_kind.get("image_request", 0)
    verified = sum(c.accepted for c in loops.checks)
    return {
        "what": "per verified inter-robot loop: the two ImageReply messages (header included) that carried "
                f"its images ({image_format} quality {quality}, 608x160)",
        "per_loop": [p.to_dict() for p in payloads],
        "median_bytes": float(np.median(replies)) if replies else None,
        "max_bytes": int(max(replies)) if replies else None,
        "target_bytes": PAYLOAD_TARGET_BYTES,
        "within_target": bool(max(p.total_bytes for p in payloads) <= PAYLOAD_TARGET_BYTES) if payloads else None,
        "within_target_what": "every loop's two replies plus its two requests at most target_bytes",
        "image_traffic_per_verified_loop_bytes": image_bytes / verified if verified else None,
        "image_traffic_per_verified_loop_what": "all image requests and replies of the run (rejected candidates "
                                                "included) over all verified loops, intra-robot ones included",
        "cieslewski": {
            "n_kp": n_kp,
            "n_kp_source": "ORB-SLAM2's 2000 ORB features per frame on KITTI",
            "orb_descriptors_bytes": cieslewski_query_bytes(n_kp, word_ids=False),
            "word_ids_bytes": cieslewski_query_bytes(n_kp, word_ids=True),
            "formula": "9 + n_kp * 44 (full ORB descriptors) or 9 + n_kp * 14 (word ids) bytes per query",
        },
    }


# ------------------------------------------------------------------------------------------
# Table I


_TABLE1_FIELDS = ("T0_ms", "T0_p95_ms", "T1_ms", "T1_p95_ms", "T2_ms", "T2_p95_ms", "T3_ms", "T3_p95_ms",
                  "Tf_ms", "N", "N_changes", "late_frames", "codes", "vo_latency_median_ms", "vo_latency_p95_ms")


def table1(agent_reports: Mapping[str, Mapping]) -> dict:
    """Table I per robot (median and p95 of T0..T3 in ms, T_f, the final N, late frames, VO
    latency, frames) from each ``agent.json``, next to :data:`PAPER_TABLE1`."""
    robots = {}
    for robot, report in agent_reports.items():
        figures = report.get("pipeline")
        if figures is None:
            raise ValueError(f"agent report of robot {robot}: no 'pipeline' figures")
        robots[robot] = {name: figures.get(name) for name in _TABLE1_FIELDS}
        robots[robot]["frames"] = report.get("frames")
        robots[robot]["fps"] = 1e3 / figures["Tf_ms"] if figures.get("Tf_ms") else None
        robots[robot]["stages"] = report.get("stages", {})
    return {"robots": robots, "paper": dict(PAPER_TABLE1),
            "stages": {"T0": "place CNN (accelerator)", "T1": "pose CNN (accelerator)",
                       "T2": "host VO (pre-processing + pose composition)", "T3": "host NetVLAD (VLAD + PCA)"}}


# ------------------------------------------------------------------------------------------
# The whole run


@dataclass(frozen=True, eq=False)
class RunEvaluation:
    """Everything :func:`evaluate_run` measured (see the module docstring for each part)."""

    robots: tuple[str, ...]
    ate_single_m: dict[str, float]
    path_length_m: dict[str, float]
    frames: dict[str, int]
    world_from_cam_gt: dict[str, np.ndarray]
    merged: MergedAte
    loops: LoopSummary
    traffic: TrafficSummary
    payloads: dict
    table1: dict
    server_summary: dict
    agents: dict[str, dict]
    map_views: dict[str, MapViewCheck] = field(default_factory=dict)


def evaluate_run(files: RunFiles, image_format: str = "jpeg", image_quality: int = 75,
                 false_distance_m: float = FALSE_LOOP_DISTANCE_M, n_kp: int = CIESLEWSKI_N_KP) -> RunEvaluation:
    """Evaluate a run from its files (see the module docstring for what is read).

    ``image_format`` / ``image_quality``: what the server asked the robots for (to re-encode the
    loops' images exactly). Raises ``FileNotFoundError`` naming any missing file.
    """
    server = Path(files.server_dir)
    gt_world: dict[str, np.ndarray] = {}
    ate_single: dict[str, float] = {}
    path_length: dict[str, float] = {}
    frames: dict[str, int] = {}
    agents: dict[str, dict] = {}
    merged_est: dict[str, np.ndarray | None] = {}
    logs = [TrafficLog.load(_existing(server / "traffic.json", "server traffic"))]
    for robot in files.robots:
        origin_from_cam, world_from_origin = _ground_truth(Path(robot.sequence))
        gt_world[robot.robot] = world_from_origin @ origin_from_cam
        odometry = _read_poses(Path(robot.agent_dir) / "odometry.txt", f"odometry of robot {robot.robot}")
        ate_single[robot.robot] = single_robot_ate(origin_from_cam, odometry)
        frames[robot.robot] = len(odometry)
        steps = np.diff(origin_from_cam[: len(odometry), :3, 3], axis=0)
        path_length[robot.robot] = float(np.linalg.norm(steps, axis=1).sum())
        agents[robot.robot] = _read_json(Path(robot.agent_dir) / "agent.json", f"report of robot {robot.robot}")
        logs.append(TrafficLog.load(_existing(Path(robot.agent_dir) / "traffic.json", f"traffic of robot {robot.robot}")))
        merged_file = server / f"robot_{robot.robot}_merged.txt"
        merged_est[robot.robot] = _read_poses(merged_file, "merged trajectory") if merged_file.is_file() else None
    merged = merged_ate(gt_world, merged_est)
    map_views = {
        robot.robot: check_map_view(robot.robot, Path(robot.agent_dir) / "map_update.json", merged_est[robot.robot])
        for robot in files.robots
        if merged_est[robot.robot] is not None and (Path(robot.agent_dir) / "map_update.json").is_file()
    }
    loops = check_loops(_read_json(server / "loops.json", "server loops"), gt_world, false_distance_m)
    traffic = summarise_traffic(logs)
    sequences = {r.robot: Path(r.sequence) for r in files.robots}
    payloads = _payload_summary(loop_payloads(loops, sequences, image_format, image_quality), traffic,
                                loops, image_format, image_quality, n_kp)
    summary = _read_json(server / "summary.json", "server summary")
    return RunEvaluation(
        robots=tuple(r.robot for r in files.robots), ate_single_m=ate_single, path_length_m=path_length,
        frames=frames, world_from_cam_gt=gt_world, merged=merged, loops=loops, traffic=traffic, payloads=payloads,
        table1=table1(agents), server_summary=summary, agents=agents, map_views=map_views,
    )


def _existing(path: Path, what: str) -> Path:
    if not path.is_file():
        raise FileNotFoundError(f"{what}: no such file {path}")
    return path


def run_metrics(evaluation: RunEvaluation) -> dict:
    """The JSON-ready metrics of a run (``metrics.json`` without the demo's own keys).

    Keys: ``ate_merged_m`` (None when no robot joined), ``ate_single_m`` and ``N`` (per robot),
    ``inter_robot_loops_detected`` / ``_verified`` / ``_rejected``, ``false_loops_accepted``,
    ``bytes`` (per message type, plus ``total``), ``bytes_by_robot``, ``bytes_per_loop``,
    ``table1``, ``merged``, ``loops``, ``traffic``, ``robots``.
    """
    e = evaluation
    bytes_by_kind = dict(e.traffic.bytes_by_kind)
    bytes_by_kind["total"] = e.traffic.total_bytes
    return {
        "ate_merged_m": e.merged.rmse_m,
        "ate_single_m": dict(e.ate_single_m),
        "inter_robot_loops_detected": e.loops.detected,
        "inter_robot_loops_verified": e.loops.verified,
        "inter_robot_loops_rejected": e.loops.rejected,
        "false_loops_accepted": e.loops.false_accepted,
        "bytes": bytes_by_kind,
        "bytes_per_robot_km": bytes_per_robot_km(e.traffic, e.path_length_m),
        "bytes_by_robot": e.traffic.bytes_by_robot,
        "map_views": {
            "what": "each robot's final map view (the keyframe poses the server sent it, map_update.json) against "
                    "the server's final merged trajectory: the largest deviation over its keyframes",
            "robots": {robot: check.to_dict() for robot, check in e.map_views.items()},
        },
        "N": {r: e.table1["robots"][r]["N"] for r in e.robots},
        "bytes_per_loop": e.payloads,
        "table1": e.table1,
        "merged": e.merged.to_dict(),
        "loops": e.loops.to_dict(),
        "traffic": e.traffic.to_dict(),
        "robots": {
            r: {"frames": e.frames[r], "path_length_m": e.path_length_m[r], "ate_single_m": e.ate_single_m[r],
                "joined": r in e.merged.joined, "ate_in_merged_map_m": e.merged.per_robot_rmse_m.get(r),
                "released": e.agents[r].get("released"), "images_served": e.agents[r].get("images_served")}
            for r in e.robots
        },
        "server": {k: e.server_summary.get(k) for k in ("anchor", "codes", "candidates", "loops_by_status",
                                                          "rejection_reasons", "image_requests", "image_cache",
                                                          "optimisations", "last_optimise_ms", "joined", "duplicates",
                                                          "map_updates", "handler_errors")},
    }


# ------------------------------------------------------------------------------------------
# Figures


def plot_merged_map(ax, gt_world: Mapping[str, np.ndarray], aligned: Mapping[str, np.ndarray],
                    loops: LoopSummary | None = None) -> None:
    """Fig. 9: ground truth (dashed) and merged estimate (solid, aligned to the world) of each
    robot, top-down (x-z), with the inter-robot loops drawn between the two frames' **true**
    positions (green: accepted and true, red: accepted but false, grey dotted: rejected), so a
    false loop shows as a long edge."""
    colours = {}
    for robot, truth in gt_world.items():
        xyz = np.asarray(truth)[:, :3, 3]
        (line,) = ax.plot(xyz[:, 0], xyz[:, 2], "--", linewidth=1.0, alpha=0.7, label=f"{robot} ground truth")
        ax.plot(xyz[0, 0], xyz[0, 2], "s", color=line.get_color(), markersize=5)
        colours[robot] = line.get_color()
    for robot, poses in aligned.items():
        xyz = np.asarray(poses)[:, :3, 3]
        ax.plot(xyz[:, 0], xyz[:, 2], "-", linewidth=1.6, color=colours.get(robot), label=f"{robot} merged")
        ax.plot(xyz[0, 0], xyz[0, 2], "o", color=colours.get(robot), markersize=6)
    drawn: set[str] = set()
    for check in (loops.checks if loops is not None else ()):
        if not check.inter_robot:
            continue
        if check.status == "verified":
            style, colour, label = ("-", "red", "accepted false loop") if check.false else ("-", "green", "accepted loop")
        elif check.status in ("rejected", "outlier"):
            style, colour, label = ":", "grey", "rejected loop"
        else:
            continue
        a = np.asarray(gt_world[check.robot_a])[check.frame_a, :3, 3]
        b = np.asarray(gt_world[check.robot_b])[check.frame_b, :3, 3]
        ax.plot([a[0], b[0]], [a[2], b[2]], style, color=colour, linewidth=1.2, marker=".", markersize=4,
                label=None if label in drawn else f"{label} (true positions)")
        drawn.add(label)
    ax.set_xlabel("x [m]")
    ax.set_ylabel("z [m]")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(True, linewidth=0.3)
    ax.legend(loc="best", fontsize="small")


def save_merged_map_figure(path: str | Path, evaluation: RunEvaluation) -> Path:
    """Save fig. 9 (see :func:`plot_merged_map`) with its positions and loop edges as JSON beside it."""
    e = evaluation
    fig = new_figure(7, 6)
    ax = fig.add_subplot()
    plot_merged_map(ax, e.world_from_cam_gt, e.merged.aligned, e.loops)
    ate_text = "n/a" if e.merged.rmse_m is None else f"{e.merged.rmse_m:.2f} m"
    title = f"Merged map in the world frame (one SE(3) alignment), ATE {ate_text}"
    if e.merged.excluded:
        title += f"\nnever joined (ground truth only): {', '.join(e.merged.excluded)}"
    ax.set_title(title, fontsize="medium")
    data = {
        "plane": "x-z (KITTI top-down), world frame",
        "ground_truth": {r: p[:, [0, 2], 3] for r, p in e.world_from_cam_gt.items()},
        "merged_aligned": {r: p[:, [0, 2], 3] for r, p in e.merged.aligned.items()},
        "loops": [c.to_dict() for c in e.loops.checks if c.inter_robot],
        "excluded": list(e.merged.excluded),
    }
    return save_figure(fig, Path(path), data)


def save_single_robot_figure(path: str | Path, evaluation: RunEvaluation, odometry: Mapping[str, np.ndarray]) -> Path:
    """Save each robot's raw VO (``odometry``: per robot ``origin_from_cam``), SE(3)-aligned on
    its own, against its ground truth, one panel per robot."""
    from dslam.eval.trajectory import align_poses

    e = evaluation
    fig = new_figure(4.2 * len(e.robots), 4.2)
    axes = np.atleast_1d(fig.subplots(1, len(e.robots)))
    data = {}
    for ax, robot in zip(axes, e.robots):
        gt = e.world_from_cam_gt[robot][: len(odometry[robot])]
        aligned = align_poses(gt, odometry[robot], "se3").est_poses_aligned
        ax.plot(gt[:, 0, 3], gt[:, 2, 3], "k--", linewidth=1.0, label="ground truth")
        ax.plot(aligned[:, 0, 3], aligned[:, 2, 3], "-", linewidth=1.4, label="raw VO")
        ax.set_title(f"{robot}: ATE {e.ate_single_m[robot]:.2f} m", fontsize="medium")
        ax.set_aspect("equal", adjustable="datalim")
        ax.grid(True, linewidth=0.3)
        ax.set_xlabel("x [m]")
        ax.legend(loc="best", fontsize="small")
        data[robot] = {"ground_truth": gt[:, [0, 2], 3], "vo_aligned": aligned[:, [0, 2], 3]}
    axes[0].set_ylabel("z [m]")
    return save_figure(fig, Path(path), {"plane": "x-z, world frame; each robot aligned on its own", **data})


def plot_traffic(ax_rate, ax_cumulative, traffic: TrafficSummary) -> None:
    """Fig. 10: bytes per second of each message type over time (``ax_rate``) and the cumulative
    bytes (``ax_cumulative``), log scale (the types differ by orders of magnitude)."""
    t = traffic.bin_start_s
    for kind in traffic.bytes_per_bin:
        series = np.asarray(traffic.bytes_per_bin[kind], dtype=float)
        if series.sum() == 0:
            continue
        label = f"{kind} ({traffic.bytes_by_kind[kind] / 1e3:.1f} kB)"
        ax_rate.step(t, series / traffic.bin_s, where="post", linewidth=1.1, label=label)
        ax_cumulative.plot(t + traffic.bin_s, np.cumsum(series), linewidth=1.3, label=kind)
    ax_rate.set_ylabel("bytes / s")
    ax_cumulative.set_ylabel("cumulative bytes")
    for ax in (ax_rate, ax_cumulative):
        ax.set_yscale("log")
        ax.set_xlabel("time since the first message [s]")
        ax.grid(True, linewidth=0.3, which="both")
    ax_rate.legend(loc="upper right", fontsize="x-small")
    ax_cumulative.legend(loc="lower right", fontsize="x-small")


def save_traffic_figure(path: str | Path, traffic: TrafficSummary) -> Path:
    """Save fig. 10 (see :func:`plot_traffic`) with the per-bin bytes as JSON beside it."""
    fig = new_figure(9, 6.5)
    ax_rate, ax_cumulative = fig.subplots(2, 1, sharex=True)
    plot_traffic(ax_rate, ax_cumulative, traffic)
    ax_rate.set_title(f"Traffic by message type, {traffic.total_bytes / 1e3:.1f} kB in all", fontsize="medium")
    data = {"bin_s": traffic.bin_s, "bin_start_s": traffic.bin_start_s, "bytes_per_bin": traffic.bytes_per_bin,
            "bytes_by_kind": traffic.bytes_by_kind}
    return save_figure(fig, Path(path), data)


# ------------------------------------------------------------------------------------------
# HTML


def _fmt(value, digits: int = 2, unit: str = "") -> str:
    if value is None:
        return "n/a"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, (int, np.integer)):
        return f"{int(value):,}{unit}"
    if isinstance(value, float):
        return f"{value:.{digits}f}{unit}"
    return html.escape(str(value))


def _table(header: Sequence[str], rows: Iterable[Sequence]) -> str:
    head = "".join(f"<th>{html.escape(h)}</th>" for h in header)
    body = "".join("<tr>" + "".join(f"<td>{cell}</td>" for cell in row) + "</tr>" for row in rows)
    return f"<table><tr>{head}</tr>{body}</table>"


def write_report_html(path: str | Path, metrics: Mapping, figures: Mapping[str, str], intro: str = "") -> Path:
    """Write ``report.html`` from ``metrics`` (:func:`run_metrics`, plus the demo's keys) and
    ``figures`` (caption -> file name beside the report). ``intro``: HTML put after the title.

    The page opens with what a reader wants at a glance, sized for a laptop screen (1366 px
    wide): fig. 9 and fig. 10 side by side (the figures whose captions start with "Fig. 9" /
    "Fig. 10"), under them the inter-robot loops table and Table I side by side; the details
    (trajectories, traffic, bytes per loop, the other figures) follow."""
    m = metrics
    robots = m["robots"]
    robot_rows = [
        (html.escape(r), _fmt(v["frames"]), _fmt(v["path_length_m"], 0), _fmt(v["ate_single_m"]),
         _fmt(v["joined"]), _fmt(v["ate_in_merged_map_m"]), _fmt(m["N"].get(r)), _fmt(v["images_served"]))
        for r, v in robots.items()
    ]
    merged = m["merged"]
    merged_text = (f"<p><b>Merged map ATE: {_fmt(m['ate_merged_m'])} m</b> over the joined robots "
                   f"({html.escape(', '.join(merged['joined']) or 'none')}) with one SE(3) alignment; each robot's raw VO "
                   f"aligned on its own: {', '.join(f'{html.escape(r)} {v:.2f} m' for r, v in m['ate_single_m'].items())}."
                   + (f" {html.escape(merged['note'])}." if merged.get("note") else "") + "</p>")
    loops = m["loops"]
    loop_rows = [
        (_fmt(c["number"]), html.escape(f"{c['robot_a']}/{c['frame_a']}"), html.escape(f"{c['robot_b']}/{c['frame_b']}"),
         html.escape(c["status"]), html.escape(c["reason"]), _fmt(c["true_distance_m"], 1),
         "<b>FALSE</b>" if c["false"] else "true", _fmt(c["translation_error_m"]), _fmt(c["rotation_error_deg"], 1))
        for c in loops["loops"] if c["inter_robot"]
    ]
    loops_text = (f"<p>Inter-robot candidates {loops['inter_robot_detected']}: verified {loops['inter_robot_verified']}, "
                  f"rejected {loops['inter_robot_rejected']} (by status: {html.escape(json.dumps(loops['inter_robot_by_status']))}); "
                  f"<b>false loops accepted: {loops['false_loops_accepted']}</b> (false: the two frames more than "
                  f"{loops['false_distance_m']:.0f} m apart in truth); true places rejected: {loops['true_loops_rejected']}; "
                  f"intra-robot candidates {loops['intra_robot_candidates']} (false ones accepted: "
                  f"{loops['intra_robot_false_loops_accepted']}).</p>")
    if m.get("loop_segments") is not None:  # dslam.eval.loops.run_loop_metrics
        closed = m["loop_segments_closed"]
        loops_text += (f"<p>Revisit stretches of the route closed by a verified loop: {m['loop_segments_closed_count']} of "
                       f"{m['loop_segments_total']} ({'n/a' if closed is None else f'{closed:.0%}'}); candidate precision "
                       f"{_fmt(m['candidate_precision'])}, stretches with a candidate {_fmt(m['candidate_recall'])}; "
                       f"raw VO ATE pooled over the robots {_fmt(m['ate_pooled_single_m'])} m "
                       f"(revisits from {html.escape(m['loop_segments']['revisits_from'])}).</p>")
    kinds = [k for k in m["bytes"] if k != "total"]
    traffic = m["traffic"]
    per_km = m.get("bytes_per_robot_km", {})
    traffic_rows = [(html.escape(k), _fmt(m["bytes"][k]), _fmt(traffic["messages_by_kind"].get(k)), _fmt(per_km.get(k), 0),
                     *(_fmt(m["bytes_by_robot"].get(r, {}).get(k)) for r in robots)) for k in kinds]
    traffic_rows.append(("<b>total</b>", f"<b>{_fmt(m['bytes']['total'])}</b>", "", _fmt(per_km.get("total"), 0),
                         *(_fmt(sum(m["bytes_by_robot"].get(r, {}).values())) for r in robots)))
    payload = m["bytes_per_loop"]
    anchors = payload["cieslewski"]
    payload_rows = [(_fmt(p["number"]), _fmt(p["image_reply_bytes"][0]), _fmt(p["image_reply_bytes"][1]),
                     _fmt(p["image_replies_total_bytes"]), _fmt(anchors["orb_descriptors_bytes"]),
                     _fmt(anchors["word_ids_bytes"])) for p in payload["per_loop"]]
    table = m["table1"]
    paper = table["paper"]
    t1_rows = [("paper (Table I)", *(_fmt(paper[f"T{i}_ms"], 0) for i in range(4)), _fmt(paper["N"]), "", "",
                _fmt(paper["fps"], 0))]
    for r, row in table["robots"].items():
        t1_rows.append((html.escape(r), *(f"{_fmt(row[f'T{i}_ms'], 1)} / {_fmt(row[f'T{i}_p95_ms'], 1)}" for i in range(4)),
                        _fmt(row["N"]), f"{_fmt(row['late_frames'])} of {_fmt(row['frames'])}",
                        f"{_fmt(row['vo_latency_median_ms'], 1)} / {_fmt(row['vo_latency_p95_ms'], 1)}", _fmt(row["fps"], 0)))
    def figure(caption: str, name: str) -> str:
        return (f'<figure><img src="{html.escape(name)}" alt="{html.escape(caption)}"><figcaption>{html.escape(caption)}'
                f"</figcaption></figure>")

    glance_keys = [c for c in figures if c.lower().startswith(("fig. 9", "fig. 10"))]
    glance_figures = "".join(figure(c, figures[c]) for c in glance_keys)
    images = "".join(figure(c, name) for c, name in figures.items() if c not in glance_keys)
    loops_summary = (f"<p>{loops['inter_robot_detected']} candidates, <b>{loops['inter_robot_verified']} verified</b>, "
                     f"{loops['inter_robot_rejected']} rejected, <b>false accepted: {loops['false_loops_accepted']}</b>; "
                     f"merged map ATE <b>{_fmt(m['ate_merged_m'])} m</b>.</p>")
    document = f"""<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>dslam multi-robot run</title>
<style>body{{font-family:sans-serif;max-width:1300px;margin:1em auto;padding:0 1em}}
table{{border-collapse:collapse;margin:0.6em 0}}td,th{{border:1px solid #bbb;padding:3px 7px;text-align:right}}
img{{max-width:100%}}figure{{margin:1.5em 0}}code{{background:#eee;padding:1px 4px}}.warn{{color:#a00}}
h1{{margin:0.3em 0}}.glance{{display:grid;grid-template-columns:1fr 1fr;gap:0 1.5em;align-items:start}}
.glance figure{{margin:0.3em 0}}.glance h2{{margin:0.2em 0;font-size:1.15em}}.glance p{{margin:0.3em 0}}
.glance table{{font-size:0.85em}}.glance td,.glance th{{padding:2px 5px}}
.scroll{{max-height:330px;overflow-y:auto}}</style></head>
<body><h1>dslam: multi-robot run</h1>
{intro}
<div class="glance" id="glance">
{glance_figures}
<div id="glance-loops"><h2>Inter-robot loops</h2>{loops_summary}<div class="scroll">
{_table(("#", "a", "b", "status", "true dist. [m]", "place", "t err [m]", "R err [deg]"), [(r[0], r[1], r[2], r[3], r[5], r[6], r[7], r[8]) for r in loop_rows])}
</div></div>
<div id="glance-table1"><h2>Pipeline (Table I)</h2><p>Median / p95 in ms per stage.</p>
{_table(("", "T0 [ms]", "T1 [ms]", "T2 [ms]", "T3 [ms]", "N", "late frames", "VO latency [ms]", "fps"), t1_rows)}
</div>
</div>
<h2>Trajectories</h2>
{merged_text}
{_table(("robot", "frames", "path [m]", "raw VO ATE [m]", "joined", "ATE in merged map [m]", "N", "images served"), robot_rows)}
<h2>Inter-robot loops</h2>
{loops_text}
{_table(("#", "robot/frame a", "robot/frame b", "status", "reason", "true distance [m]", "place", "t error [m]", "R error [deg]"), loop_rows)}
<h2>Traffic</h2>
<p>{html.escape(traffic['counted'])}. Duration {_fmt(traffic['duration_s'], 0)} s,
mean {_fmt(traffic['mean_bytes_per_s'], 0)} bytes/s.</p>
{_table(("type", "bytes", "messages", f"bytes per robot-km ({_fmt(per_km.get('robot_km'), 2)} robot-km)",
          *(f"bytes {r}" for r in robots)), traffic_rows)}
<h3>Bytes for a relative pose, against the anchors</h3>
<p>{html.escape(payload['what'])}; median {_fmt(payload['median_bytes'], 0)} bytes, largest {_fmt(payload['max_bytes'])}
(target: at most {_fmt(payload['target_bytes'])} bytes, met: {_fmt(payload['within_target'])}); all image traffic per verified
loop {_fmt(payload['image_traffic_per_verified_loop_bytes'], 0)} bytes ({html.escape(payload['image_traffic_per_verified_loop_what'])}). Cieslewski et al.'s stereo DSLAM:
{html.escape(anchors['formula'])}, n_kp = {anchors['n_kp']} ({html.escape(anchors['n_kp_source'])}).</p>
{_table(("loop", "image a [B]", "image b [B]", "this system [B]", "Cieslewski ORB [B]", "Cieslewski word ids [B]"), payload_rows)}
<h2>Pipeline (Table I)</h2>
<p>Median / p95 in ms per stage: {html.escape('; '.join(f'{k} {v}' for k, v in table['stages'].items()))}.
N: the NetVLAD period at the end of the run; late frames: frames the camera handed over after their due time (the pipeline was behind).</p>
{_table(("", "T0 [ms]", "T1 [ms]", "T2 [ms]", "T3 [ms]", "N", "late frames", "VO latency [ms]", "fps"), t1_rows)}
<h2>More figures</h2>
{images}
<p>All numbers are in <code>metrics.json</code>; each figure has its data in a JSON file of the same name.</p>
</body></html>
"""
    path = Path(path)
    path.write_text(document)
    return path
