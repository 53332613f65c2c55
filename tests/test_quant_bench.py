"""``dslam bench models``: fp32 and int8 timed side by side, shipped files or random-init models."""
from __future__ import annotations

import json

import pytest
import torch

from dslam.cli import main
from dslam.models import PoseNet, PoseNetConfig
from dslam.quant.bench import benchmark_models, format_table, time_side_by_side
from dslam.quant.calibrate import calibrate_pose_net
from dslam.quant.export import export_fp32_onnx, export_int8_onnx
from dslam.quant.models import QuantPoseNet


class Clock:
    """A runner whose ``run`` appends its name to a shared list (to see the order of the calls)."""

    def __init__(self, name: str, calls: list[str]) -> None:
        self.name, self.calls = name, calls

    def run(self, batch) -> None:
        self.calls.append(self.name)


def test_runs_alternate_and_warm_up_is_not_timed():
    calls: list[str] = []
    wall, cpu = time_side_by_side({"fp32": Clock("fp32", calls), "int8": Clock("int8", calls)}, None, runs=4, warmup=2)
    assert calls == ["fp32", "int8"] * 2 + ["fp32", "int8", "int8", "fp32", "fp32", "int8", "int8", "fp32"]
    assert [len(t) for t in wall.values()] == [4, 4] and [len(t) for t in cpu.values()] == [4, 4]
    with pytest.raises(ValueError, match="runs"):
        time_side_by_side({}, None, runs=0, warmup=0)


def test_shipped_files_are_timed_at_each_thread_count(tmp_path):
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(0)
        net = PoseNet(PoseNetConfig(height=32, width=64)).eval()
        pairs = torch.rand(2, 6, 32, 64)
    export_fp32_onnx(net, pairs[:1], tmp_path / "posenet.fp32.onnx")
    export_int8_onnx(QuantPoseNet.from_float(net, calibrate_pose_net(net, [pairs])), pairs[:1],
                     tmp_path / "posenet.int8.onnx")
    report = benchmark_models(["posenet"], threads=(1, 2), runs=3, warmup=1, weights_dir=tmp_path)
    rows = report["models"]
    assert [(r["model"], r["source"], r["threads"]) for r in rows] == [("posenet", "shipped", 1), ("posenet", "shipped", 2)]
    for row in rows:
        assert row["input_shape"] == (1, 6, 32, 64) and row["runs"] == 3
        assert row["ratio"] == pytest.approx(row["fp32_ms"] / row["int8_ms"])
        assert 0 < row["fp32_min_ms"] <= row["fp32_ms"] and 0 < row["int8_min_ms"] <= row["int8_ms"]
        if row["threads"] == 1:  # the computing thread's CPU time never exceeds the wall time by much
            assert 0 < row["int8_cpu_ms"] <= 1.5 * row["int8_ms"] and 0 < row["fp32_cpu_ms"]
        else:
            assert row["fp32_cpu_ms"] is None and row["int8_cpu_ms"] is None
    assert report["notes"] == [] and report["machine"]["cpu_count"] >= 1
    assert "posenet" in format_table(report)
    with pytest.raises(ValueError, match="unknown models"):
        benchmark_models(["resnet"], weights_dir=tmp_path)


def test_cli_falls_back_to_random_init_models_with_a_note(tmp_path, capsys):
    assert main(["bench", "models", "--json", "--models", "posenet", "--threads", "1", "--runs", "2",
                 "--warmup", "1", "--weights-dir", str(tmp_path)]) == 0
    report = json.loads(capsys.readouterr().out)
    (row,) = report["models"]
    assert row["source"] == "random-init" and row["input_shape"] == [1, 6, 160, 608]
    assert row["fp32_ms"] > 0 and row["int8_ms"] > 0
    assert "random-init" in report["notes"][0]
    assert main(["bench", "models", "--runs", "0"]) == 2
