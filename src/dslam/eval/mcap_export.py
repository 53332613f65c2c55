"""A run's merged map as one MCAP file, for Foxglove and ROS 2 tools (``dslam export mcap``).

What :func:`export_mcap` writes (topics):

``/map/<robot>/path`` (``foxglove.PosesInFrame``) and ``/ros/<robot>/path`` (``nav_msgs/msg/Path``)
    The robot's merged trajectory (every frame), one message at the robot's first frame.
``/map/<robot>/pose`` (``foxglove.PoseInFrame``) and ``/ros/<robot>/pose`` (``geometry_msgs/msg/PoseStamped``)
    The robot's pose at each frame, at that frame's time: play the file and the robots drive.
``/map/loops`` (``foxglove.SceneUpdate``)
    Every inter- and intra-robot loop between its two frames' merged positions: accepted (status
    verified, green) and rejected (rejected by verification or switched off by GNC, red), as line
    lists of one scene entity each, at the first frame's time.
``/traffic/<kind>`` (JSON, schema ``dslam.TrafficBin``)
    Per message type, each second's bytes (``bytes_per_s``) and the bytes so far
    (``total_bytes``), for Foxglove's plot panel.

Frames and axes: poses are in frame ``map``, the anchor robot's first camera pose (the common
frame of the server's ``robot_<id>_merged`` files), turned into ROS axes (REP 103: x forward,
y left, z up), for the frame and for each camera, so that a pose's x axis is the camera's
viewing direction: ``ros_from_cam = C @ common_from_cam @ C^T`` with ``C`` the rotation from the
camera's axes (x right, y down, z forward) to ROS's.

Times: message times are UNIX nanoseconds. Traffic bins keep the time they were counted at; a
robot's frame ``f`` with camera time ``t_f`` (from ``robot_<id>_merged.tum``, else ``f / fps``) is
put at ``start + t_f - t_0``, ``start`` being the first second in which the robot's messages
were counted, so the poses line up with the traffic to about a second.

The encodings: Foxglove's schemas are foxglove-sdk's (protobuf), the ROS 2 messages are CDR
encoded by mcap-ros2-support (its ``serialize_dynamic``, the function behind its own writer),
the traffic is JSON with a JSON schema; one file, no profile (it holds three encodings).
"""
from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

__all__ = ["MapExport", "RunMap", "export_mcap", "load_run_map", "ros_from_common"]

#: Rotation from the camera axes (x right, y down, z forward) to ROS's (x forward, y left, z up).
ROS_FROM_CAM = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])

#: The frame every pose is given in.
MAP_FRAME = "map"

_ACCEPTED = {"verified"}
_REJECTED = {"rejected", "outlier"}

#: ROS 2 message definitions (concatenated, as ROS 2 bags store them) of the two types written.
_POINT = "float64 x\nfloat64 y\nfloat64 z\n"
_QUATERNION = "float64 x 0\nfloat64 y 0\nfloat64 z 0\nfloat64 w 1\n"
_HEADER = "builtin_interfaces/Time stamp\nstring frame_id\n"
_SEPARATOR = "=" * 80 + "\n"


def _msgdef(top: str, parts: list[tuple[str, str]]) -> str:
    return top + "".join(f"{_SEPARATOR}MSG: {name}\n{text}" for name, text in parts)


_POSE_PARTS = [("std_msgs/Header", _HEADER), ("geometry_msgs/Pose", "geometry_msgs/Point position\n"
                                                                   "geometry_msgs/Quaternion orientation\n"),
               ("geometry_msgs/Point", _POINT), ("geometry_msgs/Quaternion", _QUATERNION)]
POSE_STAMPED_MSGDEF = _msgdef("std_msgs/Header header\ngeometry_msgs/Pose pose\n", _POSE_PARTS)
PATH_MSGDEF = _msgdef("std_msgs/Header header\ngeometry_msgs/PoseStamped[] poses\n",
                      [("geometry_msgs/PoseStamped", "std_msgs/Header header\ngeometry_msgs/Pose pose\n"), *_POSE_PARTS])

TRAFFIC_SCHEMA = {
    "title": "dslam.TrafficBin",
    "description": "Bytes of one message type in one second of a dslam run",
    "type": "object",
    "properties": {
        "kind": {"type": "string", "description": "message type (dslam.comm label)"},
        "bytes_per_s": {"type": "number", "description": "bytes in this second"},
        "total_bytes": {"type": "number", "description": "bytes up to the end of this second"},
    },
    "required": ["kind", "bytes_per_s", "total_bytes"],
}


