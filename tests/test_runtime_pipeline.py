"""The four-thread pipeline with fake stages (sleeps, counters), the real-model stages, the timeline
and the benchmark command."""
import argparse
import threading
import time

import numpy as np
import pytest
import torch

from dslam.geometry import se3, se3_from_vec6, so3_exp
from dslam.runtime.pipeline import (
    ArraySource,
    CodeOutput,
    Pipeline,
    PipelineConfig,
    PipelineError,
    PipelineStages,
    PoseOutput,
    build_stages,
    preprocess_image,
    torch_stages,
)
from dslam.runtime.schedule import SchedulerConfig

# every fake frame moves 1 m forward and turns 0.01 rad about y
STEP = np.array([0.0, 0.0, 1.0, 0.0, 0.01, 0.0])


def frames(count: int) -> ArraySource:
    """Tiny images whose pixels hold their frame index."""
    return ArraySource([np.full((4, 6, 3), index, dtype=np.uint8) for index in range(count)])


def fake_stages(pose_ms=0.0, place_ms=0.0, host_ms=0.0, pose_hook=None, place_host_hook=None) -> PipelineStages:
    """Stages that sleep, check their inputs and pass the frame index along."""

    def preprocess(image):
        return int(image[0, 0, 0])

    def pose_cnn(previous, current):
        assert current == previous + 1, f"pose CNN got frames {previous} and {current}"
        if pose_hook is not None:
            pose_hook(current)
        time.sleep(pose_ms / 1e3)
        return STEP

    def place_cnn(current):
        time.sleep(place_ms / 1e3)
        return ("features", current)

    def place_host(features):
        kind, index = features
        assert kind == "features"
        if place_host_hook is not None:
            place_host_hook(index)
        time.sleep(host_ms / 1e3)
        return np.array([index, 1.0])

    return PipelineStages(preprocess, pose_cnn, place_cnn, place_host, {"backend": "fake"})


def config(period_ms=10.0, realtime=False, fixed_n=None, calibration_runs=0, **kwargs) -> PipelineConfig:
    schedule = SchedulerConfig(frame_period_ms=period_ms, fixed_n=fixed_n, min_samples=1, patience=3)
    return PipelineConfig(schedule=schedule, realtime=realtime, calibration_runs=calibration_runs, **kwargs)


def expected_trajectory(count: int, cam0_from_left: np.ndarray = np.eye(4)) -> np.ndarray:
    left = [np.eye(4)]
    for _ in range(count - 1):
        left.append(left[-1] @ se3_from_vec6(STEP))
    return np.stack([cam0_from_left @ pose @ np.linalg.inv(cam0_from_left) for pose in left])


def test_every_frame_gets_its_pose_in_order_and_every_nth_a_code():
    outputs = []
    pipeline = Pipeline(frames(20), fake_stages(pose_ms=1.0), config(fixed_n=3), on_output=outputs.append)
    report = pipeline.run()
    poses = [o for o in outputs if isinstance(o, PoseOutput)]
    codes = [o for o in outputs if isinstance(o, CodeOutput)]
    assert [p.frame for p in poses] == list(range(20))
    assert poses[0].cam_prev_from_cam is None
    np.testing.assert_allclose(poses[5].cam_prev_from_cam, se3_from_vec6(STEP), atol=1e-12)
    np.testing.assert_allclose(report.world_from_cam, expected_trajectory(20), atol=1e-9)
    assert [c.frame for c in codes] == list(range(0, 20, 3)) == list(report.code_frames)
    assert all(c.code[0] == c.frame and c.n == 3 for c in codes)
    assert report.codes.shape == (7, 2) and report.codes.dtype == np.float32
    assert report.late_frames == () and report.frames == 20
    assert np.all(report.pose_out_s >= report.arrival_s)


def test_iterator_yields_what_the_callback_sees():
    seen = []
    pipeline = Pipeline(frames(12), fake_stages(), config(fixed_n=2), on_output=seen.append)
    with pipeline:
        yielded = list(pipeline.outputs())
    assert [(type(o), o.frame) for o in yielded] == [(type(o), o.frame) for o in seen]
    assert sum(isinstance(o, PoseOutput) for o in yielded) == 12
    assert sum(isinstance(o, CodeOutput) for o in yielded) == 6


def test_left_camera_poses_are_reported_for_camera_0():
    cam0_from_left = se3(so3_exp([0.0, 0.0, 0.0]), [0.06, 0.0, 0.0])
    cam0_from_left[:3, :3] = so3_exp([0.0, 0.02, 0.0])
    report = Pipeline(frames(6), fake_stages(), config(fixed_n=1), cam0_from_left=cam0_from_left).run()
    np.testing.assert_allclose(report.world_from_cam, expected_trajectory(6, cam0_from_left), atol=1e-9)


