"""The Zenoh key-expression scheme of dslam: where each message is published, served or asked.

Scheme (``<root>`` is ``dslam`` unless configured; ``<id>`` is a robot id, ``[a-z0-9_-]{1,32}``)::

    key                               message        direction           how
    <root>/robot/<id>/odom            CompactOdometryBatch  a -> server  put, every few frames (or the float32
                                                                         OdometryBatch, or Odometry, one frame each)
    <root>/robot/<id>/code            PlaceCode      agent -> server     put, when the robot has moved on
    <root>/robot/<id>/heartbeat       Heartbeat      agent -> server     put, periodic
                                      MapRequest     agent -> server     put, when its map view needs a full update
                                      Join           agent -> server     get (query payload): its camera, at each
                                                                         start; the server replies with the Join
                                                                         it stored
    <root>/robot/<id>/image           ImageRequest   server -> agent     get (query payload)
                                      ImageReply     agent -> server     reply of the agent's queryable
    <root>/robot/<id>/ack             Ack            server -> agent     put, after storing
    <root>/map/<id>                   MapDelta       server -> agents    put, when the map changes (at most every
                                                                         few seconds; or MapUpdate, the full
                                                                         version-1 update)
    <root>/robot/<id>/team            TeamStatus     robot -> team       put, periodic and on change (a team
                                                                         without a server, dslam.team)
    <root>/robot/<id>/replica         ReplicaBatch   host -> standby     put, after each commit of the map
                                                                         host <id> (dslam.team)

Every payload is one message of :mod:`dslam.comm.messages`, whose ``robot`` must equal the
``<id>`` of its key (:func:`KeyScheme.check`): a receiver rejects a message published under
another robot's key. Other tools subscribe with wildcards: ``dslam/robot/*/odom`` (all
odometry), ``dslam/robot/r0/**`` (everything about ``r0``), ``dslam/map/*`` (all map
updates), ``dslam/**`` (a logger).
"""
from __future__ import annotations

import enum
import re
from dataclasses import dataclass

from dslam.comm.messages import (
    ROBOT_ID_PATTERN,
    InvalidField,
    Message,
    MessageError,
    MessageType,
    validate_robot_id,
)

__all__ = ["KEYS", "Channel", "KeyMismatch", "KeyScheme", "ParsedKey", "ROBOT_ID_PATTERN", "validate_robot_id"]


class KeyMismatch(MessageError):
    """A valid message under the wrong key: another robot's id, or a type the key does not carry."""

    reason = "key_mismatch"


class Channel(enum.Enum):
    """What a key carries; the value is the key's last element (``map`` has its own branch)."""

    ODOM = "odom"
    CODE = "code"
    HEARTBEAT = "heartbeat"
    IMAGE = "image"
    ACK = "ack"
    MAP = "map"
    TEAM = "team"
    REPLICA = "replica"

    @property
    def message_types(self) -> frozenset[MessageType]:
        """The message types that may travel on this channel."""
        return _CHANNEL_TYPES[self]


_CHANNEL_TYPES = {
    Channel.ODOM: frozenset({MessageType.ODOMETRY, MessageType.ODOMETRY_BATCH, MessageType.COMPACT_ODOMETRY_BATCH}),
    Channel.CODE: frozenset({MessageType.PLACE_CODE}),
    Channel.HEARTBEAT: frozenset({MessageType.HEARTBEAT, MessageType.MAP_REQUEST, MessageType.JOIN}),
    Channel.IMAGE: frozenset({MessageType.IMAGE_REQUEST, MessageType.IMAGE_REPLY}),
    Channel.ACK: frozenset({MessageType.ACK}),
    Channel.MAP: frozenset({MessageType.MAP_UPDATE, MessageType.MAP_DELTA}),
    Channel.TEAM: frozenset({MessageType.TEAM_STATUS}),
    Channel.REPLICA: frozenset({MessageType.REPLICA_BATCH}),
}

#: The channel each message type is published on.
CHANNEL_OF_TYPE: dict[MessageType, Channel] = {
    message_type: channel for channel, types in _CHANNEL_TYPES.items() for message_type in types
}

_ROOT_PATTERN = re.compile(r"[A-Za-z0-9_-]+(/[A-Za-z0-9_-]+)*")


@dataclass(frozen=True)
class ParsedKey:
    """A concrete key split into its robot id and channel."""

    robot: str
    channel: Channel


