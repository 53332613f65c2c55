"""The KITTI odometry metric: analytic cases, a literal devkit re-implementation, published figures."""
from __future__ import annotations

import numpy as np
import pytest

from dslam.data.reference import shared_data_dir
from dslam.data.trajectory import read_kitti_poses
from dslam.eval.odometry import (
    KITTI_SEGMENT_LENGTHS_M,
    NoSegmentsError,
    kitti_odometry_error,
    trajectory_distances,
)
from dslam.geometry import se3, se3_from_vec6, so3_exp


def straight_poses(frames: int, step_m: float = 1.0) -> np.ndarray:
    """(frames, 4, 4) camera driving forward (+z) ``step_m`` per frame, no rotation."""
    poses = np.tile(np.eye(4), (frames, 1, 1))
    poses[:, 2, 3] = step_m * np.arange(frames)
    return poses


def random_drive(frames: int, seed: int) -> np.ndarray:
    """A wandering planar drive, about 2 m a frame, with small yaw changes."""
    rng = np.random.default_rng(seed)
    poses = [np.eye(4)]
    for _ in range(frames - 1):
        step = se3_from_vec6([0.0, 0.0, 2.0 + rng.normal(0, 0.2), 0.0, rng.normal(0, 0.03), 0.0])
        poses.append(poses[-1] @ step)
    return np.stack(poses)


def perturb(poses: np.ndarray, seed: int, sigma_t: float = 0.02, sigma_r: float = 0.002) -> np.ndarray:
    """Compose noisy relative motions: an estimate that drifts like a real odometry."""
    rng = np.random.default_rng(seed)
    out = [poses[0].copy()]
    for a, b in zip(poses[:-1], poses[1:]):
        noise = se3_from_vec6(np.r_[rng.normal(0, sigma_t, 3), rng.normal(0, sigma_r, 3)])
        out.append(out[-1] @ np.linalg.inv(a) @ b @ noise)
    return np.stack(out)


def devkit_reference(gt: np.ndarray, est: np.ndarray) -> tuple[float, float, int]:
    """The devkit's loops written out literally (slow; for cross-checking the vectorised code)."""
    dist = [np.float32(0.0)]
    for i in range(1, len(gt)):
        d = (gt[i - 1, :3, 3] - gt[i, :3, 3]).astype(np.float32)
        dist.append(np.float32(dist[-1] + np.sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2])))
    t_errs, r_errs = [], []
    for first in range(0, len(gt), 10):
        for length in KITTI_SEGMENT_LENGTHS_M:
            last = next((i for i in range(first, len(gt)) if dist[i] > dist[first] + np.float32(length)), -1)
            if last == -1:
                continue
            delta_gt = np.linalg.inv(gt[first]) @ gt[last]
            delta_est = np.linalg.inv(est[first]) @ est[last]
            error = np.linalg.inv(delta_est) @ delta_gt
            cos = 0.5 * (error[0, 0] + error[1, 1] + error[2, 2] - 1.0)
            r_errs.append(np.arccos(max(min(cos, 1.0), -1.0)) / length)
            t_errs.append(np.linalg.norm(error[:3, 3]) / length)
    return float(np.mean(t_errs)) * 100, float(np.degrees(np.mean(r_errs))) * 100, len(t_errs)


def test_constant_scale_error_gives_its_percentage_and_no_rotation_error():
    gt = straight_poses(1001)  # 1000 m, 1 m a frame
    est = gt.copy()
    est[:, :3, 3] *= 1.01
    result = kitti_odometry_error(gt, est)
    # A segment ends at the first frame *beyond* dist[f] + L, i.e. it spans L + 1 one-metre steps;
    # its translation error is then 0.01 * (L + 1) / L.
    expected = []
    for length in KITTI_SEGMENT_LENGTHS_M:
        starts = np.arange(0, 1001, 10)
        count = int(np.sum(starts + length + 1 <= 1000))
        expected += [0.01 * (length + 1) / length] * count
    assert result.segments == len(expected)
    assert result.t_err_pct == pytest.approx(100 * np.mean(expected), rel=1e-9)
    assert 1.0 < result.t_err_pct < 1.01
    assert result.r_err_deg_per_100m == pytest.approx(0.0, abs=1e-9)
    for row in result.per_length:
        assert row.t_err_pct == pytest.approx(100 * 0.01 * (row.length_m + 1) / row.length_m, rel=1e-9)