def test_vo_jobs_run_before_place_jobs_that_wait_with_them():
    # The pose CNN of frame 1 holds the accelerator until the host VO has pre-processed frame 4
    # (place frames 0, 2, 4; two place jobs may wait); afterwards pose jobs 2, 3, 4 and place
    # job 2 (perhaps 0 too) all wait, and the pose jobs must go first.
    frame_4_queued = threading.Event()

    def pose_hook(current):
        if current == 1:
            assert frame_4_queued.wait(5.0)
            time.sleep(0.05)

    stages = fake_stages(pose_hook=pose_hook)
    preprocess = stages.preprocess

    def tracking_preprocess(image):
        index = preprocess(image)
        if index == 4:
            frame_4_queued.set()
        return index

    stages = PipelineStages(tracking_preprocess, stages.pose_cnn, stages.place_cnn, stages.place_host)
    report = Pipeline(frames(8), stages, config(fixed_n=2, max_in_flight=4, place_queue=2)).run()
    order = [(e.job, e.frame) for e in report.events if e.thread == "accelerator"]
    assert order.index(("pose_cnn", 4)) < order.index(("place_cnn", 2))
    # and in general: no place job started while a pose job was already waiting
    for place in (e for e in report.events if e.job == "place_cnn"):
        for pose in (e for e in report.events if e.job == "pose_cnn"):
            assert not (pose.ready_s < place.start_s - 1e-4 and pose.start_s > place.start_s), (place, pose)


def test_late_frames_are_counted_not_dropped():
    # 10 ms frames, 25 ms pose CNN: the pipeline falls behind and the camera has to wait
    outputs = []
    cfg = config(period_ms=10.0, realtime=True, fixed_n=100, max_in_flight=2)
    report = Pipeline(frames(15), fake_stages(pose_ms=25.0), cfg, on_output=outputs.append).run()
    assert report.frames == 15 and np.all(np.isfinite(report.pose_out_s))
    assert len(report.late_frames) >= 5
    late_outputs = [o.frame for o in outputs if isinstance(o, PoseOutput) and o.late]
    assert late_outputs == list(report.late_frames)


def test_a_pipeline_that_keeps_up_has_no_late_frames():
    cfg = config(period_ms=40.0, realtime=True, fixed_n=2)
    report = Pipeline(frames(12), fake_stages(pose_ms=2.0, place_ms=2.0, host_ms=2.0), cfg).run()
    assert report.late_frames == ()
    # paced: arrivals 40 ms apart, the run lasts about 11 periods
    np.testing.assert_allclose(np.diff(report.arrival_s), 0.040, atol=1e-9)
    assert report.wall_s >= 11 * 0.040


def test_stop_flushes_what_was_handed_over():
    state = {}

    def on_output(output):
        if isinstance(output, PoseOutput) and output.frame == 5:
            state["pipeline"].stop()

    cfg = config(period_ms=5.0, realtime=True, fixed_n=2)
    pipeline = Pipeline(frames(200), fake_stages(pose_ms=1.0, host_ms=15.0), cfg, on_output=on_output)
    state["pipeline"] = pipeline
    report = pipeline.run()
    assert 6 <= report.frames < 200
    assert np.all(np.isfinite(report.world_from_cam[: report.frames]))
    # every place frame handed over got its code, though VLAD + PCA is the slowest stage
    assert list(report.code_frames) == list(range(0, report.frames, 2))


def test_end_of_source_flushes_slow_netvlad_jobs():
    report = Pipeline(frames(10), fake_stages(host_ms=20.0), config(fixed_n=1)).run()
    assert list(report.code_frames) == list(range(10))


@pytest.mark.parametrize(
    ("where", "stage", "job"),
    [("pose", "accelerator", "pose_cnn"), ("place_host", "host_netvlad", "vlad_pca"), ("read", "camera", "read")],
)
def test_stage_exceptions_reach_the_caller_with_the_stage_named(where, stage, job):
    def fail(index):
        if index == 3:
            # an unreadable image (ValueError / OSError) is bridged, not fatal: any other error is
            raise (RuntimeError if where == "read" else ValueError)("broken on purpose")

    stages = fake_stages(
        pose_hook=fail if where == "pose" else None, place_host_hook=fail if where == "place_host" else None
    )
    source = frames(10)
    if where == "read":
        images = source.images

        class FailingSource:
            def __len__(self):
                return len(images)

            def read(self, index):
                fail(index)
                return images[index]

        source = FailingSource()
    with pytest.raises(PipelineError) as info:
        Pipeline(source, stages, config(fixed_n=1)).run()
    error = info.value
    assert (error.stage, error.frame, error.job) == (stage, 3, job)
    assert isinstance(error.__cause__, (ValueError, RuntimeError)) and "broken on purpose" in str(error)


