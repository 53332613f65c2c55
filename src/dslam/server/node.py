"""The map server as a process: :class:`~dslam.server.merge.MapServer` behind a Zenoh transport.

This is the only module of :mod:`dslam.server` that touches the network. It moves messages and
nothing else: every decision is :class:`MapServer`'s.

Flow
----
Subscriptions on ``dslam/robot/*/odom``, ``.../code`` and ``.../heartbeat`` feed one bounded
inbox; the ingestion thread (the one in :meth:`ServerNode.run`) takes the messages in arrival
order, in batches of at most ``batch_max``, and calls the map server:

* :class:`~dslam.comm.Odometry` -> :meth:`MapServer.add_odometry`; an
  :class:`~dslam.comm.OdometryBatch` is the same, frame by frame (one sequence number for
  the batch; each frame de-duplicated and stored as if it had come alone);
* :class:`~dslam.comm.PlaceCode` -> :meth:`MapServer.on_code`; each image the new candidates
  need goes to the loop runner (:mod:`dslam.server.loops`), which asks the robot for it (a
  query on ``dslam/robot/<id>/image``), verifies the candidates it completes and re-optimises
  the graph. A robot that does not answer within ``request_timeout_s`` has the candidates that
  needed it dropped (they are counted, never waited for forever);
* every optimisation's map goes to the map feed (:mod:`dslam.server.mapfeed`), which publishes
  on ``dslam/map/<id>`` a :class:`~dslam.comm.MapDelta` against what that robot holds (new
  keyframes and keyframes moved beyond 5 cm / 0.1 degree), at most one per robot every 2 s
  (``ServerNodeConfig.map_updates``); a :class:`~dslam.comm.MapRequest` from a robot (on its
  heartbeat key: a lost delta) and a resume query (a restarted robot) make its next message a
  full one. The main thread publishes what is due at every batch and idle tick (0.1 s); the
  final map after the last optimisation goes out at once, before the robots are released.

Where the loop work runs is ``ServerNodeConfig.loops.mode``: on a second thread with the
optimisations in a child process (``process``, the default: ingestion never waits for the pose
CNN or GTSAM), on a second thread only (``thread``: GTSAM holds the GIL, so ingestion stops
while it optimises), or on the ingestion thread itself (``inline``: the server as it was; its
map depends only on the order of the messages, which tests use). One lock serialises the
calls into the map server; neither side holds it while a fetch, a verification or an
optimisation runs. ``summary()["ingest"]`` measures the result: each message's time from
arrival to its acknowledgement, and the depths of the inbox and of the loop queue.

Duplicates are dropped and counted: by ``(robot, seq)`` (a resend after a reconnect), and by
``(robot, frame)`` for odometry and codes (a restarted agent that plays frames again under new
sequence numbers). A duplicate is answered with the robot's current acknowledgement, so an agent
whose acknowledgement was lost learns it.

Durability and acknowledgements
-------------------------------
With ``store`` on (the default) every batch is written to ``out_dir/server.sqlite``
(:mod:`dslam.server.store`) in one transaction, and only after that transaction has committed
does the worker acknowledge each robot's highest contiguous sequence number
(:class:`~dslam.comm.Ack` on ``dslam/robot/<id>/ack``). Acknowledgements are cumulative and
paced (``ServerNodeConfig.acks``, :class:`~dslam.comm.policy.AckPacer`): at most one per robot
every 0.5 s, sooner after 20 more messages, at once for a release or a resume answer; one
held back goes out at the next batch or idle tick (0.1 s) after its interval. An acknowledged message is therefore on
disk; an unacknowledged one stays in its agent's outbox and is sent again. A server started on
a folder that holds a store resumes from it (:func:`~dslam.server.store.restore_map_server`):
same map, same loop decisions, same duplicate filter; the images that pending candidates still
need are asked for again when their robot is next heard from.

Resuming an agent
-----------------
An agent starting (or restarting after a crash) asks the server where it stands: a query on
``dslam/robot/<id>/heartbeat`` carrying a :class:`~dslam.comm.Heartbeat`. The worker answers,
after committing what came before, with a Heartbeat whose ``last_seq`` is the highest sequence
number it has processed from that robot (the agent numbers on from there; numbers below it that
never arrived are given up, their content comes again from the replay) and whose ``frame`` is
the last frame with a place code at or before the end of the robot's contiguous odometry (0 when
there is none): the agent replays its camera from that frame, so that everything after it is
sent again and nothing is missing, and the place-code schedule stays where it was. Among those
frames it prefers the last one that the robot's VO made a keyframe (the keyframe bits of
:class:`~dslam.comm.OdometryBatch`): a keyframe VO restarted at one of its own keyframes gives
exactly the odometry it gave the first time, restarted elsewhere it differs until it picks up
the same keyframes again. The keyframe bits are stored with the odometry
(:mod:`dslam.server.store`), so a restarted server keeps this rule.
``finished`` says the server already has the robot's finished heartbeat.

Cameras (joins)
---------------
An agent tells the server its camera at every start, after its resume query, with a
:class:`~dslam.comm.Join` sent as a query on ``dslam/robot/<id>/heartbeat`` (intrinsics at the
size of the images it sends, and its stereo baseline). The worker sets it on the map server
(:meth:`MapServer.set_camera`), writes it to the store, commits, and only then answers with the
:class:`Join` it stored: the agent asks again until that answer comes (a lost query, a server not
yet up or restarting), so an answered join is on disk like an acknowledged message, and a
restarted server has every camera from its store. The map server verifies a candidate with depth
only when it knows both robots' cameras and they are equal (:mod:`dslam.server.merge`,
"Cameras"). The depth function is made once, when the first camera is known, by
``depth_loader(camera)`` (``dslam server`` loads the shipped depth net,
:meth:`dslam.vo.direct.DirectRefiner.load`, unless ``--no-depth``), on a thread of its own so
that neither the message path nor the first verification waits for it longer than it must.

End of a run
------------
An agent whose camera has stopped sends a finished :class:`~dslam.comm.Heartbeat` carrying its
last sequence number. The server acknowledges that number only when it no longer needs the
robot: every robot it expects (``expect_robots``) has finished, their messages are all processed
and no candidate is pending. Then it optimises the graph once more over all the odometry
(:meth:`MapServer.optimise`, so the final map does not depend on when the last loop arrived),
publishes the final map updates and releases the robots; an agent leaves once its finished
heartbeat is acknowledged. Then the server writes its outputs (:meth:`ServerNode.write_outputs`)
and :meth:`ServerNode.run` returns.

Replication (a team's map host)
-------------------------------
In a team without a dedicated server (:mod:`dslam.team`) the map host's node is given a
``replication`` object (:class:`Replication`). Its store is then a
:class:`~dslam.server.replica.JournalingStore`, which hands the writes of every commit to
``replication.on_commit`` (the host streams them to its standby), and every acknowledgement, every
resume answer and the release wait for ``replication.ack_limit(robot)``: a robot is acknowledged
only up to what the standby has confirmed holding, so that nothing acknowledged is lost with the
host. ``ack_limit`` returning None means no limit (no standby is needed). A resume query waits at
most ``resume_timeout_s`` for the copy; the release waits until it covers every robot.

Bad input
---------
Payloads that do not decode, or arrive under another robot's key, are rejected by the transport
(counted in ``summary()["transport_errors"]`` by reason) and never reach the worker. A message
the map refuses (``ValueError``) is counted in ``handler_errors``; any other exception in a
handler is counted in ``internal_errors`` and logged with its traceback. Neither stops the server.
"""
from __future__ import annotations

