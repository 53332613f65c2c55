"""The robots' keyframe VO in the pipeline: bridged frames, the host VO stage protocol (depth jobs
on the accelerator), and the same trajectory as ``dslam vo run``'s offline loop."""
from __future__ import annotations

import numpy as np
import pytest

from dslam.geometry import se3_from_vec6, se3_inverse, vec6_from_se3
from dslam.runtime.pipeline import ArraySource, Pipeline, PipelineConfig, PipelineStages
from dslam.runtime.schedule import SchedulerConfig
from dslam.runtime.stages import keyframe_stages, preprocess_image, vo_stages
from dslam.vo.keyframe import KeyframeTracker, run_keyframe_vo
from test_vo_keyframe import SIZE, _biased_net, _key, _true_depth, drive  # noqa: F401 - the fixture

STEP = np.array([0.0, 0.0, 1.0, 0.0, 0.01, 0.0])


def config(**kwargs) -> PipelineConfig:
    return PipelineConfig(schedule=SchedulerConfig(frame_period_ms=10.0, fixed_n=4, min_samples=1),
                          realtime=False, calibration_runs=0, **kwargs)


class Unreadable:
    """Frames holding their index; ``bad`` frames raise as a corrupt file does."""

    def __init__(self, count, bad):
        self.images = [np.full((4, 6, 3), index, dtype=np.uint8) for index in range(count)]
        self.bad = set(bad)

    def __len__(self):
        return len(self.images)

    def read(self, index):
        if index in self.bad:
            raise ValueError(f"frame{index:06d}.png: cannot decode the image")
        return self.images[index]


def test_unreadable_frames_are_bridged_and_the_next_pair_spans_the_gap():
    pairs = []

    def pose_cnn(previous, current):
        pairs.append((previous, current))
        return STEP * (current - previous)  # the fake net: one STEP per frame apart

    stages = PipelineStages(lambda image: int(image[0, 0, 0]), pose_cnn, lambda x: x, lambda x: np.ones(2))
    report = Pipeline(Unreadable(8, {3, 4}), stages, config()).run()
    assert [frame for frame, _ in report.bridged] == [3, 4]
    assert "cannot decode" in report.bridged[0][1] and report.bridged[0][1].startswith("unreadable")
    assert (2, 5) in pairs and (2, 3) not in pairs
    step = se3_from_vec6(STEP)
    expected = [np.eye(4), step, step @ step]
    expected += [expected[-1] @ step, expected[-1] @ step @ step]  # bridged: the last motion again
    expected.append(expected[2] @ se3_from_vec6(3 * STEP))  # frame 5: frame 2 and the net's answer for (2, 5)
    expected += [expected[5] @ step, expected[5] @ step @ step]
    np.testing.assert_allclose(report.world_from_cam, np.stack(expected), atol=1e-9)


class FakeHost:
    """A HostVO stage that records its calls, asks for depth on every second frame and refuses one."""

    def __init__(self):
        self.keyframes, self.calls, self.depths = [], [], []

    def reset(self):
        self.calls.clear()

    def first(self, network_input, depth):
        self.calls.append(("first", network_input))
        self.depths.append(depth(network_input))
        self.keyframes.append(network_input)
        return np.zeros(6)

    def step(self, prev_input, network_input, answer, depth):
        self.calls.append(("step", prev_input, network_input))
        if network_input % 2 == 0:
            self.depths.append(depth(network_input))
            self.keyframes.append(network_input)
        return 2 * np.asarray(answer)

    def bridge(self, reason):
        self.calls.append(("bridge", reason))
        return np.zeros(6)

    def check(self, image):
        return "black image (test)" if image[0, 0, 0] == 5 else None


def test_host_vo_stage_sees_every_frame_and_its_depth_jobs_run_on_the_accelerator():
    host = FakeHost()
    stages = PipelineStages(lambda image: int(image[0, 0, 0]), lambda a, b: STEP, lambda x: x, lambda x: np.ones(2),
                            host_vo=host, depth_cnn=lambda index: 100 + index)
    outputs = []
    report = Pipeline(Unreadable(8, {3}), stages, config(), on_output=outputs.append).run()
    kinds = [call[0] for call in host.calls]
    assert kinds == ["first", "step", "step", "bridge", "step", "bridge", "step", "step"]
    assert host.calls[4] == ("step", 2, 4) and host.calls[6] == ("step", 4, 6)  # pairs skip the bridged frames
    assert host.depths == [100, 102, 104, 106]
    depth_events = [e for e in report.events if e.job == "depth_cnn"]
    assert [e.frame for e in depth_events] == [0, 2, 4, 6] and {e.thread for e in depth_events} == {"accelerator"}
    assert report.keyframes == (0, 2, 4, 6)
    assert [o.frame for o in outputs if getattr(o, "keyframe", False)] == [0, 2, 4, 6]
    assert [o.frame for o in outputs if getattr(o, "bridged", None)] == [3, 5]
    assert [frame for frame, _ in report.bridged] == [3, 5] and report.bridged[1][1] == "black image (test)"
    with pytest.raises(ValueError, match="depth_cnn"):
        PipelineStages(lambda x: x, lambda a, b: STEP, lambda x: x, lambda x: x, host_vo=host)


def test_pipeline_keyframe_vo_is_dslam_vo_runs(drive):
    """The agents' pipeline and the offline loop of dslam vo run give the same trajectory."""
    _, sequence, depths = drive
    estimate = _biased_net(sequence)

    def pose_cnn(prev, current):  # the "accelerator": the same poor net on the network inputs
        to_image = lambda x: np.clip(np.rint(x[0].transpose(1, 2, 0) * 255.0), 0, 255).astype(np.uint8)  # noqa: E731
        return vec6_from_se3(estimate(to_image(prev), to_image(current)))

    depth, _ = _true_depth(depths)
    base = PipelineStages(lambda image: preprocess_image(image, SIZE), pose_cnn, lambda x: x, lambda x: np.ones(2))
    stages = keyframe_stages(base, sequence.camera, depth)
    images = [sequence.frame(i).left for i in range(len(sequence))]
    report = Pipeline(ArraySource(images), stages, config(max_in_flight=3)).run()
    offline = run_keyframe_vo(sequence, lambda a, b: se3_from_vec6(vec6_from_se3(estimate(a, b))),
                              KeyframeTracker(sequence.camera, depth))
    np.testing.assert_allclose(report.world_from_cam, offline.world_from_cam, atol=1e-6)
    assert list(report.keyframes) == list(np.flatnonzero(offline.keyframe))
    assert stages.description["vo"] == "keyframe"
    with pytest.raises(ValueError, match="already"):
        keyframe_stages(stages, sequence.camera, depth)
    with pytest.raises(ValueError, match="vo must be"):
        vo_stages(base, sequence.camera, vo="magic")
    # the end of the run is within 1 % of the path, as offline
    truth = sequence.poses
    error = np.linalg.norm((se3_inverse(report.world_from_cam[0]) @ report.world_from_cam[-1])[:3, 3] - truth[-1, :3, 3])
    assert error < 0.01 * np.sum(np.linalg.norm(np.diff(truth[:, :3, 3], axis=0), axis=1))
