"""What a robot sends, and when: pure decision rules the agent applies before its transport.

Nothing here touches the network or a clock of its own (times are passed in), so every rule is
tested without a transport (``tests/test_comm_policy.py``):

* :class:`CodeGate`: a place code goes out only when the robot has moved on since the last code
  it *sent*: at least ``min_distance_m`` metres (4) away from it, or turned at least
  ``min_rotation_deg`` degrees (10), by its own odometry.
* :class:`OdometryBatcher`: consecutive frames' odometry gathered into one
  :class:`~dslam.comm.OdometryBatch` of at most ``max_frames`` frames spanning at most
  ``max_span_s`` seconds of capture time (or waiting at most ``max_wait_s`` of the sender's
  clock), flushed at the end of the run.
* :class:`OdometryEncoder`: turns those batches into :class:`~dslam.comm.CompactOdometryBatch`
  (int16 motions), feeding each frame's rounding into the next frame's motion so that the
  receiver's chained poses stay within one frame's rounding of the sender's (no random walk).
* :class:`AckPacer`: the server's side: one cumulative acknowledgement per robot per
  ``min_interval_s`` or per ``max_messages`` newly acknowledged messages, whichever first.
"""
from __future__ import annotations

import math
import threading
from collections import OrderedDict
from dataclasses import dataclass

import numpy as np

from dslam.comm.messages import COMPACT_MAX_SPAN_S, CompactOdometryBatch, Message, compact_motions
from dslam.geometry import se3_inverse

__all__ = ["AckPacer", "AckPacerConfig", "CodeGate", "CodeGateConfig", "OdometryBatcher", "OdometryBatcherConfig",
           "OdometryEncoder", "Outbox", "PendingBatch"]


# --------------------------------------------------------------------------------------------
# place codes


@dataclass(frozen=True)
class CodeGateConfig:
    """When a robot sends a place code (see :class:`CodeGate`).

    ``min_distance_m`` (default 4 m) and ``min_rotation_deg`` (default 10 degrees): a code is
    sent when the robot is at least that far from, or turned at least that much relative to,
    the pose of the last code it sent. Why 4 m: the place-recognition radius is 6 m (a revisit
    counts when two codes are taken within 6 m of each other), so with a code at least every
    4 m of travel (plus the pipeline's spacing, a few frames) each stretch of a revisit still has
    codes of both passes within about 2 m along the road of each other, inside the radius. It was
    chosen on validation routes only (``dslam slam --code-distance D``, KITTI 06 in world 1306 and
    KITTI 05 in world 1305, pipeline periods N = 6, 2 and 1; ``docs/comm.md``, "Code gate chosen on
    validation"): against 2 m, 4 m closed the same revisit stretches (1 of 1 on 06, the same 3 of 4
    on 05: the fourth, a 12-frame crossing, has no candidate at 2 m either), with 4-8 verified
    loops in each case and no false loop, and sent 181 / 251 / 283 codes on 06 instead of 184 / 458
    / 484 and 393 / 483 / 518 on 05 instead of 439 / 810 / 916 (N = 6 / 2 / 1). A larger D saves
    more but leaves revisits that pass a place only briefly (a crossing: the server wants two
    consistent neighbouring matches) with too few codes of each pass. Why 10 degrees: a robot
    turning on the spot sees new places without moving (the place CNN's field of view is about
    80 degrees wide at 608x160, so 10 degrees keeps most of each view shared with the previous
    code's); 15 degrees at 4 m lost nothing on the validation routes either but saved only 2-4 %
    of the codes. ``0`` and ``0`` send every code the pipeline makes (the behaviour before this
    gate).
    """

    min_distance_m: float = 4.0
    min_rotation_deg: float = 10.0

    def __post_init__(self) -> None:
        for name in ("min_distance_m", "min_rotation_deg"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0):
                raise ValueError(f"CodeGateConfig.{name}: expected a finite number >= 0, got {value!r}")


def _motion(a: np.ndarray, b: np.ndarray) -> tuple[float, float]:
    """Distance (m) and rotation angle (degrees) between two (4, 4) poses."""
    rel = np.linalg.solve(a, b)
    cos = (np.trace(rel[:3, :3]) - 1.0) / 2.0
    return float(np.linalg.norm(rel[:3, 3])), math.degrees(math.acos(min(1.0, max(-1.0, cos))))


