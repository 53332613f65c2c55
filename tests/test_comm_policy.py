"""The sending rules of dslam.comm.policy, without a transport: code gate, odometry batches, ack pacing."""
from __future__ import annotations

import numpy as np
import pytest

from dslam.comm import OdometryBatch, decode, encode
from dslam.comm.policy import (
    AckPacer,
    AckPacerConfig,
    CodeGate,
    CodeGateConfig,
    OdometryBatcher,
    OdometryBatcherConfig,
)
from dslam.geometry import se3_from_vec6

#: The gate's logic is tested at 2 m / 10 degrees (the default before issue 18's validation).
GATE_2M = CodeGateConfig(min_distance_m=2.0, min_rotation_deg=10.0)


def drive(step_m: float, turn_rad: float, frames: int) -> list[np.ndarray]:
    """world_from_cam of a robot moving step_m forward and turning turn_rad (about y) every frame."""
    step = se3_from_vec6(np.array([0.0, 0.0, step_m, 0.0, turn_rad, 0.0]))
    poses = [np.eye(4)]
    for _ in range(frames - 1):
        poses.append(poses[-1] @ step)
    return poses


def sent_frames(gate: CodeGate, poses: list[np.ndarray], code_every: int, code_first: bool = False) -> list[int]:
    out = []
    for frame, pose in enumerate(poses):
        if code_first and frame % code_every == 0:
            out += [f for f, _ in gate.on_code(frame, np.ones(4))]
        out += [f for f, _ in gate.on_pose(frame, pose)]
        if not code_first and frame % code_every == 0:
            out += [f for f, _ in gate.on_code(frame, np.ones(4))]
    return out + [f for f, _ in gate.flush()]


def test_gate_sends_a_code_every_two_metres_of_travel():
    poses = drive(0.55, 0.0, 41)  # 22 m, a code made every frame
    assert sent_frames(CodeGate(GATE_2M), poses, 1) == list(range(0, 41, 4))  # 0.5 m a frame: every 4th frame = 2.2 m


def test_gate_default_is_the_validated_four_metres_or_ten_degrees():
    # chosen on the validation routes (docs/comm.md, "Code gate chosen on validation")
    assert CodeGateConfig() == CodeGateConfig(min_distance_m=4.0, min_rotation_deg=10.0)
    poses = drive(0.55, 0.0, 41)
    assert sent_frames(CodeGate(), poses, 1) == list(range(0, 41, 8))  # every 8th frame = 4.4 m


def test_gate_counts_rotation_on_the_spot():
    poses = drive(0.0, np.radians(2.6), 20)  # turning on the spot, 2.6 degrees a frame
    gate = CodeGate(GATE_2M)
    assert sent_frames(gate, poses, 1) == [0, 4, 8, 12, 16]  # 10.4 degrees
    assert gate.sent == 5 and gate.skipped == 15


def test_gate_stationary_robot_sends_one_code():
    poses = [np.eye(4)] * 30
    assert sent_frames(CodeGate(GATE_2M), poses, 3) == [0]


def test_gate_measures_from_the_last_code_sent_not_the_last_code_made():
    poses = drive(0.3, 0.0, 30)
    # codes every 3 frames (0.9 m): the third code after a sent one is the first 2 m (2.7 m) away
    assert sent_frames(CodeGate(GATE_2M), poses, 3) == [0, 9, 18, 27]


def test_gate_zero_thresholds_send_every_code_and_decisions_do_not_depend_on_arrival_order():
    poses = drive(0.3, 0.01, 30)
    assert sent_frames(CodeGate(CodeGateConfig(0.0, 0.0)), poses, 5) == [0, 5, 10, 15, 20, 25]
    # a code arriving before the pose of its frame waits for it: same decisions as when it comes after
    assert sent_frames(CodeGate(GATE_2M), poses, 1, code_first=True) == sent_frames(CodeGate(GATE_2M), poses, 1)


def test_gate_flush_decides_codes_whose_pose_never_came():
    gate = CodeGate(GATE_2M)
    gate.on_pose(0, np.eye(4))
    assert [f for f, _ in gate.on_code(0, np.ones(2))] == [0]
    assert gate.on_code(7, np.ones(2)) == []  # frame 7's pose not known yet
    far = se3_from_vec6(np.array([0.0, 0.0, 5.0, 0.0, 0.0, 0.0]))
    gate.on_pose(1, far)
    assert [f for f, _ in gate.flush()] == [7]  # decided with the latest pose (5 m away)


