"""The team messages of wire version 6 (:class:`TeamStatus`, :class:`ReplicaBatch`): round trips,
every field checked at construction and at decoding, the version refused by older decoders."""
from __future__ import annotations

import json
import struct

import numpy as np
import pytest

from dslam.comm.keys import KEYS, Channel, KeyMismatch
from dslam.comm.messages import (
    TYPE_VERSIONS,
    InvalidField,
    MessageType,
    NonFiniteValue,
    ReplicaBatch,
    TeamStatus,
    TruncatedMessage,
    UnsupportedVersion,
    decode,
    encode,
)
from test_comm_messages import frame

ODOMETRY_OP = ["odometry", "r1", 4, 9, 0.2, np.eye(4).ravel().tolist(), True]


def test_team_status_round_trip_and_size():
    for status in (TeamStatus(robot="r2", time_s=3.5), TeamStatus(robot="r0", term=7, host="r0", standby="r1", hosting=True),
                   TeamStatus(robot="r1", term=7, host="r0", standby="r1", replica_stream=3, replica_index=41,
                              replica_complete=True)):
        out = decode(encode(status))
        assert type(out) is TeamStatus
        assert {k: getattr(out, k) for k in vars(status)} == vars(status)
    assert len(encode(TeamStatus(robot="r0", term=1, host="r0", standby="r1", hosting=True))) == 29 + 2 + 13 + 3 + 3


def test_team_status_fields_are_checked():
    with pytest.raises(InvalidField, match="says it is hosting"):
        TeamStatus(robot="r1", term=2, host="r0", hosting=True)
    with pytest.raises(InvalidField, match="term 0"):
        TeamStatus(robot="r0", term=0, host="r0", hosting=True)
    with pytest.raises(InvalidField, match="TeamStatus.standby"):
        TeamStatus(robot="r0", standby="R1")
    with pytest.raises(InvalidField, match="TeamStatus.term"):
        TeamStatus(robot="r0", term=-1)
    kind = int(MessageType.TEAM_STATUS)
    good = struct.pack("<IIIB", 2, 0, 0, 0) + b"\x02r0" + b"\x00"
    assert decode(frame(kind, good, frame_index=0, version=6)).host == "r0"
    with pytest.raises(InvalidField, match="unknown bits"):
        decode(frame(kind, struct.pack("<IIIB", 2, 0, 0, 4) + b"\x00\x00", frame_index=0, version=6))
    with pytest.raises(InvalidField, match="length 40"):
        decode(frame(kind, struct.pack("<IIIB", 2, 0, 0, 0) + b"\x28" + b"a" * 40 + b"\x00", frame_index=0, version=6))
    with pytest.raises(TruncatedMessage):
        decode(frame(kind, good[:-1], frame_index=0, version=6))
    with pytest.raises(UnsupportedVersion, match="version 6"):
        decode(frame(kind, good, frame_index=0, version=5))


def test_replica_batch_round_trip_keeps_float64_exactly():
    rng = np.random.default_rng(3)
    motion = rng.normal(size=16).tolist()
    code = rng.normal(size=128).astype(np.float32).astype(float).tolist()
    ops = [["odometry", "r1", 4, 9, 0.123456789012345, motion, False], ["code", "r1", 4, 10, code],
           ["loop", 3, "r0", 10, "r1", 4, 0.25, 2, -1, "verified", "ok", 0.75, json.dumps({"x": 1.0})],
           ["progress", "r1", 10, [12, 14], None, 0], ["camera", "r1", 350.0, 351.0, 304.0, 80.0, 608, 160, 0.0],
           ["map", "r0", 5]]
    batch = ReplicaBatch(robot="r0", seq=12, time_s=1.0, term=2, stream=3, reset=True, snapshot_end=True, ops=ops)
    out = decode(encode(batch))
    assert (out.robot, out.seq, out.term, out.stream, out.reset, out.snapshot_end) == ("r0", 12, 2, 3, True, True)
    assert out.ops == tuple(tuple(op) for op in ops)
    assert out.ops[0][5] == motion and out.ops[1][4] == code  # bit for bit


