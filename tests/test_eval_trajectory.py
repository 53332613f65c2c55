"""ATE / RPE through evo: alignments recover known transforms, errors match constructed ones."""
from __future__ import annotations

import numpy as np
import pytest

from dslam.data.trajectory import Trajectory, read_kitti_poses, write_kitti_poses
from dslam.eval.trajectory import Alignment, align_poses, ate, match_trajectories, rpe
from dslam.geometry import se3, se3_from_vec6, so3_exp


def wavy_drive(frames: int, seed: int) -> np.ndarray:
    """A 3-D drive (yaw and pitch wander) so that Umeyama alignment is well posed."""
    rng = np.random.default_rng(seed)
    poses = [np.eye(4)]
    for _ in range(frames - 1):
        step = se3_from_vec6([0.0, 0.0, 1.0, rng.normal(0, 0.01), rng.normal(0, 0.05), 0.0])
        poses.append(poses[-1] @ step)
    return np.stack(poses)


WORLD_FROM_OTHER = se3(so3_exp([0.2, 1.0, -0.3]), [5.0, -2.0, 30.0])


def test_identical_trajectories_have_zero_errors_under_every_alignment():
    gt = wavy_drive(120, seed=1)
    for alignment in Alignment:
        result = ate(gt, gt, alignment)
        assert result.rmse_m == pytest.approx(0.0, abs=1e-9)
        assert result.alignment.alignment is alignment


def test_constant_offset_without_alignment_is_the_offset():
    gt = wavy_drive(100, seed=2)
    est = gt.copy()
    est[:, :3, 3] += [3.0, 0.0, 4.0]
    result = ate(gt, est, "none")
    assert result.rmse_m == pytest.approx(5.0)
    assert result.stats_m.max == pytest.approx(5.0)
    assert ate(gt, est, "se3").rmse_m == pytest.approx(0.0, abs=1e-9)


def test_se3_alignment_recovers_a_rigid_transform():
    gt = wavy_drive(150, seed=3)
    est = np.linalg.inv(WORLD_FROM_OTHER) @ gt  # the estimate lives in another frame
    assert ate(gt, est, "none").rmse_m > 10
    aligned = align_poses(gt, est, Alignment.SE3)
    np.testing.assert_allclose(aligned.ref_from_est, WORLD_FROM_OTHER, atol=1e-9)
    np.testing.assert_allclose(aligned.est_poses_aligned, gt, atol=1e-9)
    assert aligned.scale == 1.0


def test_origin_alignment_moves_the_first_pose_onto_the_ground_truth():
    gt = wavy_drive(80, seed=4)
    est = np.linalg.inv(WORLD_FROM_OTHER) @ gt
    result = ate(gt, est, Alignment.ORIGIN)
    assert result.rmse_m == pytest.approx(0.0, abs=1e-9)


def test_sim3_alignment_recovers_scale_and_only_sim3_corrects_it():
    gt = wavy_drive(150, seed=5)
    est = np.linalg.inv(WORLD_FROM_OTHER) @ gt
    est[:, :3, 3] *= 0.25  # a monocular estimate at a quarter of the true scale
    sim3 = ate(gt, est, "sim3")
    assert sim3.alignment.scale == pytest.approx(4.0)
    assert sim3.rmse_m == pytest.approx(0.0, abs=1e-8)
    assert ate(gt, est, "se3").rmse_m > 1.0


def test_rpe_of_a_constant_step_error_is_that_error():
    gt = wavy_drive(60, seed=6)
    est = [gt[0]]
    extra = se3(translation=[0.1, 0.0, 0.0])  # every step drifts 0.1 m sideways
    for a, b in zip(gt[:-1], gt[1:]):
        est.append(est[-1] @ np.linalg.inv(a) @ b @ extra)
    result = rpe(gt, np.stack(est), delta=1, delta_unit="frames", alignment="none")
    assert result.pairs == 59
    np.testing.assert_allclose(result.trans_errors_m, 0.1, rtol=1e-9)
    np.testing.assert_allclose(result.rot_errors_deg, 0.0, atol=1e-6)


def test_rpe_rotation_equals_evos_rotation_angle_relation():
    from evo.core.metrics import RPE, PoseRelation, Unit
    from evo.core.trajectory import PosePath3D

    gt = wavy_drive(80, seed=7)
    rng = np.random.default_rng(8)
    est = np.stack([p @ se3_from_vec6(np.r_[rng.normal(0, 0.05, 3), rng.normal(0, 0.01, 3)]) for p in gt])
    ours = rpe(gt, est, delta=5, alignment="none")
    metric = RPE(PoseRelation.rotation_angle_deg, delta=5, delta_unit=Unit.frames, pairs_from_reference=True)
    metric.process_data((PosePath3D(poses_se3=list(gt)), PosePath3D(poses_se3=list(est))))
    np.testing.assert_allclose(ours.rot_errors_deg, metric.error, rtol=1e-9, atol=1e-12)


def test_rpe_in_metres_and_bad_deltas():
    gt = wavy_drive(100, seed=9)
    result = rpe(gt, gt, delta=10, delta_unit="m")
    assert result.delta_unit == "m" and result.pairs >= 8
    with pytest.raises(ValueError, match="delta unit"):
        rpe(gt, gt, delta=1, delta_unit="seconds")
    with pytest.raises(ValueError, match="positive integer"):
        rpe(gt, gt, delta=1.5)
    with pytest.raises(ValueError, match="RPE"):
        rpe(gt, gt, delta=1000, delta_unit="m")


def test_degenerate_alignment_and_mismatched_lengths_are_clear_errors():
    line = np.tile(np.eye(4), (50, 1, 1))
    line[:, 2, 3] = np.arange(50.0)
    with pytest.raises(ValueError, match="collinear"):
        ate(line, line, "se3")
    with pytest.raises(ValueError, match="ground truth has 50 poses but the estimate has 49"):
        ate(line, line[:-1], "none")
    with pytest.raises(ValueError, match="'bogus' is not a valid Alignment"):
        ate(line, line, "bogus")


def test_match_by_frame_index_from_a_13_column_kitti_file(tmp_path):
    gt = wavy_drive(40, seed=10)
    every_third = np.arange(0, 40, 3)
    path = write_kitti_poses(tmp_path / "est.txt", gt[every_third], frame_indices=every_third)
    est = read_kitti_poses(path)
    matched = match_trajectories(Trajectory(gt), est)
    assert matched.method == "frame_index"
    np.testing.assert_array_equal(matched.gt_rows, every_third)
    np.testing.assert_allclose(matched.gt_poses, matched.est_poses, atol=1e-8)
    outside = Trajectory(gt[:5], frame_indices=np.array([0, 1, 2, 3, 99]))
    with pytest.raises(ValueError, match="frame index 99 is outside"):
        match_trajectories(Trajectory(gt), outside)


def test_match_by_timestamp_and_refuse_unpairable():
    gt = wavy_drive(30, seed=11)
    gt_traj = Trajectory(gt, timestamps=np.arange(30) * 0.1)
    est_traj = Trajectory(gt[10:20], timestamps=np.arange(10, 20) * 0.1 + 0.003)
    matched = match_trajectories(gt_traj, est_traj, max_time_diff_s=0.01)
    assert matched.method == "timestamp"
    np.testing.assert_array_equal(matched.gt_rows, np.arange(10, 20))
    with pytest.raises(ValueError, match="no estimated timestamp"):
        match_trajectories(gt_traj, est_traj, max_time_diff_s=0.001)
    with pytest.raises(ValueError, match="30 poses and the estimate 10"):
        match_trajectories(Trajectory(gt), Trajectory(gt[:10]))