class CodeGate:
    """Decides which place codes go out (rule in :class:`CodeGateConfig`).

    Feed it every pose (:meth:`on_pose`, frames in increasing order, ``world_from_cam`` in the
    robot's own odometry frame) and every code the pipeline makes (:meth:`on_code`); each call
    returns the ``(frame, code)`` pairs decided to be sent now, in frame order. A code waits
    until the pose of its own frame is known (the place CNN may be ahead of the VO), so the
    decision depends only on the odometry and the code frames, never on timing: two runs with
    the same odometry send the same codes. :meth:`flush` decides what still waits (the end of
    the run) with the latest pose. The first code is always sent.
    """

    def __init__(self, config: CodeGateConfig = CodeGateConfig(), keep_poses: int = 512) -> None:
        self.config = config
        self._keep = keep_poses
        self._poses: dict[int, np.ndarray] = {}
        self._latest: tuple[int, np.ndarray] | None = None
        self._waiting: list[tuple[int, np.ndarray]] = []
        self._last_sent: np.ndarray | None = None
        self.sent = 0
        self.skipped = 0

    def on_pose(self, frame: int, world_from_cam: np.ndarray) -> list[tuple[int, np.ndarray]]:
        pose = np.asarray(world_from_cam, dtype=float)
        self._poses[int(frame)] = pose
        self._latest = (int(frame), pose)
        if len(self._poses) > self._keep:
            for old in sorted(self._poses)[: len(self._poses) - self._keep]:
                del self._poses[old]
        return self._decide(up_to=int(frame))

    def on_code(self, frame: int, code: np.ndarray) -> list[tuple[int, np.ndarray]]:
        self._waiting.append((int(frame), code))
        self._waiting.sort(key=lambda item: item[0])
        return self._decide(up_to=None if self._latest is None else self._latest[0])

    def flush(self) -> list[tuple[int, np.ndarray]]:
        """Decide every waiting code (with its pose if known, else the latest pose)."""
        return self._decide(up_to=None, everything=True)

    def _decide(self, up_to: int | None, everything: bool = False) -> list[tuple[int, np.ndarray]]:
        out = []
        while self._waiting and (everything or (up_to is not None and self._waiting[0][0] <= up_to)):
            frame, code = self._waiting.pop(0)
            pose = self._poses.get(frame)
            if pose is None:
                pose = None if self._latest is None else self._latest[1]
            if self._wanted(pose):
                self._last_sent = pose if pose is not None else self._last_sent
                self.sent += 1
                out.append((frame, code))
            else:
                self.skipped += 1
        return out

    def _wanted(self, pose: np.ndarray | None) -> bool:
        if self._last_sent is None or pose is None:
            return True
        distance, angle = _motion(self._last_sent, pose)
        return distance >= self.config.min_distance_m or angle >= self.config.min_rotation_deg


# --------------------------------------------------------------------------------------------
# odometry


@dataclass(frozen=True)
class OdometryBatcherConfig:
    """How odometry is batched (see :class:`OdometryBatcher`). ``max_frames`` (default 10; 1
    sends every frame on its own, as an :class:`~dslam.comm.Odometry`), ``max_span_s`` (0.5 s
    of capture time from the batch's first frame to its last), ``max_wait_s`` (0.5 s of the
    sender's clock since the first frame was added: a stalled camera does not hold odometry
    back)."""

    max_frames: int = 10
    max_span_s: float = 0.5
    max_wait_s: float = 0.5

    def __post_init__(self) -> None:
        if isinstance(self.max_frames, bool) or not isinstance(self.max_frames, int) or not 1 <= self.max_frames <= 4096:
            raise ValueError(f"OdometryBatcherConfig.max_frames: expected 1..4096, got {self.max_frames!r}")
        for name in ("max_span_s", "max_wait_s"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and 0 <= value <= 3600):
                raise ValueError(f"OdometryBatcherConfig.{name}: expected 0..3600 s, got {value!r}")