@pytest.mark.parametrize("kwargs", [{"min_distance_m": -1.0}, {"min_rotation_deg": float("nan")}])
def test_gate_config_is_checked(kwargs):
    with pytest.raises(ValueError, match="CodeGateConfig"):
        CodeGateConfig(**kwargs)


def test_batcher_closes_at_max_frames_or_span():
    batcher = OdometryBatcher(OdometryBatcherConfig(max_frames=10, max_span_s=0.5))
    batches = []
    for frame in range(25):  # 20 fps: 10 frames span 0.45 s, so max_frames closes them
        batches += batcher.add(frame, frame * 0.05, np.eye(4), now_s=0.0)
    assert [b.frames for b in batches] == [list(range(10)), list(range(10, 20))]
    assert batcher.flush().frames == list(range(20, 25)) and batcher.flush() is None
    slow = OdometryBatcher(OdometryBatcherConfig(max_frames=10, max_span_s=0.5))
    batches = [b for frame in range(12) for b in slow.add(frame, frame * 0.1, np.eye(4), now_s=0.0)]
    assert [b.frames for b in batches] == [[0, 1, 2, 3, 4, 5], [6, 7, 8, 9, 10, 11]]  # 10 Hz: 0.5 s closes them


def test_batcher_flushes_a_batch_that_waited_on_the_clock_and_splits_at_gaps():
    batcher = OdometryBatcher(OdometryBatcherConfig(max_frames=10, max_span_s=0.5, max_wait_s=0.5))
    assert batcher.add(0, 0.0, np.eye(4), now_s=100.0) == []
    assert batcher.due(100.4) is None
    assert batcher.due(100.5).frames == [0] and len(batcher) == 0
    assert batcher.add(5, 0.25, np.eye(4), now_s=101.0) == []
    closed = batcher.add(70_000, 0.3, np.eye(4), now_s=101.0)  # too far for a uint16 delta
    assert [b.frames for b in closed] == [[5]] and batcher.flush().frames == [70_000]
    batcher.add(3, 0.0, np.eye(4), 0.0)
    with pytest.raises(ValueError, match="after frame"):
        batcher.add(3, 0.0, np.eye(4), 0.0)


def test_batches_become_messages_that_carry_every_frame():
    poses = drive(0.6, 0.02, 23)
    batcher = OdometryBatcher()
    batches = [b for f in range(23) for b in batcher.add(f, f * 0.05, np.linalg.solve(poses[f - 1], poses[f]) if f else
                                                          np.eye(4), now_s=0.0)]
    batches.append(batcher.flush())
    frames = []
    for seq, batch in enumerate(batches, 1):
        out = decode(encode(OdometryBatch.of("r0", seq, batch.frames, batch.times_s, np.stack(batch.cam_prev_from_cam))))
        frames += out.frames.tolist()
        assert np.allclose(out.cam_prev_from_cam, np.stack(batch.cam_prev_from_cam), atol=2e-6)
    assert frames == list(range(23))


def test_ack_pacer():
    pacer = AckPacer(AckPacerConfig(min_interval_s=0.5, max_messages=20))
    assert pacer.should_send("r0", 1, 0, now_s=10.0)  # the first ack goes at once
    pacer.sent("r0", 10.0)
    assert not pacer.should_send("r0", 5, 1, now_s=10.2)  # within the interval, few messages
    assert pacer.should_send("r0", 21, 1, now_s=10.2)  # 20 more messages
    assert pacer.should_send("r0", 5, 1, now_s=10.2, force=True)
    assert pacer.should_send("r0", 5, 1, now_s=10.5)  # the interval has passed
    assert not pacer.should_send("r0", 5, 5, now_s=20.0, force=True)  # nothing new
    assert pacer.should_send("r1", 1, 0, now_s=10.2)  # robots are paced separately
    every = AckPacer(AckPacerConfig(0.0, 1))
    every.sent("r0", 1.0)
    assert every.should_send("r0", 2, 1, now_s=1.0)
    with pytest.raises(ValueError, match="max_messages"):
        AckPacerConfig(max_messages=0)
