"""The compact odometry batch (type 12, wire version 5): int16 motions with a stated bound.

Codec (round trips, sizes, rejections naming the field, exact frames, the version-4 decoder's
refusal) and the agent-side encoder against the server-side decoder over a long trajectory:
the server's chained poses against the robot's own, per frame and accumulated.
"""
from __future__ import annotations

import math
import struct
import zlib

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from dslam.comm.messages import (
    COMPACT_ROTATION_STEP_RAD,
    COMPACT_TIME_BOUND_S,
    COMPACT_TRANSLATION_STEP_M,
    CompactOdometryBatch,
    CompactOdometryCodes,
    InvalidField,
    LengthMismatch,
    MessageType,
    NonFiniteValue,
    OdometryBatch,
    OversizedMessage,
    TruncatedMessage,
    TYPE_VERSIONS,
    UnsupportedVersion,
    compact_motions,
    decode,
    encode,
)
from dslam.comm.policy import OdometryBatcher, OdometryBatcherConfig, OdometryEncoder
from dslam.geometry import chain_motions, se3_from_vec6, se3_inverse
from dslam.server.merge import MapServer

#: The per-frame bounds the docstring states (largest distance of a point of the half-step cube).
TRANSLATION_BOUND_M = math.sqrt(3) / 2 * COMPACT_TRANSLATION_STEP_M
ROTATION_BOUND_RAD = math.sqrt(3) / 2 * COMPACT_ROTATION_STEP_RAD
COMPACT = int(MessageType.COMPACT_ODOMETRY_BATCH)


