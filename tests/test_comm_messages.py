"""The message codec: round trips, every rejection class, and arbitrary bytes never crash."""
from __future__ import annotations

import struct
import zlib

import cv2
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from dslam.comm.fuzz import mutate, reframe, run_fuzz, sample_messages
from dslam.comm.messages import (
    HEADER_BYTES,
    Ack,
    BadMagic,
    ChecksumMismatch,
    CodeEncoding,
    DecodeLimits,
    Heartbeat,
    ImageDecodeError,
    ImageFormat,
    ImageReply,
    ImageRequest,
    InvalidField,
    Join,
    LengthMismatch,
    MapDelta,
    MapRequest,
    MapUpdate,
    Message,
    MessageError,
    MessageType,
    NonFiniteValue,
    Odometry,
    OdometryBatch,
    OversizedMessage,
    PlaceCode,
    TYPE_VERSIONS,
    TruncatedMessage,
    UnknownMessageType,
    UnsupportedVersion,
    decode,
    decode_header,
    encode,
)
from dslam.geometry import se3_from_vec6

# ---------------------------------------------------------------------------------------------
# helpers: an independent writer of raw frames (so a test can build a well-framed bad payload)


def frame(type_byte: int, payload: bytes, robot: bytes = b"r0", seq: int = 7, frame_index: int = 3,
          time_s: float = 1.5, version: int = 1, magic: bytes = b"DS") -> bytes:
    """Header + robot + payload with a correct length and CRC-32."""
    head = struct.pack("<2sBBBIIdI", magic, version, type_byte, len(robot), seq, frame_index, time_s, len(payload))
    crc = zlib.crc32(robot + payload, zlib.crc32(head))
    return head + struct.pack("<I", crc) + robot + payload


def vec6_bytes(values, dtype="<f4") -> bytes:
    return np.asarray(values, dtype=dtype).tobytes()


def smooth_image(width: int, height: int, color: bool, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:height, 0:width]
    img = 120 + 60 * np.sin(xx / 7.0 + rng.uniform(0, 3)) + 50 * np.cos(yy / 5.0)
    img = np.clip(img[..., None] + np.array([0, 20, -20]), 0, 255).astype(np.uint8)
    return img if color else img[..., 0].copy()


def psnr_db(a: np.ndarray, b: np.ndarray) -> float:
    mse = np.mean((a.astype(float) - b.astype(float)) ** 2)
    return float(10 * np.log10(255.0**2 / max(mse, 1e-12)))


# ---------------------------------------------------------------------------------------------
# strategies

robots = st.from_regex(r"[a-z0-9_-]{1,32}", fullmatch=True)
uint32 = st.integers(0, 2**32 - 1)
times = st.floats(0.0, 1e10, allow_nan=False, allow_infinity=False)


@st.composite
def poses(draw, translation_m: float, max_angle: float):
    t = draw(st.tuples(*[st.floats(-translation_m, translation_m, allow_nan=False)] * 3))
    axis = np.array(draw(st.tuples(*[st.floats(-1, 1, allow_nan=False)] * 3))) + [1e-3, 0, 0]
    angle = draw(st.floats(0.0, max_angle))
    return se3_from_vec6(np.concatenate([t, axis / np.linalg.norm(axis) * angle]))


def headers():
    return st.fixed_dictionaries({"robot": robots, "seq": uint32, "time_s": times})


# ---------------------------------------------------------------------------------------------
# round trips


@given(headers(), uint32, poses(5.0, 3.0), st.one_of(st.none(), poses(5000.0, np.pi - 1e-3)))
@settings(max_examples=150, deadline=None)
def test_odometry_round_trip(common, frame_index, relative, absolute):
    message = Odometry(**common, frame=frame_index, cam_prev_from_cam=relative, world_from_cam=absolute)
    data = encode(message)
    assert len(data) == HEADER_BYTES + len(common["robot"]) + (25 if absolute is None else 73)
    out = decode(data)
    assert isinstance(out, Odometry)
    assert (out.robot, out.seq, out.frame, out.time_s) == (common["robot"], common["seq"], frame_index, common["time_s"])
    # float32 on the wire for the relative motion: ~1e-7 relative
    assert np.allclose(out.cam_prev_from_cam, relative, atol=2e-6)
    if absolute is None:
        assert out.world_from_cam is None
    else:
        assert np.allclose(out.world_from_cam, absolute, atol=1e-9)


@given(headers(), st.integers(0, 2**32 - 200_000), st.lists(st.integers(1, 3), min_size=0, max_size=20),
       st.integers(0, 2**31))
@settings(max_examples=150, deadline=None)
def test_odometry_batch_round_trip(common, first, steps, seed):
    rng = np.random.default_rng(seed)
    frames = first + np.concatenate([[0], np.cumsum(steps)]).astype(np.int64)
    times = common["time_s"] + np.concatenate([[0.0], np.cumsum(rng.uniform(0.0, 0.2, len(steps)))])
    motions = np.array([se3_from_vec6(np.r_[rng.normal(size=3), rng.normal(size=3) * 0.1]) for _ in frames])
    keyframes = rng.random(len(frames)) < 0.3
    message = OdometryBatch.of(common["robot"], common["seq"], frames, times, motions, keyframes=keyframes)
    data = encode(message)
    assert len(data) == 25 + len(common["robot"]) + 30 * len(frames) + (len(frames) + 7) // 8
    assert data[2] == 2 == TYPE_VERSIONS[MessageType.ODOMETRY_BATCH]  # a version-2 type
    out = decode(data)
    assert isinstance(out, OdometryBatch) and (out.robot, out.seq, out.frame) == (common["robot"], common["seq"], first)
    np.testing.assert_array_equal(out.frames, frames)
    np.testing.assert_array_equal(out.keyframes, keyframes)
    assert out.time_s == common["time_s"]
    assert np.allclose(out.times_s, times, rtol=0, atol=1e-5)  # float32 offsets of < 4 s (and float64 at 1e10 s)
    assert np.allclose(out.cam_prev_from_cam, motions, atol=2e-6)  # float32, as Odometry
    assert encode(out) == data  # canonical
    per_frame = out.odometry()
    assert [m.frame for m in per_frame] == frames.tolist() and all(m.seq == common["seq"] for m in per_frame)
    assert np.allclose(per_frame[-1].cam_prev_from_cam, out.cam_prev_from_cam[-1])


def test_odometry_batch_sizes():
    motions = np.stack([se3_from_vec6(np.array([0.0, 0.0, 0.6, 0.0, 0.02, 0.0]))] * 10)
    ten = encode(OdometryBatch.of("r0", 1, np.arange(10), np.arange(10) * 0.05, motions))
    single = encode(Odometry(robot="r0", seq=1, frame=0, cam_prev_from_cam=motions[0]))
    assert (len(ten), len(single)) == (329, 56)
    assert len(encode(OdometryBatch.of("r0", 1, np.arange(5), np.arange(5) * 0.1, motions[:5]))) == 178


