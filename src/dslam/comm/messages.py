"""The binary messages robots and the server exchange, and their strict codec.

Wire format (versions 1 to 5, little-endian)
--------------------------------------------
Every message is one fixed 29-byte header, the robot id, then a type-specific payload::

    offset size  field
    0      2     magic            b"DS"
    2      1     version          the version that introduced the type (:data:`TYPE_VERSIONS`)
    3      1     type             :class:`MessageType`
    4      1     robot id length  n, 1..32
    5      4     seq              uint32, the sender's sequence number (see below)
    9      4     frame            uint32, frame index (0 for types without a frame)
    13     8     time_s           float64, seconds (see below), finite and >= 0
    21     4     payload length   uint32, bytes after the robot id
    25     4     crc32            zlib.crc32 over bytes [0, 25) and everything after the header
    29     n     robot id         ASCII, ``[a-z0-9_-]{1,32}``
    29+n   ...   payload

The robot id is the robot the message is *about* (its subject), whoever sends it: the
producer of an :class:`Odometry`, :class:`PlaceCode`, :class:`ImageReply`, :class:`Heartbeat`
or :class:`Join`; the robot whose image an :class:`ImageRequest` asks for; the robot whose
data an :class:`Ack` acknowledges; the robot a :class:`MapUpdate` places in the common frame.
It travels as a length-prefixed string so that ids stay readable in key expressions
(``dslam/robot/<id>/...``) while costing only their own length (2 bytes for ``"r0"``).

``seq`` is a per-robot counter of the agent's data messages (odometry, place codes,
heartbeats), starting at 1, so that the server can de-duplicate by ``(robot, seq)`` and
acknowledge the highest contiguous number (an :class:`Ack` of 0 means "nothing yet"). The
server numbers its own messages (map updates, acks, image requests) with its own counter.
``time_s`` is the capture time of the frame (the sequence's clock, ``times.txt``) for
messages that carry a frame, and the sender's clock (UNIX seconds) for the others.

Versions: each type travels under exactly one version, the one that introduced it. Types 1-7
(version 1) are byte for byte what version-1 peers send and read; :class:`OdometryBatch`
(type 8) is version 2; :class:`MapDelta` and :class:`MapRequest` (types 9 and 10) are version
3; :class:`Join` (type 11) is version 4; :class:`CompactOdometryBatch` (type 12, int16 motions)
is version 5; :class:`TeamStatus` and :class:`ReplicaBatch` (types 13 and 14, a team of robots
without a dedicated server, :mod:`dslam.team`) are version 6. An older decoder refuses a newer
type with "wire version 5 (this decoder reads [1, 2, 3, 4])" instead of misreading it, while
still reading everything else. This decoder reads versions 1 to 6 and refuses a type under a
version other than its own (:class:`UnsupportedVersion`).

The checksum is CRC-32 (``zlib.crc32``): it catches accidental corruption (any burst up to 32
bits, and all but 2**-32 of other errors), not forgery; authenticity is the transport's job.

Decoding
--------
:func:`decode` checks, in this order: size limit, fixed header present, magic, version,
type, robot-id length, declared payload size, total length, checksum, robot id, time, then
the payload of the type (structure, enum values, ranges, finiteness). Any failure raises a
subclass of :class:`MessageError` (itself a ``ValueError``) whose text names the message type
and the field, and whose :attr:`MessageError.reason` is a short stable tag for counting.
Nothing else is raised for any ``bytes`` input; the property tests and the fuzz benchmark
(``benchmarks/bench_comm.py``) check that.

Constructing a message validates it too (same exceptions), so an invalid message can neither
be built nor encoded.
"""
from __future__ import annotations

import enum
import io
import json
import math
import re
import struct
import warnings
import zlib
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np

from scipy.spatial.transform import Rotation

__all__ = [
    "DEFAULT_LIMITS",
    "HEADER_BYTES",
    "MAGIC",
    "MAX_ABS_TRANSLATION_M",
    "MESSAGE_CLASSES",
    "ROBOT_ID_PATTERN",
    "TYPE_VERSIONS",
    "WIRE_VERSION",
    "compact_motions",
    "Ack",
    "BadMagic",
    "ChecksumMismatch",
    "CodeEncoding",
    "CompactOdometryBatch",
    "CompactOdometryCodes",
    "DecodeLimits",
    "Header",
    "Heartbeat",
    "ImageDecodeError",
    "ImageFormat",
    "ImageReply",
    "ImageRequest",
    "InvalidField",
    "Join",
    "LengthMismatch",
    "MapDelta",
    "MapRequest",
    "MapUpdate",
    "Message",
    "MessageError",
    "MessageType",
    "NonFiniteValue",
    "Odometry",
    "OdometryBatch",
    "OversizedMessage",
    "PlaceCode",
    "REPLICA_OP_FIELDS",
    "ReplicaBatch",
    "TeamStatus",
    "TruncatedMessage",
    "UnknownMessageType",
    "UnsupportedVersion",
    "decode",
    "decode_header",
    "encode",
    "validate_robot_id",
]

MAGIC = b"DS"
#: The newest wire version (the one :class:`TeamStatus` and :class:`ReplicaBatch` introduced).
WIRE_VERSION = 6
#: Versions this decoder reads.
SUPPORTED_VERSIONS = frozenset({1, 2, 3, 4, 5, 6})

# magic, version, type, robot id length, seq, frame, time_s, payload length, crc32
_HEADER = struct.Struct("<2sBBBIIdII")
HEADER_BYTES = _HEADER.size  # 29
_CRC_OFFSET = HEADER_BYTES - 4

#: Robot ids: lower-case ASCII letters, digits, ``_`` and ``-``, 1 to 32 characters.
ROBOT_ID_PATTERN = re.compile(r"[a-z0-9_-]{1,32}")
_UINT32_MAX = 2**32 - 1


# --------------------------------------------------------------------------------------------
# errors


class MessageError(ValueError):
    """A message that cannot be decoded (or built); ``reason`` is a short tag for counting."""

    reason: ClassVar[str] = "invalid"


class TruncatedMessage(MessageError):
    """Fewer bytes than the header or the declared payload needs."""

    reason = "truncated"


class BadMagic(MessageError):
    """The first two bytes are not :data:`MAGIC`: not a dslam message."""

    reason = "bad_magic"


class UnsupportedVersion(MessageError):
    """A wire version this decoder does not read."""

    reason = "unsupported_version"


class UnknownMessageType(MessageError):
    """A type byte that names no :class:`MessageType`."""

    reason = "unknown_type"


class OversizedMessage(MessageError):
    """More bytes (or elements) than the :class:`DecodeLimits` allow."""

    reason = "oversized"


class LengthMismatch(MessageError):
    """The bytes present disagree with the lengths the message declares (e.g. trailing bytes)."""

    reason = "length_mismatch"


class ChecksumMismatch(MessageError):
    """The CRC-32 in the header does not match the bytes: corrupted in transit."""

    reason = "bad_checksum"


class NonFiniteValue(MessageError):
    """A NaN or infinity where a finite number is required (pose, code, time)."""

    reason = "non_finite"


class InvalidField(MessageError):
    """A field outside its range (robot id, enum value, rotation angle, sizes, ordering)."""

    reason = "invalid_field"


class ImageDecodeError(MessageError):
    """The compressed image of an :class:`ImageReply` does not decode to what it declares."""

    reason = "bad_image"


# --------------------------------------------------------------------------------------------
# enums and limits


class MessageType(enum.IntEnum):
    """The type byte of the header."""

    ODOMETRY = 1
    PLACE_CODE = 2
    IMAGE_REQUEST = 3
    IMAGE_REPLY = 4
    MAP_UPDATE = 5
    ACK = 6
    HEARTBEAT = 7
    ODOMETRY_BATCH = 8
    MAP_DELTA = 9
    MAP_REQUEST = 10
    JOIN = 11
    COMPACT_ODOMETRY_BATCH = 12
    TEAM_STATUS = 13
    REPLICA_BATCH = 14

    @property
    def label(self) -> str:
        """Lower-case name used in traffic logs and error counts (``"place_code"``)."""
        return self.name.lower()


class CodeEncoding(enum.IntEnum):
    """How a :class:`PlaceCode` travels: ``FLOAT16`` (2 bytes per value) or ``INT8`` (1 byte
    per value plus one float32 scale, ``value = int8 * scale``, symmetric, ``scale = max|x| / 127``)."""

    FLOAT16 = 1
    INT8 = 2


class ImageFormat(enum.IntEnum):
    """Compression of an :class:`ImageReply` (both through OpenCV): baseline JPEG or lossy WebP."""

    JPEG = 1
    WEBP = 2

    @property
    def extension(self) -> str:
        return {ImageFormat.JPEG: ".jpg", ImageFormat.WEBP: ".webp"}[self]

    @property
    def pil_format(self) -> str:
        return {ImageFormat.JPEG: "JPEG", ImageFormat.WEBP: "WEBP"}[self]


@dataclass(frozen=True)
class DecodeLimits:
    """What :func:`decode` accepts at most; anything larger raises :class:`OversizedMessage`.

    The defaults fit a 608x160 image with a wide margin, a map update (or delta) with 20,000
    poses and an odometry batch of 4,096 frames.
    """

    max_message_bytes: int = 2 * 1024 * 1024
    max_code_dim: int = 4096
    max_image_width: int = 4096
    max_image_height: int = 4096
    max_image_pixels: int = 4096 * 2048
    max_map_poses: int = 20_000
    max_batch_frames: int = 4096


DEFAULT_LIMITS = DecodeLimits()

#: Largest translation component (m) of any pose, built or decoded: finite garbage such as
#: 1e30 is rejected before it reaches a pose graph.
MAX_ABS_TRANSLATION_M = 1e6

#: Tolerance on the rotation angle (rad) above pi, for float32 rounding of a canonical rotvec.
_ANGLE_SLACK = 1e-5
#: Tolerance of the rigid-transform check on given poses (orthonormality, det, last row).
_RIGID_ATOL = 1e-5


# --------------------------------------------------------------------------------------------
# field validation (shared by construction and decoding)


def validate_robot_id(robot: object, where: str = "robot id") -> str:
    """``robot`` if it matches :data:`ROBOT_ID_PATTERN`, else :class:`InvalidField` naming it."""
    if not isinstance(robot, str) or ROBOT_ID_PATTERN.fullmatch(robot) is None:
        raise InvalidField(f"{where}: {robot!r} is not a robot id (1-32 characters of a-z, 0-9, '_', '-')")
    return robot


def _check_uint(where: str, value: object, maximum: int = _UINT32_MAX, minimum: int = 0) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise InvalidField(f"{where}: expected an integer, got {type(value).__name__}")
    if not minimum <= int(value) <= maximum:
        raise InvalidField(f"{where}: {int(value)} outside [{minimum}, {maximum}]")
    return int(value)


def _check_time(where: str, value: object) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.floating, np.integer)):
        raise InvalidField(f"{where}: expected a number of seconds, got {type(value).__name__}")
    value = float(value)
    if not math.isfinite(value):
        raise NonFiniteValue(f"{where}: {value} is not finite")
    if value < 0.0:
        raise InvalidField(f"{where}: {value} s is negative")
    return value


def _check_finite(where: str, array: np.ndarray) -> None:
    if not np.all(np.isfinite(array)):
        bad = int(np.flatnonzero(~np.isfinite(array.reshape(-1)))[0])
        raise NonFiniteValue(f"{where}: non-finite value {array.reshape(-1)[bad]} at element {bad}")


def _check_vec6s(where: str, vec6s: np.ndarray, name: Callable[[int], str] | None = None) -> None:
    """(N, 6) pose vectors from the wire: finite, translation bounded, rotation angle in [0, pi].

    The first bad row is named ``name(i)`` (default: ``where`` for one row, else ``where[i]``).
    """
    if name is None:
        name = (lambda i: where) if len(vec6s) == 1 else (lambda i: f"{where}[{i}]")
    finite = np.isfinite(vec6s)  # before any cast: casting a signalling NaN raises FE_INVALID
    if not finite.all():
        i, j = (int(k[0]) for k in np.nonzero(~finite))
        raise NonFiniteValue(f"{name(i)}: non-finite value {vec6s[i, j]} at element {j}")
    values = vec6s.astype(np.float64)
    too_far = np.abs(values[:, :3]).max(axis=1) > MAX_ABS_TRANSLATION_M
    if too_far.any():
        i = int(np.argmax(too_far))
        raise InvalidField(f"{name(i)}: translation {values[i, :3].tolist()} beyond {MAX_ABS_TRANSLATION_M:g} m")
    rotvecs = values[:, 3:]
    # components first: the norm of huge finite values would overflow
    huge = np.abs(rotvecs).max(axis=1) > math.pi + _ANGLE_SLACK
    angles = np.where(huge, np.inf, np.linalg.norm(np.where(huge[:, None], 0.0, rotvecs), axis=1))
    if (angles > math.pi + _ANGLE_SLACK).any():
        i = int(np.argmax(angles > math.pi + _ANGLE_SLACK))
        raise InvalidField(f"{name(i)}: rotation vector {rotvecs[i].tolist()} has an angle outside [0, pi] rad")


