"""The map server as a process: :class:`~dslam.server.merge.MapServer` behind a Zenoh transport.

This is the only module of :mod:`dslam.server` that touches the network. It moves messages and
nothing else: every decision is :class:`MapServer`'s.

Flow
----
Subscriptions on ``dslam/robot/*/odom``, ``.../code`` and ``.../heartbeat`` feed one bounded
inbox; one worker thread takes the messages in arrival order and calls the map server:

* :class:`~dslam.comm.Odometry` -> :meth:`MapServer.on_odometry`;
* :class:`~dslam.comm.PlaceCode` -> :meth:`MapServer.on_code`; each image the new candidates
  need is asked of its robot at once (a query on ``dslam/robot/<id>/image``), and the reply goes
  to :meth:`MapServer.on_image`. A robot that does not answer within ``request_timeout_s`` has
  the candidates that needed it dropped (they are counted, never waited for forever);
* every map update is published on ``dslam/map/<id>`` (:class:`~dslam.comm.MapUpdate`).

Duplicates (same robot and sequence number, e.g. a resend after a reconnect) are dropped and
counted. The worker acknowledges each robot's highest contiguous sequence number
(:class:`~dslam.comm.Ack` on ``dslam/robot/<id>/ack``) after processing it, image requests
included.

End of a run
------------
An agent whose camera has stopped sends a finished :class:`~dslam.comm.Heartbeat` carrying its
last sequence number. The server acknowledges that number only when it no longer needs the
robot: every robot it expects (``expect_robots``) has finished, their messages are all processed
and no candidate is pending. An agent leaves once its finished heartbeat is acknowledged. Then
the server writes its outputs (:meth:`ServerNode.write_outputs`) and :meth:`ServerNode.run`
returns.
"""
from __future__ import annotations

import json
import logging
import queue
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from dslam.comm import (
    KEYS,
    Ack,
    Channel,
    Heartbeat,
    ImageFormat,
    ImageReply,
    ImageRequest,
    MapUpdate,
    Message,
    Odometry,
    PlaceCode,
)
from dslam.comm.transport import Transport, TransportConfig
from dslam.server.merge import MapServer, ServerConfig