import json
import logging
import queue
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Protocol

import numpy as np

from dslam.comm import (
    KEYS,
    Ack,
    Channel,
    Heartbeat,
    ImageFormat,
    ImageReply,
    ImageRequest,
    Join,
    MapRequest,
    Message,
    Odometry,
    OdometryBatch,
    PlaceCode,
)
from dslam.comm.policy import AckPacer, AckPacerConfig
from dslam.comm.transport import Transport, TransportConfig
from dslam.server.graph import PoseGraphResult
from dslam.server.heap import HeapConfig, HeapTrimmer, heap_stats, tune_heap
from dslam.server.loops import LoopWorkerConfig, make_loop_runner
from dslam.server.mapfeed import MapFeed, MapFeedConfig
from dslam.server.merge import MapServer, ServerConfig
from dslam.server.replica import JournalingStore
from dslam.server.rerun_log import RerunConfig
from dslam.server.store import RobotProgressRow, ServerStore, StoreConfig, restore_map_server

__all__ = ["STORE_FILE", "LazyDepth", "Replication", "ServerNode", "ServerNodeConfig", "pose_cnn_estimator"]

log = logging.getLogger(__name__)

#: The store's file name inside ``out_dir``.
STORE_FILE = "server.sqlite"


@dataclass(frozen=True)
class ServerNodeConfig:
    """Settings of the server process.

    ``transport``: Zenoh endpoints (default: listen on ``tcp/127.0.0.1:7447``, scouting off).
    ``out_dir``: where the outputs (and the store) go. ``expect_robots``: finish after this many
    robots have finished (``None``: run until :meth:`ServerNode.stop`). ``image_format`` /
    ``image_quality``: what the server asks the robots to send. ``request_timeout_s``: how long
    an image request may take. ``map_updates``: what each robot is told of the map and how often
    (:class:`~dslam.server.mapfeed.MapFeedConfig`: deltas within 5 cm / 0.1 degree, at most every
    2 s, keyframe poses included; ``deltas=False`` for version-1 robots). ``inbox_size``: messages
    waiting for the worker. ``store``: persist the state in ``out_dir/server.sqlite`` and resume
    from it (see the module docstring); ``store_config``: its durability setting.
    ``batch_max``: messages processed per transaction (and per round of acknowledgements).
    ``resume_timeout_s``: how long an agent's resume query may wait for the worker.
    ``loops``: where loop verification and optimisation run (:class:`~dslam.server.loops.LoopWorkerConfig`,
    default a second thread plus an optimiser process). ``drain_timeout_s``: at the end of a
    run, how long to wait for the loop work still queued. ``latency_samples``: how many of the
    latest ingestion latencies ``summary()["ingest"]`` keeps. ``heap``: how the C allocator is
    tuned and trimmed in this process and the optimiser process (:mod:`dslam.server.heap`).
    ``acks``: how often each robot is acknowledged (:class:`~dslam.comm.policy.AckPacerConfig`,
    default at most every 0.5 s or every 20 messages; ``AckPacerConfig(0, 1)``: at every batch).
    ``rerun``: log the map live to Rerun (:mod:`dslam.server.rerun_log`: a ``.rrd`` file and/or a
    gRPC server on loopback; ``None``, the default: no Rerun, and ``rerun`` is never imported).
    """

    transport: TransportConfig = field(default_factory=lambda: TransportConfig.listening(7447))
    out_dir: Path = Path("server_out")
    server: ServerConfig = ServerConfig()
    expect_robots: int | None = None
    image_format: ImageFormat = ImageFormat.WEBP
    image_quality: int = 20
    request_timeout_s: float = 5.0
    map_updates: MapFeedConfig = MapFeedConfig()
    inbox_size: int = 100_000
    store: bool = True
    store_config: StoreConfig = StoreConfig()
    batch_max: int = 64
    resume_timeout_s: float = 10.0
    loops: LoopWorkerConfig = LoopWorkerConfig()
    drain_timeout_s: float = 600.0
    heap: HeapConfig = HeapConfig()
    latency_samples: int = 200_000
    acks: AckPacerConfig = AckPacerConfig()
    rerun: RerunConfig | None = None

    @property
    def store_path(self) -> Path:
        return Path(self.out_dir) / STORE_FILE