def test_output_callback_errors_and_iterator_errors_propagate():
    def on_output(output):
        if isinstance(output, PoseOutput) and output.frame == 2:
            raise RuntimeError("subscriber failed")

    with pytest.raises(PipelineError, match="host_vo.*output callback.*subscriber failed"):
        Pipeline(frames(10), fake_stages(), config(fixed_n=1), on_output=on_output).run()

    def pose_hook(current):
        if current == 4:
            raise KeyError("bad pair")

    pipeline = Pipeline(frames(10), fake_stages(pose_hook=pose_hook), config(fixed_n=1))
    with pytest.raises(PipelineError, match="accelerator"):
        with pipeline:
            for _ in pipeline.outputs():
                pass
    assert not any(thread.is_alive() for thread in pipeline._threads)


def test_bad_stage_outputs_are_reported():
    stages = fake_stages()
    bad = PipelineStages(stages.preprocess, lambda a, b: np.zeros(5), stages.place_cnn, stages.place_host)
    with pytest.raises(PipelineError, match="6 finite numbers"):
        Pipeline(frames(4), bad, config(fixed_n=1)).run()


def test_calibration_sets_the_first_n_and_drift_raises_it():
    # at 10 ms frames: VLAD + PCA of 25 ms needs N >= 3 from the calibration; when it slows to
    # 45 ms (from frame 20 on) the scheduler must raise N to at least 5
    def place_host_hook(index):
        time.sleep(0.025 if index < 20 else 0.045)

    schedule = SchedulerConfig(frame_period_ms=10.0, statistic="median", window=3, min_samples=2)
    cfg = PipelineConfig(schedule=schedule, realtime=False, calibration_runs=2)
    report = Pipeline(frames(60), fake_stages(place_host_hook=place_host_hook), cfg).run()
    assert report.calibration is not None and report.calibration.t3_ms >= 25.0
    first = report.changes[0]
    assert first.time_s == 0.0 and first.new_n >= 3
    assert np.diff(report.code_frames)[0] >= 3
    assert report.final_n >= 5 and report.changes[-1].new_n > first.new_n


def test_stage_events_and_cpu_accounting():
    report = Pipeline(frames(10), fake_stages(pose_ms=2.0), config(fixed_n=5)).run()
    jobs = {(e.thread, e.job) for e in report.events}
    assert jobs == {
        ("camera", "read"), ("host_vo", "pre"), ("host_vo", "post"), ("accelerator", "pose_cnn"),
        ("accelerator", "place_cnn"), ("host_netvlad", "vlad_pca"),
    }
    assert all(e.start_s <= e.end_s and e.ready_s <= e.start_s + 1e-6 for e in report.events)
    assert set(report.thread_cpu_s) == {"camera", "accelerator", "host_vo", "host_netvlad"}
    stats = report.stage_stats()
    assert stats["T1"].count == 9 and stats["T1"].median_ms >= 2.0  # sleeping takes wall time
    assert stats["T0"].count == 2 and stats["T2"].count == 10
    assert report.cpu_use["accelerator"] < 1.0  # sleeps use no CPU


def test_config_checks():
    with pytest.raises(ValueError, match="max_in_flight"):
        config(max_in_flight=0)
    with pytest.raises(ValueError, match="no frames"):
        Pipeline(ArraySource([]), fake_stages(), config())


# -- real stages ---------------------------------------------------------------------------------


def test_preprocess_resizes_and_scales():
    image = np.zeros((320, 1216, 3), dtype=np.uint8)
    image[..., 1] = 255
    out = preprocess_image(image)
    assert out.shape == (1, 3, 160, 608) and out.dtype == np.float32
    assert out[0, 1].min() == 1.0 and out[0, 0].max() == 0.0
    with pytest.raises(ValueError, match="uint8"):
        preprocess_image(image.astype(np.float32))