def _poses_from_vec6s(vec6s: np.ndarray) -> np.ndarray:
    """(N, 4, 4) transforms of (N, 6) ``[t, rotvec]`` rows (scipy's Rodrigues, vectorised)."""
    values = np.array(vec6s, dtype=np.float64).reshape(-1, 6)  # a writable copy: scipy refuses read-only
    out = np.zeros((len(values), 4, 4))
    if len(values):
        out[:, :3, :3] = Rotation.from_rotvec(values[:, 3:]).as_matrix()
    out[:, :3, 3] = values[:, :3]
    out[:, 3, 3] = 1.0
    return out


def _vec6s_from_poses(poses: np.ndarray) -> np.ndarray:
    """(N, 6) ``[t, rotvec]`` (angle in [0, pi]) of (N, 4, 4) rigid transforms."""
    poses = np.array(poses, dtype=np.float64).reshape(-1, 4, 4)  # a writable copy: scipy refuses read-only
    out = np.zeros((len(poses), 6))
    if len(poses):
        out[:, 3:] = Rotation.from_matrix(poses[:, :3, :3]).as_rotvec()
    out[:, :3] = poses[:, :3, 3]
    return out


def _check_poses(where: str, poses: object, single: bool = False) -> np.ndarray:
    """(N, 4, 4) rigid transforms given by a caller (one (4, 4) when ``single``): finite,
    orthonormal rotation with det +1, last row 0 0 0 1, translation bounded. The first bad
    one is named ``where[i]``."""
    stack = np.array(poses, dtype=np.float64)  # a copy, made read-only below: messages are immutable
    if single and stack.shape != (4, 4):
        raise InvalidField(f"{where}: expected a (4, 4) transform, got shape {stack.shape}")
    if not single and (stack.ndim != 3 or stack.shape[1:] != (4, 4)):
        raise InvalidField(f"{where}: expected (N, 4, 4) transforms, got shape {stack.shape}")
    flat = stack.reshape(-1, 4, 4)

    def name(i: int) -> str:
        return where if single else f"{where}[{i}]"

    finite = np.isfinite(flat).all(axis=(1, 2))
    if not finite.all():
        raise NonFiniteValue(f"{name(int(np.argmin(finite)))}: non-finite value in the transform")
    rot = flat[:, :3, :3]
    orthonormal = np.abs(rot @ rot.transpose(0, 2, 1) - np.eye(3)).max(axis=(1, 2), initial=0.0) <= _RIGID_ATOL
    proper = np.abs(np.linalg.det(rot) - 1.0) <= _RIGID_ATOL if len(rot) else np.ones(0, bool)
    last_row = np.abs(flat[:, 3] - [0.0, 0.0, 0.0, 1.0]).max(axis=1, initial=0.0) <= _RIGID_ATOL
    rigid = orthonormal & proper & last_row
    if not rigid.all():
        raise InvalidField(f"{name(int(np.argmin(rigid)))}: not a rigid transform (rotation not orthonormal "
                           "with det +1, or last row not 0 0 0 1)")
    too_far = np.abs(flat[:, :3, 3]).max(axis=1, initial=0.0) > MAX_ABS_TRANSLATION_M
    if too_far.any():
        raise InvalidField(f"{name(int(np.argmax(too_far)))}: translation beyond {MAX_ABS_TRANSLATION_M:g} m")
    stack.setflags(write=False)
    return stack


def _check_pose(where: str, pose: object) -> np.ndarray:
    """One (4, 4) rigid transform given by a caller (see :func:`_check_poses`)."""
    return _check_poses(where, pose, single=True)


def _set(obj: object, name: str, value: object) -> None:
    object.__setattr__(obj, name, value)


# --------------------------------------------------------------------------------------------
# the messages


@dataclass(frozen=True, kw_only=True, eq=False)
class Message:
    """Fields every message has (they travel in the header).

    Attributes:
        robot: the robot the message is about (see the module docstring), ``[a-z0-9_-]{1,32}``.
        seq: the sender's sequence number, uint32.
        time_s: seconds, finite, >= 0: the frame's capture time for messages with a frame,
            else the sender's clock.
    """

    TYPE: ClassVar[MessageType]
    #: Whether the header's frame field carries this type's ``frame`` (else it must be 0).
    HAS_FRAME: ClassVar[bool] = False
    #: Whether the header's frame field carries the first of several frames (:class:`OdometryBatch`).
    FIRST_FRAME_IN_HEADER: ClassVar[bool] = False

    robot: str
    seq: int = 0
    time_s: float = 0.0

    def __post_init__(self) -> None:
        name = type(self).__name__
        validate_robot_id(self.robot, f"{name}.robot")
        _set(self, "seq", _check_uint(f"{name}.seq", self.seq))
        _set(self, "time_s", _check_time(f"{name}.time_s", self.time_s))
        if self.HAS_FRAME:
            _set(self, "frame", _check_uint(f"{name}.frame", getattr(self, "frame")))

    @property
    def header_frame(self) -> int:
        return int(getattr(self, "frame")) if self.HAS_FRAME else 0

    def _payload(self) -> bytes:
        raise NotImplementedError


@dataclass(frozen=True, kw_only=True, eq=False)
class Odometry(Message):
    """The VO result of one frame: the motion since the previous frame, and optionally the pose.

    Attributes:
        frame: index of the frame (``cam``); the previous frame is ``frame - 1``.
        cam_prev_from_cam: (4, 4) motion from this frame's camera to the previous one's
            (``world_from_cam = world_from_cam_prev @ cam_prev_from_cam``). Sent as 6 float32
            (translation in metres, axis-angle in radians): 24 bytes, about 1e-7 relative error.
        world_from_cam: optional (4, 4) pose of this frame in the robot's own odometry frame
            (first frame = identity), sent as 6 float64 (48 bytes) so that it stays exact over
            kilometres.

    Payload: ``flags`` (uint8, bit 0 = pose present), 6 float32, [6 float64]: 25 or 73 bytes.
    """

    TYPE = MessageType.ODOMETRY
    HAS_FRAME = True

    frame: int
    cam_prev_from_cam: np.ndarray
    world_from_cam: np.ndarray | None = None

    def __post_init__(self) -> None:
        super().__post_init__()
        _set(self, "cam_prev_from_cam", _check_pose("Odometry.cam_prev_from_cam", self.cam_prev_from_cam))
        if self.world_from_cam is not None:
            _set(self, "world_from_cam", _check_pose("Odometry.world_from_cam", self.world_from_cam))

    def _payload(self) -> bytes:
        flags = 1 if self.world_from_cam is not None else 0
        out = struct.pack("<B", flags) + _vec6s_from_poses(self.cam_prev_from_cam).astype("<f4").tobytes()
        if self.world_from_cam is not None:
            out += _vec6s_from_poses(self.world_from_cam).astype("<f8").tobytes()
        return out


#: Largest time offset (s) of a frame in an :class:`OdometryBatch` after its first frame.
MAX_BATCH_SPAN_S = 3600.0


@dataclass(frozen=True, kw_only=True, eq=False)
class OdometryBatch(Message):
    """The VO results of several frames of one robot in one message (wire version 2).

    Each frame means exactly what one :class:`Odometry` of it means (the server ingests a batch
    as its frames' odometry, one by one); the batch only saves the header, the robot id and the
    checksum of every frame but the first, and sends each frame number and time as a delta.

    Attributes:
        frames: (N,) strictly increasing frame indices, 1 <= N <= 65535; the header's frame
            field carries ``frames[0]``; consecutive frames at most 65535 apart.
        cam_prev_from_cam: (N, 4, 4) motion of each frame from its previous frame (``frame - 1``,
            not the previous entry), 6 float32 each on the wire as in :class:`Odometry`.
        time_offsets_s: (N,) float32 seconds of each frame after ``time_s`` (the first frame's
            time): ``offsets[0] == 0``, non-decreasing, at most :data:`MAX_BATCH_SPAN_S`.
            :attr:`times_s` gives the frames' times.
        keyframes: (N,) bool, whether the sender's VO made each frame a keyframe (default all
            False). A restarted robot's VO reproduces its odometry exactly only from a keyframe,
            so the server resumes a robot from a frame that is both a code frame and a keyframe
            (:mod:`dslam.server.node`).

    Payload: ``N`` (uint16), ceil(N / 8) bytes of keyframe bits (bit ``i % 8`` of byte ``i // 8``:
    frame i is a keyframe; the bits after the last frame must be 0), N x 6 float32 (the motions),
    (N - 1) uint16 frame deltas (frame i minus frame i - 1, >= 1), (N - 1) float32 time
    offsets: 2 + ceil(N / 8) + 24 N + 6 (N - 1) bytes, so 25 + n + 30 N + ceil(N / 8) bytes in
    all for a robot id of n characters (N = 10, ``r0``: 329 bytes, against 560 for ten
    :class:`Odometry`; N = 5: 178 against 280; N = 1: 58).
    """

    TYPE = MessageType.ODOMETRY_BATCH
    FIRST_FRAME_IN_HEADER = True

    frames: np.ndarray
    cam_prev_from_cam: np.ndarray
    time_offsets_s: np.ndarray | None = None
    keyframes: np.ndarray | None = None

    def __post_init__(self) -> None:
        super().__post_init__()
        frames = np.asarray(self.frames)
        if frames.ndim != 1 or not 1 <= frames.size <= 65535 or not np.issubdtype(frames.dtype, np.integer):
            raise InvalidField(f"OdometryBatch.frames: expected (N,) integers with 1 <= N <= 65535, got "
                               f"{frames.shape} {frames.dtype}")
        frames = frames.astype(np.int64)
        if frames.min() < 0 or frames.max() > _UINT32_MAX:
            raise InvalidField(f"OdometryBatch.frames: frame indices outside [0, {_UINT32_MAX}]")
        steps = np.diff(frames)
        if np.any(steps <= 0):
            raise InvalidField("OdometryBatch.frames: frame indices are not strictly increasing")
        if np.any(steps > 65535):
            raise InvalidField("OdometryBatch.frames: consecutive frames more than 65535 apart")
        offsets = np.zeros(frames.size) if self.time_offsets_s is None else np.asarray(self.time_offsets_s)
        if offsets.shape != frames.shape or not np.issubdtype(offsets.dtype, np.number) or np.iscomplexobj(offsets):
            raise InvalidField(f"OdometryBatch.time_offsets_s: expected ({frames.size},) seconds, got "
                               f"{offsets.shape} {offsets.dtype}")
        _check_finite("OdometryBatch.time_offsets_s", offsets)
        _check_offsets("OdometryBatch.time_offsets_s", offsets.astype(np.float64))
        motions = _check_poses("OdometryBatch.cam_prev_from_cam", self.cam_prev_from_cam)
        if motions.shape[0] != frames.size:
            raise InvalidField(f"OdometryBatch.cam_prev_from_cam: expected ({frames.size}, 4, 4), got {motions.shape}")
        offsets = offsets.astype(np.float32)
        keyframes = np.zeros(frames.size, bool) if self.keyframes is None else np.asarray(self.keyframes)
        if keyframes.shape != frames.shape or keyframes.dtype != bool:
            raise InvalidField(f"OdometryBatch.keyframes: expected ({frames.size},) bool, got {keyframes.shape} "
                               f"{keyframes.dtype}")
        keyframes = keyframes.copy()
        keyframes.setflags(write=False)
        _set(self, "keyframes", keyframes)
        frames.setflags(write=False)
        offsets.setflags(write=False)
        _set(self, "frames", frames)
        _set(self, "time_offsets_s", offsets)
        _set(self, "cam_prev_from_cam", motions)

    @classmethod
    def of(cls, robot: str, seq: int, frames, times_s, cam_prev_from_cam, keyframes=None) -> "OdometryBatch":
        """The batch of ``frames`` taken at ``times_s`` (absolute seconds; the first becomes the
        header's ``time_s``, the others float32 offsets from it)."""
        times = np.asarray(times_s, dtype=np.float64).reshape(-1)
        if times.size == 0:
            raise InvalidField("OdometryBatch.frames: expected (N,) integers with 1 <= N <= 65535, got (0,)")
        _check_finite("OdometryBatch.times_s", times)
        return cls(robot=robot, seq=seq, time_s=float(times[0]), frames=frames, time_offsets_s=times - times[0],
                   keyframes=None if keyframes is None else np.asarray(keyframes, dtype=bool),
                   cam_prev_from_cam=cam_prev_from_cam)

    @property
    def frame(self) -> int:
        """The first frame (the header's frame field)."""
        return int(self.frames[0])

    @property
    def header_frame(self) -> int:
        return int(self.frames[0])

    @property
    def times_s(self) -> np.ndarray:
        """(N,) float64 capture times of the frames: ``time_s + time_offsets_s``."""
        return self.time_s + self.time_offsets_s.astype(np.float64)

    def odometry(self) -> list[Odometry]:
        """The batch as one :class:`Odometry` per frame (same robot and seq), what the server ingests."""
        return [Odometry(robot=self.robot, seq=self.seq, time_s=float(t), frame=int(f), cam_prev_from_cam=m)
                for f, t, m in zip(self.frames, self.times_s, self.cam_prev_from_cam)]

    def _payload(self) -> bytes:
        n = self.frames.size
        return b"".join([
            struct.pack("<H", n),
            np.packbits(self.keyframes, bitorder="little").tobytes(),
            _vec6s_from_poses(self.cam_prev_from_cam).astype("<f4").tobytes(),
            np.diff(self.frames).astype("<u2").tobytes(),
            self.time_offsets_s[1:].astype("<f4").tobytes(),
        ])