class Replication(Protocol):
    """What a map host's node asks of its replication (module docstring, "Replication")."""

    def on_commit(self, store: ServerStore, ops: list) -> None:
        """The writes of one commit (the worker thread, right after the commit)."""

    def wants_commit(self) -> bool:
        """Commit now even without messages (a standby waits for its snapshot)."""

    def ack_limit(self, robot: str) -> int | None:
        """The highest sequence number of ``robot`` that may be acknowledged (None: no limit)."""


@dataclass
class _RobotProgress:
    processed: set[int] = field(default_factory=set)
    contiguous: int = 0  # every seq <= this is processed
    finished_seq: int | None = None
    duplicates: int = 0
    acked: int = 0
    released: bool = False
    dirty: bool = False  # changed since the last store write

    def mark(self, seq: int) -> bool:
        """Record ``seq``; False when it was seen before."""
        if seq <= self.contiguous or seq in self.processed:
            self.duplicates += 1
            self.dirty = True
            return False
        self.processed.add(seq)
        while self.contiguous + 1 in self.processed:
            self.contiguous += 1
            self.processed.discard(self.contiguous)
        self.dirty = True
        return True

    @property
    def highest(self) -> int:
        return max(self.contiguous, max(self.processed, default=0))

    def row(self) -> RobotProgressRow:
        return RobotProgressRow(self.contiguous, set(self.processed), self.finished_seq, self.duplicates)

    @classmethod
    def from_row(cls, row: RobotProgressRow) -> "_RobotProgress":
        return cls(processed=set(row.processed), contiguous=row.contiguous_seq, finished_seq=row.finished_seq,
                   duplicates=row.duplicates)


@dataclass(frozen=True)
class _MapSnapshot:
    """What :meth:`ServerStore.save_map` reads of a map server (:class:`~dslam.server.store.MapState`),
    copied under the lock (the result itself is immutable)."""

    anchor: str | None
    version: int
    map: PoseGraphResult | None


def _distribution(values) -> dict:
    """count, p50, p95, p99, max of a sample (None when empty)."""
    data = np.asarray(values, dtype=float)
    if data.size == 0:
        return {"count": 0, "p50": None, "p95": None, "p99": None, "max": None}
    p50, p95, p99 = np.percentile(data, [50, 95, 99])
    return {"count": int(data.size), "p50": float(p50), "p95": float(p95), "p99": float(p99), "max": float(data.max())}


@dataclass
class _ResumeRequest:
    """A query the worker answers after its next commit: a resume (``join`` None) or a join."""

    robot: str
    done: threading.Event = field(default_factory=threading.Event)
    answer: Heartbeat | Join | None = None
    join: Join | None = None


class LazyDepth:
    """``depth(image) -> metres``, made by ``loader(camera)`` once the first camera is known.

    :meth:`prepare` (at the first join) starts the load on a daemon thread; a call before the load
    has finished waits for it (the map server calls the depth only for robots whose cameras it
    knows, so never before :meth:`prepare`). The depth net's output does not depend on the camera:
    the loader takes one only because :class:`~dslam.vo.direct.DirectRefiner` does. A load that
    fails is logged and makes every call raise (the loop worker then drops that candidate, counted).
    """

    def __init__(self, loader: Callable[[object], Callable[[np.ndarray], np.ndarray]]) -> None:
        self._loader = loader
        self._lock = threading.Lock()
        self._ready = threading.Event()
        self._depth: Callable[[np.ndarray], np.ndarray] | None = None
        self._camera = None
        self.error: str | None = None
        self.load_ms: float | None = None
        self.calls = 0
        self.call_ms_total = 0.0

    def prepare(self, camera) -> None:
        """Start loading with ``camera`` (the first call only)."""
        with self._lock:
            if self._camera is not None:
                return
            self._camera = camera
        threading.Thread(target=self._load, name="depth-net-load", daemon=True).start()

    def _load(self) -> None:
        tick = time.perf_counter()
        try:
            self._depth = self._loader(self._camera)
        except Exception as err:  # noqa: BLE001 - the server runs on without depth
            self.error = f"{type(err).__name__}: {err}"
            log.exception("server: loading the depth net failed")
        self.load_ms = 1e3 * (time.perf_counter() - tick)
        self._ready.set()

    @property
    def loaded(self) -> bool:
        return self._depth is not None

    def __call__(self, image: np.ndarray) -> np.ndarray:
        if self._camera is None:
            raise RuntimeError("LazyDepth: called before any camera was known")
        self._ready.wait()
        if self._depth is None:
            raise RuntimeError(f"the depth net did not load ({self.error})")
        tick = time.perf_counter()
        out = self._depth(image)
        self.calls += 1
        self.call_ms_total += 1e3 * (time.perf_counter() - tick)
        return out

    def to_dict(self) -> dict:
        return {"loaded": self.loaded, "load_ms": self.load_ms, "error": self.error, "calls": self.calls,
                "ms_mean": self.call_ms_total / self.calls if self.calls else None}