@dataclass(frozen=True)
class KeyScheme:
    """Keys under one root (``dslam`` by default; another root separates deployments that
    share a Zenoh network, e.g. ``lab/dslam``)."""

    root: str = "dslam"

    def __post_init__(self) -> None:
        if _ROOT_PATTERN.fullmatch(self.root) is None:
            raise ValueError(f"key root {self.root!r}: expected chunks of [A-Za-z0-9_-] separated by '/'")

    # concrete keys -------------------------------------------------------------------------
    def robot(self, robot: str, channel: Channel) -> str:
        """The key of ``channel`` for ``robot`` (``dslam/robot/<id>/<channel>``, ``dslam/map/<id>``)."""
        validate_robot_id(robot, "key robot id")
        if channel is Channel.MAP:
            return f"{self.root}/map/{robot}"
        return f"{self.root}/robot/{robot}/{channel.value}"

    def odom(self, robot: str) -> str:
        return self.robot(robot, Channel.ODOM)

    def code(self, robot: str) -> str:
        return self.robot(robot, Channel.CODE)

    def heartbeat(self, robot: str) -> str:
        return self.robot(robot, Channel.HEARTBEAT)

    def image(self, robot: str) -> str:
        """The key of ``robot``'s image queryable (ask it with an :class:`ImageRequest`)."""
        return self.robot(robot, Channel.IMAGE)

    def ack(self, robot: str) -> str:
        return self.robot(robot, Channel.ACK)

    def map(self, robot: str) -> str:
        return self.robot(robot, Channel.MAP)

    def team(self, robot: str) -> str:
        """The key of ``robot``'s :class:`~dslam.comm.TeamStatus` (``dslam/robot/<id>/team``)."""
        return self.robot(robot, Channel.TEAM)

    def replica(self, host: str) -> str:
        """The key of map host ``host``'s replica stream (``dslam/robot/<host>/replica``)."""
        return self.robot(host, Channel.REPLICA)

    def for_message(self, message: Message) -> str:
        """The key ``message`` travels on (by its type and ``robot``)."""
        return self.robot(message.robot, CHANNEL_OF_TYPE[message.TYPE])

    # wildcards ----------------------------------------------------------------------------
    def all_robots(self, channel: Channel) -> str:
        """Wildcard over every robot's ``channel`` (``dslam/robot/*/odom``, ``dslam/map/*``)."""
        if channel is Channel.MAP:
            return f"{self.root}/map/*"
        return f"{self.root}/robot/*/{channel.value}"

    def everything_of(self, robot: str) -> str:
        """``dslam/robot/<id>/**``: every key about one robot except its map updates."""
        return f"{self.root}/robot/{validate_robot_id(robot, 'key robot id')}/**"

    @property
    def everything(self) -> str:
        """``dslam/**``."""
        return f"{self.root}/**"

    # parsing ------------------------------------------------------------------------------
    def parse(self, key: str) -> ParsedKey:
        """Split a concrete key; :class:`KeyMismatch` if it is not one of this scheme's keys."""
        prefix = self.root + "/"
        if not isinstance(key, str) or not key.startswith(prefix):
            raise KeyMismatch(f"key {key!r} is not under {prefix!r}")
        parts = key[len(prefix) :].split("/")
        try:
            if len(parts) == 2 and parts[0] == "map":
                return ParsedKey(validate_robot_id(parts[1], f"key {key!r}"), Channel.MAP)
            if len(parts) == 3 and parts[0] == "robot" and parts[2] != Channel.MAP.value:
                return ParsedKey(validate_robot_id(parts[1], f"key {key!r}"), Channel(parts[2]))
        except (ValueError, InvalidField):
            pass
        raise KeyMismatch(f"key {key!r} is not a dslam key (see dslam.comm.keys)")

    def check(self, key: str, message: Message) -> ParsedKey:
        """Check that ``message`` may travel on ``key``: same robot id, a type of that channel.

        Raises :class:`KeyMismatch` naming both otherwise (e.g. robot ``r1`` publishing under
        ``dslam/robot/r0/odom``).
        """
        parsed = self.parse(key)
        if message.robot != parsed.robot:
            raise KeyMismatch(
                f"{type(message).__name__} about robot {message.robot!r} arrived on {key!r} (robot {parsed.robot!r})"
            )
        if message.TYPE not in parsed.channel.message_types:
            raise KeyMismatch(f"{type(message).__name__} arrived on {key!r}, which carries "
                              f"{sorted(t.label for t in parsed.channel.message_types)}")
        return parsed


#: The default scheme, rooted at ``dslam``.
KEYS = KeyScheme()
