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
    reference (both robots joined, or the same robot). A group is sent when its loops or the map
    changed, and not before it has a line to draw.
``images/<robot>``
    The latest image the server received from the robot, sent with the next update, as a JPEG:
    the bytes the robot sent when it sent a JPEG, else compressed here.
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

Cost. Rerun's Python SDK costs about 0.1-0.2 ms per ``log`` call whatever its size (the
conversion to Arrow in Python, then the Rust side), so the logger makes few calls: the map is
logged at most every ``RerunConfig.interval_s`` (5 s), the robots sharing one entity per kind of
drawing (each trajectory with at most ``max_points`` points: every k-th frame beyond that, the
last one always); an entity is sent only when what it is made of changed, a line's colours,
widths and labels only when the robots or their joined flags did (the viewer keeps each
component's latest value); the images wait for the next update (one per robot at most) and go
as JPEGs (a raw image costs the SDK about ten times as much). An update costs about 1.5-2 ms of
CPU on a loaded 2-core machine, an image about 0.5 ms; neither grows with the number of codes.
:meth:`RerunMapLog.snapshot` copies what it needs out of the
:class:`~dslam.server.merge.MapServer` under the caller's lock (the live server's): only the
frames, codes and loop candidates received since the previous snapshot (:class:`_Track`,
:class:`_Loops`); :meth:`RerunMapLog.log` sends it without that lock.
``benchmarks/bench_rerun_overhead.py`` measures the cost against the server's own time per code.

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
    at least one of the two. ``interval_s``: the map, the traffic, the counts and the latest
    images are logged at most this often (0: at every call). The default, 5 s, keeps the cost
    within 5 % of the server's time per code with its networks verifying loops
    (``benchmarks/bench_rerun_overhead.py``, docs/live.md); 2 s (the pace of the map updates the
    robots get) refreshes the view 2.5 times as often for about twice the cost.
    ``max_points``: points per trajectory line at most.
    ``memory_limit``: what the gRPC server buffers for viewers that connect late (Rerun's format,
    e.g. ``"512MiB"``). ``image_quality``: JPEG quality (1..100) of the logged images the
    robots did not send as JPEG (those they did are logged as received, bytes untouched).
    """

    path: Path | None = None
    serve_port: int | None = None
    interval_s: float = 5.0
    max_points: int = 2000
    memory_limit: str = "512MiB"
    image_quality: int = 75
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
        if isinstance(self.image_quality, bool) or not 1 <= int(self.image_quality) <= 100:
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

    ``loops``: status -> (L, 2, 3) segments (``accepted``, ``rejected``, ``candidates``), and
    ``loop_numbers`` the loop-record numbers of those segments;
    ``statuses``: loop number -> (status value, ``"robot/frame - robot/frame"``) of the loops
    whose status changed since the previous snapshot (every loop in the first);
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
    loop_numbers: Mapping[str, tuple[int, ...]] = field(default_factory=dict)


def _decimate(points: np.ndarray, max_points: int) -> np.ndarray:
    """Every k-th row so that at most ``max_points`` remain, the last row always kept."""
    if len(points) <= max_points:
        return points
    stride = math.ceil((len(points) - 1) / (max_points - 1))
    keep = np.r_[np.arange(0, len(points) - 1, stride), len(points) - 1]
    return points[keep]


class _Track:
    """One robot's frames as the logger last copied them out of the map server: camera centres of
    its raw odometry (a buffer that doubles when full) and its code frames. The map server only
    appends to both, so each snapshot copies the new rows only."""

    __slots__ = ("xyz", "count", "codes", "last_time_s")

    def __init__(self) -> None:
        self.xyz = np.zeros((0, 3))
        self.count = 0
        self.codes = np.zeros(0, dtype=np.int64)
        self.last_time_s = 0.0

    def extend(self, server, robot: str) -> int:
        """Copy what ``server`` received from ``robot`` since the last call; returns its frame count."""
        count = server.frames_received(robot)
        if count < self.count:
            self.__init__()  # another map server (restored after a restart): copy it all again
        if count > self.count:
            new = server.trajectory(robot, start=self.count)[:, :3, 3]
            count = self.count + len(new)
            if count > len(self.xyz):
                grown = np.empty((max(count, 2 * len(self.xyz), 256), 3))
                grown[: self.count] = self.xyz[: self.count]
                self.xyz = grown
            self.xyz[self.count: count] = new
            self.last_time_s = float(server.timestamps(robot, start=count - 1)[-1])
            self.count = count
        codes = server.code_frames(robot, start=len(self.codes))
        if codes:
            self.codes = np.concatenate([self.codes, np.asarray(codes, dtype=np.int64)])
        return self.count


class _Loops:
    """The map server's loop candidates as arrays (robots' colour indices, frames, a status code
    each), grown by the records added since the last snapshot; the segments of a status group are
    one fancy index into the robots' drawn positions, not a loop over the candidates, and they are
    computed again only when the map version, the robots' joined flags or a status changed (or a
    loop still waits for its frames' odometry)."""

    PENDING, VERIFIED, REJECTED, OUTLIER, OTHER = 0, 1, 2, 3, 4
    GROUPS = ("accepted", "rejected", "candidates")
    #: status code -> its group's place in GROUPS (-1: not drawn, e.g. a dropped candidate)
    GROUP_OF = np.array([2, 0, 1, 1, -1], dtype=np.int8)

    def __init__(self) -> None:
        self.ends = np.zeros((0, 4), dtype=np.int64)  # robot a, frame a, robot b, frame b (colour indices)
        self.codes = np.zeros(0, dtype=np.int8)
        self.texts: list[str] = []
        self._drawn: tuple | None = None  # (key, loops, numbers) of the last computation
        self._waiting = False  # some loop of a drawn status lacked its frames' odometry then

    def update(self, records, index_of, views, shown_of, version: int) -> tuple[dict, dict, dict]:
        """The segments and record numbers per group, and ``number -> (status, text)`` of the
        records whose status changed since the last call (every record the first time)."""
        from dslam.server.merge import LoopStatus

        code_of = {LoopStatus.PENDING: self.PENDING, LoopStatus.VERIFIED: self.VERIFIED,
                   LoopStatus.REJECTED: self.REJECTED, LoopStatus.OUTLIER: self.OUTLIER}
        known = len(self.texts)
        if len(records) < known or (known and records[known - 1].number != known - 1):
            self.__init__()  # another map server: read its candidates again
            known = 0
        if len(records) > known:
            new = [record.candidate for record in records[known:]]
            self.ends = np.concatenate([self.ends, np.array(
                [(index_of(c.robot_a), c.frame_a, index_of(c.robot_b), c.frame_b) for c in new], dtype=np.int64)])
            self.texts.extend(f"{c.robot_a}/{c.frame_a} - {c.robot_b}/{c.frame_b}" for c in new)
        codes = np.fromiter((code_of.get(record.status, self.OTHER) for record in records), dtype=np.int8,
                            count=len(records))
        before = np.r_[self.codes, np.full(len(codes) - len(self.codes), -1, dtype=np.int8)]
        changed = {int(n): (records[n].status.value, self.texts[n]) for n in np.flatnonzero(codes != before)}
        self.codes = codes
        key = (version, tuple((v.index, v.joined) for v in views), codes.tobytes())
        if self._drawn is not None and self._drawn[0] == key and not self._waiting:
            return self._drawn[1], self._drawn[2], changed
        # where each robot's frames sit in one array of every drawn position
        robots = 1 + max([int(i) for i in shown_of] + [int(self.ends[:, [0, 2]].max(initial=-1))])
        offset, count, joined = np.zeros(robots, np.int64), np.zeros(robots, np.int64), np.zeros(robots, bool)
        at = 0
        for view in views:
            offset[view.index], count[view.index], joined[view.index] = at, view.frames, view.joined
            at += view.frames
        every = np.concatenate([shown_of[v.index] for v in views]) if views else np.zeros((0, 3), np.float32)
        ra, fa, rb, fb = self.ends.T
        received = (fa < count[ra]) & (fb < count[rb])
        drawn = received & ((ra == rb) | (joined[ra] & joined[rb]))
        loops, numbers = {}, {}
        group = self.GROUP_OF[codes]
        self._waiting = bool(np.any(~received & (group >= 0)))
        for place, name in enumerate(self.GROUPS):
            pick = np.flatnonzero(drawn & (group == place))
            loops[name] = np.stack([every[offset[ra[pick]] + fa[pick]], every[offset[rb[pick]] + fb[pick]]], axis=1)
            numbers[name] = tuple(pick.tolist())
        self._drawn = (key, loops, numbers)
        return loops, numbers, changed


