"""The map server's live view in Rerun: a recording (``.rrd``) and/or a gRPC server on loopback.

The server logs, the robots log nothing. What a viewer shows (entity paths):

``world/trajectories``
    One line strip per robot, in the robot's colour and labelled with its id: its trajectory as
    the server holds it, in the common frame (the anchor robot's origin) once the robot has
    joined, optimised with every map version; before it joins, its raw odometry in its own
    origin frame, thinner and in a pale tint of its colour (it is not placed yet: its origin
    sits on the anchor's).
``world/odometry``
    For each robot that has joined: its raw odometry put into the common frame by the robot's
    latest ``common_from_robot_origin``, a thin pale line, so the correction the loops made shows.
``world/keyframes``
    The frames with a place code (the pose graph's nodes), as points in the robots' colours.
``world/loops/accepted`` / ``world/loops/rejected`` / ``world/loops/candidates``
    Loops as two-point line strips between their frames' positions: verified (green), rejected by
    verification or switched off by GNC (red), place-match candidates still waiting for their
    images or their verification (yellow). A loop is drawn when both frames are in one frame of
    reference (both robots joined, or the same robot). Sent again when the map or a loop changed.
``images/<robot>``
    The latest image the server received from the robot (as received, or a JPEG of it).
``traffic/rate`` / ``traffic/total_kB``
    The server's traffic (:class:`~dslam.comm.traffic.TrafficLog`, both directions), one series
    per message type: bytes per second since the previous update, and kilobytes so far.
``stats``
    One series each: codes, candidates, verified and rejected loops, map version, robots joined.
``events``
    A text log: a robot joins the map, a loop is verified or rejected.

Timelines: ``frame`` (the highest frame index the server has received from any robot: the run's
progress), ``camera_time`` (the latest frame time the robots sent, seconds) and ``wall_time``
(UNIX time of the update).

Cost: the map is logged at most every ``RerunConfig.interval_s`` (2 s), each trajectory with at
most ``max_points`` points (every k-th frame beyond that, the last one always), in a handful
of calls whatever the number of robots, so the cost per second does not grow with the number
of codes; an image is logged when it arrives (on the
loop worker's thread in the live server). :meth:`RerunMapLog.snapshot` copies what it needs out
of the :class:`~dslam.server.merge.MapServer` (the caller holds the map server's lock for it),
:meth:`RerunMapLog.log` sends it without that lock. ``benchmarks/bench_rerun_overhead.py``
measures the cost against the server's own time per code.

This is the only module that imports ``rerun`` (``pip install 'dslam[live]'``), inside
:class:`RerunMapLog`; everything else runs without it. The SDK sends nothing off the machine
when it writes a file or serves on 127.0.0.1 (the Rerun *viewer* collects anonymous usage data
unless ``rerun analytics disable`` was run; see docs/live.md).
"""
from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

__all__ = ["LOOPBACK", "MapSnapshot", "RerunConfig", "RerunMapLog", "RobotView", "robot_colour"]

log = logging.getLogger(__name__)

#: The only address the gRPC server binds.
LOOPBACK = "127.0.0.1"

#: Robot colours (RGB), in the order the robots are first seen; more robots cycle through them.
_PALETTE = ((31, 119, 180), (255, 127, 14), (44, 160, 44), (148, 103, 189), (140, 86, 75), (227, 119, 194),
            (23, 190, 207), (188, 189, 34))
_ACCEPTED, _REJECTED, _CANDIDATE = (40, 200, 60), (230, 40, 40), (240, 200, 30)


def _packed(colour: tuple[int, int, int]) -> int:
    """``0xRRGGBBAA`` of an opaque RGB colour (Rerun converts an int ten times faster than a tuple)."""
    r, g, b = colour
    return (r << 24) | (g << 16) | (b << 8) | 0xFF


def robot_colour(index: int, pale: bool = False) -> tuple[int, int, int]:
    """RGB of the ``index``-th robot; ``pale``: mixed half with white (a robot not placed yet)."""
    r, g, b = _PALETTE[index % len(_PALETTE)]
    if pale:
        return (r + 255) // 2, (g + 255) // 2, (b + 255) // 2
    return r, g, b