def _check_offsets(where: str, offsets: np.ndarray) -> None:
    """Time offsets of a batch (finite, float64): first 0, non-decreasing, at most MAX_BATCH_SPAN_S."""
    if offsets[0] != 0.0:
        raise InvalidField(f"{where}: the first frame's offset is {offsets[0]}, must be 0")
    if np.any(np.diff(offsets) < 0):
        raise InvalidField(f"{where}: time offsets decrease")
    if offsets[-1] > MAX_BATCH_SPAN_S:
        raise InvalidField(f"{where}: {offsets[-1]} s beyond the batch span of {MAX_BATCH_SPAN_S:g} s")


#: Fixed quantization steps of a :class:`CompactOdometryBatch` (wire version 5): int16 codes
#: reach +-32767 steps, i.e. +-16.38 m per translation component and +-0.328 rad per rotation
#: vector component in one frame; a motion beyond that travels exactly (float32).
COMPACT_TRANSLATION_STEP_M = 5e-4
COMPACT_ROTATION_STEP_RAD = 1e-5
#: Time offsets travel as uint16 milliseconds, or as one uint16 frame period in 10 us units
#: when every frame's time is within :data:`COMPACT_TIME_BOUND_S` of ``frame offset * period``.
COMPACT_TIME_STEP_S = 1e-3
COMPACT_PERIOD_STEP_S = 1e-5
#: Largest error of a frame's time in a compact batch (half a millisecond).
COMPACT_TIME_BOUND_S = 0.5e-3
#: Largest time offset (s) a compact batch carries (uint16 milliseconds).
COMPACT_MAX_SPAN_S = 65.535
_INT16_MAX = 32767
_COMPACT_STEPS = np.array([COMPACT_TRANSLATION_STEP_M] * 3 + [COMPACT_ROTATION_STEP_RAD] * 3)


@dataclass(frozen=True)
class CompactOdometryCodes:
    """What a :class:`CompactOdometryBatch` carries, as it travels (the decoder builds the batch
    from these; the sender's batch computes them from its motions and times).

    Attributes:
        quantized: (N, 6) int16, ``[t / COMPACT_TRANSLATION_STEP_M, rotvec / COMPACT_ROTATION_STEP_RAD]``
            rounded to the nearest integer, within +-32767; rows of exact frames are 0.
        exact: (N,) bool, frames whose motion did not fit int16 and travels as float32.
        exact_vec6s: (E, 6) float32 ``[t, rotvec]`` of the exact frames, E = ``exact.sum()``.
        time_ms: (N,) integers, the frames' time offsets in milliseconds (first 0, non-decreasing,
            <= 65535), or None when the times are regular.
        period_units: the frame period in units of :data:`COMPACT_PERIOD_STEP_S` (0..65535) when
            the times are regular (frame i at ``(frames[i] - frames[0]) * period``), else None.
    """

    quantized: np.ndarray
    exact: np.ndarray
    exact_vec6s: np.ndarray
    time_ms: np.ndarray | None
    period_units: int | None


def _compact_codes_of(motions: np.ndarray, frames: np.ndarray, offsets_s: np.ndarray) -> CompactOdometryCodes:
    """The codes of (N, 4, 4) checked motions and (N,) float64 checked offsets (the encoder's rule)."""
    vec6s = _vec6s_from_poses(motions)
    rounded = np.rint(vec6s / _COMPACT_STEPS)
    exact = np.abs(rounded).max(axis=1) > _INT16_MAX
    quantized = np.where(exact[:, None], 0.0, rounded).astype(np.int16)
    exact_vec6s = vec6s[exact].astype(np.float32)
    span = int(frames[-1] - frames[0])
    if frames.size >= 3 and span > 0:  # one period (2 bytes) instead of N - 1 offsets
        period = int(np.rint(offsets_s[-1] / span / COMPACT_PERIOD_STEP_S))
        regular = (frames - frames[0]) * period * COMPACT_PERIOD_STEP_S
        if period <= 65535 and np.abs(regular - offsets_s).max() <= COMPACT_TIME_BOUND_S:
            return CompactOdometryCodes(quantized, exact, exact_vec6s, None, period)
    return CompactOdometryCodes(quantized, exact, exact_vec6s, np.rint(offsets_s / COMPACT_TIME_STEP_S).astype(np.int64),
                                None)


def _check_compact_codes(codes: object, frames: np.ndarray) -> CompactOdometryCodes:
    """``codes`` checked against the batch's frames (shapes, ranges); arrays made read-only."""
    where = "CompactOdometryBatch"
    if not isinstance(codes, CompactOdometryCodes):
        raise InvalidField(f"{where}.codes: expected CompactOdometryCodes, got {type(codes).__name__}")
    n = frames.size
    quantized = np.asarray(codes.quantized)
    if quantized.shape != (n, 6) or not np.issubdtype(quantized.dtype, np.integer):
        raise InvalidField(f"{where}.quantized: expected ({n}, 6) integers, got {quantized.shape} {quantized.dtype}")
    if np.abs(quantized.astype(np.int64)).max() > _INT16_MAX:
        raise InvalidField(f"{where}.quantized: values beyond +-{_INT16_MAX} (int16; -32768 is refused)")
    exact = np.asarray(codes.exact)
    if exact.shape != (n,) or exact.dtype != bool:
        raise InvalidField(f"{where}.exact: expected ({n},) bool, got {exact.shape} {exact.dtype}")
    if np.any(quantized[exact] != 0):
        raise InvalidField(f"{where}.quantized: rows of exact frames must be 0")
    count = int(exact.sum())
    exact_vec6s = np.asarray(codes.exact_vec6s)
    if exact_vec6s.shape != (count, 6) or exact_vec6s.dtype != np.float32:
        raise InvalidField(f"{where}.exact_vec6s: expected ({count}, 6) float32 for {count} exact frames, got "
                           f"{exact_vec6s.shape} {exact_vec6s.dtype}")
    exact_frames = frames[exact]
    _check_vec6s(f"{where}.exact_vec6s", exact_vec6s, lambda i: f"{where}.exact_vec6s[{i}] (frame {int(exact_frames[i])})")
    if (codes.time_ms is None) == (codes.period_units is None):
        raise InvalidField(f"{where}.time: exactly one of time_ms and period_units is given")
    time_ms = None
    if codes.time_ms is not None:
        time_ms = np.asarray(codes.time_ms)
        if time_ms.shape != (n,) or not np.issubdtype(time_ms.dtype, np.integer):
            raise InvalidField(f"{where}.time_ms: expected ({n},) integers, got {time_ms.shape} {time_ms.dtype}")
        time_ms = time_ms.astype(np.int64)
        if time_ms[0] != 0 or np.any(np.diff(time_ms) < 0) or time_ms.max() > 65535:
            raise InvalidField(f"{where}.time_ms: offsets must start at 0, not decrease and stay within 65535 ms")
        time_ms.setflags(write=False)
    period = None
    if codes.period_units is not None:
        period = _check_uint(f"{where}.period_units", codes.period_units, maximum=65535)
        if (frames[-1] - frames[0]) * period * COMPACT_PERIOD_STEP_S > COMPACT_MAX_SPAN_S + 1e-9:
            raise InvalidField(f"{where}.period_units: {period} x {int(frames[-1] - frames[0])} frames beyond "
                               f"{COMPACT_MAX_SPAN_S} s")
    quantized = quantized.astype(np.int16)
    exact = exact.copy()
    exact_vec6s = exact_vec6s.copy()
    for array in (quantized, exact, exact_vec6s):
        array.setflags(write=False)
    return CompactOdometryCodes(quantized, exact, exact_vec6s, time_ms, period)


def _compact_motions(codes: CompactOdometryCodes) -> np.ndarray:
    """(N, 4, 4) motions the codes stand for (int16 rows times the steps; exact rows as float32)."""
    vec6s = codes.quantized.astype(np.float64) * _COMPACT_STEPS
    vec6s[codes.exact] = codes.exact_vec6s.astype(np.float64)
    return _poses_from_vec6s(vec6s)


def _compact_offsets(codes: CompactOdometryCodes, frames: np.ndarray) -> np.ndarray:
    """(N,) float64 time offsets the codes stand for."""
    if codes.time_ms is not None:
        return codes.time_ms.astype(np.float64) * COMPACT_TIME_STEP_S
    return (frames - frames[0]).astype(np.float64) * codes.period_units * COMPACT_PERIOD_STEP_S


def compact_motions(cam_prev_from_cam: object) -> np.ndarray:
    """(N, 4, 4) motions a :class:`CompactOdometryBatch` of these (N, 4, 4) rigid motions holds
    (and its receiver reconstructs): the same rule, so that a sender can feed the rounding of one
    frame back into the next (:class:`dslam.comm.policy.OdometryEncoder`)."""
    motions = _check_poses("compact_motions.cam_prev_from_cam", cam_prev_from_cam)
    n = len(motions)
    return _compact_motions(_compact_codes_of(motions, np.arange(n), np.zeros(n))) if n else np.zeros((0, 4, 4))