def ros_from_common(common_from_cam: np.ndarray) -> np.ndarray:
    """(N, 4, 4) poses in the common frame (camera axes) -> the same poses in ROS axes (module docstring)."""
    c = np.eye(4)
    c[:3, :3] = ROS_FROM_CAM
    return c @ np.asarray(common_from_cam, dtype=float) @ c.T


@dataclass(frozen=True, eq=False)
class RunMap:
    """What is exported: per robot its merged ``common_from_cam`` (N, 4, 4) and frame times (N,)
    seconds, the loop records of ``loops.json``, and the traffic (a
    :class:`~dslam.comm.traffic.TrafficLog` and the direction counted). ``timestamps_from``: per
    robot, where its times came from."""

    server_dir: Path
    trajectories: Mapping[str, np.ndarray]
    times_s: Mapping[str, np.ndarray]
    timestamps_from: Mapping[str, str]
    loops: list[dict]
    traffic: object
    traffic_directions: tuple[str, ...]


@dataclass(frozen=True)
class MapExport:
    """What :func:`export_mcap` wrote: the file, messages per topic, the robots."""

    path: Path
    messages: dict[str, int]
    robots: tuple[str, ...]

    def to_dict(self) -> dict:
        return {"path": str(self.path), "robots": list(self.robots), "messages": dict(self.messages),
                "total_messages": sum(self.messages.values())}


def _need(path: Path, what: str) -> Path:
    if not path.is_file():
        raise FileNotFoundError(f"{what}: no such file {path}")
    return path


def load_run_map(run: str | Path, fps: float = 10.0) -> RunMap:
    """Read a run: a ``dslam demo`` output folder (``server/`` with ``agents/*/traffic.json`` beside
    it: the traffic of every process, counted where it was sent, as fig. 10) or a ``dslam server
    --out`` folder (its own traffic, both directions). Needs ``loops.json``, ``traffic.json`` and at
    least one ``robot_<id>_merged.tum`` or ``.txt`` (KITTI; frame times then ``f / fps``).
    Raises ``FileNotFoundError`` naming a missing file or folder."""
    from dslam.comm.traffic import TrafficLog
    from dslam.data.trajectory import read_kitti_poses, read_tum

    run = Path(run)
    if not run.is_dir():
        raise FileNotFoundError(f"run folder not found: {run}")
    server_dir = run / "server" if (run / "server").is_dir() else run
    loops_path = _need(server_dir / "loops.json", "the server's loops")
    try:
        loops = json.loads(loops_path.read_text())
    except json.JSONDecodeError as err:
        raise ValueError(f"{loops_path}: not JSON ({err})") from None
    loops = loops["loops"] if isinstance(loops, dict) else loops
    logs = [TrafficLog.load(_need(server_dir / "traffic.json", "the server's traffic"))]
    directions: tuple[str, ...] = ("sent", "received")
    if server_dir != run and (run / "agents").is_dir():
        logs += [TrafficLog.load(path) for path in sorted((run / "agents").glob("*/traffic.json"))]
        directions = ("sent",)
    trajectories, times, sources = {}, {}, {}
    robots = sorted({path.name[len("robot_"):].rsplit("_merged", 1)[0] for path in server_dir.glob("robot_*_merged.*")})
    for robot in robots:
        tum, kitti = server_dir / f"robot_{robot}_merged.tum", server_dir / f"robot_{robot}_merged.txt"
        if tum.is_file():
            trajectory = read_tum(tum)
            trajectories[robot], times[robot] = trajectory.poses, np.asarray(trajectory.timestamps, dtype=float)
            sources[robot] = tum.name
        elif kitti.is_file():
            trajectories[robot] = read_kitti_poses(kitti).poses
            times[robot] = np.arange(len(trajectories[robot])) / fps
            sources[robot] = f"{kitti.name}: frame / {fps:g} fps"
    if not trajectories:
        raise FileNotFoundError(f"no merged trajectory in {server_dir} (robot_<id>_merged.tum or robot_<id>_merged.txt): "
                                "no robot joined the map, or this is not a server's output folder")
    return RunMap(server_dir, trajectories, times, sources, loops, TrafficLog.merged(logs, bin_s=logs[0].bin_s), directions)