@pytest.mark.parametrize("ops, error, words", [
    ([["odometry", "r1", 4, 9, 0.2, [1.0] * 15, True]], InvalidField, "16 numbers"),
    ([["odometry", "r1", -4, 9, 0.2, [1.0] * 16, True]], InvalidField, "frame"),
    ([["odometry", "R1", 4, 9, 0.2, [1.0] * 16, True]], InvalidField, "robot"),
    ([["odometry", "r1", 4, 9, 0.2, [1.0] * 16, 1]], InvalidField, "true or false"),
    ([["odometry", "r1", 4, 9, float("nan"), [1.0] * 16, True]], NonFiniteValue, "time_s"),
    ([["teleport", "r1"]], InvalidField, "unknown kind 'teleport'"),
    ([["map", None]], InvalidField, "2 fields"),
    ([["loop", 0, "r0", 1, "r1", 2, 0.5, 0, 2, "pending", "x", None, None]], InvalidField, "-1, 0 or 1"),
    ([["progress", "r1", 3, [1.5], None, 0]], InvalidField, "processed"),
    ([[]], InvalidField, "kind string"),
    ("ops", InvalidField, "list of operations"),
])
def test_replica_batches_with_bad_ops_cannot_be_built(ops, error, words):
    with pytest.raises(error, match=words):
        ReplicaBatch(robot="r0", seq=1, term=1, stream=1, ops=ops)


def test_replica_batch_fields_and_framing_are_checked():
    with pytest.raises(InvalidField, match="start at 1"):
        ReplicaBatch(robot="r0", seq=0, term=1, stream=1)
    with pytest.raises(InvalidField, match="term"):
        ReplicaBatch(robot="r0", seq=1, term=0, stream=1)
    kind = int(MessageType.REPLICA_BATCH)

    def raw(body: bytes, flags: int = 0, length: int | None = None) -> bytes:
        head = struct.pack("<IIBI", 1, 1, flags, len(body) if length is None else length)
        return frame(kind, head + body, frame_index=0, version=6)

    assert decode(raw(json.dumps([ODOMETRY_OP]).encode())).ops[0][0] == "odometry"
    with pytest.raises(NonFiniteValue, match="NaN"):
        decode(raw(b'[["map", null, NaN]]'))
    with pytest.raises(InvalidField, match="not JSON"):
        decode(raw(b'[["map", null'))
    with pytest.raises(InvalidField, match="not UTF-8"):
        decode(raw(b"\xff\xfe"))
    with pytest.raises(InvalidField, match="nested too deeply"):
        decode(raw(b"[" * 100_000 + b"]" * 100_000))
    with pytest.raises(InvalidField, match="unknown bits"):
        decode(raw(b"[]", flags=8))
    with pytest.raises(TruncatedMessage):
        decode(raw(b"[]", length=10))


def test_team_types_travel_under_version_6_on_their_own_keys():
    assert TYPE_VERSIONS[MessageType.TEAM_STATUS] == TYPE_VERSIONS[MessageType.REPLICA_BATCH] == 6
    status = TeamStatus(robot="r1", term=1, host="r0")
    batch = ReplicaBatch(robot="r0", seq=1, term=1, stream=1, ops=[["map", None, 0]])
    assert KEYS.for_message(status) == KEYS.team("r1") == "dslam/robot/r1/team"
    assert KEYS.for_message(batch) == KEYS.replica("r0") == "dslam/robot/r0/replica"
    assert KEYS.parse("dslam/robot/r0/replica").channel is Channel.REPLICA
    with pytest.raises(KeyMismatch):
        KEYS.check(KEYS.replica("r1"), batch)  # the host's stream is under its own id only
    with pytest.raises(KeyMismatch):
        KEYS.check(KEYS.team("r1"), batch)


def test_a_version_5_decoder_refuses_the_team_types_and_reads_the_rest(monkeypatch):
    import dslam.comm.messages as messages
    from dslam.comm import Join

    status = encode(TeamStatus(robot="r0", term=1, host="r0", hosting=True))
    batch = encode(ReplicaBatch(robot="r0", seq=1, term=1, stream=1, ops=[["map", None, 0]]))
    monkeypatch.setattr(messages, "SUPPORTED_VERSIONS", frozenset({1, 2, 3, 4, 5}))
    for data in (status, batch):
        with pytest.raises(UnsupportedVersion, match=r"wire version 6 \(this decoder reads \[1, 2, 3, 4, 5\]\)"):
            decode(data)
    assert isinstance(decode(encode(Join(robot="r0", fx=300.0, fy=300.0, cx=300.0, cy=80.0, width=608, height=160))), Join)