@dataclass(frozen=True, kw_only=True, eq=False)
class CompactOdometryBatch(OdometryBatch):
    """An :class:`OdometryBatch` whose motions travel as int16 steps (type 12, wire version 5).

    Built from motions and times like an :class:`OdometryBatch`; construction quantizes them, and
    the batch then holds what the receiver reconstructs (``cam_prev_from_cam``, ``time_offsets_s``
    and :attr:`codes` are the same after :func:`decode`, bit for bit). A receiver treats it as
    any :class:`OdometryBatch` (it is one): frame by frame, each motion mapping into ``frame - 1``.

    Error bound, per frame (what :attr:`cam_prev_from_cam` holds against the motion given): the
    translation within ``sqrt(3) / 2 * COMPACT_TRANSLATION_STEP_M`` = 0.433 mm, the rotation
    within ``sqrt(3) / 2 * COMPACT_ROTATION_STEP_RAD`` = 8.7e-6 rad (angle of the rotation
    between them; the rotation-vector map is 1-Lipschitz into SO(3)), when every component fits
    int16 (+-16.38 m, +-0.328 rad); a motion that does not fit travels as float32 (as in
    :class:`OdometryBatch`). Times within :data:`COMPACT_TIME_BOUND_S` (0.5 ms) of those given.

    Attributes (besides :class:`OdometryBatch`'s):
        codes: what travels (:class:`CompactOdometryCodes`). Leave it None to build a batch from
            motions and times; the decoder gives it, and then it defines the motions and times
            (``cam_prev_from_cam`` and ``time_offsets_s`` are replaced by what the codes stand for).

    Payload: ``N`` (uint16), ``flags`` (uint8: bit 0 the frames are consecutive, no frame deltas;
    bit 1 regular times, one period; bit 2 some frames are exact, exact bits follow; other bits 0),
    ceil(N / 8) bytes of keyframe bits, [ceil(N / 8) bytes of exact bits], (N - E) x 6 int16,
    E x 6 float32, [(N - 1) uint16 frame deltas], then one uint16 period (units of 10 us) or
    (N - 1) uint16 time offsets (ms): with consecutive frames, regular times and nothing exact,
    36 + 12 N + ceil(N / 8) bytes in all for ``r0`` (N = 10: 158, N = 5: 97; N = 1: 47).
    """

    TYPE = MessageType.COMPACT_ODOMETRY_BATCH

    codes: CompactOdometryCodes | None = None

    def __post_init__(self) -> None:
        given = None if self.time_offsets_s is None else np.array(self.time_offsets_s)
        motions = None
        if self.codes is not None:  # the decoder: the codes define the motions and times
            frames = np.asarray(self.frames)
            if frames.ndim == 1 and frames.size and np.issubdtype(frames.dtype, np.integer):
                codes = _check_compact_codes(self.codes, frames.astype(np.int64))
                motions = _compact_motions(codes)
                _set(self, "cam_prev_from_cam", motions)
                _set(self, "time_offsets_s", _compact_offsets(codes, frames.astype(np.int64)))
        super().__post_init__()  # frames, motions, offsets, keyframes checked
        frames = self.frames
        if self.codes is None:
            offsets = np.zeros(frames.size) if given is None else given.astype(np.float64)
            if offsets[-1] > COMPACT_MAX_SPAN_S:
                raise InvalidField(f"CompactOdometryBatch.time_offsets_s: {offsets[-1]} s beyond the "
                                   f"{COMPACT_MAX_SPAN_S} s a compact batch spans")
            codes = _check_compact_codes(_compact_codes_of(self.cam_prev_from_cam, frames, offsets), frames)
        else:
            codes = _check_compact_codes(self.codes, frames)
        if motions is None:
            motions = _compact_motions(codes)
        motions.setflags(write=False)
        offsets = _compact_offsets(codes, frames)
        offsets.setflags(write=False)
        _set(self, "codes", codes)
        _set(self, "cam_prev_from_cam", motions)
        _set(self, "time_offsets_s", offsets)

    @classmethod
    def of(cls, robot: str, seq: int, frames, times_s, cam_prev_from_cam, keyframes=None) -> "CompactOdometryBatch":
        """The compact batch of ``frames`` taken at ``times_s`` (absolute seconds; the first is the
        header's ``time_s``), quantized as the class docstring says."""
        return super().of(robot, seq, frames, times_s, cam_prev_from_cam, keyframes=keyframes)

    def _payload(self) -> bytes:
        n = self.frames.size
        codes = self.codes
        deltas = np.diff(self.frames)
        consecutive = bool(np.all(deltas == 1))
        flags = (1 if consecutive else 0) | (2 if codes.period_units is not None else 0) | (4 if codes.exact.any() else 0)
        parts = [struct.pack("<HB", n, flags), np.packbits(self.keyframes, bitorder="little").tobytes()]
        if flags & 4:
            parts.append(np.packbits(codes.exact, bitorder="little").tobytes())
        parts.append(codes.quantized[~codes.exact].astype("<i2").tobytes())
        parts.append(codes.exact_vec6s.astype("<f4").tobytes())
        if not consecutive:
            parts.append(deltas.astype("<u2").tobytes())
        if codes.period_units is not None:
            parts.append(struct.pack("<H", codes.period_units))
        else:
            parts.append(codes.time_ms[1:].astype("<u2").tobytes())
        return b"".join(parts)


@dataclass(frozen=True, kw_only=True, eq=False)
class PlaceCode(Message):
    """A place descriptor of one frame (128-D NetVLAD + PCA code, or any dimension up to the limit).

    Attributes:
        frame: the frame the code describes.
        code: (D,) float32. After decoding, the values the receiver reconstructs (float16
            values, or ``int8 * scale``), not the sender's exact floats.
        encoding: :class:`CodeEncoding`. Payload: ``encoding`` (uint8), ``D`` (uint16), then
            ``D`` float16 (2D bytes), or one float32 scale and ``D`` int8 (D + 4 bytes).
    """

    TYPE = MessageType.PLACE_CODE
    HAS_FRAME = True

    frame: int
    code: np.ndarray
    encoding: CodeEncoding = CodeEncoding.FLOAT16

    def __post_init__(self) -> None:
        super().__post_init__()
        try:
            encoding = CodeEncoding(self.encoding)
        except ValueError:
            raise InvalidField(f"PlaceCode.encoding: {self.encoding!r} is not a CodeEncoding") from None
        _set(self, "encoding", encoding)
        code = np.asarray(self.code)
        if code.ndim != 1 or not 1 <= code.shape[0] <= 65535:
            raise InvalidField(f"PlaceCode.code: expected a (D,) vector with 1 <= D <= 65535, got shape {code.shape}")
        if not np.issubdtype(code.dtype, np.number) or np.iscomplexobj(code):
            raise InvalidField(f"PlaceCode.code: expected real numbers, got dtype {code.dtype}")
        code = code.astype(np.float32)
        _check_finite("PlaceCode.code", code)
        if encoding is CodeEncoding.FLOAT16 and np.max(np.abs(code)) > np.finfo(np.float16).max:
            raise InvalidField(f"PlaceCode.code: values beyond the float16 range ({np.finfo(np.float16).max:g})")
        code.setflags(write=False)
        _set(self, "code", code)

    def _payload(self) -> bytes:
        head = struct.pack("<BH", int(self.encoding), self.code.shape[0])
        if self.encoding is CodeEncoding.FLOAT16:
            return head + self.code.astype("<f2").tobytes()
        peak = float(np.max(np.abs(self.code)))
        scale = np.float32(peak / 127.0) if peak > 0 else np.float32(1.0)
        if not scale > 0:  # peak so small that peak / 127 underflows float32
            scale = np.float32(np.finfo(np.float32).smallest_subnormal)
        quantized = np.clip(np.rint(self.code / scale), -127, 127).astype(np.int8)
        return head + struct.pack("<f", scale) + quantized.tobytes()


@dataclass(frozen=True, kw_only=True, eq=False)
class ImageRequest(Message):
    """The server asks ``robot`` for the image of ``frame``, compressed as stated.

    Payload: ``image_format`` (uint8), ``quality`` (uint8, 1..100): 2 bytes.
    """

    TYPE = MessageType.IMAGE_REQUEST
    HAS_FRAME = True

    frame: int
    image_format: ImageFormat = ImageFormat.JPEG
    quality: int = 75

    def __post_init__(self) -> None:
        super().__post_init__()
        _set(self, "image_format", _check_format("ImageRequest.image_format", self.image_format))
        _set(self, "quality", _check_uint("ImageRequest.quality", self.quality, 100, 1))

    def _payload(self) -> bytes:
        return struct.pack("<BB", int(self.image_format), self.quality)


def _check_format(where: str, value: object) -> ImageFormat:
    try:
        return ImageFormat(value)
    except ValueError:
        raise InvalidField(f"{where}: {value!r} is not an ImageFormat") from None


@dataclass(frozen=True, kw_only=True, eq=False)
class ImageReply(Message):
    """The image of ``frame`` of ``robot``, compressed with OpenCV.

    Attributes:
        frame: the frame.
        image: (H, W, 3) RGB or (H, W) gray, uint8; H, W <= 65535. After decoding: the
            decompressed pixels.
        image_format, quality: the compression (quality 1..100, OpenCV's scale for both).
        compressed: the compressed stream. Leave it empty: construction compresses ``image``;
            :func:`decode` sets it to the bytes received (so re-encoding never recompresses).

    Payload: ``image_format`` (uint8), ``quality`` (uint8), width, height (uint16),
    channels (uint8, 1 or 3), then the compressed stream.
    """

    TYPE = MessageType.IMAGE_REPLY
    HAS_FRAME = True

    frame: int
    image: np.ndarray
    image_format: ImageFormat = ImageFormat.JPEG
    quality: int = 75
    compressed: bytes = field(default=b"", repr=False)

    def __post_init__(self) -> None:
        import cv2

        super().__post_init__()
        _set(self, "image_format", _check_format("ImageReply.image_format", self.image_format))
        _set(self, "quality", _check_uint("ImageReply.quality", self.quality, 100, 1))
        image = np.asarray(self.image)
        if image.dtype != np.uint8 or not (image.ndim == 2 or (image.ndim == 3 and image.shape[2] == 3)):
            raise InvalidField(f"ImageReply.image: expected (H, W) or (H, W, 3) uint8, got {image.shape} {image.dtype}")
        if not (1 <= image.shape[0] <= 65535 and 1 <= image.shape[1] <= 65535):
            raise InvalidField(f"ImageReply.image: size {image.shape[1]}x{image.shape[0]} outside 1..65535")
        image = np.ascontiguousarray(image)
        image.setflags(write=False)
        _set(self, "image", image)
        if not self.compressed:
            bgr = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_RGB2BGR)
            flag = cv2.IMWRITE_JPEG_QUALITY if self.image_format is ImageFormat.JPEG else cv2.IMWRITE_WEBP_QUALITY
            ok, stream = cv2.imencode(self.image_format.extension, bgr, [flag, self.quality])
            if not ok:
                raise InvalidField(f"ImageReply.image: OpenCV could not encode it as {self.image_format.name}")
            _set(self, "compressed", stream.tobytes())
        else:
            _set(self, "compressed", bytes(self.compressed))

    @property
    def channels(self) -> int:
        return 1 if self.image.ndim == 2 else 3

    def _payload(self) -> bytes:
        height, width = self.image.shape[:2]
        return (
            struct.pack("<BBHHB", int(self.image_format), self.quality, width, height, self.channels) + self.compressed
        )


@dataclass(frozen=True, kw_only=True, eq=False)
class MapUpdate(Message):
    """Where the server places ``robot`` in the common (world) frame, version ``version``.

    Attributes:
        version: the server's map version counter (uint32), increasing with every change;
            a receiver keeps the update with the highest version.
        anchored: whether ``robot`` has entered the common frame (at its first verified
            inter-robot loop; the first robot is anchored by definition). When ``False``,
            ``world_from_origin`` is the identity and means nothing.
        world_from_origin: (4, 4) transform from the robot's odometry origin (its first frame)
            to the common frame, 6 float64 on the wire.
        frames: (N,) strictly increasing frame indices of the corrected poses (may be empty).
        world_from_cam: (N, 4, 4) corrected poses of those frames in the common frame.

    Payload: ``version`` (uint32), ``flags`` (uint8, bit 0 = anchored), 6 float64,
    ``N`` (uint32), then N times (frame uint32, 6 float64): 57 + 52 N bytes.
    """

    TYPE = MessageType.MAP_UPDATE

    version: int
    anchored: bool
    world_from_origin: np.ndarray
    frames: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    world_from_cam: np.ndarray = field(default_factory=lambda: np.zeros((0, 4, 4)))

    def __post_init__(self) -> None:
        super().__post_init__()
        _set(self, "version", _check_uint("MapUpdate.version", self.version))
        _set(self, "anchored", bool(self.anchored))
        _set(self, "world_from_origin", _check_pose("MapUpdate.world_from_origin", self.world_from_origin))
        frames = np.asarray(self.frames)
        if frames.ndim != 1 or (frames.size and not np.issubdtype(frames.dtype, np.integer)):
            raise InvalidField(f"MapUpdate.frames: expected (N,) integers, got {frames.shape} {frames.dtype}")
        frames = frames.astype(np.int64)
        if frames.size and (frames.min() < 0 or frames.max() > _UINT32_MAX):
            raise InvalidField(f"MapUpdate.frames: frame indices outside [0, {_UINT32_MAX}]")
        if np.any(np.diff(frames) <= 0):
            raise InvalidField("MapUpdate.frames: frame indices are not strictly increasing")
        poses = np.asarray(self.world_from_cam, dtype=np.float64)
        if poses.shape != (len(frames), 4, 4):
            raise InvalidField(f"MapUpdate.world_from_cam: expected ({len(frames)}, 4, 4), got {poses.shape}")
        _check_poses("MapUpdate.world_from_cam", poses)
        frames.setflags(write=False)
        poses.setflags(write=False)
        _set(self, "frames", frames)
        _set(self, "world_from_cam", poses)

    def _payload(self) -> bytes:
        parts = [
            struct.pack("<IB", self.version, 1 if self.anchored else 0),
            _vec6s_from_poses(self.world_from_origin).astype("<f8").tobytes(),
            struct.pack("<I", len(self.frames)),
        ]
        if len(self.frames):
            rows = np.zeros(len(self.frames), dtype=_MAP_POSE_DTYPE)
            rows["frame"] = self.frames
            rows["vec6"] = _vec6s_from_poses(self.world_from_cam)
            parts.append(rows.tobytes())
        return b"".join(parts)


_MAP_POSE_DTYPE = np.dtype([("frame", "<u4"), ("vec6", "<f8", (6,))])


#: Largest (absolute) quantized value of a :class:`MapDelta` entry (int16, symmetric).
MAP_DELTA_QUANT_MAX = 32767