@dataclass(frozen=True)
class RerunConfig:
    """Where the live view goes and how often.

    ``path``: write the recording to this ``.rrd`` file. ``serve_port``: host Rerun's gRPC server
    on ``127.0.0.1:serve_port`` (a viewer connects with ``rerun rerun+http://127.0.0.1:PORT/proxy``);
    at least one of the two. ``interval_s``: the map, the traffic and the counts are logged at
    most this often (0: at every call; default 2 s, the pace of the map updates the robots get,
    :class:`~dslam.server.mapfeed.MapFeedConfig`, and within the 5 % cost target,
    ``benchmarks/bench_rerun_overhead.py``). ``max_points``: points per trajectory line at most.
    ``memory_limit``: what the gRPC server buffers for viewers that connect late (Rerun's format,
    e.g. ``"512MiB"``). ``image_quality``: JPEG quality of the logged images; ``None`` (the
    default): the images as received, uncompressed (292 kB each at 608x160, but half the
    logging time of a JPEG; a run asks for a few tens of images).
    """

    path: Path | None = None
    serve_port: int | None = None
    interval_s: float = 2.0
    max_points: int = 2000
    memory_limit: str = "512MiB"
    image_quality: int | None = None
    application_id: str = "dslam"

    def __post_init__(self) -> None:
        if self.path is None and self.serve_port is None:
            raise ValueError("RerunConfig: give a path (.rrd file), a serve_port, or both")
        if self.path is not None:
            object.__setattr__(self, "path", Path(self.path))
            if self.path.suffix != ".rrd":
                raise ValueError(f"RerunConfig.path: a Rerun recording ends in .rrd, got {self.path}")
        if self.serve_port is not None and (isinstance(self.serve_port, bool) or not 0 < int(self.serve_port) < 65536):
            raise ValueError(f"RerunConfig.serve_port: expected a TCP port 1..65535, got {self.serve_port!r}")
        if not (math.isfinite(self.interval_s) and self.interval_s >= 0):
            raise ValueError(f"RerunConfig.interval_s: expected seconds >= 0, got {self.interval_s!r}")
        if self.max_points < 2:
            raise ValueError(f"RerunConfig.max_points: expected at least 2, got {self.max_points}")
        if self.image_quality is not None and not 1 <= self.image_quality <= 100:
            raise ValueError(f"RerunConfig.image_quality: expected 1..100, got {self.image_quality}")


@dataclass(frozen=True, eq=False)
class RobotView:
    """One robot as the snapshot saw it: ``trajectory_xyz`` (N, 3) camera centres (common frame
    when ``joined``, else the robot's own origin frame; decimated to ``max_points``),
    ``odometry_xyz`` (M, 3) the raw odometry in the common frame (joined robots only, else None),
    ``keyframes_xyz`` (K, 3), ``frames`` received, and ``index`` (its colour)."""

    robot: str
    index: int
    joined: bool
    frames: int
    trajectory_xyz: np.ndarray
    odometry_xyz: np.ndarray | None
    keyframes_xyz: np.ndarray


@dataclass(frozen=True, eq=False)
class MapSnapshot:
    """What one update logs, copied out of a map server (plain arrays: no lock needed to log it).

    ``loops``: status -> (L, 2, 3) segments (``accepted``, ``rejected``, ``candidates``);
    ``statuses``: loop number -> (status value, ``"robot/frame - robot/frame"``) of every loop;
    ``counts``: the scalars of ``stats/``.
    """

    frame: int
    camera_time_s: float
    version: int
    anchor: str | None
    robots: tuple[RobotView, ...]
    loops: Mapping[str, np.ndarray]
    statuses: Mapping[int, tuple[str, str]]
    counts: Mapping[str, float]


def _decimate(points: np.ndarray, max_points: int) -> np.ndarray:
    """Every k-th row so that at most ``max_points`` remain, the last row always kept."""
    if len(points) <= max_points:
        return points
    stride = math.ceil((len(points) - 1) / (max_points - 1))
    keep = np.r_[np.arange(0, len(points) - 1, stride), len(points) - 1]
    return points[keep]


@dataclass
class _Stats:
    updates: int = 0
    images: int = 0
    snapshot_ms: float = 0.0
    log_ms: float = 0.0
    image_ms: float = 0.0
    errors: list[str] = field(default_factory=list)