@dataclass(frozen=True)
class PendingBatch:
    """Frames ready to go: ``frames`` (N,), ``times_s`` (N,), ``cam_prev_from_cam`` (N, 4, 4),
    ``keyframes`` (N,) whether the VO made each a keyframe."""

    frames: list[int]
    times_s: list[float]
    cam_prev_from_cam: list[np.ndarray]
    keyframes: list[bool]

    def __len__(self) -> int:
        return len(self.frames)


class OdometryBatcher:
    """Gathers consecutive frames' odometry (rule in :class:`OdometryBatcherConfig`).

    :meth:`add` returns the batches that are complete (at most two: the one a frame that cannot
    join it closes, and the one it fills), :meth:`due` the batch that has waited too long on the
    sender's clock, :meth:`flush` what is left. Frames must increase; a frame more than 65535
    after the previous one, or a time earlier than the batch's first, starts a new batch.
    """

    def __init__(self, config: OdometryBatcherConfig = OdometryBatcherConfig()) -> None:
        self.config = config
        self._frames: list[int] = []
        self._times: list[float] = []
        self._motions: list[np.ndarray] = []
        self._keyframes: list[bool] = []
        self._started_s = 0.0

    def __len__(self) -> int:
        return len(self._frames)

    def add(self, frame: int, time_s: float, cam_prev_from_cam: np.ndarray, now_s: float,
            keyframe: bool = False) -> list[PendingBatch]:
        out = []
        if self._frames:
            step = int(frame) - self._frames[-1]
            if step <= 0:
                raise ValueError(f"OdometryBatcher: frame {frame} after frame {self._frames[-1]}")
            if step > 65535 or time_s < self._times[-1]:
                out.append(self._take())
        if not self._frames:
            self._started_s = now_s
        self._frames.append(int(frame))
        self._times.append(float(time_s))
        self._motions.append(np.asarray(cam_prev_from_cam, dtype=float))
        self._keyframes.append(bool(keyframe))
        if len(self._frames) >= self.config.max_frames or self._times[-1] - self._times[0] >= self.config.max_span_s:
            out.append(self._take())
        return out

    def due(self, now_s: float) -> PendingBatch | None:
        """The batch, when its first frame was added ``max_wait_s`` or more before ``now_s``."""
        if self._frames and now_s - self._started_s >= self.config.max_wait_s:
            return self._take()
        return None

    def flush(self) -> PendingBatch | None:
        return self._take() if self._frames else None

    def _take(self) -> PendingBatch:
        batch = PendingBatch(self._frames, self._times, self._motions, self._keyframes)
        self._frames, self._times, self._motions, self._keyframes = [], [], [], []
        return batch



class OdometryEncoder:
    """The sender's side of :class:`~dslam.comm.CompactOdometryBatch`, with error feedback.

    Quantizing every motion on its own makes the receiver's chained pose a random walk of
    rounding errors (and a bias for a constant motion, whose rounding is the same every frame).
    Instead the encoder sends, for a frame that follows the last frame it encoded
    (``frame == last + 1``), the motion from the *receiver's* pose of the previous frame to the
    sender's pose of this one: ``target = residual @ cam_prev_from_cam`` with ``residual =
    sent_prev^-1 @ target_prev`` (``receiver_prev^-1 @ sender_prev``, what the rounding left over),
    so the receiver's pose of every frame is the sender's times one frame's rounding:

    * pose of frame k (chained from the first frame the encoder chained, in that frame's
      coordinates): within ``sqrt(3) / 2`` of a step of the sender's (0.433 mm, 8.7e-6 rad) at
      every k, however long the run;
    * each motion the receiver holds: within two frames' rounding of the sender's motion
      (rotation 1.7e-5 rad; translation 0.87 mm + 8.7e-6 x its length).

    A frame that does not follow the previous one (a gap, the first frame, a restarted agent's
    new encoder) is sent as its own motion, and the feedback starts again from it. Frames must be
    passed in order, each once (the agent numbers and sends its batches in frame order).
    """

    def __init__(self) -> None:
        self._last_frame: int | None = None
        self._residual = np.eye(4)  # receiver_prev^-1 @ sender_prev

    def batch(self, robot: str, seq: int, pending: PendingBatch) -> CompactOdometryBatch:
        """The compact batch of ``pending`` (its motions corrected by the feedback)."""
        if pending.times_s[-1] - pending.times_s[0] > COMPACT_MAX_SPAN_S:
            raise ValueError(f"OdometryEncoder: a batch spans {pending.times_s[-1] - pending.times_s[0]} s, beyond "
                             f"the {COMPACT_MAX_SPAN_S} s of a compact batch (OdometryBatcherConfig.max_span_s)")
        targets = []
        for frame, motion in zip(pending.frames, pending.cam_prev_from_cam):
            chained = self._last_frame is not None and int(frame) == self._last_frame + 1
            target = self._residual @ np.asarray(motion, dtype=float) if chained else np.asarray(motion, dtype=float)
            sent = compact_motions(target[None])[0]
            residual = se3_inverse(sent) @ target
            # keep the residual a rotation: products of slightly non-orthonormal VO motions would
            # otherwise carry their error from frame to frame
            u, _, vt = np.linalg.svd(residual[:3, :3])
            residual[:3, :3] = u @ np.diag([1.0, 1.0, np.linalg.det(u @ vt)]) @ vt
            self._residual = residual
            self._last_frame = int(frame)
            targets.append(target)
        return CompactOdometryBatch.of(robot, seq, pending.frames, pending.times_s, np.stack(targets),
                                       keyframes=pending.keyframes)