def _check_step(where: str, value: object) -> float:
    """A quantization step: a finite positive number, kept as the float32 it travels as."""
    if isinstance(value, bool) or not isinstance(value, (int, float, np.floating, np.integer)):
        raise InvalidField(f"{where}: expected a number, got {type(value).__name__}")
    value = float(value)
    if not math.isfinite(value):
        raise NonFiniteValue(f"{where}: {value} is not finite")
    as_float32 = float(np.float32(value)) if abs(value) < 3.4e38 else math.inf
    if not 0.0 < as_float32 < math.inf:
        raise InvalidField(f"{where}: {value} must be a positive float32")
    return as_float32


@dataclass(frozen=True, kw_only=True, eq=False)
class MapDelta(Message):
    """What changed in where the server places ``robot``, since the map version the robot holds
    (wire version 3; :mod:`dslam.comm.mapview` builds and applies it).

    The robot's *map view* is its ``world_from_origin`` plus the poses of the keyframes it was
    sent (:class:`dslam.comm.mapview.MapView`). A delta applies only on top of ``base_version``
    (the version the view must hold, else the robot asks for a full update with a
    :class:`MapRequest`); a ``full`` delta replaces the view whatever it holds.

    Attributes:
        version: the server's map version this delta brings the view to (uint32).
        base_version: the version it applies on (uint32; 0 for a full delta; a delta's
            ``version`` is above its ``base_version``).
        full: the view is replaced (emptied first), not updated.
        anchored: whether ``robot`` is in the common frame (as :class:`MapUpdate`).
        world_from_origin: (4, 4), or None when unchanged (a full delta always carries it),
            6 float64 on the wire.
        frames: (N,) strictly increasing frames of the entries (new or moved keyframes).
        translation_step_m, rotation_step_rad: the quantization steps (float32 on the wire).
        quantized: (N, 6) int16: entry i's pose relative to its *reference*, in steps:
            ``world_from_cam = reference @ [R(q[3:] * rotation_step) | q[:3] * translation_step]``
            (rotation vector, translation in the reference camera's frame). The reference is the
            view's pose of that frame when it holds it, else its nearest earlier frame (entries
            before it in this delta applied first), else ``world_from_origin``. Rows of wide
            entries are 0.
        wide: (N,) bool: entry i travels as an absolute ``world_from_cam`` instead (its delta
            does not fit int16).
        wide_world_from_cam: (W, 4, 4) the wide entries' poses, W = ``wide.sum()``, in entry order.

    Error bound: a quantized entry's position is within ``sqrt(3) / 2 * translation_step_m``
    and its rotation within ``sqrt(3) / 2 * rotation_step_rad`` of the pose it encodes (the
    rotation-vector map is 1-Lipschitz into SO(3)), whatever the reference's own error; wide
    entries and ``world_from_origin`` are exact to float64.

    Payload: ``version``, ``base_version`` (uint32), ``flags`` (uint8: bit 0 anchored, bit 1 full,
    bit 2 world_from_origin present, bit 3 frame deltas are uint32), the two steps (float32),
    [6 float64 world_from_origin], ``N`` (uint32), then when N > 0: the first frame (uint32),
    N - 1 frame deltas (uint16, or uint32 with bit 3; >= 1), ceil(N / 8) bytes of wide bits
    (bit i % 8 of byte i // 8), (N - W) x 6 int16, W x 6 float64: 21 [+ 48] bytes, plus
    2 + 14 N + ceil(N / 8) + 36 W when N > 0 (uint16 deltas); so 52 bytes in all for robot ``r0``
    with nothing, 69 with one moved keyframe, 54 + 14 N + ceil(N / 8) with N and no origin.
    """

    TYPE = MessageType.MAP_DELTA

    version: int
    base_version: int = 0
    full: bool = False
    anchored: bool = True
    world_from_origin: np.ndarray | None = None
    frames: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    translation_step_m: float = 0.002
    rotation_step_rad: float = 5e-5
    quantized: np.ndarray = field(default_factory=lambda: np.zeros((0, 6), dtype=np.int16))
    wide: np.ndarray | None = None
    wide_world_from_cam: np.ndarray = field(default_factory=lambda: np.zeros((0, 4, 4)))

    def __post_init__(self) -> None:
        super().__post_init__()
        _set(self, "version", _check_uint("MapDelta.version", self.version))
        _set(self, "base_version", _check_uint("MapDelta.base_version", self.base_version))
        _set(self, "full", bool(self.full))
        _set(self, "anchored", bool(self.anchored))
        if self.full and self.base_version != 0:
            raise InvalidField(f"MapDelta: a full delta has base_version 0, got {self.base_version}")
        if self.full and self.world_from_origin is None:
            raise InvalidField("MapDelta: a full delta carries world_from_origin")
        if not self.full and self.version <= self.base_version:
            raise InvalidField(f"MapDelta: version {self.version} is not after base_version {self.base_version}")
        if self.world_from_origin is not None:
            _set(self, "world_from_origin", _check_pose("MapDelta.world_from_origin", self.world_from_origin))
        _set(self, "translation_step_m", _check_step("MapDelta.translation_step_m", self.translation_step_m))
        _set(self, "rotation_step_rad", _check_step("MapDelta.rotation_step_rad", self.rotation_step_rad))
        frames = np.asarray(self.frames)
        if frames.ndim != 1 or (frames.size and not np.issubdtype(frames.dtype, np.integer)):
            raise InvalidField(f"MapDelta.frames: expected (N,) integers, got {frames.shape} {frames.dtype}")
        frames = frames.astype(np.int64)
        if frames.size and (frames.min() < 0 or frames.max() > _UINT32_MAX):
            raise InvalidField(f"MapDelta.frames: frame indices outside [0, {_UINT32_MAX}]")
        if np.any(np.diff(frames) <= 0):
            raise InvalidField("MapDelta.frames: frame indices are not strictly increasing")
        n = frames.size
        quantized = np.asarray(self.quantized)
        if quantized.shape != (n, 6) or (n and not np.issubdtype(quantized.dtype, np.integer)):
            raise InvalidField(f"MapDelta.quantized: expected ({n}, 6) integers, got {quantized.shape} {quantized.dtype}")
        if n and np.abs(quantized.astype(np.int64)).max() > MAP_DELTA_QUANT_MAX:
            raise InvalidField(f"MapDelta.quantized: values beyond +-{MAP_DELTA_QUANT_MAX} (int16)")
        quantized = quantized.astype(np.int16)
        wide = np.zeros(n, bool) if self.wide is None else np.asarray(self.wide)
        if wide.shape != (n,) or wide.dtype != bool:
            raise InvalidField(f"MapDelta.wide: expected ({n},) bool, got {wide.shape} {wide.dtype}")
        wide = wide.copy()
        if np.any(quantized[wide] != 0):
            raise InvalidField("MapDelta.quantized: rows of wide entries must be 0")
        absolute = np.asarray(self.wide_world_from_cam, dtype=np.float64)
        count = int(wide.sum())
        if absolute.shape != (count, 4, 4):
            raise InvalidField(f"MapDelta.wide_world_from_cam: expected ({count}, 4, 4) for {count} wide entries, "
                               f"got {absolute.shape}")
        absolute = _check_poses("MapDelta.wide_world_from_cam", absolute)
        _check_vec6s("MapDelta.quantized", self._dequantized(quantized[~wide]),
                     lambda i: f"MapDelta.quantized (frame {int(frames[~wide][i])})")
        for array in (frames, quantized, wide):
            array.setflags(write=False)
        _set(self, "frames", frames)
        _set(self, "quantized", quantized)
        _set(self, "wide", wide)
        _set(self, "wide_world_from_cam", absolute)

    def _dequantized(self, rows: np.ndarray) -> np.ndarray:
        steps = np.array([self.translation_step_m] * 3 + [self.rotation_step_rad] * 3)
        return rows.astype(np.float64).reshape(-1, 6) * steps

    def relative_vec6s(self) -> np.ndarray:
        """(N, 6) float64 ``[t, rotvec]`` of every entry relative to its reference (wide rows: NaN)."""
        out = np.full((self.frames.size, 6), np.nan)
        out[~self.wide] = self._dequantized(self.quantized[~self.wide])
        return out

    def _payload(self) -> bytes:
        n = self.frames.size
        deltas = np.diff(self.frames)
        wide_deltas = bool(deltas.size and deltas.max() > 65535)
        flags = ((1 if self.anchored else 0) | (2 if self.full else 0) | (4 if self.world_from_origin is not None else 0)
                 | (8 if wide_deltas else 0))
        parts = [struct.pack("<IIBff", self.version, self.base_version, flags, self.translation_step_m,
                             self.rotation_step_rad)]
        if self.world_from_origin is not None:
            parts.append(_vec6s_from_poses(self.world_from_origin).astype("<f8").tobytes())
        parts.append(struct.pack("<I", n))
        if n:
            parts.append(struct.pack("<I", int(self.frames[0])))
            parts.append(deltas.astype("<u4" if wide_deltas else "<u2").tobytes())
            parts.append(np.packbits(self.wide, bitorder="little").tobytes())
            parts.append(self.quantized[~self.wide].astype("<i2").tobytes())
            parts.append(_vec6s_from_poses(self.wide_world_from_cam).astype("<f8").tobytes())
        return b"".join(parts)


@dataclass(frozen=True, kw_only=True, eq=False)
class MapRequest(Message):
    """``robot`` asks for a full map update (wire version 3): its view is missing (a restart) or
    a :class:`MapDelta` did not apply on what it holds (a lost delta). The server answers with a
    full :class:`MapDelta` on ``dslam/map/<id>``.

    Attributes:
        held_version: the map version the robot holds (0: none).

    Payload: ``held_version`` (uint32), 4 bytes.
    """

    TYPE = MessageType.MAP_REQUEST

    held_version: int = 0

    def __post_init__(self) -> None:
        super().__post_init__()
        _set(self, "held_version", _check_uint("MapRequest.held_version", self.held_version))

    def _payload(self) -> bytes:
        return struct.pack("<I", self.held_version)


#: Largest image side (pixels) a :class:`Join` may declare.
MAX_CAMERA_SIDE = 4096
#: Largest focal length (pixels) a :class:`Join` may declare (a 4096-pixel image then spans 2.3 deg).
MAX_FOCAL_PX = 1e5
#: Largest stereo baseline (m) a :class:`Join` may declare.
MAX_BASELINE_M = 100.0


def _check_real(where: str, value: object) -> float:
    """A finite real number (``NonFiniteValue`` for NaN / inf, ``InvalidField`` for a non-number)."""
    if isinstance(value, bool) or not isinstance(value, (int, float, np.floating, np.integer)):
        raise InvalidField(f"{where}: expected a number, got {type(value).__name__}")
    value = float(value)
    if not math.isfinite(value):
        raise NonFiniteValue(f"{where}: {value} is not finite")
    return value


@dataclass(frozen=True, kw_only=True, eq=False)
class Join(Message):
    """``robot`` tells the server its camera, once per start (wire version 4): the pinhole
    intrinsics of the images it sends on request (:class:`ImageReply`, 608x160 for the robots of
    :mod:`dslam.agent`) and its stereo baseline. With the cameras of both robots of a loop
    candidate the server refines the pose net's answers by direct alignment with depth
    (:mod:`dslam.server.verify`); without them it verifies with the pose net alone.

    It travels as a query on the robot's heartbeat key with ``seq`` 0 (outside the robot's data
    sequence: a server that cannot read it leaves no gap in the acknowledgements); the server
    answers, after committing the camera to its store, with the :class:`Join` it stored.

    Attributes:
        fx, fy: focal lengths (pixels), finite, in (0, :data:`MAX_FOCAL_PX`].
        cx, cy: principal point (pixels, pixel centres at integers), finite, inside the image:
            ``-0.5 <= cx <= width - 0.5``, ``-0.5 <= cy <= height - 0.5``.
        width, height: the size of the images the robot sends, 1..:data:`MAX_CAMERA_SIDE`.
        baseline_m: stereo baseline (m), finite, in [0, :data:`MAX_BASELINE_M`]; 0: monocular.

    Payload: ``fx, fy, cx, cy`` (float64), ``width, height`` (uint16), ``baseline_m`` (float64):
    44 bytes (75 in all for robot ``r0``).
    """

    TYPE = MessageType.JOIN

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    baseline_m: float = 0.0

    def __post_init__(self) -> None:
        super().__post_init__()
        width = _check_uint("Join.width", self.width, MAX_CAMERA_SIDE, 1)
        height = _check_uint("Join.height", self.height, MAX_CAMERA_SIDE, 1)
        _set(self, "width", width)
        _set(self, "height", height)
        for name in ("fx", "fy"):
            value = _check_real(f"Join.{name}", getattr(self, name))
            if not 0.0 < value <= MAX_FOCAL_PX:
                raise InvalidField(f"Join.{name}: focal length {value} px outside (0, {MAX_FOCAL_PX:g}]")
            _set(self, name, value)
        for name, size in (("cx", width), ("cy", height)):
            value = _check_real(f"Join.{name}", getattr(self, name))
            if not -0.5 <= value <= size - 0.5:
                raise InvalidField(f"Join.{name}: principal point {value} px outside the image [-0.5, {size - 0.5}]")
            _set(self, name, value)
        baseline = _check_real("Join.baseline_m", self.baseline_m)
        if not 0.0 <= baseline <= MAX_BASELINE_M:
            raise InvalidField(f"Join.baseline_m: {baseline} m outside [0, {MAX_BASELINE_M:g}] (0: monocular)")
        _set(self, "baseline_m", baseline)

    @classmethod
    def of(cls, robot: str, camera, baseline_m: float = 0.0, time_s: float = 0.0) -> "Join":
        """The join of ``robot`` with ``camera`` (a :class:`~dslam.geometry.PinholeCamera` at the size
        of the images it sends)."""
        return cls(robot=robot, time_s=time_s, fx=camera.fx, fy=camera.fy, cx=camera.cx, cy=camera.cy,
                   width=camera.width, height=camera.height, baseline_m=baseline_m)

    def camera(self):
        """The intrinsics as a :class:`~dslam.geometry.PinholeCamera`."""
        from dslam.geometry import PinholeCamera

        return PinholeCamera(self.fx, self.fy, self.cx, self.cy, self.width, self.height)

    def _payload(self) -> bytes:
        return struct.pack("<ddddHHd", self.fx, self.fy, self.cx, self.cy, self.width, self.height, self.baseline_m)


