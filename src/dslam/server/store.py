"""The map server's durable state in SQLite, so that a restarted server resumes where it stopped.

What is stored (one file, ``server.sqlite`` in the server's output folder)
-------------------------------------------------------------------------
``odometry``   every odometry message processed: robot, frame, seq, time, ``cam_prev_from_cam``
               (16 float64, row-major), ``arrival`` (the order the server processed inputs) and
               ``keyframe`` (the robot's VO made the frame a keyframe: the bits of an
               :class:`~dslam.comm.OdometryBatch`; 0 for single odometry messages);
``codes``      every place code processed: robot, frame, seq, arrival, the code (float32);
``loops``      every loop candidate with its status, reason, GNC weight and the verification
               numbers (JSON), including the relative pose ``a_from_b`` a verified loop puts in
               the graph: a restart never asks for images or runs the pose CNN again for a
               decided candidate;
``progress``   per robot: the highest contiguous sequence number processed, the processed
               numbers above it, the finished heartbeat's number, duplicates dropped;
``graph``      the last optimised poses per robot (the warm start after a restart);
``cameras``    per robot, the camera of its latest :class:`~dslam.comm.Join` (fx, fy, cx, cy in
               pixels at ``width`` x ``height``, the size of the images it sends, and its stereo
               baseline, 0 for a monocular robot): a restarted server verifies with depth at once;
``meta``       the schema version, the anchor, the map version.

Everything the server did for one batch of messages is written in one transaction, and the
server acknowledges a message only after the transaction holding it has committed
(:mod:`dslam.server.node`): what an agent drops from its outbox is on disk. A message processed
but not committed when the process dies is not acknowledged either, so its agent sends it again.

A restart (:func:`restore_map_server`) replays odometry and codes in their original order into a
fresh :class:`~dslam.server.merge.MapServer` (the candidate detector is deterministic, so the
same candidates come back with the same numbers), then puts the stored loop decisions back
(:meth:`MapServer.restore_loops`) and optimises once.

Schema versions
---------------
``meta.schema_version`` says which schema a file has. This server writes version 3 and opens
older files by migrating them in place, each step in one transaction:

* 1 -> 2 (made before the keyframe bits were stored): ``ALTER TABLE odometry ADD COLUMN keyframe
  INTEGER NOT NULL DEFAULT 0``. Their odometry has no keyframe bits (0: unknown), so a robot
  resumed from such a store restarts at its last code frame, as before.
* 2 -> 3 (made before the robots' cameras were stored): the ``cameras`` table, empty. Until a
  robot joins again (its agent does at every start, and when it sees a new server) its loops are
  verified without depth, as before.

A file of a newer version than this server reads is refused (:class:`StoreError`), never changed.

Why SQLite
----------
It is in Python's standard library and needs no server process; a transaction is atomic, so a
``kill -9`` in the middle of a batch leaves the file at the previous commit; in WAL mode
(``journal_mode=WAL``) readers (a dashboard, ``sqlite3 server.sqlite``) do not block the
writer, and a commit appends to the log instead of rewriting pages. ``synchronous=NORMAL`` in
WAL mode survives any crash of the process (the case the fault tests exercise); ``FULL``
(:attr:`StoreConfig.synchronous`) also survives a power cut at the price of an fsync per
commit. An append-only log of messages would need its own framing, checksums, fsync policy
and compaction; SQLite gives all of that, plus queries, for free.
"""
from __future__ import annotations

import json
import sqlite3
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol

import numpy as np

from dslam.geometry import PinholeCamera
from dslam.server.candidates import LoopCandidate
from dslam.server.graph import PoseGraphResult
from dslam.server.merge import LoopRecord, LoopStatus, MapServer, ServerConfig
from dslam.server.verify import PoseEstimator, Verification

__all__ = ["MapState", "RobotProgressRow", "ServerStore", "StoreConfig", "StoreError", "StoredInput", "loop_record", "loop_row",
           "restore_map_server"]

SCHEMA_VERSION = 3

