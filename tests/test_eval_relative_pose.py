"""Relative-pose accuracy against displacement: pair drawing, error definitions, the CLI."""
from __future__ import annotations

import json

import numpy as np
import pytest

from dslam.eval.relative_pose import pairs_by_displacement, relative_pose_errors, summarise_by_displacement
from dslam.geometry import relative_se3, se3, se3_from_vec6, so3_exp


def straight_drive(frames: int = 120, step_m: float = 0.5) -> np.ndarray:
    """Camera driving along +z with a slow yaw, KITTI-like camera axes."""
    poses = np.tile(np.eye(4), (frames, 1, 1))
    for k in range(1, frames):
        poses[k] = poses[k - 1] @ se3(so3_exp([0.0, 0.002, 0.0]), [0.0, 0.0, step_m])
    return poses


def test_pairs_lie_at_the_asked_distances_both_ways_round():
    poses = straight_drive()
    pairs = pairs_by_displacement(poses, [2.0, 5.0], per_distance=10, tolerance_m=0.3, seed=1)
    assert len(pairs) == 20
    gaps = np.linalg.norm(poses[pairs[:, 0], :3, 3] - poses[pairs[:, 1], :3, 3], axis=1)
    assert np.all(np.abs(gaps[:10] - 2.0) <= 0.3) and np.all(np.abs(gaps[10:] - 5.0) <= 0.3)
    assert (pairs[:, 1] > pairs[:, 0]).any() and (pairs[:, 1] < pairs[:, 0]).any()
    again = pairs_by_displacement(poses, [2.0, 5.0], per_distance=10, tolerance_m=0.3, seed=1)
    assert np.array_equal(pairs, again)


def test_pairs_facing_different_ways_are_left_out():
    poses = straight_drive(40)
    turned = poses.copy()
    turned[20:] = turned[20:] @ se3(so3_exp([0.0, np.pi / 2, 0.0]), [0, 0, 0])  # a sharp turn on the spot
    pairs = pairs_by_displacement(turned, [5.0], per_distance=100, tolerance_m=0.3, max_heading_deg=15)
    assert len(pairs) > 0
    assert not np.any((pairs.min(axis=1) < 20) & (pairs.max(axis=1) >= 20))


def test_exact_estimates_have_no_error_and_a_known_bias_is_measured():
    poses = straight_drive()
    pairs = pairs_by_displacement(poses, [1.0, 4.0], per_distance=6, tolerance_m=0.3)
    exact = relative_pose_errors(poses, pairs, lambda i, j: relative_se3(poses[i], poses[j]))
    assert np.allclose(exact.translation_error_m, 0, atol=1e-9) and np.allclose(exact.rotation_error_deg, 0, atol=1e-5)

    bias = se3_from_vec6([0.0, 0.0, 0.0, 0.0, np.radians(2.0), 0.0])  # 2 degrees of extra yaw, no translation change

    def biased(i, j):
        truth = relative_se3(poses[i], poses[j])
        scaled = truth.copy()
        scaled[:3, 3] *= 1.1  # 10 % too long
        scaled[:3, :3] = scaled[:3, :3] @ bias[:3, :3]
        return scaled

    errors = relative_pose_errors(poses, pairs, biased)
    assert np.allclose(errors.relative_translation_error, 0.1, atol=1e-9)
    assert np.allclose(errors.rotation_error_deg, 2.0, atol=1e-6)
    bins = summarise_by_displacement(errors, [0.5, 1.5, 3.5, 4.5])
    assert [b.pairs for b in bins] == [6, 6]  # the empty middle bin is left out
    assert bins[1].median_translation_error_m == pytest.approx(0.4, abs=0.04)
    forward = summarise_by_displacement(errors, [0.5, 1.5, 3.5, 4.5], "forward")
    backward = summarise_by_displacement(errors, [0.5, 1.5, 3.5, 4.5], "backward")
    assert [b.pairs for b in forward] == [3, 3] and [b.pairs for b in backward] == [3, 3]  # drawn half each way
    with pytest.raises(ValueError, match="direction"):
        summarise_by_displacement(errors, [0.5, 1.5], "sideways")


def test_a_bad_estimate_is_refused():
    poses = straight_drive(30)
    with pytest.raises(ValueError, match="finite 4x4"):
        relative_pose_errors(poses, np.array([[0, 4]]), lambda i, j: np.full((4, 4), np.nan))


def test_cli_reports_bins(tmp_path, capsys):
    from dslam.cli import main
    from test_vo_cnn import constant_motion_net, save_pose_file
    from test_train_dataset import write_tiny_sequence

    sequence = write_tiny_sequence(tmp_path / "seq", frames=12)
    model = save_pose_file(constant_motion_net(), tmp_path / "posenet.pt")
    code = main(["eval", "relative-pose", "--sequence", str(sequence), "--model", str(model),
                 "--distances", "1", "2", "--per-distance", "3", "--tolerance", "2", "--json"])
    assert code == 0
    report = json.loads(capsys.readouterr().out)
    assert report["pairs"] > 0 and report["bins"]
    assert sum(b["pairs"] for b in report["forward_bins"] + report["backward_bins"]) == report["pairs"]
    assert all(b["median_rotation_error_deg"] >= 0 for b in report["bins"])
    # refined: the constant net turns 1.7 degrees a pair, so every pair is refined and comes out turned twice
    code = main(["eval", "relative-pose", "--sequence", str(sequence), "--model", str(model),
                 "--distances", "1", "2", "--per-distance", "3", "--tolerance", "2", "--json",
                 "--refine-rotation", "1"])
    refined = json.loads(capsys.readouterr().out)
    assert code == 0 and refined["refine_above_deg"] == 1.0 and refined["pairs"] == report["pairs"]
    first = [b["median_rotation_error_deg"] for b in report["bins"]]
    second = [b["median_rotation_error_deg"] for b in refined["bins"]]
    assert all(s > f + 1.0 for f, s in zip(first, second))  # true motion: none; 3.4 deg against 1.7