class RerunMapLog:
    """Logs a map server's state to Rerun (see the module docstring).

    ``clock``: the clock of :meth:`due` (seconds; default ``time.monotonic``; a benchmark passes
    the stream's own time). Raises ``ImportError`` with the install command when ``rerun-sdk``
    is missing, ``OSError`` when the port is taken.
    """

    def __init__(self, config: RerunConfig, clock: Callable[[], float] = time.monotonic) -> None:
        try:
            import rerun as rr
        except ImportError as err:  # pragma: no cover - the dev install has it
            raise ImportError("the Rerun live view needs rerun-sdk: pip install 'dslam[live]'") from err
        self._rr = rr
        self.config = config
        self._clock = clock
        self._lock = threading.Lock()
        self._colours: dict[str, int] = {}
        self._last_due: float | None = None
        self._last_traffic: tuple[float, np.ndarray] | None = None
        self._statuses: dict[int, str] = {}
        self._logged_loops: tuple | None = None
        self._logged_counts: list[float] | None = None
        self._kinds: list[str] = []
        self._joined: set[str] = set()
        self._frame = 0
        self._camera_time_s = 0.0
        self.stats = _Stats()
        self.uri: str | None = None
        self.recording = rr.RecordingStream(config.application_id, make_default=False, make_thread_default=False)
        sinks = []
        if config.path is not None:
            config.path.parent.mkdir(parents=True, exist_ok=True)
            sinks.append(rr.FileSink(str(config.path)))
        if config.serve_port is not None:
            server = rr.GrpcServerSink(bind_ip=LOOPBACK, port=int(config.serve_port),
                                       server_memory_limit=config.memory_limit)
            sinks.append(server)
            self.uri = server.uri
        self.recording.set_sinks(*sinks)
        # KITTI camera axes: x right, y down, z forward; the ground is the x-z plane
        self.recording.log("world", rr.ViewCoordinates.RDF, static=True)

    # -- when ------------------------------------------------------------------------------

    def due(self, now: float | None = None) -> bool:
        """True when ``interval_s`` has passed since the last update that was due (the first call: True)."""
        now = self._clock() if now is None else now
        if self._last_due is not None and now - self._last_due < self.config.interval_s:
            return False
        self._last_due = now
        return True

    def update(self, server, traffic=None, force: bool = False) -> bool:
        """:meth:`snapshot` and :meth:`log` when :meth:`due` (or ``force``); True when it logged.
        For callers that own the map server alone (the offline paths, tests, benchmarks)."""
        if not (force or self.due()):
            return False
        self.log(self.snapshot(server), traffic)
        return True

    # -- what --------------------------------------------------------------------------------

    def _index(self, robot: str) -> int:
        if robot not in self._colours:
            self._colours[robot] = len(self._colours)
        return self._colours[robot]

    def snapshot(self, server) -> MapSnapshot:
        """Copy what an update shows out of ``server`` (a :class:`~dslam.server.merge.MapServer`;
        the caller serialises the calls into it, e.g. holds the live server's lock)."""
        from dslam.server.merge import LoopStatus

        tick = time.perf_counter()
        result = server.map
        views: list[RobotView] = []
        positions: dict[str, tuple[np.ndarray, bool]] = {}  # robot -> (every frame's centre, in the common frame)
        frame, camera_time_s = 0, 0.0
        for robot in server.robots:
            count = server.frames_received(robot)
            if count == 0:
                continue
            frame = max(frame, count - 1)
            camera_time_s = max(camera_time_s, float(server.timestamps(robot)[-1]))
            raw = server.trajectory(robot)
            common = server.common_trajectory(robot)
            joined = common is not None
            shown = (common if joined else raw)[:, :3, 3].astype(np.float32)
            odometry = None
            if joined:
                common_from_origin = np.asarray(result.common_from_robot_origin[robot])
                odometry = (raw[:, :3, 3] @ common_from_origin[:3, :3].T + common_from_origin[:3, 3]).astype(np.float32)
            keyframes = np.array([f for f in server.code_frames(robot) if f < count], dtype=np.int64)
            positions[robot] = (shown, joined)
            views.append(RobotView(
                robot, self._index(robot), joined, count, _decimate(shown, self.config.max_points),
                None if odometry is None else _decimate(odometry, self.config.max_points),
                shown[keyframes] if keyframes.size else np.zeros((0, 3))))
        groups: dict[str, list[np.ndarray]] = {"accepted": [], "rejected": [], "candidates": []}
        group_of = {LoopStatus.VERIFIED: "accepted", LoopStatus.REJECTED: "rejected", LoopStatus.OUTLIER: "rejected",
                    LoopStatus.PENDING: "candidates"}
        statuses: dict[int, tuple[str, str]] = {}
        for record in server.loops:
            c = record.candidate
            statuses[record.number] = (record.status.value, f"{c.robot_a}/{c.frame_a} - {c.robot_b}/{c.frame_b}")
            group = group_of.get(record.status)
            a, b = positions.get(c.robot_a), positions.get(c.robot_b)
            if group is None or a is None or b is None or c.frame_a >= len(a[0]) or c.frame_b >= len(b[0]):
                continue
            if c.robot_a != c.robot_b and not (a[1] and b[1]):  # the two robots are not in one frame yet
                continue
            groups[group].append(np.stack([a[0][c.frame_a], b[0][c.frame_b]]))
        summary_counts = {
            "codes": float(server.detector.stats.codes),
            "candidates": float(len(server.loops)),
            "loops_verified": float(sum(record.status is LoopStatus.VERIFIED for record in server.loops)),
            "loops_rejected": float(sum(record.status in (LoopStatus.REJECTED, LoopStatus.OUTLIER) for record in server.loops)),
            "map_version": float(server.version),
            "robots_joined": float(sum(view.joined for view in views)),
        }
        snapshot = MapSnapshot(frame, camera_time_s, server.version, server.anchor, tuple(views),
                               {name: np.asarray(segments, dtype=np.float32).reshape(-1, 2, 3)
                                for name, segments in groups.items()},
                               statuses, summary_counts)
        with self._lock:
            self.stats.snapshot_ms += 1e3 * (time.perf_counter() - tick)
        return snapshot

    # -- logging -------------------------------------------------------------------------------

    def _set_time(self, wall_s: float) -> None:
        """The timelines of everything logged next on this thread (Rerun's time is per thread)."""
        self.recording.set_time("frame", sequence=self._frame)
        self.recording.set_time("camera_time", duration=self._camera_time_s)
        self.recording.set_time("wall_time", timestamp=wall_s)

    def log(self, snapshot: MapSnapshot, traffic=None, wall_s: float | None = None) -> None:
        """Send one snapshot (and the traffic of ``traffic``, a :class:`~dslam.comm.traffic.TrafficLog`).

        The robots share one entity per kind of drawing (a strip or points per robot, each with its
        colour and label): Rerun's cost is per call far more than per point. The loops and the
        counts are sent only when they changed."""
        rr = self._rr
        tick = time.perf_counter()
        wall_s = time.time() if wall_s is None else wall_s
        rec = self.recording
        with self._lock:
            self._frame, self._camera_time_s = snapshot.frame, snapshot.camera_time_s
            self._set_time(wall_s)
            events = self._events(snapshot)
        views = snapshot.robots
        if views:
            colours = np.array([_packed(robot_colour(v.index, not v.joined)) for v in views], dtype=np.uint32)
            rec.log("world/trajectories", rr.LineStrips3D([v.trajectory_xyz for v in views], colors=colours,
                                                          radii=[-2.0 if v.joined else -1.0 for v in views],
                                                          labels=[v.robot for v in views]))
            counts = [len(v.keyframes_xyz) for v in views]
            rec.log("world/keyframes", rr.Points3D(np.concatenate([v.keyframes_xyz for v in views]),
                                                   colors=np.repeat(colours, counts), radii=-3.0))
            placed = [v for v in views if v.odometry_xyz is not None]
            if placed:
                rec.log("world/odometry", rr.LineStrips3D(
                    [v.odometry_xyz for v in placed], radii=-0.75, labels=[f"{v.robot} odometry" for v in placed],
                    colors=np.array([_packed(robot_colour(v.index, True)) for v in placed], dtype=np.uint32)))
        loops_key = (snapshot.version, tuple(v.joined for v in views), tuple(len(x) for x in snapshot.loops.values()))
        if loops_key != self._logged_loops:
            self._logged_loops = loops_key
            for name, segments in snapshot.loops.items():
                colour = {"accepted": _ACCEPTED, "rejected": _REJECTED, "candidates": _CANDIDATE}[name]
                rec.log(f"world/loops/{name}", rr.LineStrips3D(segments, colors=_packed(colour), radii=-1.5))
        values = list(snapshot.counts.values())
        if values != self._logged_counts:
            if self._logged_counts is None:
                rec.log("stats", rr.SeriesLines(names=list(snapshot.counts)), static=True)
            self._logged_counts = values
            rec.log("stats", rr.Scalars(values))
        if traffic is not None:
            self._log_traffic(traffic, wall_s)
        for text, level in events:
            rec.log("events", rr.TextLog(text, level=level))
        with self._lock:
            self.stats.updates += 1
            self.stats.log_ms += 1e3 * (time.perf_counter() - tick)

    def _events(self, snapshot: MapSnapshot) -> list[tuple[str, str]]:
        """Joins and loop decisions since the previous snapshot (call with the lock held)."""
        events = []
        for view in snapshot.robots:
            if view.joined and view.robot not in self._joined:
                self._joined.add(view.robot)
                events.append((f"{view.robot} joined the map (anchor {snapshot.anchor}, map version {snapshot.version})",
                               "INFO"))
        for number, (status, where) in snapshot.statuses.items():
            if self._statuses.get(number) != status:
                self._statuses[number] = status
                if status != "pending":
                    events.append((f"loop {number} {where}: {status}", "WARN" if status in ("rejected", "outlier") else "INFO"))
        return events

    def _log_traffic(self, traffic, wall_s: float) -> None:
        """Bytes per message type (both directions): ``traffic/total_kB`` and, from the second
        update on, ``traffic/rate`` (bytes per second since the previous one); one series per
        type, in the order the types first appeared (their names sent again when one is added)."""
        rr = self._rr
        by_kind: dict[str, int] = {}
        for direction in traffic.totals().values():
            for kind, entry in direction["by_kind"].items():
                by_kind[kind] = by_kind.get(kind, 0) + int(entry["bytes"])
        new = [kind for kind in sorted(by_kind) if kind not in self._kinds]
        if new:
            self._kinds.extend(new)
            for series in ("traffic/total_kB", "traffic/rate"):
                self.recording.log(series, rr.SeriesLines(names=list(self._kinds)))
        if not self._kinds:
            return
        totals = np.array([by_kind.get(kind, 0) for kind in self._kinds], dtype=float)
        self.recording.log("traffic/total_kB", rr.Scalars(totals / 1e3))
        previous = self._last_traffic
        if previous is not None and wall_s > previous[0]:
            before = np.r_[previous[1], np.zeros(len(totals) - len(previous[1]))]
            self.recording.log("traffic/rate", rr.Scalars((totals - before) / (wall_s - previous[0])))
        self._last_traffic = (wall_s, totals)

    def image(self, robot: str, frame: int, image: np.ndarray, wall_s: float | None = None) -> None:
        """The latest image of ``robot`` the server received (``(H, W, 3) uint8``), logged at once
        (any thread)."""
        rr = self._rr
        tick = time.perf_counter()
        with self._lock:
            self._index(robot)
            self._set_time(time.time() if wall_s is None else wall_s)
        archetype = rr.Image(np.ascontiguousarray(image))
        if self.config.image_quality is not None:
            archetype = archetype.compress(self.config.image_quality)
        self.recording.log(f"images/{robot}", archetype)
        with self._lock:
            self.stats.images += 1
            self.stats.image_ms += 1e3 * (time.perf_counter() - tick)

    # -- the end -----------------------------------------------------------------------------

    def to_dict(self) -> dict:
        """Where it went and what it cost: updates, images, milliseconds spent (snapshot, log, images)."""
        with self._lock:
            s = self.stats
            return {"path": None if self.config.path is None else str(self.config.path), "uri": self.uri,
                    "updates": s.updates, "images": s.images, "snapshot_ms_total": round(s.snapshot_ms, 3),
                    "log_ms_total": round(s.log_ms, 3), "image_ms_total": round(s.image_ms, 3),
                    "errors": list(s.errors[:20])}

    def record_error(self, what: str, err: BaseException) -> None:
        """A failed update (counted in :meth:`to_dict`; the server runs on)."""
        with self._lock:
            self.stats.errors.append(f"{what}: {type(err).__name__}: {err}")
        log.warning("rerun: %s failed: %s: %s", what, type(err).__name__, err)

    def close(self) -> None:
        """Flush everything to the sinks and close them (the file gets its footer; the gRPC server stops)."""
        self.recording.flush()
        self.recording.disconnect()