def test_version_1_types_are_unchanged_and_each_type_has_one_version():
    data = encode(Odometry(robot="r0", seq=1, frame=0, cam_prev_from_cam=np.eye(4)))
    assert data[2] == 1  # the bytes a version-1 peer sends and reads
    assert {TYPE_VERSIONS[t] for t in MessageType if t < MessageType.ODOMETRY_BATCH} == {1}
    assert TYPE_VERSIONS[MessageType.ODOMETRY_BATCH] == 2
    assert TYPE_VERSIONS[MessageType.MAP_DELTA] == TYPE_VERSIONS[MessageType.MAP_REQUEST] == 3
    batch = bytearray(encode(OdometryBatch.of("r0", 1, [4, 5], [0.0, 0.1], np.stack([np.eye(4)] * 2))))
    batch[2] = 1
    with pytest.raises(UnsupportedVersion, match="OdometryBatch: travels as wire version 2, got version 1"):
        decode(reframe(bytes(batch)))


def test_a_version_1_decoder_refuses_a_batch_by_its_version(monkeypatch):
    """What a peer of the old protocol does with the new message: a clear version error."""
    import dslam.comm.messages as messages

    data = encode(OdometryBatch.of("r0", 1, [4, 5], [0.0, 0.1], np.stack([np.eye(4)] * 2)))
    monkeypatch.setattr(messages, "SUPPORTED_VERSIONS", frozenset({1}))
    with pytest.raises(UnsupportedVersion, match=r"wire version 2 \(this decoder reads \[1\]\)"):
        decode(data)


@pytest.mark.parametrize("build, error, words", [
    (lambda: OdometryBatch.of("r0", 1, [], [], np.zeros((0, 4, 4))), InvalidField, "frames"),
    (lambda: OdometryBatch.of("r0", 1, [3, 3], [0.0, 0.1], np.stack([np.eye(4)] * 2)), InvalidField, "increasing"),
    (lambda: OdometryBatch.of("r0", 1, [0, 70_000], [0.0, 0.1], np.stack([np.eye(4)] * 2)), InvalidField, "65535"),
    (lambda: OdometryBatch.of("r0", 1, [3, 4], [0.1, 0.0], np.stack([np.eye(4)] * 2)), InvalidField, "decrease"),
    (lambda: OdometryBatch.of("r0", 1, [3, 4], [0.0, np.nan], np.stack([np.eye(4)] * 2)), NonFiniteValue, "times_s"),
    (lambda: OdometryBatch.of("r0", 1, [3, 4], [0.0, 1e5], np.stack([np.eye(4)] * 2)), InvalidField, "span"),
    (lambda: OdometryBatch.of("r0", 1, [3, 4], [0.0, 0.1], np.stack([np.eye(4)] * 3)), InvalidField, "(2, 4, 4)"),
    (lambda: OdometryBatch.of("r0", 1, [3, 4], [0.0, 0.1], np.stack([np.eye(4), 2 * np.eye(4)])), InvalidField,
     "cam_prev_from_cam[1]"),
    (lambda: OdometryBatch(robot="r0", frames=[3, 4], time_offsets_s=[0.5, 0.6], cam_prev_from_cam=np.stack([np.eye(4)] * 2)),
     InvalidField, "first frame's offset"),
])
def test_invalid_batches_cannot_be_built(build, error, words):
    with pytest.raises(error) as info:
        build()
    assert words in str(info.value), str(info.value)


def batch_payload(count: int, vec6s, deltas, offsets, keyframe_bits: bytes | None = None) -> bytes:
    bits = bytes((count + 7) // 8) if keyframe_bits is None else keyframe_bits
    return (struct.pack("<H", count) + bits + vec6_bytes(vec6s) + np.asarray(deltas, "<u2").tobytes()
            + np.asarray(offsets, "<f4").tobytes())


BATCH = int(MessageType.ODOMETRY_BATCH)
STEP = [0.0, 0.0, 0.6, 0.0, 0.02, 0.0]
BATCH_REJECTIONS = [
    (frame(BATCH, batch_payload(2, [STEP] * 2, [1], [0.1]), version=2)[:-2], TruncatedMessage, "OdometryBatch"),
    (frame(BATCH, batch_payload(2, [STEP] * 2, [1], [0.1])[:-2], version=2), TruncatedMessage, "1 time offsets"),
    (frame(BATCH, batch_payload(2, [STEP] * 2, [1], [0.1]) + b"\0", version=2), LengthMismatch, "OdometryBatch"),
    (frame(BATCH, batch_payload(0, np.zeros((0, 6)), [], []), version=2), InvalidField, "frame count 0"),
    (frame(BATCH, struct.pack("<H", 5000), version=2), OversizedMessage, "5000 frames"),
    (frame(BATCH, batch_payload(2, [STEP] * 2, [0], [0.1]), version=2), InvalidField, "delta 0"),
    (frame(BATCH, batch_payload(2, [STEP] * 2, [65535], [0.1]), version=2, frame_index=2**32 - 10), InvalidField,
     "beyond"),
    (frame(BATCH, batch_payload(2, [STEP] * 2, [1], [np.nan]), version=2), NonFiniteValue, "time_offsets_s"),
    (frame(BATCH, batch_payload(3, [STEP] * 3, [1, 1], [0.2, 0.1]), version=2), InvalidField, "decrease"),
    (frame(BATCH, batch_payload(2, [STEP] * 2, [1], [-0.1]), version=2), InvalidField, "decrease"),
    (frame(BATCH, batch_payload(2, [STEP, [0, 0, np.inf, 0, 0, 0]], [1], [0.1]), version=2), NonFiniteValue,
     "cam_prev_from_cam[1] (frame 4)"),
    (frame(BATCH, batch_payload(2, [STEP, [0, 0, 0, 4.0, 0, 0]], [1], [0.1]), version=2), InvalidField, "angle"),
    (frame(BATCH, batch_payload(2, [STEP, [1e9, 0, 0, 0, 0, 0]], [1], [0.1]), version=2), InvalidField, "translation"),
    (frame(BATCH, batch_payload(2, [STEP] * 2, [1], [0.1]), version=1), UnsupportedVersion, "version 2"),
    (frame(BATCH, batch_payload(2, [STEP] * 2, [1], [0.1], keyframe_bits=b"\x04"), version=2), InvalidField,
     "bits set after the last of 2 frames"),
]


def test_well_formed_raw_batch_decodes():
    out = decode(frame(BATCH, batch_payload(3, [STEP] * 3, [1, 2], [0.1, 0.3], keyframe_bits=b"\x05"), version=2))
    assert isinstance(out, OdometryBatch) and out.frames.tolist() == [3, 4, 6]
    assert out.keyframes.tolist() == [True, False, True]
    assert np.allclose(out.times_s, [1.5, 1.6, 1.8]) and np.isclose(out.cam_prev_from_cam[2][2, 3], 0.6)


@pytest.mark.parametrize("data, error, words", BATCH_REJECTIONS, ids=[f"{e.__name__}:{w}" for _, e, w in BATCH_REJECTIONS])
def test_batch_rejections_name_what_was_wrong(data, error, words):
    with pytest.raises(error) as info:
        decode(data)
    assert words in str(info.value), str(info.value)


def test_every_prefix_of_a_batch_is_truncated():
    data = encode(OdometryBatch.of("r0", 1, [4, 5, 7], [0.0, 0.1, 0.3], np.stack([np.eye(4)] * 3)))
    for n in range(len(data)):
        with pytest.raises(TruncatedMessage):
            decode(data[:n])


@given(headers(), uint32, st.integers(1, 300), st.integers(0, 2**31), st.sampled_from(list(CodeEncoding)))
@settings(max_examples=150, deadline=None)
def test_place_code_round_trip(common, frame_index, dim, seed, encoding):
    code = np.random.default_rng(seed).normal(size=dim).astype(np.float32)
    code /= max(np.linalg.norm(code), 1e-6)
    out = decode(encode(PlaceCode(**common, frame=frame_index, code=code, encoding=encoding)))
    assert isinstance(out, PlaceCode) and out.encoding is encoding and out.frame == frame_index
    assert out.code.dtype == np.float32 and out.code.shape == (dim,)
    if encoding is CodeEncoding.FLOAT16:
        np.testing.assert_array_equal(out.code, code.astype(np.float16).astype(np.float32))
    else:
        step = np.max(np.abs(code)) / 127
        assert np.max(np.abs(out.code - code)) <= step / 2 * (1 + 1e-5) + 1e-12


def test_code_sizes_float16_vs_int8():
    code = np.random.default_rng(0).normal(size=128).astype(np.float32)
    sizes = {e: len(encode(PlaceCode(robot="r0", frame=1, code=code, encoding=e))) for e in CodeEncoding}
    head = HEADER_BYTES + 2 + 3  # header, robot id, encoding + dimension
    assert sizes[CodeEncoding.FLOAT16] == head + 256
    assert sizes[CodeEncoding.INT8] == head + 4 + 128


def test_int8_code_of_zeros_and_tiny_values():
    for code in (np.zeros(16, np.float32), np.full(16, 1e-44, np.float32)):
        out = decode(encode(PlaceCode(robot="r0", frame=0, code=code, encoding=CodeEncoding.INT8)))
        assert np.allclose(out.code, code, atol=1e-40)


@given(headers(), uint32, st.sampled_from(list(ImageFormat)), st.integers(1, 100))
@settings(max_examples=50, deadline=None)
def test_image_request_round_trip_and_canonical(common, frame_index, image_format, quality):
    data = encode(ImageRequest(**common, frame=frame_index, image_format=image_format, quality=quality))
    out = decode(data)
    assert (out.frame, out.image_format, out.quality) == (frame_index, image_format, quality)
    assert encode(out) == data


@given(headers(), uint32, st.integers(8, 64), st.integers(8, 40), st.booleans(),
       st.sampled_from(list(ImageFormat)), st.integers(50, 95))
@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.too_slow])
def test_image_reply_round_trip(common, frame_index, width, height, color, image_format, quality):
    image = smooth_image(width, height, color)
    message = ImageReply(**common, frame=frame_index, image=image, image_format=image_format, quality=quality)
    data = encode(message)
    out = decode(data)
    assert isinstance(out, ImageReply)
    assert out.image.shape == image.shape and out.image.dtype == np.uint8
    assert (out.image_format, out.quality, out.frame) == (image_format, quality, frame_index)
    assert out.compressed == message.compressed
    assert encode(out) == data  # the received stream is kept, never recompressed
    assert psnr_db(out.image, image) > 25.0


