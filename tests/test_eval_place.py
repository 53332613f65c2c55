"""Place-recognition metrics: known answers for perfect and random descriptors, the protocol's rules."""
from __future__ import annotations

import numpy as np
import pytest

from dslam.data.reference import shared_data_dir
from dslam.data.trajectory import read_kitti_poses
from dslam.eval.place import (
    LoopGroundTruth,
    _pr_curve,
    evaluate_place_recognition,
    loop_ground_truth_from_positions,
    read_loop_pairs,
)


def two_passes(frames_per_pass: int = 200) -> np.ndarray:
    """(2 * frames_per_pass, 3) positions: the same three-quarter circle arc driven twice, 1 m a frame.

    The arc is open (its ends are far apart), so the only loops are the second pass revisiting the
    first; the second pass runs half a metre aside.
    """
    radius = frames_per_pass / (1.5 * np.pi)
    angle = np.arange(frames_per_pass) / radius
    arc = np.stack([radius * np.cos(angle), np.zeros_like(angle), radius * np.sin(angle)], axis=1)
    return np.concatenate([arc, arc + [0.0, 0.0, 0.5]])


def test_perfect_descriptors_give_auc_one():
    positions = two_passes()
    truth = loop_ground_truth_from_positions(positions, radius_m=6.0)
    # Descriptor = position, compared by L2: the best match is the nearest eligible frame, which is
    # a true match exactly when one exists within 6 m, so every correct score beats every wrong one.
    result = evaluate_place_recognition(positions, np.arange(len(positions)), truth, exclude_frames=50, metric="l2")
    assert result.positives == 200  # every second-lap frame revisits the first lap
    assert result.auc == pytest.approx(1.0)
    assert result.recall_at_100_precision == pytest.approx(1.0)
    assert result.max_f1 == pytest.approx(1.0)
    assert result.recall_at_1 == pytest.approx(1.0)


def test_revisits_with_copied_descriptors_are_perfect_under_cosine():
    positions = two_passes()
    rng = np.random.default_rng(0)
    descriptors = rng.normal(size=(400, 64))
    descriptors[200:] = descriptors[:200] + rng.normal(0, 0.01, (200, 64))
    truth = loop_ground_truth_from_positions(positions, radius_m=6.0)
    result = evaluate_place_recognition(descriptors, np.arange(400), truth)
    assert result.auc == pytest.approx(1.0)
    np.testing.assert_array_equal(result.best_frames[result.query_frames >= 200], np.arange(200))


def test_random_descriptors_score_low():
    positions = two_passes()
    truth = loop_ground_truth_from_positions(positions, radius_m=6.0)
    descriptors = np.random.default_rng(1).normal(size=(400, 64))
    result = evaluate_place_recognition(descriptors, np.arange(400), truth)
    # A random top-1 among ~150-350 eligible frames hits one of ~12 true ones a few % of the time.
    assert result.recall_at_1 < 0.2
    assert result.auc < 0.2
    assert result.max_f1 < 0.3


def test_pr_curve_by_hand():
    scores = np.array([0.9, 0.8, 0.8, 0.5, 0.3])
    correct = np.array([True, False, True, True, False])
    thresholds, precision, recall = _pr_curve(scores, correct, positives=4)
    np.testing.assert_allclose(thresholds, [0.9, 0.8, 0.5, 0.3])
    np.testing.assert_allclose(precision, [1.0, 2 / 3, 3 / 4, 3 / 5])
    np.testing.assert_allclose(recall, [0.25, 0.5, 0.75, 0.75])


def test_summary_figures_by_hand():
    # Five database frames, then queries 100..104 whose descriptors copy (or miss) them.
    truth = LoopGroundTruth.from_pairs(np.array([[100, 0], [101, 1], [102, 2], [103, 3]]), source="hand")
    frames = np.array([0, 1, 2, 3, 4, 100, 101, 102, 103, 104])
    basis = np.eye(10)
    descriptors = basis[[0, 1, 2, 3, 4, 0, 1, 2, 3, 4]].copy()
    descriptors[6] = 0.9 * basis[4] + np.sqrt(1 - 0.81) * basis[9]  # query 101 retrieves frame 4: wrong
    descriptors[8] = 0.5 * basis[3] + np.sqrt(0.75) * basis[8]  # query 103 is right with a low score
    result = evaluate_place_recognition(descriptors, frames, truth, exclude_frames=50)
    # Queries 100..104 (score, correct): 100 (1, T), 101 (0.9, F), 102 (1, T), 103 (0.5, T), 104 (1, F).
    assert (result.queries, result.positives) == (5, 4)
    # Thresholds 1.0 (3 accepted: 2 T, 1 F), 0.9 (+F), 0.5 (+T): P = 2/3, 2/4, 3/5; R = 2/4, 2/4, 3/4.
    assert result.auc == pytest.approx(0.5 * 2 / 3 + 0.25 * 3 / 5)
    assert result.recall_at_100_precision == 0.0  # a wrong frame shares the top score
    assert result.max_f1 == pytest.approx(2 * 0.6 * 0.75 / 1.35)
    assert result.recall_at_1 == pytest.approx(0.75)