@dataclass(frozen=True, kw_only=True, eq=False)
class Ack(Message):
    """The server has every data message of ``robot`` with ``seq <= acked_seq`` (0: none yet).

    Payload: ``acked_seq`` (uint32), 4 bytes.
    """

    TYPE = MessageType.ACK

    acked_seq: int

    def __post_init__(self) -> None:
        super().__post_init__()
        _set(self, "acked_seq", _check_uint("Ack.acked_seq", self.acked_seq))

    def _payload(self) -> bytes:
        return struct.pack("<I", self.acked_seq)


@dataclass(frozen=True, kw_only=True, eq=False)
class Heartbeat(Message):
    """An agent is alive: ``frame`` is its latest processed frame, ``last_seq`` the highest
    sequence number it has sent (so the server can spot a gap before the next data arrives),
    ``finished`` that its camera has stopped: ``last_seq`` is final, nothing more will come
    (the agent still answers image requests until the server lets it go).

    Payload: ``last_seq`` (uint32), ``flags`` (uint8, bit 0 = finished; other bits must be 0):
    5 bytes.
    """

    TYPE = MessageType.HEARTBEAT
    HAS_FRAME = True

    frame: int
    last_seq: int
    finished: bool = False

    def __post_init__(self) -> None:
        super().__post_init__()
        _set(self, "last_seq", _check_uint("Heartbeat.last_seq", self.last_seq))
        _set(self, "finished", bool(self.finished))

    def _payload(self) -> bytes:
        return struct.pack("<IB", self.last_seq, 1 if self.finished else 0)


def _check_optional_robot(where: str, value: object) -> str | None:
    return None if value is None else validate_robot_id(value, where)


def _pack_robot(robot: str | None) -> bytes:
    data = b"" if robot is None else robot.encode("ascii")
    return struct.pack("<B", len(data)) + data


def _read_robot(r: "_PayloadReader", where: str) -> str | None:
    (length,) = r.unpack("<B", f"{where} length")
    if length == 0:
        return None
    if length > 32:
        raise InvalidField(f"{where}: length {length} outside 0..32")
    raw = r.take(length, where)
    try:
        text = raw.decode("ascii")
    except UnicodeDecodeError:
        raise InvalidField(f"{where}: not ASCII") from None
    return validate_robot_id(text, where)


@dataclass(frozen=True, kw_only=True, eq=False)
class TeamStatus(Message):
    """A team robot's view of its team (wire version 6, :mod:`dslam.team`), put on
    ``dslam/robot/<id>/team`` every few hundred milliseconds and at once when it changes.

    Attributes:
        term: the host term the robot follows (0: no host elected yet); a takeover starts term + 1.
        host: the robot it takes for the map host in that term (None: none known).
        standby: the robot the host streams its store to (as the sender knows it; None: none).
        hosting: the sender runs the map host of ``term`` now.
        replica_stream, replica_index: the replica the sender holds, when it is a standby: the
            host's stream number and the highest batch index applied in order (0 and 0: none).
        replica_complete: that replica holds the whole snapshot the stream started with.

    Payload: ``term``, ``replica_stream``, ``replica_index`` (uint32 each), ``flags`` (uint8: bit 0
    hosting, bit 1 replica complete, other bits 0), ``host`` and ``standby`` (uint8 length, 0 for
    none, then the ASCII id): 15 bytes plus the two ids.
    """

    TYPE = MessageType.TEAM_STATUS

    term: int = 0
    host: str | None = None
    standby: str | None = None
    hosting: bool = False
    replica_stream: int = 0
    replica_index: int = 0
    replica_complete: bool = False

    def __post_init__(self) -> None:
        super().__post_init__()
        for name in ("term", "replica_stream", "replica_index"):
            _set(self, name, _check_uint(f"TeamStatus.{name}", getattr(self, name)))
        _set(self, "host", _check_optional_robot("TeamStatus.host", self.host))
        _set(self, "standby", _check_optional_robot("TeamStatus.standby", self.standby))
        _set(self, "hosting", bool(self.hosting))
        _set(self, "replica_complete", bool(self.replica_complete))
        if self.hosting and self.host != self.robot:
            raise InvalidField(f"TeamStatus: robot {self.robot!r} says it is hosting, but names {self.host!r} as the host")
        if self.hosting and self.term == 0:
            raise InvalidField("TeamStatus: hosting in term 0 (terms of a host start at 1)")

    def _payload(self) -> bytes:
        flags = (1 if self.hosting else 0) | (2 if self.replica_complete else 0)
        return (struct.pack("<IIIB", self.term, self.replica_stream, self.replica_index, flags)
                + _pack_robot(self.host) + _pack_robot(self.standby))


def _op_robot(where: str, value: object) -> str:
    return validate_robot_id(value, where)


def _op_uint(where: str, value: object) -> int:
    return _check_uint(where, value, 2**63 - 1)


def _op_real(where: str, value: object) -> float:
    return _check_real(where, value)


def _op_optional(check: Callable[[str, object], object]) -> Callable[[str, object], object]:
    return lambda where, value: None if value is None else check(where, value)


def _op_text(where: str, value: object) -> str:
    if not isinstance(value, str):
        raise InvalidField(f"{where}: expected a string, got {type(value).__name__}")
    if len(value) > 65536:
        raise InvalidField(f"{where}: {len(value)} characters, more than 65536")
    return value


def _op_reals(length: int | None) -> Callable[[str, object], list[float]]:
    def check(where: str, value: object) -> list[float]:
        if not isinstance(value, list) or (length is not None and len(value) != length) or not value:
            wanted = f"{length} numbers" if length is not None else "a non-empty list of numbers"
            raise InvalidField(f"{where}: expected {wanted}")
        return [_check_real(f"{where}[{i}]", v) for i, v in enumerate(value)]
    return check


def _op_uints(where: str, value: object) -> list[int]:
    if not isinstance(value, list):
        raise InvalidField(f"{where}: expected a list of integers")
    return [_op_uint(f"{where}[{i}]", v) for i, v in enumerate(value)]


def _op_direction(where: str, value: object) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value not in (-1, 0, 1):
        raise InvalidField(f"{where}: expected -1, 0 or 1, got {value!r}")
    return value


def _op_flag(where: str, value: object) -> bool:
    if not isinstance(value, bool):
        raise InvalidField(f"{where}: expected true or false, got {type(value).__name__}")
    return value


#: The operations a :class:`ReplicaBatch` carries, by kind: the names of their fields, in order
#: (each op travels as ``[kind, field, ...]``). They are the writes of the map server's store
#: (:mod:`dslam.server.store`), replayed in the same order on the standby's copy.
REPLICA_OP_FIELDS: dict[str, tuple[str, ...]] = {
    "odometry": ("robot", "frame", "seq", "time_s", "cam_prev_from_cam", "keyframe"),
    "code": ("robot", "frame", "seq", "code"),
    "loop": ("number", "robot_a", "frame_a", "robot_b", "frame_b", "distance", "support", "direction", "status",
             "reason", "weight", "verification"),
    "progress": ("robot", "contiguous_seq", "processed", "finished_seq", "duplicates"),
    "camera": ("robot", "fx", "fy", "cx", "cy", "width", "height", "baseline_m"),
    "map": ("anchor", "version"),
}

_REPLICA_OP_CHECKS: dict[str, tuple[Callable[[str, object], object], ...]] = {
    "odometry": (_op_robot, _op_uint, _op_uint, _op_real, _op_reals(16), _op_flag),
    "code": (_op_robot, _op_uint, _op_uint, _op_reals(None)),
    "loop": (_op_uint, _op_robot, _op_uint, _op_robot, _op_uint, _op_real, _op_uint,
             _op_direction,
             _op_text, _op_text, _op_optional(_op_real), _op_optional(_op_text)),
    "progress": (_op_robot, _op_uint, _op_uints, _op_optional(_op_uint), _op_uint),
    "camera": (_op_robot, _op_real, _op_real, _op_real, _op_real, _op_uint, _op_uint, _op_real),
    "map": (_op_optional(_op_robot), _op_uint),
}


def _check_replica_ops(ops: object) -> tuple[tuple, ...]:
    """``ops`` as a tuple of ``(kind, field, ...)`` tuples, each field checked (:data:`REPLICA_OP_FIELDS`)."""
    if not isinstance(ops, (list, tuple)):
        raise InvalidField(f"ReplicaBatch.ops: expected a list of operations, got {type(ops).__name__}")
    out = []
    for i, op in enumerate(ops):
        where = f"ReplicaBatch.ops[{i}]"
        if not isinstance(op, (list, tuple)) or not op or not isinstance(op[0], str):
            raise InvalidField(f"{where}: expected [kind, field, ...] with a kind string")
        kind = op[0]
        checks = _REPLICA_OP_CHECKS.get(kind)
        if checks is None:
            raise InvalidField(f"{where}: unknown kind {kind!r} (known: {sorted(REPLICA_OP_FIELDS)})")
        names = REPLICA_OP_FIELDS[kind]
        if len(op) != len(names) + 1:
            raise InvalidField(f"{where}: a {kind} op has {len(names)} fields ({', '.join(names)}), got {len(op) - 1}")
        out.append((kind, *(check(f"{where}.{name}", value) for check, name, value in zip(checks, names, op[1:]))))
    return tuple(out)


@dataclass(frozen=True, kw_only=True, eq=False)
class ReplicaBatch(Message):
    """What the map host committed to its store, streamed to its standby (wire version 6,
    :mod:`dslam.team`), put on ``dslam/robot/<host>/replica``; ``robot`` is the host.

    ``seq`` is the batch's index in its stream: the standby applies batches in order, index after
    index, and confirms the last one applied in its :class:`TeamStatus`; the host sends again what
    is not confirmed. A stream starts with ``reset`` (the standby drops the copy it had) and a
    snapshot of the whole store, whose last batch has ``snapshot_end``; after it each batch is
    one commit's writes.

    Attributes:
        term: the host's term. stream: the stream's number (a new one for each standby, increasing).
        reset: the first batch of a stream. snapshot_end: the last batch of the starting snapshot.
        ops: the store writes, ``(kind, field, ...)`` tuples (:data:`REPLICA_OP_FIELDS`), checked.

    Payload: ``term``, ``stream`` (uint32), ``flags`` (uint8: bit 0 reset, bit 1 snapshot end),
    ``length`` (uint32), then ``length`` bytes of UTF-8 JSON: the list of ops (numbers as JSON
    numbers: float64 values survive exactly; no NaN or infinity).
    """

    TYPE = MessageType.REPLICA_BATCH

    term: int
    stream: int
    reset: bool = False
    snapshot_end: bool = False
    ops: tuple = ()

    def __post_init__(self) -> None:
        super().__post_init__()
        _set(self, "term", _check_uint("ReplicaBatch.term", self.term, minimum=1))
        _set(self, "stream", _check_uint("ReplicaBatch.stream", self.stream, minimum=1))
        _set(self, "reset", bool(self.reset))
        _set(self, "snapshot_end", bool(self.snapshot_end))
        _set(self, "ops", _check_replica_ops(self.ops))
        if self.seq == 0:
            raise InvalidField("ReplicaBatch.seq: batch indices start at 1")

    def body(self) -> bytes:
        """The JSON of the ops (what the payload carries after its fixed fields)."""
        return json.dumps([list(op) for op in self.ops], allow_nan=False, separators=(",", ":")).encode("utf-8")

    def _payload(self) -> bytes:
        body = self.body()
        flags = (1 if self.reset else 0) | (2 if self.snapshot_end else 0)
        return struct.pack("<IIBI", self.term, self.stream, flags, len(body)) + body