def test_torch_stages_match_the_models():
    from tiny_models import TINY_HEIGHT, TINY_PLACE_CONFIG, TINY_WIDTH

    from dslam.models import PlaceRecognizer, PoseNet, PoseNetConfig, pose_vec_to_matrix
    from dslam.models.inputs import image_to_tensor

    torch.manual_seed(0)
    pose_net = PoseNet(PoseNetConfig(height=TINY_HEIGHT, width=TINY_WIDTH, conv_channels=(4, 4, 8, 8, 8, 8), fc_width=16))
    recognizer = PlaceRecognizer(TINY_PLACE_CONFIG).eval()
    rng = np.random.default_rng(0)
    images = [rng.integers(0, 256, (TINY_HEIGHT, TINY_WIDTH, 3), dtype=np.uint8) for _ in range(4)]
    report = Pipeline(ArraySource(images), torch_stages(pose_net, recognizer), config(fixed_n=2)).run()
    with torch.inference_mode():
        pair = torch.cat([image_to_tensor(images[0]), image_to_tensor(images[1])])[None]
        expected = pose_vec_to_matrix(pose_net(pair))[0].double().numpy()
        codes = recognizer.describe_images(np.stack([images[0], images[2]]))
    np.testing.assert_allclose(report.world_from_cam[1], expected, atol=1e-5)
    np.testing.assert_allclose(report.codes, codes, atol=1e-5)


def test_build_stages_flags_random_weights(monkeypatch, tmp_path):
    import dslam.place.describe
    import dslam.vo.cnn

    # as on a clone without trained weights
    monkeypatch.setattr(dslam.vo.cnn, "SHIPPED_WEIGHTS", tmp_path / "posenet.pt")
    monkeypatch.setattr(dslam.place.describe, "SHIPPED_PLACE_MODEL", tmp_path / "netvlad.pt")
    with pytest.warns(UserWarning, match="RANDOM weights"):
        stages = build_stages(encoder="light_vgg", backend="torch")
    assert stages.description["random_weights"] == ["pose_net", "place_recognizer"]
    with pytest.raises(ValueError, match="int8"):
        with pytest.warns(UserWarning):
            build_stages(backend="torch", precision="int8")


# -- timeline and benchmark ------------------------------------------------------------------------


def test_timeline_figure_and_its_events(tmp_path):
    import json

    from dslam.runtime.timeline import save_timeline, timeline_window

    report = Pipeline(frames(30), fake_stages(pose_ms=1.0, place_ms=3.0), config(fixed_n=4)).run()
    start, end = timeline_window(report, periods=2)
    assert start == report.arrival_s[report.code_frames[len(report.code_frames) // 2]]
    assert end > start
    path = save_timeline(tmp_path / "timeline.png", report, periods=2)
    assert path.is_file() and path.stat().st_size > 10_000
    data = json.loads(path.with_suffix(".json").read_text())
    assert {e["job"] for e in data["events"]} >= {"pose_cnn", "place_cnn", "pre", "post"}
    assert data["N"] == 4


def test_bench_pipeline_command(tmp_path, capsys, monkeypatch):
    import json

    import dslam.place.describe
    import dslam.vo.cnn
    from dslam.cli import bench_pipeline

    # random weights, as on a clone without trained ones (the tiny sequence does not fit them anyway)
    monkeypatch.setattr(dslam.vo.cnn, "SHIPPED_WEIGHTS", tmp_path / "posenet.pt")
    monkeypatch.setattr(dslam.place.describe, "SHIPPED_PLACE_MODEL", tmp_path / "netvlad.pt")
    from dslam.data.kitti import write_calib, write_image, write_times

    parser = argparse.ArgumentParser()
    bench_pipeline.register(parser.add_subparsers(dest="bench_command"))
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction)).choices["pipeline"]
    for action in sub._actions:
        if action.option_strings and action.dest != "help":
            assert action.help, f"option {action.option_strings} has no help text"

    # a tiny sequence on disk (the pipeline resizes it to 608x160)
    sequence = tmp_path / "seq"
    rng = np.random.default_rng(1)
    for index in range(6):
        write_image(sequence / "image_2" / f"{index:06d}.png", rng.integers(0, 256, (40, 152, 3), dtype=np.uint8))
    projection = np.array([[100.0, 0, 76, 0], [0, 100.0, 20, 0], [0, 0, 1, 0]])
    right = projection.copy()
    right[0, 3] = -54.0
    write_calib(sequence / "calib.txt", {"P0": projection, "P1": right, "P2": projection, "P3": right})
    write_times(sequence / "times.txt", np.arange(6) * 0.1)

    args = parser.parse_args(
        ["pipeline", "--sequence", str(sequence), "--frames", "8", "--fps", "4", "--backend", "torch",
         "--out", str(tmp_path / "out"), "--periods", "1", "--json"]
    )
    assert args.func(args) == 0
    result = json.loads(capsys.readouterr().out)
    for key in ("T0_ms", "T1_ms", "T2_ms", "T3_ms", "Tf_ms", "N", "late_frames"):
        assert key in result
    assert result["Tf_ms"] == 250.0 and result["frames"] == 8 and result["sequence_loops"] == 1
    assert result["paper"]["N"] == 8 and result["stages"]["random_weights"]
    assert result["stages"]["refine_above_deg"] == 1.5  # timed as the agents run it (the keyframe VO's default)
    assert (tmp_path / "out" / "timeline_default_4fps.png").is_file()
    args = parser.parse_args(
        ["pipeline", "--sequence", str(sequence), "--frames", "4", "--fps", "4", "--backend", "torch",
         "--out", str(tmp_path / "out"), "--periods", "1", "--json", "--no-refine"]
    )
    assert args.func(args) == 0
    assert "refine_above_deg" not in json.loads(capsys.readouterr().out)["stages"]


