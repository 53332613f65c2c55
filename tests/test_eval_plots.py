"""Plots draw on a given axes; the save wrappers write a PNG and the numbers beside it."""
from __future__ import annotations

import json

import numpy as np
import pytest
from matplotlib.figure import Figure

from dslam.eval.odometry import kitti_odometry_error
from dslam.eval.place import LoopGroundTruth, evaluate_place_recognition
from dslam.eval.plots import (
    plot_per_length_errors,
    plot_pr_curves,
    plot_trajectories_top_down,
    save_json,
    save_per_length_figure,
    save_pr_figure,
    save_trajectory_figure,
)


def line_poses(frames: int, heading_x: float = 0.0) -> np.ndarray:
    poses = np.tile(np.eye(4), (frames, 1, 1))
    poses[:, 2, 3] = np.arange(frames, dtype=float)
    poses[:, 0, 3] = heading_x * np.arange(frames)
    return poses


def small_place_result():
    truth = LoopGroundTruth.from_pairs(np.array([[60, 0], [61, 1]]), source="hand")
    descriptors = np.eye(4)[[0, 1, 0, 3]]
    return evaluate_place_recognition(descriptors, np.array([0, 1, 60, 61]), truth, exclude_frames=50)


def test_top_down_plot_uses_x_and_z_with_equal_axes():
    ax = Figure().add_subplot()
    robots = {"robot 0": line_poses(20, 0.5), "robot 1": line_poses(10, -0.5)[:, :3, 3]}
    plot_trajectories_top_down(ax, robots, ground_truth=line_poses(20))
    lines = {line.get_label(): line for line in ax.get_lines()}
    assert {"ground truth", "robot 0", "robot 1"} <= set(lines)
    np.testing.assert_allclose(lines["robot 0"].get_xdata(), 0.5 * np.arange(20))
    np.testing.assert_allclose(lines["robot 0"].get_ydata(), np.arange(20))
    assert ax.get_aspect() == 1.0
    assert len(ax.get_lines()) == 6  # a path and a start marker each


def test_per_length_and_pr_plots():
    gt = line_poses(400)
    est = gt.copy()
    est[:, :3, 3] *= 1.02
    result = kitti_odometry_error(gt, est)
    fig = Figure()
    ax_t, ax_r = fig.subplots(1, 2)
    plot_per_length_errors(ax_t, ax_r, {"scaled": result})
    np.testing.assert_allclose(ax_t.get_lines()[0].get_xdata(), [row.length_m for row in result.per_length])
    np.testing.assert_allclose(ax_t.get_lines()[0].get_ydata(), [row.t_err_pct for row in result.per_length])

    ax = Figure().add_subplot()
    place = small_place_result()
    plot_pr_curves(ax, {"net": place})
    assert ax.get_legend().get_texts()[0].get_text() == f"net (AUC {place.auc:.3f})"


def test_save_wrappers_write_png_and_json(tmp_path):
    gt = line_poses(300)
    est = gt.copy()
    est[:, :3, 3] *= 1.02
    path = save_trajectory_figure(tmp_path / "traj.png", {"est": est}, ground_truth=gt, title="t")
    assert path.read_bytes()[:4] == b"\x89PNG"
    data = json.loads((tmp_path / "traj.json").read_text())
    np.testing.assert_allclose(data["trajectories"]["est"], est[:, :3, 3][:, [0, 2]])

    result = kitti_odometry_error(gt, est)
    save_per_length_figure(tmp_path / "per_length.png", {"est": result})
    data = json.loads((tmp_path / "per_length.json").read_text())
    assert data["est"]["t_err_pct"] == pytest.approx(result.t_err_pct)

    place = small_place_result()
    save_pr_figure(tmp_path / "pr.png", {"net": place})
    data = json.loads((tmp_path / "pr.json").read_text())
    assert data["net"]["auc"] == pytest.approx(place.auc)
    assert data["net"]["pr_curve"]["recall"] == pytest.approx(place.recall.tolist())


def test_save_json_converts_numpy_and_non_finite(tmp_path):
    path = save_json(tmp_path / "x.json", {"a": np.float32(1.5), "b": np.arange(3), "c": float("nan"), 4: (1, 2)})
    assert json.loads(path.read_text()) == {"a": 1.5, "b": [0, 1, 2], "c": None, "4": [1, 2]}