__all__ = ["ServerNode", "ServerNodeConfig"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class ServerNodeConfig:
    """Settings of the server process.

    ``transport``: Zenoh endpoints (default: listen on ``tcp/127.0.0.1:7447``, scouting off).
    ``out_dir``: where the outputs go. ``expect_robots``: finish after this many robots have
    finished (``None``: run until :meth:`ServerNode.stop`). ``image_format`` / ``image_quality``:
    what the server asks the robots to send. ``request_timeout_s``: how long an image request
    may take. ``publish_poses``: include the corrected keyframe poses in map updates (else only
    each robot's transform into the common frame). ``inbox_size``: messages waiting for the worker.
    """

    transport: TransportConfig = field(default_factory=lambda: TransportConfig.listening(7447))
    out_dir: Path = Path("server_out")
    server: ServerConfig = ServerConfig()
    expect_robots: int | None = None
    image_format: ImageFormat = ImageFormat.JPEG
    image_quality: int = 75
    request_timeout_s: float = 5.0
    publish_poses: bool = True
    inbox_size: int = 100_000


@dataclass
class _RobotProgress:
    processed: set[int] = field(default_factory=set)
    contiguous: int = 0  # every seq <= this is processed
    finished_seq: int | None = None
    duplicates: int = 0
    acked: int = 0
    released: bool = False

    def mark(self, seq: int) -> bool:
        """Record ``seq``; False when it was seen before."""
        if seq <= self.contiguous or seq in self.processed:
            self.duplicates += 1
            return False
        self.processed.add(seq)
        while self.contiguous + 1 in self.processed:
            self.contiguous += 1
            self.processed.discard(self.contiguous)
        return True


class ServerNode:
    """The server process's body: a :class:`Transport`, a :class:`MapServer` and one worker thread.

    ``estimate(img_a, img_b) -> a_from_b`` is the relative-pose estimator (the pose CNN on the two
    images, see :func:`pose_cnn_estimator`); ``depth``/``camera`` enable the photometric check.
    """

    def __init__(self, config: ServerNodeConfig, estimate: Callable[[np.ndarray, np.ndarray], np.ndarray],
                 depth=None, camera=None) -> None:
        self.config = config
        self.map = MapServer(estimate, config.server, depth=depth, camera=camera)
        self.transport = Transport(config.transport)
        self.progress: dict[str, _RobotProgress] = {}
        self.image_requests = {"asked": 0, "answered": 0, "failed": 0}
        self.handler_errors: list[str] = []
        self._stop = threading.Event()
        self._done = threading.Event()
        self._started_s = time.time()
        self._queue: queue.Queue[tuple[Message, str]] = queue.Queue(maxsize=config.inbox_size)
        self.inbox_dropped = 0
        for channel in (Channel.ODOM, Channel.CODE, Channel.HEARTBEAT):
            self.transport.subscribe(KEYS.all_robots(channel), self._enqueue)

    def _enqueue(self, message: Message, key: str) -> None:
        """On Zenoh's thread: hand the message to the worker (never block Zenoh)."""
        try:
            self._queue.put_nowait((message, key))
        except queue.Full:
            self.inbox_dropped += 1

    # -- lifecycle --------------------------------------------------------------------------

    def stop(self) -> None:
        """Ask :meth:`run` to finish (it writes the outputs first)."""
        self._stop.set()

    @property
    def finished(self) -> bool:
        return self._done.is_set()

    def run(self, timeout_s: float | None = None) -> dict:
        """Process messages until every expected robot is done (or :meth:`stop`, or ``timeout_s``);
        write the outputs; close the transport. Returns the summary written to ``summary.json``."""
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        try:
            while not self._stop.is_set():
                if deadline is not None and time.monotonic() > deadline:
                    log.warning("server: timeout after %.0f s, writing what it has", timeout_s)
                    break
                try:
                    self._handle(*self._queue.get(timeout=0.1))
                except queue.Empty:
                    pass
                if self._all_done():
                    self._release_all()
                    break
            return self.write_outputs()
        finally:
            self._done.set()
            self.transport.close()

    # -- messages ---------------------------------------------------------------------------

    def _handle(self, message: Message, key: str) -> None:
        progress = self.progress.setdefault(message.robot, _RobotProgress())
        if message.seq and not progress.mark(message.seq):
            return
        try:
            if isinstance(message, Odometry):
                updates = self.map.on_odometry(message.robot, message.frame, message.cam_prev_from_cam, message.time_s)
                self._publish_updates(updates)
            elif isinstance(message, PlaceCode):
                for request in self.map.on_code(message.robot, message.frame, message.code):
                    self._fetch_image(request.robot, request.frame)
            elif isinstance(message, Heartbeat) and message.finished:
                progress.finished_seq = message.last_seq
        except ValueError as err:  # a message the map refuses (e.g. odometry twice): counted, not fatal
            self.handler_errors.append(f"{type(message).__name__} of {message.robot} seq {message.seq}: {err}")
            log.warning("server: %s", self.handler_errors[-1])
        self._acknowledge(message.robot, progress)

    def _fetch_image(self, robot: str, frame: int) -> None:
        self.image_requests["asked"] += 1
        request = ImageRequest(robot=robot, frame=frame, time_s=time.time() - self._started_s,
                               image_format=self.config.image_format, quality=self.config.image_quality)
        reply = self.transport.request(KEYS.image(robot), request, timeout_s=self.config.request_timeout_s,
                                       expect=ImageReply)
        if reply is None or reply.frame != frame:
            self.image_requests["failed"] += 1
            dropped = self.map.cancel_pending(robot, reason=f"robot {robot} did not send frame {frame}")
            log.warning("server: no image %s/%d (%d candidates dropped)", robot, frame, dropped)
            return
        self.image_requests["answered"] += 1
        self._publish_updates(self.map.on_image(robot, frame, reply.image))

    def _publish_updates(self, updates) -> None:
        for update in updates:
            poses = self.config.publish_poses
            message = MapUpdate(
                robot=update.robot, time_s=time.time() - self._started_s, version=update.version, anchored=True,
                world_from_origin=update.common_from_robot_origin,
                frames=update.keyframes if poses else np.zeros(0, dtype=np.int64),
                world_from_cam=update.common_from_cam if poses else np.zeros((0, 4, 4)),
            )
            self.transport.publish(message)

    def _acknowledge(self, robot: str, progress: _RobotProgress) -> None:
        limit = progress.contiguous
        if progress.finished_seq is not None and not progress.released:
            limit = min(limit, progress.finished_seq - 1)  # the finished heartbeat is acked at release
        if limit > progress.acked:
            progress.acked = limit
            self.transport.publish(Ack(robot=robot, time_s=time.time() - self._started_s, acked_seq=limit))

    def _all_done(self) -> bool:
        expected = self.config.expect_robots
        if expected is None or len(self.progress) < expected:
            return False
        return (all(p.finished_seq is not None and p.contiguous >= p.finished_seq for p in self.progress.values())
                and self.map.pending_count() == 0)

    def _release_all(self) -> None:
        for robot, progress in self.progress.items():
            progress.released = True
            self._acknowledge(robot, progress)

    # -- outputs ----------------------------------------------------------------------------

    def summary(self) -> dict:
        """What the run did: the map server's counts, images, duplicates, errors, traffic."""
        return {
            **self.map.summary(),
            "image_requests": dict(self.image_requests),
            "duplicates": {robot: p.duplicates for robot, p in self.progress.items()},
            "inbox_dropped": self.inbox_dropped,
            "frames": {robot: len(self.map.trajectory(robot)) for robot in self.map.robots},
            "handler_errors": self.handler_errors[:100],
            "transport_errors": self.transport.errors.to_dict(),
            "traffic": self.transport.traffic.totals(),
        }

    def write_outputs(self) -> dict:
        """Write ``robot_<id>_odometry.txt`` (as received), ``robot_<id>_merged.txt`` (common frame,
        robots that joined), ``common_from_origin.json``, ``loops.json``, ``traffic.json`` and
        ``summary.json`` into ``out_dir``; returns the summary."""
        from dslam.data.trajectory import write_kitti_poses

        out = Path(self.config.out_dir)
        out.mkdir(parents=True, exist_ok=True)
        transforms = {}
        for robot in self.map.robots:
            raw = self.map.trajectory(robot)
            write_kitti_poses(out / f"robot_{robot}_odometry.txt", raw)
            merged = self.map.common_trajectory(robot)
            if merged is not None:
                write_kitti_poses(out / f"robot_{robot}_merged.txt", merged)
                transforms[robot] = self.map.map.common_from_robot_origin[robot].tolist()
        (out / "common_from_origin.json").write_text(json.dumps({"anchor": self.map.anchor, "robots": transforms}, indent=1))
        (out / "loops.json").write_text(json.dumps([record.to_dict() for record in self.map.loops], indent=1, default=float))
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