MESSAGE_CLASSES: dict[MessageType, type[Message]] = {
    cls.TYPE: cls for cls in (Odometry, PlaceCode, ImageRequest, ImageReply, MapUpdate, Ack, Heartbeat, OdometryBatch,
                              MapDelta, MapRequest, Join, CompactOdometryBatch, TeamStatus, ReplicaBatch)
}

#: The wire version each type travels under: the version that introduced it (module docstring).
TYPE_VERSIONS: dict[MessageType, int] = {
    **{kind: 1 for kind in MessageType},
    MessageType.ODOMETRY_BATCH: 2,
    MessageType.MAP_DELTA: 3,
    MessageType.MAP_REQUEST: 3,
    MessageType.JOIN: 4,
    MessageType.COMPACT_ODOMETRY_BATCH: 5,
    MessageType.TEAM_STATUS: 6,
    MessageType.REPLICA_BATCH: 6,
}


# --------------------------------------------------------------------------------------------
# encoding


def encode(message: Message) -> bytes:
    """The wire bytes of ``message`` (header, robot id, payload; see the module docstring)."""
    if not isinstance(message, Message) or type(message) not in MESSAGE_CLASSES.values():
        raise TypeError(f"encode: expected a dslam message, got {type(message).__name__}")
    robot = message.robot.encode("ascii")
    payload = message._payload()
    head = _HEADER.pack(
        MAGIC, TYPE_VERSIONS[message.TYPE], int(message.TYPE), len(robot), message.seq, message.header_frame,
        message.time_s, len(payload), 0,
    )
    crc = zlib.crc32(payload, zlib.crc32(robot, zlib.crc32(head[:_CRC_OFFSET])))
    return head[:_CRC_OFFSET] + struct.pack("<I", crc) + robot + payload


# --------------------------------------------------------------------------------------------
# decoding


@dataclass(frozen=True)
class Header:
    """The checked header of a message (:func:`decode_header`); ``payload_offset`` is where
    the payload starts in the bytes."""

    version: int
    message_type: MessageType
    robot: str
    seq: int
    frame: int
    time_s: float
    payload_bytes: int
    payload_offset: int


def decode_header(data: bytes | bytearray | memoryview, limits: DecodeLimits = DEFAULT_LIMITS) -> Header:
    """Check the framing of ``data`` (everything up to and including the checksum and robot id).

    Raises a :class:`MessageError` subclass for anything wrong; see the module docstring.
    """
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise InvalidField(f"message: expected bytes, got {type(data).__name__}")
    data = bytes(data)
    if len(data) > limits.max_message_bytes:
        raise OversizedMessage(f"message: {len(data)} bytes exceed the limit of {limits.max_message_bytes}")
    if len(data) < HEADER_BYTES:
        raise TruncatedMessage(f"message: {len(data)} bytes, shorter than the {HEADER_BYTES}-byte header")
    magic, version, type_byte, robot_len, seq, frame, time_s, payload_len, crc = _HEADER.unpack_from(data)
    if magic != MAGIC:
        raise BadMagic(f"message: magic {magic!r} is not {MAGIC!r} (not a dslam message)")
    if version not in SUPPORTED_VERSIONS:
        raise UnsupportedVersion(f"message: wire version {version} (this decoder reads {sorted(SUPPORTED_VERSIONS)})")
    try:
        kind = MessageType(type_byte)
    except ValueError:
        raise UnknownMessageType(f"message: unknown type {type_byte}") from None
    name = MESSAGE_CLASSES[kind].__name__
    if version != TYPE_VERSIONS[kind]:
        raise UnsupportedVersion(f"{name}: travels as wire version {TYPE_VERSIONS[kind]}, got version {version}")
    if not 1 <= robot_len <= 32:
        raise InvalidField(f"{name}: robot id length {robot_len} outside 1..32")
    expected = HEADER_BYTES + robot_len + payload_len
    if expected > limits.max_message_bytes:
        raise OversizedMessage(f"{name}: declares {expected} bytes, beyond the limit of {limits.max_message_bytes}")
    if len(data) < expected:
        raise TruncatedMessage(f"{name}: {len(data)} bytes, but the header declares {expected}")
    if len(data) > expected:
        raise LengthMismatch(f"{name}: {len(data) - expected} bytes after the declared end ({expected} bytes)")
    actual = zlib.crc32(data[HEADER_BYTES:], zlib.crc32(data[:_CRC_OFFSET]))
    if actual != crc:
        raise ChecksumMismatch(f"{name}: CRC-32 {actual:08x} of the bytes does not match the header's {crc:08x}")
    try:
        robot = data[HEADER_BYTES : HEADER_BYTES + robot_len].decode("ascii")
    except UnicodeDecodeError:
        raise InvalidField(f"{name}.robot: not ASCII") from None
    validate_robot_id(robot, f"{name}.robot")
    _check_time(f"{name}.time_s", time_s)
    if not (MESSAGE_CLASSES[kind].HAS_FRAME or MESSAGE_CLASSES[kind].FIRST_FRAME_IN_HEADER) and frame != 0:
        raise InvalidField(f"{name}: header frame {frame} must be 0 for a message without a frame")
    return Header(version, kind, robot, seq, frame, time_s, payload_len, HEADER_BYTES + robot_len)


def decode(data: bytes | bytearray | memoryview, limits: DecodeLimits = DEFAULT_LIMITS) -> Message:
    """The message in ``data``; raises a :class:`MessageError` subclass (and nothing else) when
    ``data`` is not a valid message under ``limits``."""
    header = decode_header(data, limits)
    payload = bytes(data)[header.payload_offset :]
    common = {"robot": header.robot, "seq": header.seq, "time_s": header.time_s}
    reader = _PayloadReader(payload, MESSAGE_CLASSES[header.message_type].__name__)
    message = _DECODERS[header.message_type](reader, header, common, limits)
    reader.finish()
    return message


class _PayloadReader:
    """Reads fixed-size fields off a payload, raising :class:`TruncatedMessage` when short."""

    def __init__(self, payload: bytes, name: str):
        self.payload = payload
        self.name = name
        self.offset = 0

    def take(self, size: int, what: str) -> bytes:
        if self.offset + size > len(self.payload):
            raise TruncatedMessage(
                f"{self.name}: payload ends at {len(self.payload)} bytes, {what} needs {self.offset + size}"
            )
        chunk = self.payload[self.offset : self.offset + size]
        self.offset += size
        return chunk

    def unpack(self, fmt: str, what: str) -> tuple:
        return struct.unpack(fmt, self.take(struct.calcsize(fmt), what))

    def array(self, dtype: str | np.dtype, count: int, what: str) -> np.ndarray:
        dt = np.dtype(dtype)
        return np.frombuffer(self.take(dt.itemsize * count, what), dtype=dt, count=count)

    def rest(self) -> bytes:
        chunk = self.payload[self.offset :]
        self.offset = len(self.payload)
        return chunk

    def finish(self) -> None:
        if self.offset != len(self.payload):
            raise LengthMismatch(
                f"{self.name}: payload is {len(self.payload)} bytes, its fields take {self.offset}"
            )


def _pose_from_wire(where: str, vec6: np.ndarray) -> np.ndarray:
    _check_vec6s(where, vec6.reshape(1, 6))
    return _poses_from_vec6s(vec6)[0]


def _decode_odometry(r: _PayloadReader, h: Header, common: dict, limits: DecodeLimits) -> Odometry:
    (flags,) = r.unpack("<B", "flags")
    if flags & ~1:
        raise InvalidField(f"Odometry: unknown flag bits {flags:#04x}")
    relative = _pose_from_wire("Odometry.cam_prev_from_cam", r.array("<f4", 6, "cam_prev_from_cam"))
    absolute = None
    if flags & 1:
        absolute = _pose_from_wire("Odometry.world_from_cam", r.array("<f8", 6, "world_from_cam"))
    return Odometry(**common, frame=h.frame, cam_prev_from_cam=relative, world_from_cam=absolute)


def _decode_place_code(r: _PayloadReader, h: Header, common: dict, limits: DecodeLimits) -> PlaceCode:
    encoding_byte, dim = r.unpack("<BH", "encoding and dimension")
    try:
        encoding = CodeEncoding(encoding_byte)
    except ValueError:
        raise InvalidField(f"PlaceCode.encoding: unknown code encoding {encoding_byte}") from None
    if not 1 <= dim <= limits.max_code_dim:
        kind = OversizedMessage if dim > limits.max_code_dim else InvalidField
        raise kind(f"PlaceCode: dimension {dim} outside 1..{limits.max_code_dim}")
    if encoding is CodeEncoding.FLOAT16:
        half = r.array("<f2", dim, "the float16 code")
        _check_finite("PlaceCode.code", half)  # before the cast (signalling NaNs)
        code = half.astype(np.float32)
    else:
        (scale,) = r.unpack("<f", "scale")
        if not math.isfinite(scale):
            raise NonFiniteValue(f"PlaceCode.scale: {scale} is not finite")
        if scale <= 0.0:
            raise InvalidField(f"PlaceCode.scale: {scale} must be positive")
        with np.errstate(over="ignore"):  # int8 * a huge scale overflows to inf, caught below
            code = r.array("<i1", dim, "the int8 code").astype(np.float32) * np.float32(scale)
    _check_finite("PlaceCode.code", code)  # float16 inf/NaN, or int8 * a huge scale
    return PlaceCode(**common, frame=h.frame, code=code, encoding=encoding)


def _decode_image_request(r: _PayloadReader, h: Header, common: dict, limits: DecodeLimits) -> ImageRequest:
    fmt, quality = r.unpack("<BB", "image format and quality")
    return ImageRequest(**common, frame=h.frame, image_format=_check_format("ImageRequest.image_format", fmt),
                        quality=quality)


def _decode_image_reply(r: _PayloadReader, h: Header, common: dict, limits: DecodeLimits) -> ImageReply:
    import cv2

    fmt_byte, quality, width, height, channels = r.unpack("<BBHHB", "image description")
    fmt = _check_format("ImageReply.image_format", fmt_byte)
    if channels not in (1, 3):
        raise InvalidField(f"ImageReply: {channels} channels (1 or 3)")
    if width == 0 or height == 0:
        raise InvalidField(f"ImageReply: empty image size {width}x{height}")
    if width > limits.max_image_width or height > limits.max_image_height or width * height > limits.max_image_pixels:
        raise OversizedMessage(
            f"ImageReply: {width}x{height} beyond the limits ({limits.max_image_width}x{limits.max_image_height}, "
            f"{limits.max_image_pixels} pixels)"
        )
    stream = r.rest()
    if not stream:
        raise TruncatedMessage("ImageReply: no compressed image after the description")
    _check_stream_size(stream, fmt, width, height)
    flags = cv2.IMREAD_GRAYSCALE if channels == 1 else cv2.IMREAD_COLOR
    image = cv2.imdecode(np.frombuffer(stream, dtype=np.uint8), flags)
    expected_shape = (height, width) if channels == 1 else (height, width, 3)
    if image is None or image.shape != expected_shape or image.dtype != np.uint8:
        got = "nothing" if image is None else f"{image.shape} {image.dtype}"
        raise ImageDecodeError(f"ImageReply: the {fmt.name} stream decodes to {got}, declared {expected_shape} uint8")
    if channels == 3:
        image = cv2.cvtColor(image, cv2.COLOR_BGR2RGB)
    return ImageReply(**common, frame=h.frame, image=image, image_format=fmt, quality=quality, compressed=stream)


def _check_stream_size(stream: bytes, fmt: ImageFormat, width: int, height: int) -> None:
    """Read the stream's own header (Pillow, no pixel decoding) and check it says ``fmt`` at
    ``width`` x ``height``, so that a stream claiming a huge size is never decompressed."""
    from PIL import Image

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            with Image.open(io.BytesIO(stream), formats=[fmt.pil_format]) as img:
                size = img.size
    except Exception as err:  # noqa: BLE001 - Pillow raises many types for corrupt headers
        raise ImageDecodeError(f"ImageReply: not a readable {fmt.name} stream ({type(err).__name__})") from None
    if size != (width, height):
        raise ImageDecodeError(f"ImageReply: the {fmt.name} stream is {size[0]}x{size[1]}, declared {width}x{height}")


