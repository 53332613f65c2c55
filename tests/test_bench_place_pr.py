"""benchmarks/bench_place_pr.py's helpers: the route's loop pairs, the server-gate check, the per-route summary."""
from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest

from dslam.eval.place import LoopGroundTruth, evaluate_place_recognition

BENCH = Path(__file__).resolve().parents[1] / "benchmarks" / "bench_place_pr.py"


@pytest.fixture(scope="module")
def bench():
    spec = importlib.util.spec_from_file_location("bench_place_pr", BENCH)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_loop_pairs_follow_the_route_and_the_rendered_frames(bench, tmp_path):
    shared = tmp_path / "shared"
    (shared / "kitti_loop_closure_6m").mkdir(parents=True)
    (shared / "kitti_loop_closure_6m" / "loop_pairs_05.txt").write_text("100 10\n300 150\n400 250\n")
    whole, part = tmp_path / "whole", tmp_path / "part"
    for folder, frames in ((whole, [0, 500]), (part, [120, 350])):
        folder.mkdir()
        (folder / "sim.json").write_text(json.dumps({"route": "05", "source_frames": frames}))
    truth, route = bench.route_loop_pairs(whole, shared)
    assert route == "05" and truth.pairs.tolist() == [[100, 10], [300, 150], [400, 250]]
    truth, _ = bench.route_loop_pairs(part, shared)
    assert truth.pairs.tolist() == [[180, 30]] and "120:350" in truth.source
    (part / "sim.json").write_text(json.dumps({"route": "04", "source_frames": [0, 271]}))
    assert bench.route_loop_pairs(part, shared) == (None, "04")


def test_threshold_check_and_summary(bench):
    # frames 0..3 are places A, B, C, D; frame 60 revisits A, 61 revisits B (a wrong match scores lower)
    codes = np.array([[1, 0, 0], [0, 1, 0], [0, 0, 1], [0.6, 0.8, 0], [0.99, 0.141, 0], [0.1, 0.7, 0.707]])
    codes /= np.linalg.norm(codes, axis=1, keepdims=True)
    frames = np.array([0, 1, 2, 3, 60, 61])
    truth = LoopGroundTruth.from_pairs(np.array([[60, 0], [61, 1]]), "toy")
    result = evaluate_place_recognition(codes, frames, truth, exclude_frames=50)
    check = bench.threshold_check(result, 0.9)
    assert check["precision"] == 1.0 and check["recall"] == 0.5
    assert check["precision_1_from_similarity"] == pytest.approx(result.thresholds[0])
    figures = {"w1": {"c": {"auc": 0.9, "recall_at_100_precision": 0.5, "recall_at_1": 1.0}},
               "w2": {"c": {"auc": 0.7, "recall_at_100_precision": 0.7, "recall_at_1": 0.8}}}
    summary = bench.summarise(figures, {"w1": "00", "w2": "00"})
    assert summary["00"]["worlds"] == ["w1", "w2"]
    assert summary["00"]["c"]["auc"] == {"mean": pytest.approx(0.8), "worst": 0.7}
