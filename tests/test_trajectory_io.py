import numpy as np
import pytest

from dslam.data.trajectory import (
    TrajectoryFormatError,
    read_kitti_poses,
    read_trajectory,
    read_tum,
    write_kitti_poses,
    write_tum,
)
from dslam.geometry import se3_from_vec6


@pytest.fixture
def poses():
    rng = np.random.default_rng(1)
    return np.stack([se3_from_vec6(np.concatenate([rng.normal(size=3) * 10, rng.normal(size=3)])) for _ in range(7)])


def test_kitti_round_trip(tmp_path, poses):
    path = write_kitti_poses(tmp_path / "est.txt", poses)
    traj = read_kitti_poses(path)
    assert np.allclose(traj.poses, poses, atol=1e-8)
    assert traj.frame_indices is None


def test_kitti_with_frame_index(tmp_path, poses):
    idx = np.arange(0, 70, 10)
    traj = read_kitti_poses(write_kitti_poses(tmp_path / "est.txt", poses, frame_indices=idx))
    assert np.array_equal(traj.frame_indices, idx)
    assert np.allclose(traj.poses, poses, atol=1e-8)


def test_tum_round_trip_and_auto(tmp_path, poses):
    stamps = np.arange(len(poses)) * 0.1
    path = write_tum(tmp_path / "est.tum", poses, stamps)
    traj = read_trajectory(path)
    assert np.allclose(traj.poses, poses, atol=1e-8)
    assert np.allclose(traj.timestamps, stamps)
    assert np.allclose(read_tum(path).poses, poses, atol=1e-8)


def test_real_kitti_file(shared_data):
    traj = read_kitti_poses(shared_data / "kitti_odometry_poses" / "00.txt")
    assert len(traj) == 4541
    assert np.allclose(traj.poses[0], np.eye(4), atol=1e-6)


@pytest.mark.parametrize(
    "text, message",
    [
        ("", "no poses"),
        ("1 2 3\n", "expected 12 numbers"),
        ("1 0 0 0 0 1 0 0 0 0 1 0\n1 0 0 0 0 1 0 0 0 0 1\n", ":2: expected 12"),
        ("1 0 0 0 0 1 0 0 0 0 1 x\n", "not a number"),
        ("1 0 0 nan 0 1 0 0 0 0 1 0\n", "non-finite"),
        ("2 0 0 0 0 1 0 0 0 0 1 0\n", "not orthonormal"),
    ],
)
def test_kitti_errors_name_file_and_line(tmp_path, text, message):
    path = tmp_path / "bad.txt"
    path.write_text(text)
    with pytest.raises(TrajectoryFormatError, match=message) as info:
        read_kitti_poses(path)
    assert "bad.txt" in str(info.value)


def test_missing_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="nope.txt"):
        read_kitti_poses(tmp_path / "nope.txt")


def test_tum_zero_quaternion(tmp_path):
    path = tmp_path / "bad.tum"
    path.write_text("0 1 2 3 0 0 0 0\n")
    with pytest.raises(TrajectoryFormatError, match="zero quaternion"):
        read_tum(path)