def rotation_angles(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Angles (rad) of the rotations between (N, 4, 4) poses ``a`` and ``b``."""
    return np.linalg.norm(Rotation.from_matrix(np.swapaxes(a[:, :3, :3], 1, 2) @ b[:, :3, :3]).as_rotvec(), axis=1)


def random_motions(rng: np.random.Generator, n: int, translation_m: float = 1.0, rotation_rad: float = 0.05):
    return np.array([se3_from_vec6(np.r_[rng.normal(size=3) * translation_m, rng.normal(size=3) * rotation_rad])
                     for _ in range(n)])


def frame(payload: bytes, version: int = 5, frame_index: int = 3, time_s: float = 1.5, robot: bytes = b"r0") -> bytes:
    head = struct.pack("<2sBBBIIdI", b"DS", version, COMPACT, len(robot), 7, frame_index, time_s, len(payload))
    return head + struct.pack("<I", zlib.crc32(robot + payload, zlib.crc32(head))) + robot + payload


# --------------------------------------------------------------------------------------------
# the codec


@given(st.integers(0, 2**32 - 200_000), st.lists(st.integers(1, 3), min_size=0, max_size=30), st.integers(0, 2**31),
       st.booleans(), st.floats(0.0, 1e6))
@settings(max_examples=150, deadline=None)
def test_round_trip_is_exact_and_within_the_bound(first, steps, seed, regular, time_s):
    rng = np.random.default_rng(seed)
    frames = first + np.concatenate([[0], np.cumsum(steps)]).astype(np.int64)
    if regular:
        times = time_s + (frames - frames[0]) * 0.1036 + rng.uniform(-2e-4, 2e-4, frames.size) * (frames > frames[0])
    else:
        times = time_s + np.concatenate([[0.0], np.cumsum(rng.uniform(0.0, 0.3, len(steps)))])
    motions = random_motions(rng, frames.size)
    big = rng.random(frames.size) < 0.2  # beyond int16: 20 m, or 0.5 rad about one axis
    for i in np.flatnonzero(big):
        motions[i] = se3_from_vec6(np.r_[20.0, 0, 0, 0, 0, 0] if rng.random() < 0.5 else np.r_[0, 0, 1.0, 0, 0.5, 0])
    keyframes = rng.random(frames.size) < 0.3
    message = CompactOdometryBatch.of("r0", 9, frames, times, motions, keyframes=keyframes)
    data = encode(message)
    assert data[2] == 5 == TYPE_VERSIONS[MessageType.COMPACT_ODOMETRY_BATCH] and data[3] == COMPACT
    out = decode(data)
    assert type(out) is CompactOdometryBatch and isinstance(out, OdometryBatch)  # ingested as any batch
    assert (out.robot, out.seq, out.frame, out.time_s) == ("r0", 9, first, times[0])
    np.testing.assert_array_equal(out.frames, frames)
    np.testing.assert_array_equal(out.keyframes, keyframes)
    np.testing.assert_array_equal(out.cam_prev_from_cam, message.cam_prev_from_cam)  # what the sender holds, bit for bit
    np.testing.assert_array_equal(out.times_s, message.times_s)
    np.testing.assert_array_equal(out.codes.exact, big)
    assert encode(out) == data  # canonical
    # the stated bounds against the motions and times given
    narrow = ~big
    errors = np.linalg.norm(out.cam_prev_from_cam[:, :3, 3] - motions[:, :3, 3], axis=1)
    angles = rotation_angles(out.cam_prev_from_cam, motions)
    assert errors[narrow].max(initial=0.0) <= TRANSLATION_BOUND_M + 1e-12
    assert angles[narrow].max(initial=0.0) <= ROTATION_BOUND_RAD + 1e-12
    assert errors[big].max(initial=0.0) <= 1e-5 and angles[big].max(initial=0.0) <= 1e-6  # float32, as OdometryBatch
    assert np.abs(out.times_s - times).max() <= COMPACT_TIME_BOUND_S + 1e-9
    per_frame = out.odometry()
    assert [m.frame for m in per_frame] == frames.tolist()
    np.testing.assert_array_equal(per_frame[-1].cam_prev_from_cam, out.cam_prev_from_cam[-1])


def test_sizes():
    motions = np.stack([se3_from_vec6(np.array([0.0, 0.0, 0.6, 0.0, 0.02, 0.0]))] * 10)
    sizes = {n: len(encode(CompactOdometryBatch.of("r0", 1, np.arange(n), np.arange(n) * 0.1036, motions[:n])))
             for n in (1, 2, 5, 10)}
    assert sizes == {1: 47, 2: 61, 5: 97, 10: 158}  # 36 + 12 N + ceil(N / 8) from N = 3 (regular times)
    assert len(encode(OdometryBatch.of("r0", 1, np.arange(10), np.arange(10) * 0.1036, motions))) == 329
    irregular = np.cumsum(np.r_[0.0, [0.1, 0.05, 0.2, 0.1, 0.1, 0.3, 0.1, 0.1, 0.1]])
    assert len(encode(CompactOdometryBatch.of("r0", 1, np.arange(10), irregular, motions))) == 158 - 2 + 18
    gaps = CompactOdometryBatch.of("r0", 1, [0, 1, 3, 4, 5], np.array([0, 1, 3, 4, 5]) * 0.1, motions[:5])
    assert gaps.codes.period_units == 10_000 and len(encode(gaps)) == 97 + 8  # 4 uint16 frame deltas
    wide = motions[:5].copy()
    wide[2, 2, 3] = 16.5
    exact = CompactOdometryBatch.of("r0", 1, np.arange(5), np.arange(5) * 0.1, wide)
    assert exact.codes.exact.tolist() == [False, False, True, False, False]
    assert len(encode(exact)) == 97 + 1 + 24 - 12  # exact bits, one float32 row instead of an int16 one


@pytest.mark.parametrize("vec6, exact", [
    ([16.38, 0, 0, 0, 0, 0], False),       # 32760 steps
    ([0, -16.3835, 0, 0, 0, 0], False),    # -32767 steps, the last that fits
    ([0, -16.384, 0, 0, 0, 0], True),      # -32768 steps: int16 has it, the format refuses it (symmetric range)
    ([0, 0, 16.4, 0, 0, 0], True),
    ([0, 0, 1.0, 0.3276, 0, 0], False),
    ([0, 0, 1.0, 0, 0, -0.33], True),
    ([0, 0, 1.0, 2.0, 1.0, 0.5], True),
])
def test_out_of_range_motions_travel_exactly(vec6, exact):
    motion = se3_from_vec6(np.array(vec6, dtype=float))
    out = decode(encode(CompactOdometryBatch.of("r0", 1, [5], [0.0], motion[None])))
    assert bool(out.codes.exact[0]) is exact
    error = np.linalg.norm(out.cam_prev_from_cam[0, :3, 3] - motion[:3, 3])
    assert error <= (2e-6 if exact else TRANSLATION_BOUND_M)
    np.testing.assert_allclose(compact_motions(motion[None])[0], out.cam_prev_from_cam[0], atol=0)


def test_a_version_4_decoder_refuses_it_and_still_reads_the_float32_batch(monkeypatch):
    import dslam.comm.messages as messages

    data = encode(CompactOdometryBatch.of("r0", 1, [4, 5], [0.0, 0.1], np.stack([np.eye(4)] * 2)))
    old = encode(OdometryBatch.of("r0", 1, [4, 5], [0.0, 0.1], np.stack([np.eye(4)] * 2)))
    monkeypatch.setattr(messages, "SUPPORTED_VERSIONS", frozenset({1, 2, 3, 4}))
    with pytest.raises(UnsupportedVersion, match=r"wire version 5 \(this decoder reads \[1, 2, 3, 4\]\)"):
        decode(data)
    assert type(decode(old)) is OdometryBatch


def test_it_travels_under_version_5_only():
    payload = encode(CompactOdometryBatch.of("r0", 1, [3, 4], [1.5, 1.6], np.stack([np.eye(4)] * 2)))[31:]
    assert isinstance(decode(frame(payload)), CompactOdometryBatch)
    with pytest.raises(UnsupportedVersion, match="CompactOdometryBatch: travels as wire version 5, got version 4"):
        decode(frame(payload, version=4))


def payload(count: int, flags: int, rows, exact_rows=(), deltas=(), times=(), keyframe_bits=None, exact_bits=None,
            period=None) -> bytes:
    out = struct.pack("<HB", count, flags) + (bytes((count + 7) // 8) if keyframe_bits is None else keyframe_bits)
    if exact_bits is not None:
        out += exact_bits
    out += np.asarray(rows, "<i2").tobytes() + np.asarray(exact_rows, "<f4").tobytes()
    out += np.asarray(deltas, "<u2").tobytes()
    out += struct.pack("<H", period) if period is not None else np.asarray(times, "<u2").tobytes()
    return out


ROW = [0, 0, 1200, 0, 2000, 0]  # 0.6 m forward, 0.02 rad about y
GOOD = payload(2, 1, [ROW] * 2, times=[100])
REJECTIONS = [
    (frame(GOOD)[:-1], TruncatedMessage, "CompactOdometryBatch"),
    (frame(GOOD[:-1]), TruncatedMessage, "1 time offsets"),
    (frame(GOOD + b"\0"), LengthMismatch, "CompactOdometryBatch"),
    (frame(payload(0, 1, [])), InvalidField, "frame count 0"),
    (frame(struct.pack("<HB", 5000, 1)), OversizedMessage, "5000 frames"),
    (frame(payload(2, 8, [ROW] * 2, times=[100])), InvalidField, "CompactOdometryBatch.flags: unknown flag bits"),
    (frame(payload(2, 1, [ROW] * 2, times=[100], keyframe_bits=b"\x04")), InvalidField,
     "CompactOdometryBatch.keyframes: bits set after the last of 2 frames"),
    (frame(payload(2, 5, [ROW] * 2, times=[100], exact_bits=b"\x00")), InvalidField, "no frame is exact"),
    (frame(payload(2, 5, [ROW], [[0, 0, 20.0, 0, 0, 0]], times=[100], exact_bits=b"\x06")), InvalidField,
     "CompactOdometryBatch.exact: bits set after the last of 2 frames"),
    (frame(payload(2, 5, [ROW], [[0, 0, np.nan, 0, 0, 0]], times=[100], exact_bits=b"\x02")), NonFiniteValue,
     "CompactOdometryBatch.exact_vec6s[0] (frame 4)"),
    (frame(payload(2, 5, [ROW], [[0, 0, 1.0, 4.0, 0, 0]], times=[100], exact_bits=b"\x02")), InvalidField, "angle"),
    (frame(payload(2, 1, [ROW, [0, -32768, 0, 0, 0, 0]], times=[100])), InvalidField,
     "CompactOdometryBatch.quantized: values beyond +-32767"),
    (frame(payload(2, 0, [ROW] * 2, deltas=[0], times=[100])), InvalidField, "CompactOdometryBatch.frames: frame delta 0"),
    (frame(payload(2, 0, [ROW] * 2, deltas=[65535], times=[100]), frame_index=2**32 - 10), InvalidField, "beyond"),
    (frame(payload(3, 1, [ROW] * 3, times=[200, 100])), InvalidField, "CompactOdometryBatch.time_ms"),
    (frame(payload(3, 2, [ROW] * 3, deltas=[60000, 5000], period=1000)), InvalidField, "CompactOdometryBatch.period_units"),
    (frame(payload(2, 1, [ROW] * 2, times=[100]), version=2), UnsupportedVersion, "version 5"),
]


@pytest.mark.parametrize("data, error, words", REJECTIONS, ids=[f"{e.__name__}:{w}" for _, e, w in REJECTIONS])
def test_rejections_name_the_field(data, error, words):
    with pytest.raises(error) as info:
        decode(data)
    assert words in str(info.value), str(info.value)


def test_a_well_formed_raw_batch_decodes_to_its_steps():
    out = decode(frame(payload(3, 6, [ROW] * 2, [[0, 0, 20.0, 0, 0, 0]], deltas=[1, 2], period=5000,
                               keyframe_bits=b"\x05", exact_bits=b"\x02")))
    assert out.frames.tolist() == [3, 4, 6] and out.keyframes.tolist() == [True, False, True]
    assert out.codes.exact.tolist() == [False, True, False]
    np.testing.assert_allclose(out.times_s, [1.5, 1.55, 1.65], rtol=0, atol=1e-12)  # period 50 ms, frame offsets 0 1 3
    np.testing.assert_allclose(out.cam_prev_from_cam[:, 2, 3], [0.6, 20.0, 0.6], rtol=0, atol=1e-12)
    np.testing.assert_allclose(Rotation.from_matrix(out.cam_prev_from_cam[0, :3, :3]).as_rotvec(), [0, 0.02, 0], atol=1e-15)


def test_every_prefix_is_truncated():
    data = encode(CompactOdometryBatch.of("r0", 1, [4, 5, 7], [0.0, 0.1, 0.3], np.stack([np.eye(4)] * 3)))
    for end in range(len(data)):
        with pytest.raises((TruncatedMessage, LengthMismatch)):
            decode(data[:end])


@pytest.mark.parametrize("build, words", [
    (lambda: CompactOdometryBatch.of("r0", 1, [3, 4], [0.0, 70.0], np.stack([np.eye(4)] * 2)),
     "CompactOdometryBatch.time_offsets_s: 70.0 s beyond the 65.535 s"),
    (lambda: CompactOdometryBatch.of("r0", 1, [3, 3], [0.0, 0.1], np.stack([np.eye(4)] * 2)), "increasing"),
    (lambda: CompactOdometryBatch.of("r0", 1, [3, 4], [0.0, 0.1], np.stack([np.eye(4), 2 * np.eye(4)])),
     "cam_prev_from_cam[1]"),
    (lambda: CompactOdometryBatch(robot="r0", frames=[3, 4], cam_prev_from_cam=np.stack([np.eye(4)] * 2),
                                  codes=CompactOdometryCodes(np.zeros((2, 6), np.int16), np.zeros(2, bool),
                                                             np.zeros((0, 6), np.float32), None, None)),
     "exactly one of time_ms and period_units"),
    (lambda: CompactOdometryBatch(robot="r0", frames=[3, 4], cam_prev_from_cam=np.stack([np.eye(4)] * 2),
                                  codes=CompactOdometryCodes(np.zeros((2, 6), np.int16), np.array([True, False]),
                                                             np.zeros((0, 6), np.float32), np.array([0, 1]), None)),
     "CompactOdometryBatch.exact_vec6s: expected (1, 6) float32"),
])
def test_invalid_compact_batches_cannot_be_built(build, words):
    with pytest.raises(InvalidField) as info:
        build()
    assert words in str(info.value), str(info.value)


# --------------------------------------------------------------------------------------------
# the agent's encoder against the server's decoder, over a long trajectory


def drive(n_frames: int, seed: int) -> np.ndarray:
    """(N, 4, 4) motions of a car-like drive at 10 Hz: straight stretches at a constant speed (the
    same motion every frame: the worst case for independent rounding, a bias), turns, and noisy
    stretches; some frames beyond int16 (a jump of 20 m, a 0.5 rad turn)."""
    rng = np.random.default_rng(seed)
    out = []
    while len(out) < n_frames:
        kind = rng.integers(3)
        length = int(rng.integers(50, 300))
        if kind == 0:  # constant: the same float64 motion repeated
            step = se3_from_vec6(np.r_[0.0, 0.0, rng.uniform(0.3, 1.5), 0.0, rng.uniform(-1e-4, 1e-4), 0.0])
            out += [step] * length
        elif kind == 1:  # a turn
            yaw = rng.uniform(-0.08, 0.08)
            out += [se3_from_vec6(np.r_[0.01 * rng.normal(), 0.0, 0.8, 0.0, yaw, 0.0]) for _ in range(length)]
        else:  # noisy VO
            out += [se3_from_vec6(np.r_[rng.normal(0, 0.02, 2), 1.0 + 0.05 * rng.normal(), rng.normal(0, 2e-3, 3)])
                    for _ in range(length)]
        if rng.random() < 0.1:
            out.append(se3_from_vec6(np.r_[0.0, 0.0, 20.0, 0.0, 0.0, 0.0] if rng.random() < 0.5
                                     else np.r_[0.0, 0.0, 1.0, 0.0, 0.5, 0.0]))
    motions = np.stack(out[:n_frames])
    motions[0] = np.eye(4)  # frame 0 is the origin
    return motions




def server_trajectory(messages: list[OdometryBatch]) -> np.ndarray:
    """What the server holds: each batch decoded from its bytes, ingested frame by frame."""
    server = MapServer(estimate=None)
    for message in messages:
        received = decode(encode(message))
        for single in received.odometry():
            server.add_odometry("r0", single.frame, single.cam_prev_from_cam, single.time_s)
    return server.trajectory("r0")


def test_the_servers_trajectory_stays_within_one_frames_rounding_of_the_robots():
    n = 5000
    motions = drive(n, seed=18)
    times = np.arange(n) * 0.1036 + np.random.default_rng(1).uniform(-1e-4, 1e-4, n)
    robot = chain_motions(motions)
    batcher = OdometryBatcher(OdometryBatcherConfig(max_frames=10, max_span_s=0.5))
    encoder = OdometryEncoder()
    sent: list[OdometryBatch] = []
    independent: list[OdometryBatch] = []  # each motion rounded on its own, for comparison
    for i in range(n):
        for batch in batcher.add(i, times[i], motions[i], now_s=times[i], keyframe=i % 7 == 0):
            sent.append(encoder.batch("r0", len(sent) + 1, batch))
            independent.append(CompactOdometryBatch.of("r0", len(independent) + 1, batch.frames, batch.times_s,
                                                       np.stack(batch.cam_prev_from_cam), keyframes=batch.keyframes))
    last = batcher.flush()
    sent.append(encoder.batch("r0", len(sent) + 1, last))
    independent.append(CompactOdometryBatch.of("r0", len(independent) + 1, last.frames, last.times_s,
                                               np.stack(last.cam_prev_from_cam)))
    server = server_trajectory(sent)
    assert server.shape == (n, 4, 4)
    compact_bytes = sum(len(encode(m)) for m in sent)
    float32_bytes = sum(len(encode(OdometryBatch.of("r0", m.seq, m.frames, m.times_s, m.cam_prev_from_cam,
                                                    keyframes=m.keyframes))) for m in sent)
    assert compact_bytes < 0.53 * float32_bytes  # 10 Hz, 0.5 s batches of 5-6 frames: 18.2 against 34.6 B a frame
    # poses: within one frame's rounding at every frame, however long the run
    position_errors = np.linalg.norm(server[:, :3, 3] - robot[:, :3, 3], axis=1)
    angle_errors = rotation_angles(server, robot)
    assert position_errors.max() <= TRANSLATION_BOUND_M + 1e-9, position_errors.max()
    assert angle_errors.max() <= ROTATION_BOUND_RAD + 1e-9, angle_errors.max()
    # motions: within two frames' rounding (rotation; translation plus the rotation's lever arm)
    server_motions = se3_inverse(server[:-1]) @ server[1:]
    lengths = np.linalg.norm(motions[1:, :3, 3], axis=1)
    motion_errors = np.linalg.norm(server_motions[:, :3, 3] - motions[1:, :3, 3], axis=1)
    assert np.all(motion_errors <= 2 * TRANSLATION_BOUND_M + ROTATION_BOUND_RAD * lengths + 1e-9)
    assert rotation_angles(server_motions, motions[1:]).max() <= 2 * ROTATION_BOUND_RAD + 1e-9
    # keyframe bits and times arrive as sent
    kept = np.concatenate([m.keyframes for m in sent])
    np.testing.assert_array_equal(kept, np.arange(n) % 7 == 0)
    assert np.abs(np.concatenate([m.times_s for m in sent]) - times).max() <= COMPACT_TIME_BOUND_S + 1e-9
    # rounding each motion on its own instead: the errors accumulate (the constant stretches' bias)
    drifting = server_trajectory(independent)
    drift = np.linalg.norm(drifting[:, :3, 3] - robot[:, :3, 3], axis=1)
    assert drift[-1] > 100 * position_errors.max()


def test_the_encoder_starts_again_after_a_gap_and_in_a_new_agent():
    rng = np.random.default_rng(4)
    motions = random_motions(rng, 40, 0.5, 0.02)
    encoder = OdometryEncoder()
    batcher = OdometryBatcher(OdometryBatcherConfig(max_frames=10, max_span_s=10.0))
    frames = [f for f in range(1, 41) if f not in (20, 21)]  # frames 20 and 21 never sent
    batches = []
    for f in frames:
        batches += batcher.add(f, f * 0.1, motions[f - 1], now_s=0.0)
    batches.append(batcher.flush())
    out = [decode(encode(encoder.batch("r0", i + 1, b))) for i, b in enumerate(batches)]
    received = {int(f): m for batch in out for f, m in zip(batch.frames, batch.cam_prev_from_cam)}
    # frame 22 follows a gap: its motion is its own, rounded once (no correction for frame 19's rounding)
    np.testing.assert_array_equal(received[22], compact_motions(motions[21][None])[0])
    assert not np.array_equal(received[5], compact_motions(motions[4][None])[0])  # chained: corrected
    fresh = OdometryEncoder()  # a restarted agent: its first frame is sent as its own motion
    again = fresh.batch("r0", 1, batches[1])
    np.testing.assert_array_equal(again.cam_prev_from_cam[0], compact_motions(motions[batches[1].frames[0] - 1][None])[0])