def test_exclusion_window_is_strict_and_counts_frames():
    frames = np.array([0, 9, 10, 60])
    descriptors = np.eye(4)[[0, 1, 2, 2]]  # frame 60 looks exactly like frame 10
    truth = LoopGroundTruth.from_pairs(np.array([[60, 10], [60, 9]]), source="hand")
    result = evaluate_place_recognition(descriptors, frames, truth, exclude_frames=50)
    # 60 - 10 = 50 is inside the window; 60 - 9 = 51 is eligible. Frames 9, 10 have no database.
    np.testing.assert_array_equal(result.query_frames, [60])
    assert result.best_frames[0] == 0 and result.positives == 1  # a tie goes to the earliest frame


def test_row_order_does_not_matter():
    positions = two_passes()
    truth = loop_ground_truth_from_positions(positions)
    descriptors = positions + np.random.default_rng(2).normal(0, 2.0, positions.shape)
    order = np.random.default_rng(3).permutation(400)
    a = evaluate_place_recognition(descriptors, np.arange(400), truth, metric="l2")
    b = evaluate_place_recognition(descriptors[order], order, truth, metric="l2")
    assert (a.auc, a.max_f1, a.recall_at_1) == (b.auc, b.max_f1, b.recall_at_1)


def test_subsets_evaluate_only_described_frames():
    positions = two_passes()
    truth = loop_ground_truth_from_positions(positions)
    frames = np.arange(0, 400, 5)
    result = evaluate_place_recognition(positions[frames], frames, truth, metric="l2")
    assert set(result.query_frames) <= set(frames) and set(result.best_frames) <= set(frames)
    assert result.positives == 40 and result.auc == pytest.approx(1.0)


def test_bad_inputs_are_refused():
    truth = LoopGroundTruth.from_pairs(np.array([[60, 0]]), source="hand")
    good = np.random.default_rng(4).normal(size=(3, 8))
    frames = np.array([0, 1, 60])
    nan = good.copy()
    nan[1, 3] = np.nan
    with pytest.raises(ValueError, match="row 1 contains NaN"):
        evaluate_place_recognition(nan, frames, truth)
    with pytest.raises(ValueError, match="3 descriptors but frame indices of shape"):
        evaluate_place_recognition(good, frames[:2], truth)
    with pytest.raises(ValueError, match="repeat"):
        evaluate_place_recognition(good, np.array([0, 0, 60]), truth)
    with pytest.raises(ValueError, match="no evaluated query has a true match"):
        evaluate_place_recognition(good, frames, LoopGroundTruth.from_pairs(np.array([[1, 0]]), "hand"))
    with pytest.raises(ValueError, match="unknown metric"):
        evaluate_place_recognition(good, frames, truth, metric="hamming")


def test_read_loop_pairs_and_its_errors(tmp_path):
    path = tmp_path / "pairs.txt"
    path.write_text("# query ref\n120 3\n120 4  # a comment\n\n130 5\n")
    truth = read_loop_pairs(path)
    np.testing.assert_array_equal(truth.pairs, [[120, 3], [120, 4], [130, 5]])
    np.testing.assert_array_equal(truth.positive_queries(exclude_frames=50), [120, 130])
    path.write_text("120 3\n5 9\n")
    with pytest.raises(ValueError, match=r"pairs.txt:2: the reference frame 9 must precede the query 5"):
        read_loop_pairs(path)
    path.write_text("120 3\n7 x\n")
    with pytest.raises(ValueError, match=r"pairs.txt:2: expected two non-negative integers"):
        read_loop_pairs(path)
    with pytest.raises(FileNotFoundError, match="loop pair file not found"):
        read_loop_pairs(tmp_path / "missing.txt")


def test_kitti_00_ground_truth_from_poses_agrees_with_zhang():
    data = shared_data_dir()
    if data is None or not (data / "kitti_loop_closure_6m/loop_pairs_00.txt").is_file():
        pytest.skip("shared reference data (kitti_loop_closure_6m/loop_pairs_00.txt) not found")
    positions = read_kitti_poses(data / "kitti_odometry_poses/00.txt").positions_xyz
    from_poses = loop_ground_truth_from_positions(positions, radius_m=6.0)
    zhang = read_loop_pairs(data / "kitti_loop_closure_6m/loop_pairs_00.txt")
    zhang_queries = zhang.positive_queries(exclude_frames=50)
    pose_queries = from_poses.positive_queries(exclude_frames=50)
    assert len(zhang_queries) == 819  # the count the data README states
    assert np.isin(zhang_queries, pose_queries).mean() >= 0.95
    assert np.isin(pose_queries, zhang_queries).mean() >= 0.9
    # Most of Zhang's pairs lie within 6 m (a few hand-curated ones reach 8.8 m).
    assert from_poses.contains(zhang.pairs[:, 0], zhang.pairs[:, 1]).mean() >= 0.9