def _decode_map_update(r: _PayloadReader, h: Header, common: dict, limits: DecodeLimits) -> MapUpdate:
    version, flags = r.unpack("<IB", "version and flags")
    if flags & ~1:
        raise InvalidField(f"MapUpdate: unknown flag bits {flags:#04x}")
    world_from_origin = _pose_from_wire("MapUpdate.world_from_origin", r.array("<f8", 6, "world_from_origin"))
    (count,) = r.unpack("<I", "pose count")
    if count > limits.max_map_poses:
        raise OversizedMessage(f"MapUpdate: {count} poses beyond the limit of {limits.max_map_poses}")
    rows = r.array(_MAP_POSE_DTYPE, count, f"{count} poses")
    frames = rows["frame"].astype(np.int64)
    if np.any(np.diff(frames) <= 0):
        raise InvalidField("MapUpdate.frames: frame indices are not strictly increasing")
    _check_vec6s("MapUpdate.world_from_cam", rows["vec6"].reshape(-1, 6),
                 lambda i: f"MapUpdate.world_from_cam[{i}] (frame {frames[i]})")
    poses = _poses_from_vec6s(rows["vec6"])
    return MapUpdate(**common, version=version, anchored=bool(flags & 1), world_from_origin=world_from_origin,
                     frames=frames, world_from_cam=poses)


def _decode_ack(r: _PayloadReader, h: Header, common: dict, limits: DecodeLimits) -> Ack:
    (acked,) = r.unpack("<I", "acked_seq")
    return Ack(**common, acked_seq=acked)


def _decode_heartbeat(r: _PayloadReader, h: Header, common: dict, limits: DecodeLimits) -> Heartbeat:
    last_seq, flags = r.unpack("<IB", "last_seq and flags")
    if flags & ~1:
        raise InvalidField(f"Heartbeat.flags: unknown bits set in {flags:#04x} (only bit 0, finished, is defined)")
    return Heartbeat(**common, frame=h.frame, last_seq=last_seq, finished=bool(flags & 1))


def _decode_odometry_batch(r: _PayloadReader, h: Header, common: dict, limits: DecodeLimits) -> OdometryBatch:
    (count,) = r.unpack("<H", "frame count")
    if count == 0:
        raise InvalidField("OdometryBatch: frame count 0 (at least one frame)")
    if count > limits.max_batch_frames:
        raise OversizedMessage(f"OdometryBatch: {count} frames beyond the limit of {limits.max_batch_frames}")
    bits = r.array("<u1", (count + 7) // 8, "keyframe bits")
    keyframes = np.unpackbits(bits, bitorder="little")
    if keyframes[count:].any():
        raise InvalidField(f"OdometryBatch.keyframes: bits set after the last of {count} frames")
    keyframes = keyframes[:count].astype(bool)
    vec6s = r.array("<f4", 6 * count, f"{count} motions").reshape(count, 6)
    deltas = r.array("<u2", count - 1, f"{count - 1} frame deltas").astype(np.int64)
    offsets = r.array("<f4", count - 1, f"{count - 1} time offsets")
    if np.any(deltas == 0):
        raise InvalidField("OdometryBatch.frames: frame delta 0 (frames must be strictly increasing)")
    frames = h.frame + np.concatenate([[0], np.cumsum(deltas)])
    if frames[-1] > _UINT32_MAX:
        raise InvalidField(f"OdometryBatch.frames: last frame {int(frames[-1])} beyond {_UINT32_MAX}")
    _check_finite("OdometryBatch.time_offsets_s", offsets)  # before any cast (signalling NaNs)
    offsets = np.concatenate([[0.0], offsets.astype(np.float64)])
    _check_offsets("OdometryBatch.time_offsets_s", offsets)
    _check_vec6s("OdometryBatch.cam_prev_from_cam", vec6s, lambda i: f"OdometryBatch.cam_prev_from_cam[{i}] "
                 f"(frame {int(frames[i])})")
    return OdometryBatch(**common, frames=frames, time_offsets_s=offsets, cam_prev_from_cam=_poses_from_vec6s(vec6s),
                         keyframes=keyframes)


def _decode_compact_odometry_batch(r: _PayloadReader, h: Header, common: dict, limits: DecodeLimits
                                   ) -> CompactOdometryBatch:
    where = "CompactOdometryBatch"
    count, flags = r.unpack("<HB", "frame count and flags")
    if count == 0:
        raise InvalidField(f"{where}: frame count 0 (at least one frame)")
    if count > limits.max_batch_frames:
        raise OversizedMessage(f"{where}: {count} frames beyond the limit of {limits.max_batch_frames}")
    if flags & ~0x07:
        raise InvalidField(f"{where}.flags: unknown flag bits {flags:#04x}")

    def bits(what: str) -> np.ndarray:
        unpacked = np.unpackbits(r.array("<u1", (count + 7) // 8, f"{what} bits"), bitorder="little")
        if unpacked[count:].any():
            raise InvalidField(f"{where}.{what}: bits set after the last of {count} frames")
        return unpacked[:count].astype(bool)

    keyframes = bits("keyframes")
    exact = bits("exact") if flags & 4 else np.zeros(count, bool)
    if flags & 4 and not exact.any():
        raise InvalidField(f"{where}.exact: flag bit 2 set but no frame is exact")
    n_exact = int(exact.sum())
    rows = r.array("<i2", 6 * (count - n_exact), f"{count - n_exact} quantized motions").reshape(-1, 6)
    exact_vec6s = r.array("<f4", 6 * n_exact, f"{n_exact} exact motions").reshape(-1, 6)
    if flags & 1:
        deltas = np.ones(count - 1, dtype=np.int64)
    else:
        deltas = r.array("<u2", count - 1, f"{count - 1} frame deltas").astype(np.int64)
        if np.any(deltas == 0):
            raise InvalidField(f"{where}.frames: frame delta 0 (frames must be strictly increasing)")
    frames = h.frame + np.concatenate([[0], np.cumsum(deltas)])
    if frames[-1] > _UINT32_MAX:
        raise InvalidField(f"{where}.frames: last frame {int(frames[-1])} beyond {_UINT32_MAX}")
    if flags & 2:
        (period,) = r.unpack("<H", "period")
        time_ms = None
    else:
        period = None
        time_ms = np.concatenate([[0], r.array("<u2", count - 1, f"{count - 1} time offsets").astype(np.int64)])
    quantized = np.zeros((count, 6), dtype=np.int16)
    quantized[~exact] = rows
    codes = _check_compact_codes(CompactOdometryCodes(quantized, exact, exact_vec6s.astype(np.float32), time_ms, period),
                                 frames)
    return CompactOdometryBatch(**common, frames=frames, cam_prev_from_cam=_compact_motions(codes),
                                time_offsets_s=_compact_offsets(codes, frames), keyframes=keyframes, codes=codes)


def _decode_map_delta(r: _PayloadReader, h: Header, common: dict, limits: DecodeLimits) -> MapDelta:
    version, base_version, flags, translation_step, rotation_step = r.unpack("<IIBff", "versions, flags and steps")
    if flags & ~0x0F:
        raise InvalidField(f"MapDelta: unknown flag bits {flags:#04x}")
    origin = None
    if flags & 4:
        origin = _pose_from_wire("MapDelta.world_from_origin", r.array("<f8", 6, "world_from_origin"))
    (count,) = r.unpack("<I", "entry count")
    if count > limits.max_map_poses:
        raise OversizedMessage(f"MapDelta: {count} entries beyond the limit of {limits.max_map_poses}")
    frames = np.zeros(0, dtype=np.int64)
    wide = np.zeros(0, dtype=bool)
    quantized = np.zeros((0, 6), dtype=np.int16)
    absolute = np.zeros((0, 4, 4))
    if count:
        (first,) = r.unpack("<I", "first frame")
        deltas = r.array("<u4" if flags & 8 else "<u2", count - 1, f"{count - 1} frame deltas").astype(np.int64)
        if np.any(deltas == 0):
            raise InvalidField("MapDelta.frames: frame delta 0 (frames must be strictly increasing)")
        frames = first + np.concatenate([[0], np.cumsum(deltas)])
        if frames[-1] > _UINT32_MAX:
            raise InvalidField(f"MapDelta.frames: last frame {int(frames[-1])} beyond {_UINT32_MAX}")
        bits = np.unpackbits(r.array("<u1", (count + 7) // 8, "wide bits"), bitorder="little")
        if bits[count:].any():
            raise InvalidField(f"MapDelta.wide: bits set after the last of {count} entries")
        wide = bits[:count].astype(bool)
        n_wide = int(wide.sum())
        rows = r.array("<i2", 6 * (count - n_wide), f"{count - n_wide} quantized entries").reshape(-1, 6)
        vec6s = r.array("<f8", 6 * n_wide, f"{n_wide} wide entries").reshape(-1, 6)
        wide_frames = frames[wide]
        _check_vec6s("MapDelta.wide_world_from_cam", vec6s,
                     lambda i: f"MapDelta.wide_world_from_cam[{i}] (frame {int(wide_frames[i])})")
        absolute = _poses_from_vec6s(vec6s)
        quantized = np.zeros((count, 6), dtype=np.int16)
        quantized[~wide] = rows
    return MapDelta(**common, version=version, base_version=base_version, full=bool(flags & 2),
                    anchored=bool(flags & 1), world_from_origin=origin, frames=frames,
                    translation_step_m=translation_step, rotation_step_rad=rotation_step, quantized=quantized,
                    wide=wide, wide_world_from_cam=absolute)


def _decode_map_request(r: _PayloadReader, h: Header, common: dict, limits: DecodeLimits) -> MapRequest:
    (held,) = r.unpack("<I", "held_version")
    return MapRequest(**common, held_version=held)


def _decode_join(r: _PayloadReader, h: Header, common: dict, limits: DecodeLimits) -> Join:
    fx, fy, cx, cy, width, height, baseline = r.unpack("<ddddHHd", "camera")
    return Join(**common, fx=fx, fy=fy, cx=cx, cy=cy, width=width, height=height, baseline_m=baseline)


def _decode_team_status(r: _PayloadReader, h: Header, common: dict, limits: DecodeLimits) -> TeamStatus:
    term, stream, index, flags = r.unpack("<IIIB", "term, replica and flags")
    if flags & ~3:
        raise InvalidField(f"TeamStatus.flags: unknown bits set in {flags:#04x} (bit 0 hosting, bit 1 replica complete)")
    host = _read_robot(r, "TeamStatus.host")
    standby = _read_robot(r, "TeamStatus.standby")
    return TeamStatus(**common, term=term, host=host, standby=standby, hosting=bool(flags & 1), replica_stream=stream,
                      replica_index=index, replica_complete=bool(flags & 2))


def _decode_replica_batch(r: _PayloadReader, h: Header, common: dict, limits: DecodeLimits) -> ReplicaBatch:
    term, stream, flags, length = r.unpack("<IIBI", "term, stream, flags and length")
    if flags & ~3:
        raise InvalidField(f"ReplicaBatch.flags: unknown bits set in {flags:#04x} (bit 0 reset, bit 1 snapshot end)")
    body = r.take(length, "the ops")
    try:
        ops = json.loads(body.decode("utf-8"), parse_constant=_refuse_constant)
    except UnicodeDecodeError:
        raise InvalidField("ReplicaBatch.ops: not UTF-8") from None
    except RecursionError:
        raise InvalidField("ReplicaBatch.ops: nested too deeply") from None
    except ValueError as err:
        if isinstance(err, MessageError):
            raise
        raise InvalidField(f"ReplicaBatch.ops: not JSON ({err})") from None
    return ReplicaBatch(**common, term=term, stream=stream, reset=bool(flags & 1), snapshot_end=bool(flags & 2), ops=ops)


def _refuse_constant(name: str) -> None:
    raise NonFiniteValue(f"ReplicaBatch.ops: {name} is not a finite number")


_DECODERS = {
    MessageType.ODOMETRY: _decode_odometry,
    MessageType.PLACE_CODE: _decode_place_code,
    MessageType.IMAGE_REQUEST: _decode_image_request,
    MessageType.IMAGE_REPLY: _decode_image_reply,
    MessageType.MAP_UPDATE: _decode_map_update,
    MessageType.ACK: _decode_ack,
    MessageType.HEARTBEAT: _decode_heartbeat,
    MessageType.ODOMETRY_BATCH: _decode_odometry_batch,
    MessageType.COMPACT_ODOMETRY_BATCH: _decode_compact_odometry_batch,
    MessageType.MAP_DELTA: _decode_map_delta,
    MessageType.MAP_REQUEST: _decode_map_request,
    MessageType.JOIN: _decode_join,
    MessageType.TEAM_STATUS: _decode_team_status,
    MessageType.REPLICA_BATCH: _decode_replica_batch,
}