_SCHEMA = """
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS odometry (
    robot TEXT NOT NULL, frame INTEGER NOT NULL, seq INTEGER NOT NULL, time_s REAL NOT NULL,
    arrival INTEGER NOT NULL, cam_prev_from_cam BLOB NOT NULL, keyframe INTEGER NOT NULL DEFAULT 0,
    PRIMARY KEY (robot, frame));
CREATE TABLE IF NOT EXISTS codes (
    robot TEXT NOT NULL, frame INTEGER NOT NULL, seq INTEGER NOT NULL, arrival INTEGER NOT NULL,
    code BLOB NOT NULL, PRIMARY KEY (robot, frame));
CREATE TABLE IF NOT EXISTS loops (
    number INTEGER PRIMARY KEY, robot_a TEXT NOT NULL, frame_a INTEGER NOT NULL, robot_b TEXT NOT NULL,
    frame_b INTEGER NOT NULL, distance REAL NOT NULL, support INTEGER NOT NULL, direction INTEGER NOT NULL,
    status TEXT NOT NULL, reason TEXT NOT NULL, weight REAL, verification TEXT);
CREATE TABLE IF NOT EXISTS progress (
    robot TEXT PRIMARY KEY, contiguous_seq INTEGER NOT NULL, processed TEXT NOT NULL,
    finished_seq INTEGER, duplicates INTEGER NOT NULL);
CREATE TABLE IF NOT EXISTS graph (robot TEXT PRIMARY KEY, common_from_cam BLOB NOT NULL, frames INTEGER NOT NULL);
CREATE TABLE IF NOT EXISTS cameras (
    robot TEXT PRIMARY KEY, fx REAL NOT NULL, fy REAL NOT NULL, cx REAL NOT NULL, cy REAL NOT NULL,
    width INTEGER NOT NULL, height INTEGER NOT NULL, baseline_m REAL NOT NULL);
CREATE INDEX IF NOT EXISTS odometry_arrival ON odometry (arrival);
CREATE INDEX IF NOT EXISTS codes_arrival ON codes (arrival);
"""


class MapState(Protocol):
    """What :meth:`ServerStore.save_map` reads: ``anchor``, ``version`` and ``map`` (the last
    :class:`~dslam.server.graph.PoseGraphResult` or None), as on a :class:`MapServer`."""

    anchor: str | None
    version: int
    map: PoseGraphResult | None


class StoreError(RuntimeError):
    """The store file cannot be used: another schema version, or contents that contradict each other."""


@dataclass(frozen=True)
class StoreConfig:
    """``synchronous``: SQLite's ``PRAGMA synchronous`` (``"NORMAL"``: survives a crash of the
    process; ``"FULL"``: also a power cut, one fsync per commit)."""

    synchronous: str = "NORMAL"

    def __post_init__(self) -> None:
        if self.synchronous not in ("OFF", "NORMAL", "FULL", "EXTRA"):
            raise ValueError(f"StoreConfig.synchronous: {self.synchronous!r} is not OFF, NORMAL, FULL or EXTRA")


@dataclass(frozen=True)
class StoredInput:
    """One stored input of the map server, in processing order: ``kind`` is ``"odometry"``
    (``value`` = ``cam_prev_from_cam`` (4, 4)) or ``"code"`` (``value`` = the code (D,))."""

    kind: str
    robot: str
    frame: int
    seq: int
    time_s: float
    value: np.ndarray


@dataclass
class RobotProgressRow:
    """A robot's sequence numbers as stored: every seq <= ``contiguous_seq`` processed, plus
    ``processed`` above it; ``finished_seq``: the finished heartbeat's seq (None before)."""

    contiguous_seq: int = 0
    processed: set[int] = field(default_factory=set)
    finished_seq: int | None = None
    duplicates: int = 0


