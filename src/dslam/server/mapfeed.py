"""What the server tells each robot about the map, and when: deltas, rate limit, full on request.

The map server returns one :class:`~dslam.server.merge.MapUpdate` per joined robot after every
optimisation. :class:`MapFeed` turns them into messages:

* **Deltas** (default): a :class:`~dslam.comm.MapDelta` against the view the robot holds
  (:mod:`dslam.comm.mapview`: only new keyframes and keyframes moved beyond 5 cm / 0.1 degree,
  int16-quantized). The feed keeps a *mirror* of each robot's view, to which it applies every
  delta it hands out, decoded from its own bytes, so the mirror is what the robot holds bit for
  bit once the message arrives. Nothing new and nothing moved: no message.
* **Rate limit and coalescing**: at most one message per robot per ``min_interval_s`` (default
  2 s); optimisations in between overwrite each other (only the latest map is sent), so a burst
  of loop closures costs one delta, not one per optimisation.
* **Full on request**: :meth:`MapFeed.request_full` (a robot's :class:`~dslam.comm.MapRequest`
  after a gap, or its resume query after a restart) drops the mirror, so the next message is a
  full delta of every keyframe. A request naming the version the mirror holds is ignored (the
  robot already holds that map).
* ``deltas=False``: the version-1 :class:`~dslam.comm.MapUpdate` with every keyframe pose
  (52 bytes each), as before, for robots that do not read version 3; same rate limit.

Thread-safe: the loop worker offers updates, the server's main thread takes what is due
(:meth:`MapFeed.due`) and publishes it.
"""
from __future__ import annotations

import math
import threading
from collections import Counter
from dataclasses import dataclass, field

import numpy as np

from dslam.comm import MapDelta, MapUpdate, decode, encode
from dslam.comm.mapview import MapDeltaConfig, MapView, plan_delta
from dslam.comm.messages import Message
from dslam.server.merge import MapUpdate as ServerMapUpdate

__all__ = ["MapFeed", "MapFeedConfig"]


@dataclass(frozen=True)
class MapFeedConfig:
    """``deltas``: send :class:`~dslam.comm.MapDelta` (default) or full version-1
    :class:`~dslam.comm.MapUpdate` messages. ``delta``: the tolerance and quantization of the
    deltas. ``min_interval_s``: at most one message per robot this often (0: after every
    optimisation). ``poses``: include the keyframe poses (else only ``world_from_origin``)."""

    deltas: bool = True
    delta: MapDeltaConfig = field(default_factory=MapDeltaConfig)
    min_interval_s: float = 2.0
    poses: bool = True

    def __post_init__(self) -> None:
        if not (isinstance(self.min_interval_s, (int, float)) and math.isfinite(self.min_interval_s)
                and 0 <= self.min_interval_s <= 3600):
            raise ValueError(f"MapFeedConfig.min_interval_s: expected 0..3600 s, got {self.min_interval_s!r}")


@dataclass
class _Robot:
    latest: ServerMapUpdate | None = None  # the newest map of this robot
    pending: bool = False  # latest not sent yet
    mirror: MapView = field(default_factory=MapView)
    sent_s: float = -math.inf


class MapFeed:
    """Per robot: the newest map, the mirror of the robot's view, when it was last sent to."""

    def __init__(self, config: MapFeedConfig = MapFeedConfig()) -> None:
        self.config = config
        self._lock = threading.Lock()
        self._robots: dict[str, _Robot] = {}
        self.counts: Counter[str] = Counter()

    def offer(self, update: ServerMapUpdate) -> None:
        """The map server's newest map of ``update.robot`` (replaces one not sent yet)."""
        with self._lock:
            state = self._robots.setdefault(update.robot, _Robot())
            state.latest, state.pending = update, True
            self.counts["offered"] += 1

    def request_full(self, robot: str, held_version: int | None = None) -> bool:
        """The next message to ``robot`` is a full one (its view is lost or out of step); False
        when ignored: ``held_version`` is the version the mirror holds (nothing to repair)."""
        with self._lock:
            state = self._robots.setdefault(robot, _Robot())
            if held_version is not None and state.mirror.held and held_version == state.mirror.version:
                self.counts["requests_ignored"] += 1
                return False
            state.mirror = MapView()
            state.pending = state.latest is not None
            self.counts["full_requested"] += 1
            return True

    def due(self, now_s: float, time_s: float = 0.0, force: bool = False) -> list[Message]:
        """The messages to publish now (``now_s``: a monotonic clock; ``time_s``: their
        ``time_s`` field): one per robot with a map not sent yet whose interval has passed
        (every such robot with ``force``, e.g. the final map)."""
        out: list[Message] = []
        with self._lock:
            for robot, state in self._robots.items():
                if not state.pending or state.latest is None:
                    continue
                if not force and now_s - state.sent_s < self.config.min_interval_s:
                    continue
                state.pending = False
                message = self._message(robot, state, time_s)
                if message is None:
                    self.counts["unchanged"] += 1
                    continue
                state.sent_s = now_s
                out.append(message)
        return out

    def _message(self, robot: str, state: _Robot, time_s: float) -> Message | None:
        update = state.latest
        assert update is not None
        poses = self.config.poses
        if not self.config.deltas:
            self.counts["full_messages"] += 1
            return MapUpdate(robot=robot, time_s=time_s, version=update.version, anchored=True,
                             world_from_origin=update.common_from_robot_origin,
                             frames=update.keyframes if poses else np.zeros(0, dtype=np.int64),
                             world_from_cam=update.common_from_cam if poses else np.zeros((0, 4, 4)))
        mirror = state.mirror
        if mirror.held and update.version <= mirror.version:
            return None  # the robot already holds this map (or a newer one)
        if poses and update.trajectory_common_from_cam is not None:
            trajectory = update.trajectory_common_from_cam
            held = mirror.frames
            held = held[held < len(trajectory)]
            frames = np.union1d(np.asarray(update.keyframes, dtype=np.int64), held)
            targets = trajectory[frames]
        elif poses:  # the nodes only: held frames that are no longer nodes stay as they are
            frames, targets = np.asarray(update.keyframes, dtype=np.int64), update.common_from_cam
        else:
            frames, targets = np.zeros(0, dtype=np.int64), np.zeros((0, 4, 4))
        delta = plan_delta(mirror, robot=robot, version=update.version, anchored=True,
                           world_from_origin=update.common_from_robot_origin, frames=frames, world_from_cam=targets,
                           config=self.config.delta, time_s=time_s)
        if delta is None:
            return None
        received = decode(encode(delta))  # what the robot will apply, to the bit
        assert isinstance(received, MapDelta)
        mirror.apply(received)
        self.counts["full_messages" if delta.full else "delta_messages"] += 1
        self.counts["entries"] += int(delta.frames.size)
        self.counts["wide_entries"] += int(delta.wide.sum())
        return delta

    def mirror(self, robot: str) -> MapView | None:
        """A copy of what the feed believes ``robot`` holds (None for a robot never offered)."""
        with self._lock:
            state = self._robots.get(robot)
            return None if state is None else state.mirror.copy()

    def stats(self) -> dict:
        with self._lock:
            return {"protocol": "delta" if self.config.deltas else "full", "min_interval_s": self.config.min_interval_s,
                    "tolerance_m": self.config.delta.tolerance_m, "tolerance_deg": self.config.delta.tolerance_deg,
                    **{key: int(value) for key, value in sorted(self.counts.items())}}