class ServerNode:
    """The server process's body: a :class:`Transport`, a :class:`MapServer` and one worker thread.

    ``estimate(img_a, img_b) -> a_from_b`` is the relative-pose estimator (the pose CNN on the two
    images, see :func:`pose_cnn_estimator`). Verification with depth (refinement and photometric
    check) needs a depth function, ``depth`` or, made when the first robot joins,
    ``depth_loader(camera) -> depth`` (module docstring, "Cameras"), and the robots' cameras: each
    robot's join, else ``camera`` for every robot.
    """

    def __init__(self, config: ServerNodeConfig, estimate: Callable[[np.ndarray, np.ndarray], np.ndarray],
                 depth=None, camera=None, depth_loader=None, replication: Replication | None = None) -> None:
        if depth is not None and depth_loader is not None:
            raise ValueError("ServerNode: give depth or depth_loader, not both")
        self.lazy_depth = LazyDepth(depth_loader) if depth_loader is not None else None
        if self.lazy_depth is not None:
            depth = self.lazy_depth
        self.joins: dict[str, int] = {}
        self.config = config
        self.heap_tuning = tune_heap(config.heap)  # before the transport's and the loop worker's threads
        self._trimmer = HeapTrimmer(config.heap.trim_every_s if config.heap.enabled else 0.0)
        self._lock = threading.RLock()  # around every call into self.map (the loop worker shares it)
        self.progress: dict[str, _RobotProgress] = {}
        self._pacer = AckPacer(config.acks)
        #: per robot, the frames its VO made keyframes (from OdometryBatch; also in the store)
        self.keyframes: dict[str, set[int]] = {}
        self.map_feed = MapFeed(config.map_updates)
        self.map_requests: dict[str, int] = {}
        self.acks_sent = 0
        self.store: ServerStore | None = None
        self.restored: dict | None = None
        self.replication = replication
        if replication is not None and not config.store:
            raise ValueError("ServerNode: replication needs the store (ServerNodeConfig.store)")
        if config.store:
            self.store = ServerStore(config.store_path, config.store_config) if replication is None else \
                JournalingStore(config.store_path, config.store_config, on_commit=replication.on_commit,
                                wants_commit=replication.wants_commit)
            if self.store.empty:
                self.map = MapServer(estimate, config.server, depth=depth, camera=camera)
                for robot, (robot_camera, _) in self.store.cameras().items():  # joins before any data
                    self.map.set_camera(robot, robot_camera)
            else:
                tick = time.perf_counter()
                self.map = restore_map_server(self.store, estimate, config.server, depth=depth, camera=camera)
                self.progress = {robot: _RobotProgress.from_row(row) for robot, row in self.store.progress().items()}
                self.keyframes = self.store.keyframe_frames()
                self.restored = {"from": str(config.store_path), "inputs": self.store.counts(),
                                 "loops": len(self.map.loops), "restore_ms": 1e3 * (time.perf_counter() - tick)}
                log.info("server: resumed from %s (%s)", config.store_path, self.restored)
        else:
            self.map = MapServer(estimate, config.server, depth=depth, camera=camera)
        if self.lazy_depth is not None and self.map.cameras:  # robots joined before a restart
            self.lazy_depth.prepare(next(iter(self.map.cameras.values())))
        self._saved_loops: dict[int, tuple] = {record.number: self._loop_state(record) for record in self.map.loops}
        self._saved_version = self.map.version if self.restored is None else -1
        self._saved_anchor = self.map.anchor
        self._refetch: set[tuple[str, int]] = self.map.wanted_images()  # asked again when the robot is heard
        self.image_requests = {"asked": 0, "answered": 0, "failed": 0}
        self.handler_errors: list[str] = []
        self.internal_errors: list[str] = []
        self.frame_duplicates: dict[str, int] = {}
        self.resumes: dict[str, int] = {}
        self.max_inbox = 0
        self._latency_ms: deque[float] = deque(maxlen=config.latency_samples)
        self._inbox_depths: deque[int] = deque(maxlen=config.latency_samples)
        self._loop_depths: deque[int] = deque(maxlen=config.latency_samples)
        self._stop = threading.Event()
        self._done = threading.Event()
        self._started_s = time.time()
        self._queue: queue.Queue[tuple[Message, str, float] | _ResumeRequest] = queue.Queue(maxsize=config.inbox_size)
        self.inbox_dropped = 0
        self.rerun = None
        if config.rerun is not None:
            from dslam.server.rerun_log import RerunMapLog

            self.rerun = RerunMapLog(config.rerun)
            log.info("server: logging to Rerun (%s)", ", ".join(str(v) for v in (config.rerun.path, self.rerun.uri) if v))
        self.transport = Transport(config.transport)
        try:
            self._loops = make_loop_runner(self.map, self._lock, self._fetch_image, self._publish_updates, config.loops,
                                           heap=config.heap)
        except BaseException:
            self.transport.close()
            if self.rerun is not None:
                self.rerun.close()
            raise
        for channel in (Channel.ODOM, Channel.CODE, Channel.HEARTBEAT):
            self.transport.subscribe(KEYS.all_robots(channel), self._enqueue)
        self.transport.serve(KEYS.all_robots(Channel.HEARTBEAT), self._on_resume_query)

    def _enqueue(self, message: Message, key: str) -> None:
        """On Zenoh's thread: hand the message to the worker (never block Zenoh)."""
        try:
            self._queue.put_nowait((message, key, time.perf_counter()))
        except queue.Full:
            self.inbox_dropped += 1

    def _on_resume_query(self, request: Message, key: str) -> Heartbeat | Join | None:
        """On Zenoh's thread: an agent asks where it stands, or joins; the worker answers (module docstring)."""
        if not isinstance(request, (Heartbeat, Join)) or self._done.is_set():
            return None
        ticket = _ResumeRequest(request.robot, join=request if isinstance(request, Join) else None)
        try:
            self._queue.put(ticket, timeout=self.config.resume_timeout_s)
        except queue.Full:
            return None
        ticket.done.wait(self.config.resume_timeout_s)
        return ticket.answer

    # -- lifecycle --------------------------------------------------------------------------

    def stop(self) -> None:
        """Ask :meth:`run` to finish (it writes the outputs first)."""
        self._stop.set()

    @property
    def finished(self) -> bool:
        return self._done.is_set()

    def run(self, timeout_s: float | None = None) -> dict:
        """Process messages until every expected robot is done (or :meth:`stop`, or ``timeout_s``);
        write the outputs; close the transport and the store. Returns the summary written to
        ``summary.json``."""
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        try:
            while not self._stop.is_set():
                if deadline is not None and time.monotonic() > deadline:
                    log.warning("server: timeout after %.0f s, writing what it has", timeout_s)
                    break
                if self.step(wait_s=0.1) == 0:
                    if isinstance(self.store, JournalingStore) and self.store.wants_commit():
                        self._commit()  # a new standby's snapshot, with no message to carry it
                    for robot, progress in self.progress.items():  # acks held back by the pacer (or the replica)
                        self._acknowledge(robot, progress)
                self._send_map_updates()
                self._log_live()
                self._trimmer.maybe_trim()
                if self._all_done():
                    self._loops.drain(self.config.drain_timeout_s)
                    self._publish_updates(self._loops.optimise_now())
                    self._send_map_updates(force=True)  # the final map, before the release
                    self._commit()
                    if not self._replicated(self.config.resume_timeout_s):
                        log.warning("server: the standby does not hold everything yet: the release waits")
                        continue
                    self._release_all()
                    break
            self._log_live(force=True)  # the final map
            return self.write_outputs()
        finally:
            self._done.set()
            self._loops.close()
            if self.rerun is not None:
                self.rerun.close()
            self.transport.close()
            self._answer_waiting_resumes()
            if self.store is not None:
                self.store.close()

    def step(self, wait_s: float = 0.0) -> int:
        """Process one batch (waiting up to ``wait_s`` for its first item), commit it, acknowledge,
        answer the resume queries it held. Returns the number of items processed."""
        try:
            first = self._queue.get(timeout=wait_s) if wait_s > 0 else self._queue.get_nowait()
        except queue.Empty:
            return 0
        depth = self._queue.qsize() + 1
        self.max_inbox = max(self.max_inbox, depth)
        self._inbox_depths.append(depth)
        self._loop_depths.append(self._loops.queue_depth())
        batch = [first]
        while len(batch) < self.config.batch_max:
            try:
                batch.append(self._queue.get_nowait())
            except queue.Empty:
                break
        resumes = []
        arrivals = []
        for item in batch:
            if isinstance(item, _ResumeRequest):
                resumes.append(item)
            else:
                message, key, arrival = item
                arrivals.append(arrival)
                self._handle(message, key)
        self._commit()
        for robot, progress in self.progress.items():
            self._acknowledge(robot, progress)
        acked = time.perf_counter()
        self._latency_ms.extend(1e3 * (acked - arrival) for arrival in arrivals)
        for ticket in resumes:
            ticket.answer = self._resume(ticket.robot) if ticket.join is None else self._join(ticket.join)
            self._commit()
            if ticket.join is None and not self._replicated(self.config.resume_timeout_s, ticket.robot):
                ticket.answer = None  # the robot would number on from what the standby may not hold: it asks again
            ticket.done.set()
        return len(batch)

    def _ack_limit(self, robot: str) -> int | None:
        return None if self.replication is None else self.replication.ack_limit(robot)

    def _replicated(self, timeout_s: float, robot: str | None = None) -> bool:
        """Wait (at most ``timeout_s``) until the replication allows acknowledging every processed
        message of ``robot`` (of every robot when None); True at once without replication."""
        if self.replication is None:
            return True
        started = time.monotonic()
        robots = [robot] if robot is not None else list(self.progress)
        while True:
            limits = {r: self._ack_limit(r) for r in robots}
            if all(limit is None or limit >= self.progress[r].contiguous for r, limit in limits.items() if r in self.progress):
                if time.monotonic() - started > 0.5:
                    log.info("server: waited %.2f s for the standby to hold %s", time.monotonic() - started, robots)
                return True
            if isinstance(self.store, JournalingStore) and self.store.wants_commit():
                self._commit()  # a new standby (or one that lost its copy) waits for its snapshot: this thread makes it
            if time.monotonic() - started >= timeout_s:
                log.warning("server: the standby holds %s, not yet %s", limits,
                            {r: self.progress[r].contiguous for r in robots if r in self.progress})
                return False
            time.sleep(0.005)

    def _answer_waiting_resumes(self) -> None:
        while True:
            try:
                item = self._queue.get_nowait()
            except queue.Empty:
                return
            if isinstance(item, _ResumeRequest):
                item.done.set()  # no answer: the agent gets an error reply

    # -- messages ---------------------------------------------------------------------------

    def _handle(self, message: Message, key: str) -> None:
        """Process one decoded message (no commit, no acknowledgement: see :meth:`step`)."""
        progress = self.progress.setdefault(message.robot, _RobotProgress(dirty=True))
        self._fetch_again(message.robot)
        if message.seq and not progress.mark(message.seq):
            progress.acked = min(progress.acked, progress.contiguous - 1)  # answer the resend with an ack
            return
        try:
            if isinstance(message, Odometry):
                self._odometry(message)
            elif isinstance(message, OdometryBatch):
                for single, keyframe in zip(message.odometry(), message.keyframes):  # frame by frame, as if each
                    self._odometry(single, bool(keyframe))                              # had come alone
            elif isinstance(message, PlaceCode):
                with self._lock:
                    duplicate = self.map.has_code(message.robot, message.frame)
                    requests = [] if duplicate else self.map.on_code(message.robot, message.frame, message.code)
                if duplicate:
                    self._frame_duplicate(message.robot)
                else:
                    if self.store is not None:
                        self.store.add_code(message.robot, message.frame, message.seq, message.code)
                    for request in requests:
                        self._loops.submit_fetch(request.robot, request.frame)
            elif isinstance(message, MapRequest):
                self.map_requests[message.robot] = self.map_requests.get(message.robot, 0) + 1
                self.map_feed.request_full(message.robot, message.held_version)
            elif isinstance(message, Heartbeat):
                if message.finished:
                    progress.finished_seq = message.last_seq
                    progress.dirty = True
                else:
                    progress.acked = min(progress.acked, progress.contiguous - 1)  # repeat the ack now and then
        except ValueError as err:  # a message the map refuses: counted, not fatal
            self.handler_errors.append(f"{type(message).__name__} of {message.robot} seq {message.seq}: {err}")
            log.warning("server: %s", self.handler_errors[-1])
        except Exception as err:  # noqa: BLE001 - one bad message must not stop the server
            self.internal_errors.append(f"{type(message).__name__} of {message.robot} seq {message.seq}: "
                                        f"{type(err).__name__}: {err}")
            log.exception("server: handling %s failed", type(message).__name__)

    def _odometry(self, message: Odometry, keyframe: bool = False) -> None:
        with self._lock:
            duplicate = self.map.has_odometry(message.robot, message.frame)
            due = not duplicate and self.map.add_odometry(message.robot, message.frame,
                                                          message.cam_prev_from_cam, message.time_s)
        if duplicate:
            self._frame_duplicate(message.robot)
        else:
            if keyframe:
                self.keyframes.setdefault(message.robot, set()).add(int(message.frame))
            if self.store is not None:
                self.store.add_odometry(message.robot, message.frame, message.seq, message.time_s,
                                        message.cam_prev_from_cam, keyframe=keyframe)
            if due:
                self._loops.request_optimisation()

    def _frame_duplicate(self, robot: str) -> None:
        self.frame_duplicates[robot] = self.frame_duplicates.get(robot, 0) + 1

    def _resume(self, robot: str) -> Heartbeat:
        """The answer to ``robot``'s resume query (module docstring); forgets its sequence gaps."""
        progress = self.progress.setdefault(robot, _RobotProgress())
        progress.contiguous = progress.highest
        progress.processed.clear()
        progress.dirty = True
        progress.acked = min(progress.acked, progress.contiguous - 1)
        with self._lock:
            end = self.map.frames_received(robot) - 1
            codes = [f for f in self.map.code_frames(robot) if f <= end]
        # a keyframe VO reproduces its odometry exactly only when restarted at one of its keyframes:
        # prefer the last code frame that was also a keyframe (when the robot says which they are)
        keyframes = self.keyframes.get(robot, set())
        both = [f for f in codes if f in keyframes]
        start = max(both) if both else max(codes, default=0)
        self.resumes[robot] = self.resumes.get(robot, 0) + 1
        self.map_feed.request_full(robot)  # a (re)started robot holds no map: its next update is a full one
        self._acknowledge(robot, progress, force=True)
        return Heartbeat(robot=robot, seq=0, time_s=time.time() - self._started_s, frame=start,
                         last_seq=progress.contiguous, finished=progress.finished_seq is not None)

    def _join(self, join: Join) -> Join:
        """A robot's camera (module docstring, "Cameras"): into the map server and the store
        (committed by the caller before the answer goes out); the answer is the join stored."""
        camera = join.camera()
        with self._lock:
            self.map.set_camera(join.robot, camera)
        if self.store is not None:
            self.store.save_camera(join.robot, camera, join.baseline_m)
        if self.lazy_depth is not None:
            self.lazy_depth.prepare(camera)
        self.joins[join.robot] = self.joins.get(join.robot, 0) + 1
        log.info("server: robot %s joined with camera %s, baseline %.3f m", join.robot, camera, join.baseline_m)
        return Join.of(join.robot, camera, join.baseline_m, time_s=time.time() - self._started_s)

    def _fetch_again(self, robot: str) -> None:
        """After a restart: ask ``robot`` for the images its pending candidates still need."""
        if not self._refetch:
            return
        wanted = sorted(key for key in self._refetch if key[0] == robot)
        for key in wanted:
            self._refetch.discard(key)
            with self._lock:
                still = key in self.map.wanted_images()
            if still:
                self._loops.submit_fetch(*key)

    def _fetch_image(self, robot: str, frame: int) -> np.ndarray | None:
        """Ask ``robot`` for its image of ``frame`` (on the loop runner's thread); None when it
        does not answer in time or answers with another frame."""
        self.image_requests["asked"] += 1
        request = ImageRequest(robot=robot, frame=frame, time_s=time.time() - self._started_s,
                               image_format=self.config.image_format, quality=self.config.image_quality)
        reply = self.transport.request(KEYS.image(robot), request, timeout_s=self.config.request_timeout_s,
                                       expect=ImageReply)
        if reply is None or reply.frame != frame:
            self.image_requests["failed"] += 1
            return None
        self.image_requests["answered"] += 1
        if self.rerun is not None:
            try:
                jpeg = reply.compressed if reply.image_format is ImageFormat.JPEG and reply.compressed else None
                self.rerun.image(robot, frame, reply.image, jpeg=jpeg)  # a JPEG as received, else one made here
            except Exception as err:  # noqa: BLE001 - the live view must never cost a loop
                self.rerun.record_error(f"image {robot}/{frame}", err)
        return reply.image

    def _log_live(self, force: bool = False) -> None:
        """The map, traffic and counts to Rerun when due (the main thread): a snapshot under the
        lock, the logging outside it (:mod:`dslam.server.rerun_log`). A failure is counted, never fatal."""
        if self.rerun is None or not (force or self.rerun.due()):
            return
        try:
            with self._lock:
                snapshot = self.rerun.snapshot(self.map)
            self.rerun.log(snapshot, self.transport.traffic)
        except Exception as err:  # noqa: BLE001 - the live view must never stop the server
            self.rerun.record_error("map update", err)

    def _publish_updates(self, updates) -> None:
        """An optimisation's map updates (any thread): to the feed, which sends them when due."""
        for update in updates:
            self.map_feed.offer(update)

    def _send_map_updates(self, force: bool = False) -> None:
        """Publish the map messages that are due (the main thread; ``force``: all, now)."""
        for message in self.map_feed.due(time.monotonic(), time.time() - self._started_s, force=force):
            self.transport.publish(message)

    @staticmethod
    def _loop_state(record) -> tuple:
        return (record.status, record.reason, None if record.weight != record.weight else record.weight,
                record.verification is not None)

    def _commit(self) -> None:
        """Write what changed (loops, progress, map) and commit: from here on it may be acked.

        The loop records and the map are read under the lock (the loop worker changes them), so
        the transaction holds one consistent state of the map server."""
        if self.store is None:
            return
        with self._lock:
            changed = [replace(record) for record in self.map.loops
                       if self._saved_loops.get(record.number) != self._loop_state(record)]
            version, anchor = self.map.version, self.map.anchor
            # the poses change only with the version: a loop record that changed alone (a new
            # candidate, a rejection) is saved above, without rewriting every robot's trajectory
            map_changed = version != self._saved_version or anchor != self._saved_anchor
            map_state = _MapSnapshot(anchor, version, self.map.map) if map_changed else None
        if changed:
            self.store.save_loops(changed)
            self._saved_loops.update({record.number: self._loop_state(record) for record in changed})
        for robot, progress in self.progress.items():
            if progress.dirty:
                self.store.save_progress(robot, progress.row())
                progress.dirty = False
        if map_state is not None:
            self.store.save_map(map_state)
            self._saved_version, self._saved_anchor = version, anchor
        self.store.commit()

    def _acknowledge(self, robot: str, progress: _RobotProgress, force: bool = False) -> None:
        """Acknowledge ``robot`` up to its highest contiguous number, when the pacer says so
        (``force``: now, e.g. a release or a resume answer)."""
        limit = progress.contiguous
        allowed = self._ack_limit(robot)
        if allowed is not None:
            limit = min(limit, allowed)  # only what the standby holds (module docstring, "Replication")
        if progress.finished_seq is not None and not progress.released:
            limit = min(limit, progress.finished_seq - 1)  # the finished heartbeat is acked at release
        now = time.monotonic()
        if self._pacer.should_send(robot, limit, progress.acked, now, force=force):
            progress.acked = limit
            self._pacer.sent(robot, now)
            self.acks_sent += 1
            self.transport.publish(Ack(robot=robot, time_s=time.time() - self._started_s, acked_seq=limit))

    def _all_done(self) -> bool:
        expected = self.config.expect_robots
        if expected is None or len(self.progress) < expected:
            return False
        if not all(p.finished_seq is not None and p.contiguous >= p.finished_seq for p in self.progress.values()):
            return False
        with self._lock:
            pending = self.map.pending_count()
        return pending == 0 and self._loops.idle()

    def _release_all(self) -> None:
        for robot, progress in self.progress.items():
            progress.released = True
            self._acknowledge(robot, progress, force=True)

    # -- outputs ----------------------------------------------------------------------------

    def ingest_stats(self) -> dict:
        """Ingestion figures: ``latency_ms`` (arrival of a message at the server to the
        acknowledgement of its batch, i.e. handled, committed and acked; the latest
        ``latency_samples`` messages), ``inbox_depth`` (messages waiting, sampled at each batch)
        and ``loop_queue_depth`` (image fetches waiting for the loop worker, same samples)."""
        return {"latency_ms": _distribution(self._latency_ms), "inbox_depth": _distribution(self._inbox_depths),
                "loop_queue_depth": _distribution(self._loop_depths)}

    def summary(self) -> dict:
        """What the run did: the map server's counts, images, duplicates, errors, store, traffic,
        ingestion latency and queue depths, the loop worker's figures."""
        with self._lock:
            counts = self.map.summary()
            frames = {robot: self.map.frames_received(robot) for robot in self.map.robots}
        return {
            **counts,
            "image_requests": dict(self.image_requests),
            "duplicates": {robot: p.duplicates for robot, p in self.progress.items()},
            "frame_duplicates": dict(self.frame_duplicates),
            "resumes": dict(self.resumes),
            "joins": dict(self.joins),
            "depth_net": None if self.lazy_depth is None else self.lazy_depth.to_dict(),
            "acks_sent": self.acks_sent,
            "map_updates": {**self.map_feed.stats(), "requests": dict(self.map_requests)},
            "inbox_dropped": self.inbox_dropped,
            "max_inbox": self.max_inbox,
            "frames": frames,
            "ingest": self.ingest_stats(),
            "loop_worker": self._loops.stats(),
            "handler_errors": self.handler_errors[:100],
            "internal_errors": self.internal_errors[:100],
            "transport_errors": self.transport.errors.to_dict(),
            "store": None if self.store is None else {"path": str(self.config.store_path), "commits": self.store.commits},
            "restored": self.restored,
            "replication": None if self.replication is None or not hasattr(self.replication, "to_dict")
            else self.replication.to_dict(),
            "traffic": self.transport.traffic.totals(),
            "heap": self.heap_summary(),
            "rerun": None if self.rerun is None else self.rerun.to_dict(),
        }

    def heap_summary(self) -> dict:
        """The allocator settings applied, the trims done, and this process's malloc figures now."""
        stats = heap_stats()
        return {"tuning": list(self.heap_tuning.applied), "trimmer": self._trimmer.to_dict(),
                "malloc": None if stats is None else stats.to_dict()}

    def write_outputs(self) -> dict:
        """Write ``robot_<id>_odometry.txt`` (as received), ``robot_<id>_merged.txt`` (common frame,
        robots that joined), the same two in TUM format with the robot's frame times
        (``robot_<id>_odometry.tum``, ``robot_<id>_merged.tum``: ``t tx ty tz qx qy qz qw``, for
        evo), ``common_from_origin.json``, ``loops.json``, ``traffic.json`` and ``summary.json``
        into ``out_dir``; returns the summary."""
        from dslam.data.trajectory import write_kitti_poses, write_tum

        out = Path(self.config.out_dir)
        out.mkdir(parents=True, exist_ok=True)
        transforms = {}
        with self._lock:
            for robot in self.map.robots:
                if self.map.frames_received(robot) == 0:  # codes but no odometry yet
                    continue
                raw, times_s = self.map.trajectory(robot), self.map.timestamps(robot)
                write_kitti_poses(out / f"robot_{robot}_odometry.txt", raw)
                write_tum(out / f"robot_{robot}_odometry.tum", raw, times_s)
                merged = self.map.common_trajectory(robot)
                if merged is not None:
                    write_kitti_poses(out / f"robot_{robot}_merged.txt", merged)
                    write_tum(out / f"robot_{robot}_merged.tum", merged, times_s)
                    transforms[robot] = self.map.map.common_from_robot_origin[robot].tolist()
            anchor = self.map.anchor
            loops = [record.to_dict() for record in self.map.loops]
        (out / "common_from_origin.json").write_text(json.dumps({"anchor": anchor, "robots": transforms}, indent=1))
        (out / "loops.json").write_text(json.dumps(loops, indent=1, default=float))
        self.transport.traffic.save(out / "traffic.json")
        summary = self.summary()
        (out / "summary.json").write_text(json.dumps(summary, indent=1, default=str))
        return summary


def pose_cnn_estimator(model: str | Path | None = None, threads: int = 1) -> Callable[[np.ndarray, np.ndarray], np.ndarray]:
    """``estimate(img_a, img_b) -> cam_a_from_cam_b``: the float pose CNN (:func:`dslam.vo.cnn.pose_between`)
    on two 608x160 RGB images, the same net the robots run."""
    import torch

    from dslam.vo.cnn import load_pose_net, pose_between

    torch.set_num_threads(threads)
    net = load_pose_net(model)
    return lambda image_a, image_b: pose_between(net, image_a, image_b)