def test_constant_yaw_rate_error_gives_the_accumulated_angle_per_metre():
    yaw_per_frame = 1e-4
    gt = straight_poses(1001)
    est = gt.copy()
    for k in range(len(est)):
        est[k, :3, :3] = so3_exp([0.0, yaw_per_frame * k, 0.0])
    result = kitti_odometry_error(gt, est)
    # Each segment spans L + 1 frames, so it accumulates yaw_per_frame * (L + 1) of rotation.
    per_segment = np.concatenate(
        [
            np.full(row.segments, yaw_per_frame * (row.length_m + 1) / row.length_m)
            for row in result.per_length
        ]
    )
    assert result.r_err_deg_per_100m == pytest.approx(np.degrees(per_segment.mean()) * 100, rel=1e-7)
    assert result.r_err_deg_per_100m == pytest.approx(np.degrees(1e-4) * 100, rel=0.01)


def test_matches_a_literal_devkit_loop_on_a_random_drive():
    gt = random_drive(700, seed=3)
    est = perturb(gt, seed=4)
    result = kitti_odometry_error(gt, est)
    t_ref, r_ref, n_ref = devkit_reference(gt, est)
    assert result.segments == n_ref
    assert result.t_err_pct == pytest.approx(t_ref, rel=1e-10)
    assert result.r_err_deg_per_100m == pytest.approx(r_ref, rel=1e-10)
    assert sum(row.segments for row in result.per_length) == result.segments


def test_a_rigid_transform_of_the_whole_estimate_changes_nothing():
    gt = random_drive(500, seed=5)
    est = perturb(gt, seed=6)
    moved = se3(so3_exp([0.3, -1.2, 0.4]), [10.0, -3.0, 250.0]) @ est
    a, b = kitti_odometry_error(gt, est), kitti_odometry_error(gt, moved)
    assert b.t_err_pct == pytest.approx(a.t_err_pct, rel=1e-8)
    assert b.r_err_deg_per_100m == pytest.approx(a.r_err_deg_per_100m, rel=1e-8)


def test_distances_are_accumulated_in_float32_like_the_devkit():
    gt = random_drive(300, seed=7)
    dist = trajectory_distances(gt)
    assert dist.dtype == np.float32
    steps = np.linalg.norm(np.diff(gt[:, :3, 3], axis=0), axis=1)
    np.testing.assert_allclose(dist, np.r_[0.0, np.cumsum(steps)], rtol=1e-5)


def test_a_trajectory_shorter_than_100_m_has_no_segments():
    gt = straight_poses(60)  # 59 m
    with pytest.raises(NoSegmentsError, match="59.0 m long, shorter than the shortest segment length 100 m"):
        kitti_odometry_error(gt, gt)


def test_mismatched_lengths_and_bad_shapes_are_refused():
    gt = straight_poses(200)
    with pytest.raises(ValueError, match="ground truth has 200 poses but the estimate has 199"):
        kitti_odometry_error(gt, gt[:-1])
    with pytest.raises(ValueError, match=r"must be \(N, 4, 4\) or \(N, 3, 4\)"):
        kitti_odometry_error(gt[:, :3, :3], gt[:, :3, :3])
    bad = gt.copy()
    bad[5, 0, 3] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        kitti_odometry_error(gt, bad)


def test_three_by_four_poses_are_accepted():
    gt = random_drive(200, seed=8)
    est = perturb(gt, seed=9)
    full = kitti_odometry_error(gt, est)
    short = kitti_odometry_error(gt[:, :3, :], est[:, :3, :])
    assert short.t_err_pct == full.t_err_pct


def test_orb_slam2_on_kitti_00_gives_the_published_figures():
    data = shared_data_dir()
    if data is None or not (data / "published_trajectories/KITTI_00_ORB.txt").is_file():
        pytest.skip("shared reference data (published_trajectories/KITTI_00_ORB.txt) not found")
    gt = read_kitti_poses(data / "kitti_odometry_poses/00.txt").poses
    est = read_kitti_poses(data / "published_trajectories/KITTI_00_ORB.txt").poses
    result = kitti_odometry_error(gt, est)
    assert round(result.t_err_pct, 2) == 0.70
    assert round(result.r_err_deg_per_100m, 2) == 0.25
    assert [row.length_m for row in result.per_length] == list(KITTI_SEGMENT_LENGTHS_M)