def test_refined_stages_re_estimate_turning_motions_on_a_derotated_image():
    from dslam.geometry import vec6_from_se3
    from dslam.runtime.stages import refined_stages
    from dslam.sim import kitti_camera
    from dslam.vo.cnn import derotated, rotation_angle_deg

    camera = kitti_camera(32, 16)
    turn = np.array([0.0, 0.0, 1.0, 0.0, np.radians(3.0), 0.0])  # 3 degrees about y, 1 m forward
    seen = []

    def pose_cnn(previous, current):
        seen.append(current)
        return turn

    rng = np.random.default_rng(1)
    prev, current = (rng.random((1, 3, 16, 32), dtype=np.float32) for _ in range(2))
    base = PipelineStages(lambda image: image, pose_cnn, lambda x: x, lambda x: x, {"backend": "fake"})
    kept = refined_stages(base, camera, 5.0)
    assert np.allclose(kept.pose_cnn(prev, current), turn) and len(seen) == 1
    refined = refined_stages(base, camera, 2.0)
    motion = se3_from_vec6(refined.pose_cnn(prev, current))
    assert rotation_angle_deg(motion) == pytest.approx(6.0, abs=1e-6)  # the remainder composed with the first turn
    assert len(seen) == 3 and seen[2].shape == (1, 3, 16, 32)
    expected = derotated(np.ascontiguousarray(current[0].transpose(1, 2, 0)), se3_from_vec6(turn)[:3, :3], camera)
    assert np.allclose(seen[2][0].transpose(1, 2, 0), expected)
    assert refined.description == {"backend": "fake", "refine_above_deg": 2.0}
    assert np.allclose(vec6_from_se3(motion)[:3], se3_from_vec6(turn)[:3, 3], atol=1e-9)  # translation: the remainder's
    with pytest.raises(ValueError, match="refine_above_deg"):
        refined_stages(base, camera, -1.0)


def test_host_pose_stage_sees_each_pairs_inputs_and_its_answer_is_composed():
    from dataclasses import replace

    seen = []

    def pose_host(previous, current, answer):
        seen.append((previous, current))
        time.sleep(0.002)
        return 2 * np.asarray(answer)  # twice the CNN's motion

    stages = replace(fake_stages(), pose_host=pose_host)
    report = Pipeline(frames(8), stages, config(fixed_n=4)).run()
    assert seen[-7:] == [(i, i + 1) for i in range(7)]  # after the calibration's call(s), every pair in order
    left = [np.eye(4)]
    for _ in range(7):
        left.append(left[-1] @ se3_from_vec6(2 * STEP))
    np.testing.assert_allclose(report.world_from_cam, np.stack(left), atol=1e-9)
    assert min(e.duration_ms for e in report.events if e.job == "post" and e.frame > 0) >= 2.0


def test_place_codes_are_phase_locked_to_the_frame_index():
    """Two runs whose N settles at 6 at different frames describe the same frames afterwards."""
    from dslam.runtime.pipeline import place_frame_due

    def code_frames(change_at):
        frames, since = [], 0
        for index in range(120):
            n = 2 if index < change_at else 6
            due = index == 0 or place_frame_due(index, n, since)
            since = 0 if due else since + 1
            if due:
                frames.append(index)
        return np.array(frames)

    early, late = code_frames(11), code_frames(37)
    assert set(early[early >= 40]) == set(late[late >= 40]) == set(range(42, 120, 6))
    for frames in (early, late):
        assert np.diff(frames).max() < 12  # never a gap of 2N