class ServerStore:
    """The SQLite file of one server (see the module docstring). Single writer: the server's
    worker thread. Writes go into the open transaction until :meth:`commit`. ``migrated_from``:
    the schema version the file had when this store migrated it on opening (None: no migration)."""

    def __init__(self, path: str | Path, config: StoreConfig = StoreConfig()) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        try:
            self._db = sqlite3.connect(self.path, check_same_thread=False, isolation_level="DEFERRED")
            self._db.execute("PRAGMA journal_mode=WAL")
            self._db.execute(f"PRAGMA synchronous={config.synchronous}")
            has_meta = self._db.execute("SELECT 1 FROM sqlite_master WHERE type = 'table' AND name = 'meta'").fetchone()
            found = self._meta("schema_version") if has_meta else None
            if found is not None and int(found) not in range(1, SCHEMA_VERSION + 1):
                self._db.close()  # before the schema script: a file this server cannot read is left untouched
                raise StoreError(f"{self.path}: store schema version {found}, this server reads 1 to {SCHEMA_VERSION}")
            self._db.executescript(_SCHEMA)
        except sqlite3.DatabaseError as err:
            raise StoreError(f"{self.path}: not a usable SQLite store ({err})") from None
        if found is None:
            self._set_meta("schema_version", str(SCHEMA_VERSION))
            self._db.commit()
        elif int(found) < SCHEMA_VERSION:
            self._migrate(int(found))
        self.migrated_from = None if found is None or int(found) == SCHEMA_VERSION else int(found)
        row = self._db.execute(
            "SELECT MAX(a) FROM (SELECT MAX(arrival) AS a FROM odometry UNION ALL SELECT MAX(arrival) FROM codes)"
        ).fetchone()
        self._next_arrival = 0 if row[0] is None else int(row[0]) + 1
        self.commits = 0

    # -- plumbing ---------------------------------------------------------------------------

    def _meta(self, key: str) -> str | None:
        row = self._db.execute("SELECT value FROM meta WHERE key = ?", (key,)).fetchone()
        return None if row is None else str(row[0])

    def _set_meta(self, key: str, value: str) -> None:
        self._db.execute("INSERT OR REPLACE INTO meta (key, value) VALUES (?, ?)", (key, value))

    def _migrate(self, version: int) -> None:
        """Schema ``version`` -> :data:`SCHEMA_VERSION`, one step per transaction (module docstring).

        1 -> 2: the keyframe bit of every odometry row (0 for the rows already there). 2 -> 3: the
        ``cameras`` table (made by the schema script on opening, empty); only the version changes."""
        while version < SCHEMA_VERSION:
            try:
                if version == 1:
                    columns = {row[1] for row in self._db.execute("PRAGMA table_info(odometry)")}
                    if "keyframe" not in columns:
                        self._db.execute("ALTER TABLE odometry ADD COLUMN keyframe INTEGER NOT NULL DEFAULT 0")
                elif version == 2:
                    self._db.executescript(_SCHEMA)  # the cameras table, if the file lacks it
                self._set_meta("schema_version", str(version + 1))
                self._db.commit()
            except sqlite3.DatabaseError as err:
                self._db.rollback()
                raise StoreError(f"{self.path}: could not migrate the store from schema version {version} ({err})") from None
            version += 1

    def commit(self) -> None:
        """Make everything written since the last commit durable (one transaction)."""
        self._db.commit()
        self.commits += 1

    def close(self) -> None:
        """Commit and close (idempotent)."""
        if self._db is not None:
            self._db.commit()
            self._db.close()
            self._db = None  # type: ignore[assignment]

    def __enter__(self) -> "ServerStore":
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()

    @property
    def empty(self) -> bool:
        """True when nothing was ever processed into this store."""
        return self._next_arrival == 0 and self.loop_count() == 0

    # -- writing ----------------------------------------------------------------------------

    def add_odometry(self, robot: str, frame: int, seq: int, time_s: float, cam_prev_from_cam: np.ndarray,
                     keyframe: bool = False) -> None:
        self._db.execute(
            "INSERT INTO odometry (robot, frame, seq, time_s, arrival, cam_prev_from_cam, keyframe) "
            "VALUES (?, ?, ?, ?, ?, ?, ?)",
            (robot, int(frame), int(seq), float(time_s), self._next_arrival,
             np.ascontiguousarray(cam_prev_from_cam, dtype="<f8").tobytes(), 1 if keyframe else 0),
        )
        self._next_arrival += 1

    def add_code(self, robot: str, frame: int, seq: int, code: np.ndarray) -> None:
        self._db.execute(
            "INSERT INTO codes (robot, frame, seq, arrival, code) VALUES (?, ?, ?, ?, ?)",
            (robot, int(frame), int(seq), self._next_arrival, np.ascontiguousarray(code, dtype="<f4").tobytes()),
        )
        self._next_arrival += 1

    def save_loops(self, records: Iterable[LoopRecord]) -> None:
        """Insert or update these loop records (all of their fields)."""
        self._db.executemany("INSERT OR REPLACE INTO loops VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                             [loop_row(record) for record in records])

    def save_progress(self, robot: str, progress: RobotProgressRow) -> None:
        self._db.execute(
            "INSERT OR REPLACE INTO progress VALUES (?, ?, ?, ?, ?)",
            (robot, progress.contiguous_seq, json.dumps(sorted(progress.processed)), progress.finished_seq,
             progress.duplicates),
        )

    def save_map(self, server: MapServer | MapState) -> None:
        """The anchor, the map version and the last optimised poses of every joined robot
        (of a map server, or of a copy of those three fields taken under the server's lock)."""
        if server.anchor is not None:
            self._set_meta("anchor", server.anchor)
        self._set_meta("version", str(server.version))
        if server.map is not None:
            for robot, poses in server.map.common_from_cam.items():
                self._db.execute("INSERT OR REPLACE INTO graph VALUES (?, ?, ?)",
                                 (robot, np.ascontiguousarray(poses, dtype="<f8").tobytes(), len(poses)))

    def save_camera(self, robot: str, camera: PinholeCamera, baseline_m: float = 0.0) -> None:
        """``robot``'s camera (its latest join), replacing the one stored."""
        self._db.execute("INSERT OR REPLACE INTO cameras VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
                         (robot, float(camera.fx), float(camera.fy), float(camera.cx), float(camera.cy),
                          int(camera.width), int(camera.height), float(baseline_m)))

    # -- reading ----------------------------------------------------------------------------

    def cameras(self) -> dict[str, tuple[PinholeCamera, float]]:
        """Per robot, ``(camera, baseline_m)`` of its latest stored join."""
        return {str(robot): (PinholeCamera(float(fx), float(fy), float(cx), float(cy), int(w), int(h)), float(b))
                for robot, fx, fy, cx, cy, w, h, b in self._db.execute("SELECT * FROM cameras ORDER BY robot")}

    def inputs(self) -> Iterator[StoredInput]:
        """Every stored odometry message and code, in the order the server processed them."""
        query = (
            "SELECT 'odometry', robot, frame, seq, time_s, cam_prev_from_cam, arrival FROM odometry "
            "UNION ALL SELECT 'code', robot, frame, seq, 0.0, code, arrival FROM codes ORDER BY 7"
        )
        for kind, robot, frame, seq, time_s, blob, _ in self._db.execute(query):
            value = np.frombuffer(blob, dtype="<f8").reshape(4, 4) if kind == "odometry" else np.frombuffer(blob, dtype="<f4")
            yield StoredInput(kind, robot, int(frame), int(seq), float(time_s), value.copy())

    def counts(self) -> dict[str, dict[str, int]]:
        """``{"odometry": {robot: frames}, "codes": {robot: codes}}``, what the store holds."""
        out: dict[str, dict[str, int]] = {}
        for table in ("odometry", "codes"):
            out[table] = {robot: int(n) for robot, n in self._db.execute(f"SELECT robot, COUNT(*) FROM {table} GROUP BY robot")}
        return out

    def odometry_frames(self, robot: str) -> np.ndarray:
        """(N,) frames of ``robot`` with stored odometry, increasing."""
        return np.array([f for (f,) in self._db.execute("SELECT frame FROM odometry WHERE robot = ? ORDER BY frame", (robot,))],
                        dtype=np.int64)

    def keyframe_frames(self) -> dict[str, set[int]]:
        """Per robot, the frames with stored odometry that its VO made keyframes."""
        out: dict[str, set[int]] = {}
        for robot, frame in self._db.execute("SELECT robot, frame FROM odometry WHERE keyframe != 0"):
            out.setdefault(str(robot), set()).add(int(frame))
        return out

    def code_frames(self, robot: str) -> np.ndarray:
        """(M,) frames of ``robot`` with a stored code, increasing."""
        return np.array([f for (f,) in self._db.execute("SELECT frame FROM codes WHERE robot = ? ORDER BY frame", (robot,))],
                        dtype=np.int64)

    def loop_count(self) -> int:
        return int(self._db.execute("SELECT COUNT(*) FROM loops").fetchone()[0])

    def loops(self) -> list[LoopRecord]:
        """The stored loop records, by number (numbers 0..L-1, none missing)."""
        records = []
        for row in self._db.execute("SELECT * FROM loops ORDER BY number"):
            if row[0] != len(records):
                raise StoreError(f"{self.path}: loop numbers are not 0..{len(records)} (found {row[0]})")
            records.append(loop_record(row))
        return records

    def rollback(self) -> None:
        """Drop everything written since the last commit."""
        self._db.rollback()

    def progress(self) -> dict[str, RobotProgressRow]:
        """Every robot's stored sequence numbers."""
        return {
            robot: RobotProgressRow(int(contiguous), set(json.loads(processed)),
                                    None if finished is None else int(finished), int(duplicates))
            for robot, contiguous, processed, finished, duplicates in self._db.execute("SELECT * FROM progress")
        }

    def map_state(self) -> tuple[str | None, int, dict[str, np.ndarray]]:
        """``(anchor, version, {robot: common_from_cam (N, 4, 4)})`` of the last stored map."""
        version = self._meta("version")
        poses = {robot: np.frombuffer(blob, dtype="<f8").reshape(int(n), 4, 4).copy()
                 for robot, blob, n in self._db.execute("SELECT robot, common_from_cam, frames FROM graph")}
        return self._meta("anchor"), 0 if version is None else int(version), poses


def loop_row(record: LoopRecord) -> tuple:
    """The ``loops`` table's row of ``record``: number, robot_a, frame_a, robot_b, frame_b, distance,
    support, direction, status, reason, weight (None for NaN), verification (JSON text or None)."""
    c = record.candidate
    verification = None if record.verification is None else json.dumps(record.verification.to_dict())
    weight = None if record.weight != record.weight else float(record.weight)
    return (int(record.number), c.robot_a, int(c.frame_a), c.robot_b, int(c.frame_b), float(c.distance), int(c.support),
            int(c.direction), record.status.value, record.reason, weight, verification)


def loop_record(row: tuple) -> LoopRecord:
    """The :class:`LoopRecord` of a ``loops`` row (:func:`loop_row`); ``ValueError`` for an unknown
    status or a verification that does not parse."""
    number, ra, fa, rb, fb, distance, support, direction, status, reason, weight, verification = row
    candidate = LoopCandidate(ra, int(fa), rb, int(fb), float(distance), int(support), int(direction))
    return LoopRecord(int(number), candidate, LoopStatus(status), reason,
                      None if verification is None else _verification_from_json(verification),
                      float("nan") if weight is None else float(weight))


def _verification_from_json(text: str) -> Verification:
    values = json.loads(text)
    for name in ("a_from_b", "a_from_b_forward", "b_from_a_backward"):
        values[name] = np.asarray(values[name], dtype=float)
    return Verification(**values)


def restore_map_server(
    store: ServerStore,
    estimate: PoseEstimator,
    config: ServerConfig = ServerConfig(),
    depth=None,
    camera=None,
) -> MapServer:
    """A :class:`MapServer` rebuilt from ``store``: its inputs replayed in their original order,
    the stored loop decisions put back, the graph optimised once (from the stored poses); the
    stored cameras set (:meth:`MapServer.set_camera`).

    The anchor is the stored one (a configured ``config.anchor`` that disagrees raises
    :class:`StoreError`: the common frame cannot change under a running map).
    """
    from dataclasses import replace

    anchor, version, poses = store.map_state()
    if config.anchor is not None and anchor is not None and config.anchor != anchor:
        raise StoreError(f"{store.path}: the stored map is anchored on robot {anchor!r}, the server is configured "
                         f"with anchor {config.anchor!r}")
    server = MapServer(estimate, replace(config, anchor=anchor or config.anchor), depth=depth, camera=camera)
    for robot, (robot_camera, _) in store.cameras().items():
        server.set_camera(robot, robot_camera)
    for item in store.inputs():
        if item.kind == "odometry":
            server.on_odometry(item.robot, item.frame, item.value, item.time_s)
        else:
            server.on_code(item.robot, item.frame, item.value)
    try:
        server.restore_loops(store.loops(), version=version, warm_start=poses or None)
    except ValueError as err:
        raise StoreError(f"{store.path}: {err}") from None
    return server