@dataclass
class _Stats:
    updates: int = 0
    images: int = 0
    images_received: int = 0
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
        self._tracks: dict[str, _Track] = {}
        self._images: dict[str, tuple[int, np.ndarray, bytes | None]] = {}  # robot -> the image for the next update
        self._loops = _Loops()
        self._logged_style: dict[str, tuple] = {}  # entity -> the robots (and joined flags) its colours were sent for
        self._logged_keys: dict[str, tuple] = {}  # entity -> what its last row was made of
        self._last_due: float | None = None
        self._last_traffic: tuple[float, np.ndarray] | None = None
        self._statuses: dict[int, str] = {}
        from dslam.comm.messages import MessageType

        # every message type from the start, so that the traffic series keep one count of values
        # (a kind outside them, e.g. "malformed", is added when it first comes)
        self._kinds: list[str] = [kind.label for kind in MessageType]
        self._kinds_sent = 0
        self._joined: set[str] = set()
        self._frame = 0
        self._wall_s = time.time()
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
        self._image_heights: dict[str, float] = {}  # robot -> the rows its images take in the images view
        self._send_layout()

    def _send_layout(self) -> None:
        """The viewer's default layout (once; a viewer keeps any layout its user made): the map
        large, the latest images (one under the other), the counts, the traffic and the events
        beside it; the time panel on the ``frame`` timeline, following the newest data."""
        import rerun.blueprint as rrb

        layout = rrb.Blueprint(
            rrb.Horizontal(
                rrb.Spatial3DView(origin="world", name="map (common frame)"),
                rrb.Vertical(
                    rrb.Spatial2DView(origin="images", name="latest images"),
                    rrb.TimeSeriesView(origin="stats", name="counts"),
                    rrb.TimeSeriesView(origin="traffic/rate", name="traffic, bytes/s"),
                    rrb.TimeSeriesView(origin="traffic/total_kB", name="traffic, kB so far"),
                    rrb.TextLogView(origin="events", name="events"),
                    row_shares=[3, 2, 2, 2, 2],
                ),
                column_shares=[3, 2],
            ),
            rrb.TimePanel(timeline="frame", play_state="following"),
            collapse_panels=True,
        )
        self.recording.send_blueprint(layout, make_active=False, make_default=True)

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
        the caller serialises the calls into it, e.g. holds the live server's lock). Only the
        frames, codes and loop candidates received since the previous snapshot are copied
        (:class:`_Track`, :class:`_Loops`); the rest is numpy on arrays the logger already holds,
        so the time under the lock hardly grows with the length of the run."""
        tick = time.thread_time()
        result = server.map
        views: list[RobotView] = []
        shown_of: dict[int, np.ndarray] = {}  # robot's colour index -> every frame's centre as drawn
        frame, camera_time_s = 0, 0.0
        for robot in server.robots:
            track = self._tracks.setdefault(robot, _Track())
            count = track.extend(server, robot)
            if count == 0:
                continue
            frame = max(frame, count - 1)
            camera_time_s = max(camera_time_s, track.last_time_s)
            raw = track.xyz[:count]
            common = server.common_trajectory(robot)  # stacks only the frames after the last optimisation
            joined = common is not None
            shown = (common[:, :3, 3] if joined else raw).astype(np.float32)
            odometry = None
            if joined:
                common_from_origin = np.asarray(result.common_from_robot_origin[robot])
                odometry = (raw @ common_from_origin[:3, :3].T + common_from_origin[:3, 3]).astype(np.float32)
            keyframes = track.codes[track.codes < count]
            index = self._index(robot)
            shown_of[index] = shown
            views.append(RobotView(
                robot, index, joined, count, _decimate(shown, self.config.max_points),
                None if odometry is None else _decimate(odometry, self.config.max_points),
                shown[keyframes] if keyframes.size else np.zeros((0, 3), np.float32)))
        loops, numbers, changed = self._loops.update(server.loops, self._index, views, shown_of, server.version)
        codes = self._loops.codes
        summary_counts = {
            "codes": float(server.detector.stats.codes),
            "candidates": float(len(codes)),
            "loops_verified": float(np.count_nonzero(codes == _Loops.VERIFIED)),
            "loops_rejected": float(np.count_nonzero((codes == _Loops.REJECTED) | (codes == _Loops.OUTLIER))),
            "map_version": float(server.version),
            "robots_joined": float(sum(view.joined for view in views)),
        }
        snapshot = MapSnapshot(frame, camera_time_s, server.version, server.anchor, tuple(views), loops,
                               changed, summary_counts, numbers)
        with self._lock:
            self.stats.snapshot_ms += 1e3 * (time.thread_time() - tick)
        return snapshot

    # -- logging -------------------------------------------------------------------------------

    def _set_time(self, wall_s: float) -> None:
        """The timelines of everything logged next on this thread (Rerun's time is per thread)."""
        self.recording.set_time("frame", sequence=self._frame)
        self.recording.set_time("camera_time", duration=self._camera_time_s)
        self.recording.set_time("wall_time", timestamp=wall_s)

    def log(self, snapshot: MapSnapshot, traffic=None, wall_s: float | None = None) -> None:
        """Send one snapshot (and the traffic of ``traffic``, a :class:`~dslam.comm.traffic.TrafficLog`).

        Rerun's cost is per call and per component far more than per point, so: the robots share
        one entity per kind of drawing (a strip or points per robot); an entity is sent only when
        what it is made of changed (the map version, the robots' frames, codes, loops, counts);
        and the lines' colours, widths and labels only when the robots or their joined flags
        changed, the strips alone otherwise (the viewer keeps the latest value of each component)."""
        rr = self._rr
        tick = time.thread_time()
        wall_s = time.time() if wall_s is None else wall_s
        rec = self.recording
        with self._lock:
            self._frame, self._camera_time_s, self._wall_s = snapshot.frame, snapshot.camera_time_s, wall_s
            self._set_time(wall_s)
            events = self._events(snapshot)
        views = snapshot.robots
        style = tuple((v.robot, v.joined) for v in views)
        frames = (snapshot.version, style, tuple(v.frames for v in views))
        if views and self._changed("world/trajectories", frames):
            self._strips("world/trajectories", [v.trajectory_xyz for v in views], style, lambda: dict(
                colors=np.array([_packed(robot_colour(v.index, not v.joined)) for v in views], dtype=np.uint32),
                radii=np.array([-2.0 if v.joined else -1.0 for v in views], dtype=np.float32),
                labels=[v.robot for v in views]))
        counts = [len(v.keyframes_xyz) for v in views]
        if views and self._changed("world/keyframes", (snapshot.version, style, tuple(counts))):
            colours = np.array([_packed(robot_colour(v.index, not v.joined)) for v in views], dtype=np.uint32)
            rec.log("world/keyframes", rr.Points3D(np.concatenate([v.keyframes_xyz for v in views]),
                                                   colors=np.repeat(colours, counts), radii=-3.0))
        placed = [v for v in views if v.odometry_xyz is not None]
        if placed and self._changed("world/odometry", frames):
            self._strips("world/odometry", [v.odometry_xyz for v in placed], tuple(v.robot for v in placed), lambda: dict(
                colors=np.array([_packed(robot_colour(v.index, True)) for v in placed], dtype=np.uint32),
                radii=-0.75, labels=[f"{v.robot} odometry" for v in placed], show_labels=False))
        for name, segments in snapshot.loops.items():
            # a group is sent when its loops or where they are drawn changed; never while it is empty
            # and was never drawn (no entity for what has not happened yet)
            entity = f"world/loops/{name}"
            key = (snapshot.version, style, snapshot.loop_numbers.get(name, (len(segments),)))
            if (len(segments) or entity in self._logged_keys) and self._changed(entity, key):
                colour = _packed({"accepted": _ACCEPTED, "rejected": _REJECTED, "candidates": _CANDIDATE}[name])
                # the two frames' positions as dots too: a loop between frames that the map put
                # on one spot (as it should) is a dot, not an invisible line
                rec.log(entity, rr.LineStrips3D(segments, colors=colour, radii=-1.5),
                        rr.Points3D(segments.reshape(-1, 3), colors=colour, radii=-4.0))
        values = tuple(snapshot.counts.values())
        if self._changed("stats", values):
            if "stats/names" not in self._logged_keys:
                self._logged_keys["stats/names"] = ()
                rec.log("stats", rr.SeriesLines(names=list(snapshot.counts)), static=True)
            rec.log("stats", rr.Scalars(np.array(values)))
        if traffic is not None:
            self._log_traffic(traffic, wall_s)
        tock = time.thread_time()
        self._log_images()
        tick += time.thread_time() - tock  # counted in image_ms
        for text, level in events:
            rec.log("events", rr.TextLog(text, level=level))
        with self._lock:
            self.stats.updates += 1
            self.stats.log_ms += 1e3 * (time.thread_time() - tick)

    def _changed(self, entity: str, key: tuple) -> bool:
        """Whether ``entity`` was last sent from something else than ``key`` (and remember ``key``)."""
        if self._logged_keys.get(entity) == key:
            return False
        self._logged_keys[entity] = key
        return True

    def _strips(self, entity: str, strips: list[np.ndarray], style: tuple, looks: Callable[[], dict]) -> None:
        """Line strips, with ``looks()`` (colours, radii, labels) when ``style`` (which strips they
        are) differs from the last time, else the strips alone."""
        rr = self._rr
        if self._logged_style.get(entity) != style:
            self._logged_style[entity] = style
            self.recording.log(entity, rr.LineStrips3D(strips, **looks()))
        else:
            self.recording.log(entity, rr.LineStrips3D.from_fields(strips=strips))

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
        type: every :class:`~dslam.comm.messages.MessageType` in its order, then any other kind
        in the order it first came (the names are static, sent again when one is added)."""
        rr = self._rr
        by_kind = traffic.bytes_by_kind()  # kept by the log as it counts: no walk over its bins
        self._kinds.extend(kind for kind in sorted(by_kind) if kind not in self._kinds)
        if len(self._kinds) != self._kinds_sent:
            self._kinds_sent = len(self._kinds)
            for series in ("traffic/total_kB", "traffic/rate"):
                self.recording.log(series, rr.SeriesLines(names=list(self._kinds)), static=True)
        totals = np.array([by_kind.get(kind, 0) for kind in self._kinds], dtype=float)
        self.recording.log("traffic/total_kB", rr.Scalars(totals / 1e3))
        previous = self._last_traffic
        if previous is not None and wall_s > previous[0]:
            before = np.r_[previous[1], np.zeros(len(totals) - len(previous[1]))]
            self.recording.log("traffic/rate", rr.Scalars((totals - before) / (wall_s - previous[0])))
        self._last_traffic = (wall_s, totals)

    def image(self, robot: str, frame: int, image: np.ndarray, wall_s: float | None = None,
              jpeg: bytes | None = None) -> None:
        """Keep ``image``, the latest image of ``robot`` the server received (``(H, W, 3)`` RGB or
        ``(H, W)`` gray ``uint8``; ``jpeg``: its bytes when the robot sent a JPEG), for the next
        :meth:`log` (any thread; cheap: a later image of the same robot replaces it, so what the
        images cost is bounded by the update rate, not by the rate of loop candidates).
        ``wall_s`` is accepted for the callers' symmetry; the image is logged at the update's time."""
        pixels = np.asarray(image)
        if pixels.dtype != np.uint8 or not (pixels.ndim == 2 or (pixels.ndim == 3 and pixels.shape[2] == 3)):
            raise ValueError(f"image: expected (H, W) or (H, W, 3) uint8, got {pixels.shape} {pixels.dtype}")
        if jpeg is None and pixels.flags.writeable:
            pixels = pixels.copy()  # the caller may reuse its buffer before the update
        with self._lock:
            self._index(robot)
            self._images[robot] = (int(frame), pixels, jpeg)
            self.stats.images_received += 1

    def _log_images(self) -> None:
        """The images kept since the last update, one per robot, as JPEGs: the bytes as received
        when the robot sent a JPEG, else compressed here at ``image_quality`` (Rerun's viewer
        decodes JPEG and PNG, not WebP; a raw image costs Rerun's SDK about ten times as much)."""
        rr = self._rr
        with self._lock:
            images, self._images = self._images, {}
        if not images:
            return
        tick = time.thread_time()
        import cv2

        for robot, (_frame, pixels, jpeg) in images.items():
            if robot not in self._image_heights:  # each robot's images under the previous robot's (static, once)
                top = float(sum(self._image_heights.values()))
                self._image_heights[robot] = 1.05 * pixels.shape[0]
                self.recording.log(f"images/{robot}", rr.Transform3D(translation=[0.0, top, 0.0]), static=True)
            if jpeg is None:
                bgr = pixels if pixels.ndim == 2 else cv2.cvtColor(np.ascontiguousarray(pixels), cv2.COLOR_RGB2BGR)
                ok, buffer = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, int(self.config.image_quality)])
                if not ok:
                    raise ValueError(f"image: OpenCV could not encode a {pixels.shape} image as JPEG")
                jpeg = buffer.tobytes()
            self.recording.log(f"images/{robot}", rr.EncodedImage(contents=jpeg, media_type="image/jpeg"))
        with self._lock:
            self.stats.images += len(images)
            self.stats.image_ms += 1e3 * (time.thread_time() - tick)

    # -- the end -----------------------------------------------------------------------------

    def to_dict(self) -> dict:
        """Where it went and what it cost: updates, images logged and received, milliseconds of CPU
        time spent by the calling threads (snapshot, log, images; Rerun's own threads not included)."""
        with self._lock:
            s = self.stats
            return {"path": None if self.config.path is None else str(self.config.path), "uri": self.uri,
                    "updates": s.updates, "images": s.images, "images_received": s.images_received,
                    "snapshot_ms_total": round(s.snapshot_ms, 3),
                    "log_ms_total": round(s.log_ms, 3), "image_ms_total": round(s.image_ms, 3),
                    "errors": list(s.errors[:20])}

    def record_error(self, what: str, err: BaseException) -> None:
        """A failed update (counted in :meth:`to_dict`; the server runs on)."""
        with self._lock:
            self.stats.errors.append(f"{what}: {type(err).__name__}: {err}")
        log.warning("rerun: %s failed: %s: %s", what, type(err).__name__, err)

    def close(self) -> None:
        """Send the images kept since the last update (at its time), flush everything to the sinks and
        close them (the file gets its footer; the gRPC server stops)."""
        try:
            with self._lock:
                self._set_time(self._wall_s)
            self._log_images()
        except Exception as err:  # noqa: BLE001 - the recording must still be closed
            self.record_error("images at close", err)
        self.recording.flush()
        self.recording.disconnect()