# --------------------------------------------------------------------------------------------
# acknowledgements (server side)


@dataclass(frozen=True)
class AckPacerConfig:
    """How often the server acknowledges a robot (see :class:`AckPacer`): at most once per
    ``min_interval_s`` (default 0.5 s), sooner when ``max_messages`` (20) more are acknowledged
    since the last ack. ``0`` and ``1``: an ack at every change (the behaviour before)."""

    min_interval_s: float = 0.5
    max_messages: int = 20

    def __post_init__(self) -> None:
        if not (isinstance(self.min_interval_s, (int, float)) and math.isfinite(self.min_interval_s)
                and 0 <= self.min_interval_s <= 60):
            raise ValueError(f"AckPacerConfig.min_interval_s: expected 0..60 s, got {self.min_interval_s!r}")
        if isinstance(self.max_messages, bool) or not isinstance(self.max_messages, int) or self.max_messages < 1:
            raise ValueError(f"AckPacerConfig.max_messages: expected an integer >= 1, got {self.max_messages!r}")


class AckPacer:
    """Per robot: whether a cumulative ack of ``limit`` should go out now.

    :meth:`should_send` is True when ``limit`` is above the last ack sent and either ``force``
    (release, a resume), ``max_messages`` numbers have been added since the last ack, or
    ``min_interval_s`` has passed since it. A held-back ack is not lost: the caller asks again
    (the server does at every batch and every idle tick of 0.1 s), so it goes out at most
    ``min_interval_s`` (plus a tick) late.
    """

    def __init__(self, config: AckPacerConfig = AckPacerConfig()) -> None:
        self.config = config
        self._last_s: dict[str, float] = {}

    def should_send(self, robot: str, limit: int, acked: int, now_s: float, force: bool = False) -> bool:
        if limit <= acked:
            return False
        if force or limit - acked >= self.config.max_messages:
            return True
        return now_s - self._last_s.get(robot, -math.inf) >= self.config.min_interval_s

    def sent(self, robot: str, now_s: float) -> None:
        self._last_s[robot] = now_s


# --------------------------------------------------------------------------------------------
# the sender's outbox


class Outbox:
    """Data messages not yet acknowledged, by sequence number, oldest first, with the time each was
    last sent: :meth:`due` gives those to send again (an agent's, a protocol-level robot's)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._pending: OrderedDict[int, tuple[Message, float]] = OrderedDict()
        self.resent = 0

    def add(self, message: Message, sent_s: float) -> None:
        with self._lock:
            self._pending[message.seq] = (message, sent_s)

    def acknowledge(self, acked_seq: int) -> None:
        with self._lock:
            for seq in [s for s in self._pending if s <= acked_seq]:
                del self._pending[seq]

    def due(self, now_s: float, older_than_s: float) -> list[Message]:
        with self._lock:
            due = [m for m, sent in self._pending.values() if now_s - sent >= older_than_s]
            for message in due:
                self._pending[message.seq] = (message, now_s)
            self.resent += len(due)
            return due

    def __len__(self) -> int:
        with self._lock:
            return len(self._pending)