def test_image_reply_colour_order_is_rgb():
    image = np.zeros((16, 16, 3), np.uint8)
    image[..., 0] = 250  # pure red in RGB
    out = decode(encode(ImageReply(robot="r0", frame=0, image=image, quality=95)))
    assert out.image[..., 0].mean() > 200 and out.image[..., 2].mean() < 50


@given(headers(), st.integers(0, 2**32 - 1), st.booleans(), poses(100.0, 3.1), st.integers(0, 6), st.integers(0, 99))
@settings(max_examples=60, deadline=None)
def test_map_update_round_trip(common, version, anchored, world_from_origin, n_poses, seed):
    rng = np.random.default_rng(seed)
    frames = np.sort(rng.choice(10_000, n_poses, replace=False))
    world_from_cam = np.array([se3_from_vec6(np.r_[rng.normal(size=3) * 50, rng.normal(size=3) * 0.5])
                               for _ in range(n_poses)]).reshape(n_poses, 4, 4)
    message = MapUpdate(**common, version=version, anchored=anchored, world_from_origin=world_from_origin,
                        frames=frames, world_from_cam=world_from_cam)
    data = encode(message)
    assert len(data) == HEADER_BYTES + len(common["robot"]) + 57 + 52 * n_poses
    out = decode(data)
    assert (out.version, out.anchored) == (version, anchored)
    np.testing.assert_array_equal(out.frames, frames)
    assert np.allclose(out.world_from_origin, world_from_origin, atol=1e-9)
    assert np.allclose(out.world_from_cam, world_from_cam, atol=1e-9)


@given(headers(), st.integers(1, 2**32 - 1), st.booleans(), st.booleans(), st.one_of(st.none(), poses(100.0, 3.1)),
       st.lists(st.integers(1, 70_000), min_size=0, max_size=12), st.integers(0, 2**31))