def _nanoseconds(time_s: float) -> int:
    return int(round(time_s * 1e9))


def _robot_starts(run: RunMap) -> dict[str, float]:
    """UNIX time of each robot's first frame: the first traffic bin that counts its messages."""
    span = run.traffic.span_s
    fallback = span[0] if span is not None else 0.0
    starts = {}
    for robot in run.trajectories:
        first = None
        for direction in run.traffic_directions:
            bins, rows = run.traffic.series(direction, by="robot")
            if robot in rows and rows[robot].any():
                when = float(bins[int(np.flatnonzero(rows[robot])[0])])
                first = when if first is None else min(first, when)
        starts[robot] = fallback if first is None else first
    return starts


def export_mcap(run: str | Path, out_path: str | Path, fps: float = 10.0) -> MapExport:
    """Write the merged map, loops and traffic of ``run`` (:func:`load_run_map`) to ``out_path``
    (module docstring for the topics). Returns what was written."""
    from foxglove.messages import (Color, LinePrimitive, LinePrimitiveLineType, Point3, Pose, PoseInFrame, PosesInFrame,
                                   Quaternion, SceneEntity, SceneUpdate, Timestamp, Vector3)
    from mcap.writer import CompressionType, Writer
    from mcap_ros2._dynamic import serialize_dynamic

    data = load_run_map(run, fps)
    out_path = Path(out_path)
    if out_path.suffix != ".mcap":
        raise ValueError(f"--out: an MCAP file ends in .mcap, got {out_path}")
    out_path.parent.mkdir(parents=True, exist_ok=True)
    starts = _robot_starts(data)
    counts: dict[str, int] = {}

    with out_path.open("wb") as stream:
        writer = Writer(stream, compression=CompressionType.ZSTD)
        writer.start(profile="", library="dslam export mcap")
        channels: dict[str, int] = {}

        def channel(topic: str, schema_name: str, encoding: str, schema: bytes, message_encoding: str) -> int:
            if topic not in channels:
                schema_id = writer.register_schema(schema_name, encoding, schema)
                channels[topic] = writer.register_channel(topic, message_encoding, schema_id)
            return channels[topic]

        def write(topic: str, channel_id: int, time_s: float, payload: bytes) -> None:
            stamp = _nanoseconds(time_s)
            writer.add_message(channel_id, log_time=stamp, publish_time=stamp, data=payload,
                               sequence=counts.get(topic, 0))
            counts[topic] = counts.get(topic, 0) + 1

        def foxglove(topic: str, message) -> int:
            schema = message.get_schema()
            return channel(topic, schema.name, schema.encoding, schema.data, "protobuf")

        ros_encoders = {name: serialize_dynamic(name, text)[name]
                        for name, text in (("nav_msgs/msg/Path", PATH_MSGDEF),
                                           ("geometry_msgs/msg/PoseStamped", POSE_STAMPED_MSGDEF))}

        def ros(topic: str, name: str, text: str) -> int:
            return channel(topic, name, "ros2msg", text.encode(), "cdr")

        positions_ros: dict[str, np.ndarray] = {}
        first_time_s = min(starts.values())
        for robot, common_from_cam in data.trajectories.items():
            poses = ros_from_common(common_from_cam)
            positions_ros[robot] = poses[:, :3, 3]
            quaternions = Rotation.from_matrix(poses[:, :3, :3]).as_quat()  # x, y, z, w
            times_s = starts[robot] + data.times_s[robot] - data.times_s[robot][0]
            fox_poses = [Pose(position=Vector3(x=float(p[0]), y=float(p[1]), z=float(p[2])),
                              orientation=Quaternion(x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3])))
                         for p, q in zip(positions_ros[robot], quaternions)]
            ros_poses = [{"header": {"stamp": _ros_time(t), "frame_id": MAP_FRAME},
                          "pose": {"position": {"x": float(p[0]), "y": float(p[1]), "z": float(p[2])},
                                   "orientation": {"x": float(q[0]), "y": float(q[1]), "z": float(q[2]), "w": float(q[3])}}}
                         for p, q, t in zip(positions_ros[robot], quaternions, times_s)]
            path = PosesInFrame(timestamp=Timestamp.from_epoch_secs(float(times_s[0])), frame_id=MAP_FRAME, poses=fox_poses)
            write(f"/map/{robot}/path", foxglove(f"/map/{robot}/path", path), times_s[0], path.encode())
            ros_path = {"header": {"stamp": _ros_time(times_s[0]), "frame_id": MAP_FRAME}, "poses": ros_poses}
            write(f"/ros/{robot}/path", ros(f"/ros/{robot}/path", "nav_msgs/msg/Path", PATH_MSGDEF), times_s[0],
                  ros_encoders["nav_msgs/msg/Path"](ros_path))
            pose_channel = ros(f"/ros/{robot}/pose", "geometry_msgs/msg/PoseStamped", POSE_STAMPED_MSGDEF)
            for index, (time_s, pose) in enumerate(zip(times_s, fox_poses)):
                message = PoseInFrame(timestamp=Timestamp.from_epoch_secs(float(time_s)), frame_id=MAP_FRAME, pose=pose)
                write(f"/map/{robot}/pose", foxglove(f"/map/{robot}/pose", message), time_s, message.encode())
                write(f"/ros/{robot}/pose", pose_channel, time_s, ros_encoders["geometry_msgs/msg/PoseStamped"](ros_poses[index]))

        groups = {"accepted": [], "rejected": []}
        for loop in data.loops:
            group = "accepted" if loop["status"] in _ACCEPTED else "rejected" if loop["status"] in _REJECTED else None
            a, b = positions_ros.get(loop["robot_a"]), positions_ros.get(loop["robot_b"])
            if group is None or a is None or b is None or loop["frame_a"] >= len(a) or loop["frame_b"] >= len(b):
                continue
            groups[group] += [a[loop["frame_a"]], b[loop["frame_b"]]]
        colours = {"accepted": Color(r=0.16, g=0.78, b=0.24, a=1.0), "rejected": Color(r=0.9, g=0.16, b=0.16, a=1.0)}
        entities = [SceneEntity(timestamp=Timestamp.from_epoch_secs(first_time_s), frame_id=MAP_FRAME, id=f"loops_{name}",
                                lines=[LinePrimitive(type=LinePrimitiveLineType.LineList, thickness=2.0, scale_invariant=True,
                                                     color=colours[name],
                                                     points=[Point3(x=float(p[0]), y=float(p[1]), z=float(p[2])) for p in points])])
                    for name, points in groups.items()]
        scene = SceneUpdate(entities=entities)
        write("/map/loops", foxglove("/map/loops", scene), first_time_s, scene.encode())

        schema = json.dumps(TRAFFIC_SCHEMA).encode()
        bins, per_kind = _traffic_rows(data)
        for kind, row in per_kind.items():
            traffic_channel = channel(f"/traffic/{kind}", "dslam.TrafficBin", "jsonschema", schema, "json")
            totals = np.cumsum(row)
            for time_s, size, total in zip(bins, row, totals):
                payload = {"kind": kind, "bytes_per_s": float(size) / data.traffic.bin_s, "total_bytes": float(total)}
                write(f"/traffic/{kind}", traffic_channel, float(time_s), json.dumps(payload).encode())
        writer.add_metadata("dslam", {"server_dir": str(data.server_dir), "anchor_frame": MAP_FRAME,
                                      "axes": "ROS REP 103 (x forward, y left, z up), from the camera axes",
                                      "traffic": " + ".join(data.traffic_directions),
                                      **{f"times_{robot}": source for robot, source in data.timestamps_from.items()}})
        writer.finish()
    return MapExport(out_path, dict(sorted(counts.items())), tuple(data.trajectories))


def _ros_time(time_s: float) -> dict:
    nanoseconds = _nanoseconds(time_s)
    return {"sec": nanoseconds // 1_000_000_000, "nanosec": nanoseconds % 1_000_000_000}


def _traffic_rows(data: RunMap) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """Bin start times (UNIX s) and bytes per bin of each message type, the counted directions added."""
    span = data.traffic.span_s
    if span is None:
        return np.zeros(0), {}
    rows: dict[str, np.ndarray] = {}
    bins = np.zeros(0)
    for direction in data.traffic_directions:
        bins, per_kind = data.traffic.series(direction, by="kind", start_s=span[0], stop_s=span[1])
        for kind, row in per_kind.items():
            rows[kind] = rows.get(kind, np.zeros(len(bins), dtype=np.int64)) + row
    return bins, dict(sorted(rows.items()))
