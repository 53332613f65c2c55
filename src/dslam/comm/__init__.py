"""Communication between robots and the server: messages, key expressions, Zenoh, byte accounting.

* :mod:`dslam.comm.messages`: the message dataclasses and their versioned, checksummed,
  strictly validated binary codec (:func:`encode`, :func:`decode`, :class:`MessageError`).
* :mod:`dslam.comm.keys`: the key-expression scheme (``dslam/robot/<id>/odom``, ...).
* :mod:`dslam.comm.transport`: :class:`Transport`, a thin adapter over a Zenoh session with
  explicit endpoints and scouting off (imports ``zenoh``; the other modules do not).
* :mod:`dslam.comm.traffic`: :class:`TrafficLog`, bytes per type and robot over time.

See ``docs/comm.md`` for the wire format, the keys and measured sizes and latencies.
"""
from dslam.comm.keys import KEYS, Channel, KeyMismatch, KeyScheme
from dslam.comm.messages import (
    Ack,
    CodeEncoding,
    CompactOdometryBatch,
    DecodeLimits,
    Heartbeat,
    ImageFormat,
    ImageReply,
    ImageRequest,
    MapDelta,
    Join,
    MapRequest,
    MapUpdate,
    Message,
    MessageError,
    MessageType,
    Odometry,
    OdometryBatch,
    PlaceCode,
    ReplicaBatch,
    TeamStatus,
    decode,
    encode,
)
from dslam.comm.traffic import TrafficLog

__all__ = [
    "KEYS",
    "Ack",
    "Channel",
    "CodeEncoding",
    "CompactOdometryBatch",
    "DecodeLimits",
    "Heartbeat",
    "ImageFormat",
    "ImageReply",
    "ImageRequest",
    "KeyMismatch",
    "KeyScheme",
    "MapDelta",
    "Join",
    "MapRequest",
    "MapUpdate",
    "Message",
    "MessageError",
    "MessageType",
    "Odometry",
    "OdometryBatch",
    "PlaceCode",
    "ReplicaBatch",
    "TeamStatus",
    "TrafficLog",
    "decode",
    "encode",
]