@settings(max_examples=150, deadline=None)
def test_map_delta_round_trip(common, version, full, anchored, origin, steps, seed):
    rng = np.random.default_rng(seed)
    if full and origin is None:
        origin = np.eye(4)
    frames = int(rng.integers(0, 1000)) + np.concatenate([[0], np.cumsum(steps)]).astype(np.int64)[: len(steps)]
    n = len(frames)
    wide = rng.random(n) < 0.3
    quantized = rng.integers(-32767, 32768, (n, 6))
    quantized[:, 3:] //= 20  # rotation vectors within pi at the default 5e-5 rad step
    quantized[wide] = 0
    absolute = np.array([se3_from_vec6(np.r_[rng.normal(size=3) * 500, rng.normal(size=3) * 0.5])
                         for _ in range(int(wide.sum()))]).reshape(-1, 4, 4)
    message = MapDelta(**common, version=version, base_version=0 if full else version - 1, full=full, anchored=anchored,
                       world_from_origin=origin, frames=frames, quantized=quantized, wide=wide,
                       wide_world_from_cam=absolute)
    data = encode(message)
    wide_deltas = bool(n > 1 and np.diff(frames).max() > 65535)
    expected = 52 + (48 if origin is not None else 0) + (
        (4 + (n - 1) * (4 if wide_deltas else 2) + (n + 7) // 8 + 12 * (n - wide.sum()) + 48 * wide.sum()) if n else 0)
    assert len(data) == expected + len(common["robot"]) - 2
    assert data[2] == 3 == TYPE_VERSIONS[MessageType.MAP_DELTA]
    out = decode(data)
    assert isinstance(out, MapDelta) and (out.version, out.base_version, out.full, out.anchored) == (
        version, message.base_version, full, anchored)
    np.testing.assert_array_equal(out.frames, frames)
    np.testing.assert_array_equal(out.quantized, quantized)
    np.testing.assert_array_equal(out.wide, wide)
    assert np.allclose(out.wide_world_from_cam, absolute, atol=1e-9)
    assert (out.world_from_origin is None) == (origin is None)
    if origin is not None:
        assert np.allclose(out.world_from_origin, origin, atol=1e-9)
    assert (out.translation_step_m, out.rotation_step_rad) == (message.translation_step_m, message.rotation_step_rad)
    if origin is None and not wide.any():  # canonical; float64 poses go through a rotation matrix and back
        assert encode(out) == data
    relative = out.relative_vec6s()
    assert np.isnan(relative[wide]).all() and np.allclose(relative[~wide, :3], quantized[~wide, :3] * np.float32(0.002))


@given(headers(), uint32)
@settings(max_examples=30, deadline=None)
def test_map_request_round_trip(common, held):
    data = encode(MapRequest(**common, held_version=held))
    assert len(data) == HEADER_BYTES + len(common["robot"]) + 4 and data[2] == 3
    out = decode(data)
    assert isinstance(out, MapRequest) and out.held_version == held and encode(out) == data


def test_a_version_2_decoder_refuses_the_version_3_types(monkeypatch):
    import dslam.comm.messages as messages

    delta = encode(MapDelta(robot="r0", version=2, base_version=1))
    request = encode(MapRequest(robot="r0", held_version=1))
    monkeypatch.setattr(messages, "SUPPORTED_VERSIONS", frozenset({1, 2}))
    for data in (delta, request):
        with pytest.raises(UnsupportedVersion, match=r"wire version 3 \(this decoder reads \[1, 2\]\)"):
            decode(data)
    assert isinstance(decode(encode(Ack(robot="r0", acked_seq=1))), Ack)  # the older types still read


@pytest.mark.parametrize("build, error, words", [
    (lambda: MapDelta(robot="r0", version=3, base_version=3), InvalidField, "not after base_version"),
    (lambda: MapDelta(robot="r0", version=3, full=True), InvalidField, "carries world_from_origin"),
    (lambda: MapDelta(robot="r0", version=3, base_version=1, full=True, world_from_origin=np.eye(4)), InvalidField,
     "base_version 0"),
    (lambda: MapDelta(robot="r0", version=3, base_version=1, frames=[4, 4], quantized=np.zeros((2, 6))), InvalidField,
     "increasing"),
    (lambda: MapDelta(robot="r0", version=3, base_version=1, frames=[4], quantized=np.zeros((2, 6), int)), InvalidField,
     "(1, 6)"),
    (lambda: MapDelta(robot="r0", version=3, base_version=1, frames=[4], quantized=[[40000, 0, 0, 0, 0, 0]]),
     InvalidField, "int16"),
    (lambda: MapDelta(robot="r0", version=3, base_version=1, frames=[4], quantized=[[0, 0, 0, 30000, 30000, 0]],
                      rotation_step_rad=1e-4), InvalidField, "angle"),
    (lambda: MapDelta(robot="r0", version=3, base_version=1, frames=[4], quantized=[[1, 0, 0, 0, 0, 0]],
                      wide=np.array([True]), wide_world_from_cam=[np.eye(4)]), InvalidField, "rows of wide entries"),
    (lambda: MapDelta(robot="r0", version=3, base_version=1, frames=[4], quantized=[[0] * 6], wide=np.array([True])),
     InvalidField, "1 wide entries"),
    (lambda: MapDelta(robot="r0", version=3, base_version=1, translation_step_m=0.0), InvalidField,
     "translation_step_m"),
    (lambda: MapDelta(robot="r0", version=3, base_version=1, rotation_step_rad=float("nan")), NonFiniteValue,
     "rotation_step_rad"),
    (lambda: MapRequest(robot="r0", held_version=-1), InvalidField, "held_version"),
])
def test_invalid_map_deltas_cannot_be_built(build, error, words):
    with pytest.raises(error) as info:
        build()
    assert words in str(info.value), str(info.value)


def delta_payload(flags: int = 1, version: int = 5, base: int = 4, steps=(0.002, 5e-5), origin=None, count=None,
                  frames=(), wide_bits: bytes | None = None, rows=None, wide_vec6s=None, delta_dtype="<u2") -> bytes:
    frames = list(frames)
    n = len(frames) if count is None else count
    out = struct.pack("<IIBff", version, base, flags, *steps)
    if origin is not None:
        out += vec6_bytes(origin, "<f8")
    out += struct.pack("<I", n)
    if frames:
        out += struct.pack("<I", frames[0]) + np.diff(frames).astype(delta_dtype).tobytes()
        out += bytes((len(frames) + 7) // 8) if wide_bits is None else wide_bits
        out += np.asarray(rows if rows is not None else np.zeros((len(frames), 6)), "<i2").tobytes()
        if wide_vec6s is not None:
            out += vec6_bytes(wide_vec6s, "<f8")
    return out


DELTA = int(MessageType.MAP_DELTA)
DELTA_REJECTIONS = [
    (frame(DELTA, delta_payload(flags=0x11), version=3, frame_index=0), InvalidField, "unknown flag bits"),
    (frame(DELTA, delta_payload(frames=[3, 5]), version=2, frame_index=0), UnsupportedVersion, "version 3"),
    (frame(DELTA, delta_payload(frames=[3, 5]), version=3, frame_index=7), InvalidField, "frame 7 must be 0"),
    (frame(DELTA, delta_payload(frames=[3, 5])[:-1], version=3, frame_index=0), TruncatedMessage, "quantized entries"),
    (frame(DELTA, delta_payload(frames=[3, 5]) + b"\0", version=3, frame_index=0), LengthMismatch, "MapDelta"),
    (frame(DELTA, delta_payload(frames=[3, 3]), version=3, frame_index=0), InvalidField, "delta 0"),
    (frame(DELTA, delta_payload(count=30_000), version=3, frame_index=0), OversizedMessage, "30000 entries"),
    (frame(DELTA, delta_payload(frames=[3, 5], wide_bits=b"\x04"), version=3, frame_index=0), InvalidField,
     "bits set after the last of 2 entries"),
    (frame(DELTA, delta_payload(frames=[3, 5], wide_bits=b"\x02", rows=np.zeros((1, 6)),
                                wide_vec6s=[0, np.nan, 0, 0, 0, 0]), version=3, frame_index=0), NonFiniteValue,
     "wide_world_from_cam[0] (frame 5)"),
    (frame(DELTA, delta_payload(frames=[3, 5], wide_bits=b"\x02", rows=np.zeros((1, 6)),
                                wide_vec6s=[0, 0, 0, 4.0, 0, 0]), version=3, frame_index=0), InvalidField, "angle"),
    (frame(DELTA, delta_payload(steps=(np.inf, 5e-5)), version=3, frame_index=0), NonFiniteValue, "translation_step_m"),
    (frame(DELTA, delta_payload(steps=(0.002, -1.0)), version=3, frame_index=0), InvalidField, "rotation_step_rad"),
    (frame(DELTA, delta_payload(frames=[3], rows=[[0, 0, 0, -32768, 0, 0]]), version=3, frame_index=0), InvalidField,
     "int16"),
    (frame(DELTA, delta_payload(frames=[3], rows=[[0, 0, 0, 32767, 32767, 0]], steps=(0.002, 1e-4)), version=3,
           frame_index=0), InvalidField, "MapDelta.quantized (frame 3)"),
    (frame(DELTA, delta_payload(frames=[3], rows=[[32767, 0, 0, 0, 0, 0]], steps=(1e3, 5e-5)), version=3,
           frame_index=0), InvalidField, "translation"),
    (frame(DELTA, delta_payload(flags=5, origin=[0, 0, np.inf, 0, 0, 0]), version=3, frame_index=0), NonFiniteValue,
     "world_from_origin"),
    (frame(DELTA, delta_payload(flags=3), version=3, frame_index=0), InvalidField, "base_version 0"),
    (frame(DELTA, delta_payload(flags=3, base=0), version=3, frame_index=0), InvalidField, "carries world_from_origin"),
    (frame(DELTA, delta_payload(base=5), version=3, frame_index=0), InvalidField, "not after base_version"),
    (frame(DELTA, delta_payload(frames=[2**32 - 3, 2**32 + 2], delta_dtype="<u4", flags=9), version=3, frame_index=0),
     InvalidField, "beyond"),
    (frame(int(MessageType.MAP_REQUEST), b"\0\0\0", version=3, frame_index=0), TruncatedMessage, "held_version"),
]


def test_well_formed_raw_delta_decodes():
    data = frame(DELTA, delta_payload(flags=9, frames=[3, 70_003], wide_bits=b"\x01", rows=[[0, 0, 500, 0, 20, 0]],
                                      wide_vec6s=[1, 2, 3, 0, 0, 0.5], delta_dtype="<u4"), version=3, frame_index=0)
    out = decode(data)
    assert isinstance(out, MapDelta) and out.frames.tolist() == [3, 70_003] and out.wide.tolist() == [True, False]
    assert out.quantized[1].tolist() == [0, 0, 500, 0, 20, 0] and np.allclose(out.wide_world_from_cam[0][:3, 3], [1, 2, 3])


@pytest.mark.parametrize("data, error, words", DELTA_REJECTIONS, ids=[f"{e.__name__}:{w}" for _, e, w in DELTA_REJECTIONS])
def test_delta_rejections_name_what_was_wrong(data, error, words):
    with pytest.raises(error) as info:
        decode(data)
    assert words in str(info.value), str(info.value)


def test_every_prefix_of_a_delta_is_truncated():
    data = encode(MapDelta(robot="r0", version=4, base_version=2, world_from_origin=np.eye(4), frames=[3, 9],
                           quantized=[[1, 2, 3, 4, 5, 6], [0] * 6], wide=np.array([False, True]),
                           wide_world_from_cam=[np.eye(4)]))
    for n in range(len(data)):
        with pytest.raises(TruncatedMessage):
            decode(data[:n])


# ---------------------------------------------------------------------------------------------
# join (wire version 4)

JOIN = int(MessageType.JOIN)


def join_payload(fx=352.2, fy=305.9, cx=297.2, cy=78.5, width=608, height=160, baseline_m=0.54) -> bytes:
    return struct.pack("<ddddHHd", fx, fy, cx, cy, width, height, baseline_m)


@st.composite
def cameras(draw):
    width, height = draw(st.integers(1, 4096)), draw(st.integers(1, 4096))
    focal = st.floats(1e-3, 1e5, allow_nan=False)
    return dict(fx=draw(focal), fy=draw(focal), cx=draw(st.floats(-0.5, width - 0.5)),
                cy=draw(st.floats(-0.5, height - 0.5)), width=width, height=height,
                baseline_m=draw(st.one_of(st.just(0.0), st.floats(0.0, 100.0))))


@given(headers(), cameras())
@settings(max_examples=80, deadline=None)
def test_join_round_trip(common, camera):
    data = encode(Join(**common, **camera))
    assert len(data) == HEADER_BYTES + len(common["robot"]) + 44 and data[2] == 4 and data[3] == 11
    out = decode(data)
    assert isinstance(out, Join) and encode(out) == data
    assert {name: getattr(out, name) for name in camera} == camera  # float64 on the wire: exact


def test_join_of_a_camera_and_back():
    from dslam.geometry import PinholeCamera

    camera = PinholeCamera(718.856, 718.856, 607.1928, 185.2157, 1241, 376).scaled(608, 160)
    join = Join.of("r0", camera, 0.537, time_s=2.0)
    out = decode(encode(join))
    assert out.camera() == camera and out.baseline_m == 0.537 and out.seq == 0
    assert len(encode(join)) == 75


def test_a_version_3_decoder_refuses_the_join(monkeypatch):
    import dslam.comm.messages as messages

    data = encode(Join(robot="r0", fx=300.0, fy=300.0, cx=300.0, cy=80.0, width=608, height=160))
    monkeypatch.setattr(messages, "SUPPORTED_VERSIONS", frozenset({1, 2, 3}))
    with pytest.raises(UnsupportedVersion, match=r"wire version 4 \(this decoder reads \[1, 2, 3\]\)"):
        decode(data)
    assert isinstance(decode(encode(MapRequest(robot="r0", held_version=1))), MapRequest)  # the older types still read


def test_the_join_travels_under_version_4_only():
    data = bytearray(encode(Join(robot="r0", fx=300.0, fy=300.0, cx=300.0, cy=80.0, width=608, height=160)))
    data[2] = 3
    with pytest.raises(UnsupportedVersion, match="Join: travels as wire version 4, got version 3"):
        decode(reframe(bytes(data)))


_GOOD_JOIN = dict(fx=300.0, fy=300.0, cx=300.0, cy=80.0, width=608, height=160, baseline_m=0.5)


@pytest.mark.parametrize("change, error, words", [
    ({"fx": 0.0}, InvalidField, "Join.fx: focal length 0.0 px outside (0, 100000]"),
    ({"fy": -3.0}, InvalidField, "Join.fy: focal length"),
    ({"fx": 2e5}, InvalidField, "Join.fx"),
    ({"fx": float("nan")}, NonFiniteValue, "Join.fx"),
    ({"cy": float("inf")}, NonFiniteValue, "Join.cy"),
    ({"cx": 608.0}, InvalidField, "Join.cx: principal point 608.0 px outside the image [-0.5, 607.5]"),
    ({"cy": -1.0}, InvalidField, "Join.cy"),
    ({"width": 0}, InvalidField, "Join.width: 0 outside [1, 4096]"),
    ({"height": 5000}, InvalidField, "Join.height"),
    ({"width": 608.0}, InvalidField, "Join.width: expected an integer"),
    ({"baseline_m": -0.1}, InvalidField, "Join.baseline_m: -0.1 m outside [0, 100] (0: monocular)"),
    ({"baseline_m": float("nan")}, NonFiniteValue, "Join.baseline_m"),
    ({"fx": "300"}, InvalidField, "Join.fx: expected a number"),
])
def test_invalid_joins_cannot_be_built_or_decoded(change, error, words):
    with pytest.raises(error) as info:
        Join(robot="r0", **{**_GOOD_JOIN, **change})
    assert words in str(info.value), str(info.value)
    if isinstance(change.get("width", 1), int) and isinstance(change.get("fx", 1.0), float) \
            and 0 <= change.get("width", 1) <= 65535 and 0 <= change.get("height", 1) <= 65535:
        with pytest.raises(error) as info:  # the same values arriving on the wire
            decode(frame(JOIN, join_payload(**{**_GOOD_JOIN, **change}), version=4, frame_index=0, seq=0))
        assert words in str(info.value), str(info.value)


def test_join_framing_rejections():
    assert isinstance(decode(frame(JOIN, join_payload(), version=4, frame_index=0)), Join)
    with pytest.raises(TruncatedMessage, match="camera"):
        decode(frame(JOIN, join_payload()[:-1], version=4, frame_index=0))
    with pytest.raises(LengthMismatch, match="Join"):
        decode(frame(JOIN, join_payload() + b"\0", version=4, frame_index=0))
    with pytest.raises(InvalidField, match="frame 3 must be 0"):
        decode(frame(JOIN, join_payload(), version=4, frame_index=3))
    data = encode(Join(robot="r0", **_GOOD_JOIN))
    for n in range(len(data)):
        with pytest.raises(TruncatedMessage):
            decode(data[:n])


@given(headers(), uint32, uint32)
@settings(max_examples=50, deadline=None)
def test_ack_and_heartbeat_round_trip(common, number, frame_index):
    for message in (Ack(**common, acked_seq=number), Heartbeat(**common, frame=frame_index, last_seq=number),
                    Heartbeat(**common, frame=frame_index, last_seq=number, finished=True)):
        data = encode(message)
        out = decode(data)
        assert type(out) is type(message)
        assert (out.robot, out.seq, out.time_s, out.header_frame) == (
            message.robot, message.seq, message.time_s, message.header_frame)
        assert encode(out) == data
        if isinstance(message, Heartbeat):
            assert out.finished == message.finished


def test_heartbeat_flags_are_strict():
    heartbeat_type = int(MessageType.HEARTBEAT)
    assert decode(frame(heartbeat_type, struct.pack("<IB", 5, 1))).finished is True
    assert decode(frame(heartbeat_type, struct.pack("<IB", 5, 0))).finished is False
    with pytest.raises(InvalidField, match="unknown bits"):
        decode(frame(heartbeat_type, struct.pack("<IB", 5, 0x81)))


def test_header_names_type_and_robot():
    data = encode(Heartbeat(robot="scout-7", seq=12, frame=40, time_s=4.0, last_seq=11))
    header = decode_header(data)
    assert header.message_type is MessageType.HEARTBEAT
    assert (header.robot, header.seq, header.frame, header.time_s) == ("scout-7", 12, 40, 4.0)
    assert header.payload_offset == HEADER_BYTES + len("scout-7")


# ---------------------------------------------------------------------------------------------
# invalid messages cannot be built


@pytest.mark.parametrize(
    "build, error, words",
    [
        (lambda: Ack(robot="R0", acked_seq=1), InvalidField, "robot"),
        (lambda: Ack(robot="", acked_seq=1), InvalidField, "robot"),
        (lambda: Ack(robot="a" * 33, acked_seq=1), InvalidField, "robot"),
        (lambda: Ack(robot="r0", seq=-1, acked_seq=1), InvalidField, "seq"),
        (lambda: Ack(robot="r0", seq=2**32, acked_seq=1), InvalidField, "seq"),
        (lambda: Ack(robot="r0", time_s=float("nan"), acked_seq=1), NonFiniteValue, "time_s"),
        (lambda: Ack(robot="r0", time_s=-1.0, acked_seq=1), InvalidField, "time_s"),
        (lambda: Odometry(robot="r0", frame=0, cam_prev_from_cam=np.full((4, 4), np.nan)), NonFiniteValue,
         "cam_prev_from_cam"),
        (lambda: Odometry(robot="r0", frame=0, cam_prev_from_cam=2 * np.eye(4)), InvalidField, "rigid"),
        (lambda: Odometry(robot="r0", frame=0, cam_prev_from_cam=np.eye(3)), InvalidField, "(4, 4)"),
        (lambda: Odometry(robot="r0", frame=-1, cam_prev_from_cam=np.eye(4)), InvalidField, "frame"),
        (lambda: PlaceCode(robot="r0", frame=0, code=np.array([1.0, np.inf])), NonFiniteValue, "code"),
        (lambda: PlaceCode(robot="r0", frame=0, code=np.zeros((2, 2))), InvalidField, "code"),
        (lambda: PlaceCode(robot="r0", frame=0, code=np.array([1e6])), InvalidField, "float16"),
        (lambda: PlaceCode(robot="r0", frame=0, code=np.ones(3), encoding=9), InvalidField, "encoding"),
        (lambda: ImageRequest(robot="r0", frame=0, quality=0), InvalidField, "quality"),
        (lambda: ImageReply(robot="r0", frame=0, image=np.zeros((8, 8, 4), np.uint8)), InvalidField, "image"),
        (lambda: ImageReply(robot="r0", frame=0, image=np.zeros((8, 8), np.float32)), InvalidField, "image"),
        (lambda: MapUpdate(robot="r0", version=1, anchored=True, world_from_origin=np.eye(4),
                           frames=np.array([3, 2]), world_from_cam=np.stack([np.eye(4)] * 2)),
         InvalidField, "increasing"),
        (lambda: MapUpdate(robot="r0", version=1, anchored=True, world_from_origin=np.eye(4),
                           frames=np.array([1]), world_from_cam=np.zeros((2, 4, 4))), InvalidField, "world_from_cam"),
    ],
)
def test_invalid_messages_cannot_be_built(build, error, words):
    with pytest.raises(error, match=None) as info:
        build()
    assert words in str(info.value)
    assert isinstance(info.value, MessageError) and isinstance(info.value, ValueError)


# ---------------------------------------------------------------------------------------------
# every rejection, with a message naming what was wrong

ODOM_PAYLOAD = b"\x00" + vec6_bytes([0.1, 0, 1.0, 0, 0.01, 0])


def test_well_formed_raw_frame_decodes():
    out = decode(frame(MessageType.ODOMETRY, ODOM_PAYLOAD))
    assert isinstance(out, Odometry) and out.frame == 3 and np.isclose(out.cam_prev_from_cam[2, 3], 1.0)


def test_every_prefix_is_truncated():
    data = encode(Odometry(robot="r0", frame=1, cam_prev_from_cam=np.eye(4), world_from_cam=np.eye(4)))
    for n in range(len(data)):
        with pytest.raises(TruncatedMessage):
            decode(data[:n])


REJECTIONS = [
        (frame(MessageType.ODOMETRY, ODOM_PAYLOAD, magic=b"XS"), BadMagic, "magic"),
        (frame(MessageType.ODOMETRY, ODOM_PAYLOAD, version=2), UnsupportedVersion, "version 2"),
        (frame(99, ODOM_PAYLOAD), UnknownMessageType, "type 99"),
        (frame(0, ODOM_PAYLOAD), UnknownMessageType, "type 0"),
        (frame(MessageType.ODOMETRY, ODOM_PAYLOAD) + b"\x00", LengthMismatch, "after the declared end"),
        (frame(MessageType.ODOMETRY, ODOM_PAYLOAD + b"\x00"), LengthMismatch, "Odometry: payload is 26 bytes"),
        (frame(MessageType.ODOMETRY, ODOM_PAYLOAD[:-1]), TruncatedMessage, "Odometry"),
        (frame(MessageType.ODOMETRY, b"\x02" + ODOM_PAYLOAD[1:]), InvalidField, "flag"),
        (frame(MessageType.ODOMETRY, b"\x00" + vec6_bytes([0, np.nan, 0, 0, 0, 0])), NonFiniteValue,
         "cam_prev_from_cam"),
        (frame(MessageType.ODOMETRY, b"\x00" + vec6_bytes([0, 0, 0, np.inf, 0, 0])), NonFiniteValue, "non-finite"),
        (frame(MessageType.ODOMETRY, b"\x01" + vec6_bytes(np.zeros(6)) + vec6_bytes([np.nan] * 6, "<f8")),
         NonFiniteValue, "world_from_cam"),
        (frame(MessageType.ODOMETRY, b"\x00" + vec6_bytes([0, 0, 0, 4.0, 0, 0])), InvalidField, "angle"),
        (frame(MessageType.ODOMETRY, b"\x00" + vec6_bytes([1e9, 0, 0, 0, 0, 0])), InvalidField, "translation"),
        (frame(MessageType.ODOMETRY, ODOM_PAYLOAD, robot=b"Robot"), InvalidField, "robot"),
        (frame(MessageType.ODOMETRY, ODOM_PAYLOAD, robot=b"r\xff"), InvalidField, "robot"),
        (frame(MessageType.ODOMETRY, ODOM_PAYLOAD, robot=b""), InvalidField, "robot id length 0"),
        (frame(MessageType.ODOMETRY, ODOM_PAYLOAD, robot=b"a" * 33), InvalidField, "robot id length 33"),
        (frame(MessageType.ODOMETRY, ODOM_PAYLOAD, time_s=float("nan")), NonFiniteValue, "time_s"),
        (frame(MessageType.ODOMETRY, ODOM_PAYLOAD, time_s=float("-inf")), NonFiniteValue, "time_s"),
        (frame(MessageType.ACK, struct.pack("<I", 5), frame_index=4), InvalidField, "frame 4 must be 0"),
        (frame(MessageType.PLACE_CODE, struct.pack("<BH", 3, 2) + b"\x00" * 4), InvalidField, "encoding"),
        (frame(MessageType.PLACE_CODE, struct.pack("<BH", 1, 0)), InvalidField, "dimension 0"),
        (frame(MessageType.PLACE_CODE, struct.pack("<BH", 1, 2) + struct.pack("<ee", 1.0, np.nan)),
         NonFiniteValue, "PlaceCode.code"),
        (frame(MessageType.PLACE_CODE, struct.pack("<BH", 1, 2) + struct.pack("<ee", np.inf, 0.0)),
         NonFiniteValue, "PlaceCode.code"),
        (frame(MessageType.PLACE_CODE, struct.pack("<BHf", 2, 2, np.nan) + b"\x01\x02"), NonFiniteValue, "scale"),
        (frame(MessageType.PLACE_CODE, struct.pack("<BHf", 2, 2, -1.0) + b"\x01\x02"), InvalidField, "scale"),
        (frame(MessageType.PLACE_CODE, struct.pack("<BHf", 2, 2, 3e38) + b"\x7f\x02"), NonFiniteValue, "code"),
        (frame(MessageType.PLACE_CODE, struct.pack("<BH", 1, 4) + b"\x00" * 4), TruncatedMessage, "float16"),
        (frame(MessageType.IMAGE_REQUEST, struct.pack("<BB", 3, 50)), InvalidField, "image_format"),
        (frame(MessageType.IMAGE_REQUEST, struct.pack("<BB", 1, 101)), InvalidField, "quality"),
        (frame(MessageType.IMAGE_REPLY, struct.pack("<BBHHB", 1, 75, 16, 16, 2) + b"x"), InvalidField, "channels"),
        (frame(MessageType.IMAGE_REPLY, struct.pack("<BBHHB", 1, 75, 16, 0, 1) + b"x"), InvalidField, "empty"),
        (frame(MessageType.IMAGE_REPLY, struct.pack("<BBHHB", 1, 75, 16, 16, 1)), TruncatedMessage, "no compressed"),
        (frame(MessageType.IMAGE_REPLY, struct.pack("<BBHHB", 1, 75, 16, 16, 1) + b"not a jpeg"), ImageDecodeError,
         "JPEG"),
        (frame(MessageType.IMAGE_REPLY, struct.pack("<BBHHB", 1, 75, 60000, 60000, 3) + b"x"), OversizedMessage,
         "60000x60000"),
        (frame(MessageType.MAP_UPDATE, struct.pack("<IB", 1, 4) + vec6_bytes(np.zeros(6), "<f8") + b"\0" * 4,
               frame_index=0),
         InvalidField, "flag"),
        (frame(MessageType.MAP_UPDATE, struct.pack("<IB", 1, 1) + vec6_bytes(np.zeros(6), "<f8")
               + struct.pack("<I", 2) + (struct.pack("<I", 5) + vec6_bytes(np.zeros(6), "<f8")) * 2, frame_index=0),
         InvalidField, "increasing"),
        (frame(MessageType.MAP_UPDATE, struct.pack("<IB", 1, 1) + vec6_bytes(np.zeros(6), "<f8")
               + struct.pack("<I", 3) + struct.pack("<I", 5) + vec6_bytes(np.zeros(6), "<f8"), frame_index=0),
         TruncatedMessage, "3 poses"),
        (frame(MessageType.MAP_UPDATE, struct.pack("<IB", 1, 1) + vec6_bytes(np.zeros(6), "<f8")
               + struct.pack("<I", 1) + struct.pack("<I", 5) + vec6_bytes([0, 0, 0, np.nan, 0, 0], "<f8"),
               frame_index=0),
         NonFiniteValue, "frame 5"),
        (frame(MessageType.MAP_UPDATE, struct.pack("<IB", 1, 1) + vec6_bytes([np.inf, 0, 0, 0, 0, 0], "<f8")
               + struct.pack("<I", 0), frame_index=0), NonFiniteValue, "world_from_origin"),
]


@pytest.mark.parametrize("data, error, words", REJECTIONS, ids=[f"{e.__name__}:{w}" for _, e, w in REJECTIONS])
def test_rejections_name_what_was_wrong(data, error, words):
    with pytest.raises(error) as info:
        decode(data)
    assert words in str(info.value), str(info.value)
    assert type(info.value).reason == info.value.reason


def test_checksum_catches_every_single_bit_flip_after_the_crc():
    data = encode(PlaceCode(robot="r0", seq=3, frame=9, code=np.linspace(-1, 1, 32)))
    for byte in range(HEADER_BYTES, len(data)):
        for bit in (0, 5):
            corrupted = bytearray(data)
            corrupted[byte] ^= 1 << bit
            with pytest.raises(ChecksumMismatch, match="CRC-32"):
                decode(bytes(corrupted))


def test_checksum_covers_the_header_fields():
    data = bytearray(encode(Heartbeat(robot="r0", seq=3, frame=9, last_seq=2)))
    data[5] ^= 1  # the sequence number
    with pytest.raises(ChecksumMismatch):
        decode(bytes(data))


def test_limits_are_configurable():
    code = PlaceCode(robot="r0", frame=0, code=np.ones(512))
    data = encode(code)
    decode(data)
    with pytest.raises(OversizedMessage, match="dimension 512"):
        decode(data, DecodeLimits(max_code_dim=256))
    with pytest.raises(OversizedMessage, match="exceed the limit of 100"):
        decode(data, DecodeLimits(max_message_bytes=100))
    update = MapUpdate(robot="r0", version=1, anchored=True, world_from_origin=np.eye(4), frames=np.arange(5),
                       world_from_cam=np.stack([np.eye(4)] * 5))
    with pytest.raises(OversizedMessage, match="5 poses"):
        decode(encode(update), DecodeLimits(max_map_poses=4))
    image = encode(ImageReply(robot="r0", frame=0, image=smooth_image(64, 32, False)))
    with pytest.raises(OversizedMessage, match="64x32"):
        decode(image, DecodeLimits(max_image_width=32))


def test_declared_payload_beyond_the_limit_is_oversized_before_reading_it():
    head = struct.pack("<2sBBBIIdII", b"DS", 1, MessageType.IMAGE_REPLY, 2, 0, 0, 0.0, 2**31, 0)
    with pytest.raises(OversizedMessage, match="declares"):
        decode(head + b"r0")


def test_image_stream_must_match_its_declared_size():
    stream = cv2.imencode(".jpg", smooth_image(32, 16, False))[1].tobytes()
    with pytest.raises(ImageDecodeError, match="32x16, declared 40x16"):
        decode(frame(MessageType.IMAGE_REPLY, struct.pack("<BBHHB", 1, 75, 40, 16, 1) + stream))
    # declared WebP, sent JPEG
    with pytest.raises(ImageDecodeError, match="WEBP"):
        decode(frame(MessageType.IMAGE_REPLY, struct.pack("<BBHHB", 2, 75, 32, 16, 1) + stream))


@pytest.mark.parametrize("width, height, words", [(5000, 3000, "5000x3000, declared 32x16"),
                                                   (60000, 60000, "DecompressionBombError")])
def test_image_claiming_a_huge_size_is_never_decompressed(width, height, words):
    """A JPEG whose frame header claims a huge size is refused from its header alone."""
    stream = bytearray(cv2.imencode(".jpg", smooth_image(32, 16, False))[1].tobytes())
    sof = stream.index(b"\xff\xc0")
    struct.pack_into(">HH", stream, sof + 5, height, width)  # the SOF0 segment: height, then width
    with pytest.raises(ImageDecodeError, match=words):
        decode(frame(MessageType.IMAGE_REPLY, struct.pack("<BBHHB", 1, 75, 32, 16, 1) + bytes(stream)))


def test_non_bytes_input_is_a_message_error():
    for value in (None, "DS...", 12, [1, 2]):
        with pytest.raises(MessageError):
            decode(value)  # type: ignore[arg-type]


def test_encode_refuses_non_messages():
    with pytest.raises(TypeError):
        encode(Message(robot="r0"))  # the base class has no wire type


# ---------------------------------------------------------------------------------------------
# arbitrary and mutated bytes never crash


def _decode_or_message_error(data: bytes) -> None:
    try:
        out = decode(data)
    except MessageError:
        return
    assert isinstance(out, Message)
    assert decode(encode(out)).TYPE == out.TYPE  # whatever decodes re-encodes


@pytest.mark.filterwarnings("error::RuntimeWarning")  # a numeric warning on bad input counts as a bug
@given(st.binary(max_size=400))
@settings(max_examples=400, deadline=None)
def test_arbitrary_bytes_never_crash(data):
    _decode_or_message_error(data)


@pytest.mark.filterwarnings("error::RuntimeWarning")  # a numeric warning on bad input counts as a bug
@given(st.binary(max_size=120))
@settings(max_examples=300, deadline=None)
def test_bytes_after_a_valid_header_prefix_never_crash(tail):
    for type_byte in range(1, 12):
        for version in (1, 2, 3):
            _decode_or_message_error(b"DS" + bytes([version, type_byte]) + tail)


_CORPUS = sample_messages(np.random.default_rng(123))


@pytest.mark.filterwarnings("error::RuntimeWarning")  # a numeric warning on bad input counts as a bug
@given(st.integers(0, len(_CORPUS) - 1), st.integers(0, 2**32 - 1), st.booleans())
@settings(max_examples=400, deadline=None)
def test_mutated_messages_never_crash(index, seed, refresh_framing):
    rng = np.random.default_rng(seed)
    base = _CORPUS[index]
    data = mutate(base, rng, start=HEADER_BYTES + base[4] if refresh_framing else 0)
    _decode_or_message_error(reframe(data) if refresh_framing else data)


def test_corpus_is_valid_and_covers_every_type():
    decoded = [decode(data) for data in _CORPUS]
    assert {m.TYPE for m in decoded} == set(MessageType)


@pytest.mark.filterwarnings("error::RuntimeWarning")  # a numeric warning on bad input counts as a bug
def test_fuzzer_finds_no_crash_and_reaches_the_payload_decoders():
    report = run_fuzz(3000, seed=5)
    assert report.n_crashes == 0, report.crashes[:3]
    assert report.n_inputs == 3000
    # the reframed inputs get past the checksum into the payload checks
    for reason in ("non_finite", "invalid_field", "bad_image", "length_mismatch", "bad_checksum", "bad_magic"):
        assert report.rejected.get(reason, 0) > 0, (reason, report.rejected)
    assert report.n_accepted > 0


def test_fuzzer_reports_crashes_of_a_broken_target():
    def broken(data: bytes) -> None:
        if len(data) % 2:
            raise IndexError("boom")
        decode(data)

    report = run_fuzz(200, seed=1, target=broken, keep_crashes=3)
    assert report.n_crashes > 0 and len(report.crashes) == 3
    assert "IndexError: boom" in report.crashes[0].error and report.crashes[0].input_hex
