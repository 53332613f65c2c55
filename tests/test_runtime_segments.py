"""A place encoder cut into accelerator jobs (dslam.runtime.segments) and the pipeline running them
between pose jobs."""
from __future__ import annotations

import threading
import time

import numpy as np
import onnx
import pytest
import torch

from dslam.models import PlaceConfig, PlaceRecognizer, PoseNet, PoseNetConfig
from dslam.models.encoders import ConvEncoder, EncoderConfig
from dslam.runtime.models import PlaceEncoderRunner, pipeline_runners
from dslam.runtime.pipeline import ArraySource, Pipeline, PipelineConfig, PipelineStages
from dslam.runtime.schedule import SchedulerConfig
from dslam.onnx_session import make_session
from dslam.runtime.segments import cut_points, load_segmented_place_runner, split_model

# three stages, two pools: a tiny encoder that exports and quantizes in a second
TINY = EncoderConfig(name="tiny", stages=((8, 8), (16, 16), (16, 16)))
SIZE = (48, 32)  # width, height


@pytest.fixture(scope="module")
def tiny_graphs():
    """``{precision: ONNX bytes}`` of one tiny recognizer's encoder, int8 calibrated on random images."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(0)
        recognizer = PlaceRecognizer(PlaceConfig(encoder=TINY, height=SIZE[1], width=SIZE[0], num_clusters=4, dim=8)).eval()
        pose_net = PoseNet(PoseNetConfig(height=SIZE[1], width=SIZE[0])).eval()
    generator = torch.Generator().manual_seed(1)
    calibration = (torch.rand((4, 6, SIZE[1], SIZE[0]), generator=generator),
                   torch.rand((4, 3, SIZE[1], SIZE[0]), generator=generator))
    from dslam.runtime.models import _export_on_the_spot

    graphs = {precision: _export_on_the_spot("place", recognizer.encoder, precision, calibration, SIZE)
              for precision in ("fp32", "int8")}
    return graphs, recognizer, pose_net, calibration


@pytest.mark.parametrize("precision", ["fp32", "int8"])
@pytest.mark.parametrize("at, count", [("pool", 3), ("conv", 6)])
def test_segments_compose_to_the_whole_encoder(tiny_graphs, precision, at, count):
    graphs, *_ = tiny_graphs
    graph = graphs[precision]
    cuts = cut_points(graph, at)
    assert len(cuts) == count - 1
    runner = load_segmented_place_runner(graph, at, precision)
    assert len(runner.segments) == count and runner.input_size == SIZE
    whole = PlaceEncoderRunner(make_session(graph), precision, "whole", 1)
    images = np.random.default_rng(2).random((2, 3, SIZE[1], SIZE[0]), dtype=np.float32)
    expected = whole(images)
    value = images
    for segment in runner.segments:
        value = segment(value)
    np.testing.assert_array_equal(value, expected)  # the same nodes, run in the same order
    np.testing.assert_array_equal(runner(images), expected)
    uint8 = (images[0].transpose(1, 2, 0) * 255).astype(np.uint8)
    np.testing.assert_array_equal(runner(uint8), whole(uint8))
    plain = load_segmented_place_runner(graph, at, precision, channels_last=False)
    np.testing.assert_array_equal(plain(images), expected)
    if precision == "int8":  # only 8-bit activations cross the cuts
        types = [session.get_inputs()[0].type for session in runner.sessions[1:]]
        assert set(types) == {"tensor(uint8)"}


def test_cuts_are_in_front_of_the_pools(tiny_graphs):
    graphs, *_ = tiny_graphs
    model = onnx.load_from_string(graphs["fp32"])
    producer = {output: node.op_type for node in model.graph.node for output in node.output}
    assert [producer[name] for name in cut_points(model, "pool")] == ["Relu", "Relu"]
    segments = [onnx.load_from_string(data) for data in split_model(model, cut_points(model, "pool"))]
    ops = [[node.op_type for node in segment.graph.node if node.op_type not in ("Identity", "Constant")]
           for segment in segments]
    assert "MaxPool" not in ops[0] and ops[1][:2] == ["Transpose", "MaxPool"] and ops[2][:2] == ["Transpose", "MaxPool"]
    # the tensors between segments go channels-last: (B, H, W, C), 8 channels at 32x48 after conv1_2
    dims = [d.dim_value for d in segments[1].graph.input[0].type.tensor_type.shape.dim]
    assert dims[1:] == [32, 48, 8] and ops[0][-1] == "Transpose"
    plain = [onnx.load_from_string(data) for data in split_model(model, cut_points(model, "pool"), channels_last=False)]
    assert [d.dim_value for d in plain[1].graph.input[0].type.tensor_type.shape.dim][1:] == [8, 32, 48]
    # each weight goes with the segment that uses it (an initializer shared across a cut, like the
    # exporter's one zero bias for several layers, is copied into each)
    names = {init.name for segment in segments for init in segment.graph.initializer}
    assert names == {init.name for init in model.graph.initializer}
    size = sum(len(init.raw_data) for segment in segments for init in segment.graph.initializer)
    assert size < 1.1 * sum(len(init.raw_data) for init in model.graph.initializer)


def test_bad_cut_and_non_chain_graphs_are_refused(tiny_graphs):
    graphs, *_ = tiny_graphs
    with pytest.raises(ValueError, match="at must be one of"):
        cut_points(graphs["fp32"], "relu")
    model = onnx.load_from_string(graphs["fp32"])
    cut = cut_points(model, "pool")[0]
    model.graph.output.append(onnx.helper.make_tensor_value_info("extra", onnx.TensorProto.FLOAT, None))
    model.graph.node.append(onnx.helper.make_node("Identity", [cut], ["extra"]))
    with pytest.raises(ValueError, match="must be a chain"):
        cut_points(model, "pool")


def test_pipeline_runners_give_segmented_stages(tiny_graphs, tmp_path):
    from dslam.runtime.stages import onnx_stages

    _, recognizer, pose_net, calibration = tiny_graphs
    pose, place = pipeline_runners(pose_net, recognizer, "int8", weights_dir=tmp_path, calibration=calibration,
                                   place_segments="pool")
    _, whole = pipeline_runners(pose_net, recognizer, "int8", weights_dir=tmp_path, calibration=calibration)
    images = np.random.default_rng(3).random((1, 3, SIZE[1], SIZE[0]), dtype=np.float32)
    np.testing.assert_array_equal(place(images), whole(images))
    stages = onnx_stages(pose, place, recognizer, SIZE)
    assert len(stages.place_segments) == 3 and stages.description["place_segments"] == 3


# -- the pipeline ----------------------------------------------------------------------------------


def _frames(count: int) -> ArraySource:
    return ArraySource([np.full((4, 6, 3), index, dtype=np.uint8) for index in range(count)])


def _segmented_stages(segment_ms: float, segments: int, order: list, lock: threading.Lock) -> PipelineStages:
    def preprocess(image):
        return int(image[0, 0, 0])

    def pose_cnn(previous, current):
        with lock:
            order.append(("pose", current))
        time.sleep(0.001)
        return np.array([0.0, 0.0, 1.0, 0.0, 0.0, 0.0])

    def segment(k):
        def run(value):
            frame, steps = value if isinstance(value, tuple) else (value, ())
            with lock:
                order.append(("seg", frame, k))
            time.sleep(segment_ms / 1e3)
            return frame, (*steps, k)

        return run

    chain = tuple(segment(k) for k in range(segments))

    def place_cnn(value):
        for step in chain:
            value = step(value)
        return value

    def place_host(features):
        frame, steps = features
        assert steps == tuple(range(segments)), f"segments ran as {steps}"
        return np.array([frame, 1.0])

    return PipelineStages(preprocess, pose_cnn, place_cnn, place_host, {"backend": "fake"}, place_segments=chain)


def _run_place_jobs(segmented: bool):
    """30 frames at 40 ms, a place job every 10th frame of 4 segments x 60 ms (240 ms, six frame
    periods, longer than the 4-frame camera buffer lasts)."""
    order: list = []
    stages = _segmented_stages(60.0, 4, order, threading.Lock())
    if not segmented:
        stages = PipelineStages(stages.preprocess, stages.pose_cnn, stages.place_cnn, stages.place_host,
                                {"backend": "fake"})
    schedule = SchedulerConfig(frame_period_ms=40.0, fixed_n=10, min_samples=1)
    report = Pipeline(_frames(30), stages, PipelineConfig(schedule=schedule, realtime=True, calibration_runs=0)).run()
    return report, order


def _poses_between_segments(order: list, frame: int) -> list:
    positions = [i for i, entry in enumerate(order) if entry[0] == "seg" and entry[1] == frame]
    assert [order[i][2] for i in positions] == [0, 1, 2, 3]
    return [entry for entry in order[positions[0]:positions[-1]] if entry[0] == "pose"]


def test_pose_jobs_run_between_the_segments_of_a_place_job():
    report, order = _run_place_jobs(segmented=True)
    assert list(report.code_frames) == [0, 10, 20]
    np.testing.assert_array_equal(report.codes[:, 0], [0, 10, 20])
    for frame in (10, 20):  # the frames that arrive during a place job get their poses meanwhile
        assert len(_poses_between_segments(order, frame)) >= 3, f"frame {frame}: {order}"
    events = [e for e in report.events if e.job == "place_seg"]
    assert len(events) == 12 and not [e for e in report.events if e.job == "place_cnn"]
    # T0 is the sum of a job's segments, T0s the longest
    t0 = next(iter(report.stage_stats().values()))
    assert t0.count == 3 and 235.0 <= t0.median_ms <= 300.0
    segment = report.segment_stats()
    assert segment.count == 3 and 58.0 <= segment.median_ms <= 90.0
    # a frame waits for one segment at most, not for the whole job: none is late
    assert report.late_frames == ()
    assert np.nanmax(report.vo_latency_ms) < 160.0


def test_whole_place_job_holds_pose_jobs_back():
    """The counterpart: the same work as one job holds back every frame that arrives during it."""
    report, order = _run_place_jobs(segmented=False)
    assert not _poses_between_segments(order, 10)
    assert np.nanmax(report.vo_latency_ms) > 200.0
    assert len(report.late_frames) > 0  # six frame periods of work, a four-frame buffer


def test_calibration_seeds_the_segment_window():
    order: list = []
    lock = threading.Lock()
    stages = _segmented_stages(5.0, 3, order, lock)
    schedule = SchedulerConfig(frame_period_ms=50.0, min_samples=1)
    pipeline = Pipeline(_frames(4), stages, PipelineConfig(schedule=schedule, realtime=False, calibration_runs=2))
    report = pipeline.run()
    assert pipeline.scheduler.timings.segment_stats().count >= 2
    assert report.calibration.t0_segment_ms is not None and report.calibration.t0_segment_ms < report.calibration.t0_ms
    times = pipeline.scheduler.current_times()
    assert times.t0_segment_ms is not None and times.t0_segment_ms < times.t0_ms


def test_empty_segment_chain_is_refused():
    stages = _segmented_stages(0.0, 1, [], threading.Lock())
    with pytest.raises(ValueError, match="place_segments"):
        PipelineStages(stages.preprocess, stages.pose_cnn, stages.place_cnn, stages.place_host, place_segments=())


def test_build_stages_cuts_long_encoders_only(monkeypatch, tmp_path):
    import warnings

    import dslam.place.describe
    from dslam.runtime.stages import build_stages

    monkeypatch.setattr(dslam.place.describe, "SHIPPED_PLACE_MODEL", tmp_path / "netvlad.pt")  # random recognizers
    calls = []

    def factory(pose_net, recognizer, precision, **options):
        calls.append(options)
        return (lambda pair: np.zeros((1, 6))), (lambda images: images)

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        build_stages(encoder="light_vgg", backend="onnxruntime", precision="int8", runners_factory=factory)
        build_stages(encoder="vgg16_conv5", backend="onnxruntime", precision="int8", runners_factory=factory,
                     place_threads=2)
        build_stages(encoder="vgg16_conv5", backend="onnxruntime", precision="int8", runners_factory=factory,
                     place_segments=None)
        build_stages(encoder="light_vgg", backend="onnxruntime", precision="int8", runners_factory=factory,
                     place_segments="conv")
        with pytest.raises(ValueError, match="place_segments must be"):
            build_stages(encoder="light_vgg", backend="onnxruntime", runners_factory=factory, place_segments="relu")
        with pytest.raises(ValueError, match="onnxruntime' only"):
            build_stages(encoder="light_vgg", backend="torch", place_segments="pool")
    # 1.48 G MACs: whole; 29.7 G: at the pools (SEGMENT_ABOVE_MACS = 5 G); or as asked
    assert calls == [{}, {"place_segments": "pool", "place_threads": 2}, {}, {"place_segments": "conv"}]


def test_bench_reports_the_segments(tmp_path):
    from pathlib import Path

    from dslam.runtime.bench import PipelineBenchConfig, PipelineBenchmark, format_table
    from dslam.runtime.schedule import StageTimes, budget_for_n, solve_n

    median = StageTimes(170.0, 8.0, 20.0, 3.0, t0_segment_ms=45.0)
    p95 = StageTimes(190.0, 12.0, 35.0, 5.0, t0_segment_ms=60.0)
    config = PipelineBenchConfig(encoder="vgg16", segments="pool")
    result = PipelineBenchmark(
        config=config, times_median=median, times_p95=p95, n=6, n_from_medians=solve_n(median, 50.0),
        late_frames=(), frames=100, codes=17, cpu_use={"accelerator": 0.9}, vo_latency_ms=np.full(100, 30.0),
        changes=[], budget_smaller_n=budget_for_n(5, 12.0, 35.0, 50.0, segmented=True), calibration=None,
        stages={"place_segments": 5, "backend": "onnxruntime", "precision": "int8"}, sequence=Path(tmp_path),
        loops=1, wall_s=5.0, timeline_png=Path(tmp_path / "t.png"), load_before=(0.1, 0.1, 0.1),
        load_after=(0.2, 0.2, 0.2))
    data = result.to_dict()
    assert data["T0s_ms"] == 45.0 and data["T0s_p95_ms"] == 60.0 and data["place_segments"] == 5
    assert data["T0_hold_p95_frame_periods"] == pytest.approx(60.0 / 50.0)
    assert data["budget_smaller_N"]["t0_segment_max_ms"] == pytest.approx(250 / 1.1 - 12 - 4 * 35)
    table = format_table(result)
    assert "T0s longest of 5 segments" in table and "each segment <" in table
    with pytest.raises(ValueError, match="segments must be one of"):
        PipelineBenchConfig(segments="layers")
