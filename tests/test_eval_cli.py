"""`dslam eval odometry` and `dslam eval place` through ``dslam.cli.main``."""
from __future__ import annotations

import json

import numpy as np
import pytest

from dslam.cli import main
from dslam.data.trajectory import write_kitti_poses, write_tum
from dslam.eval.odometry import kitti_odometry_error
from dslam.eval.trajectory import ate
from dslam.geometry import se3_from_vec6


def drive(frames: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    poses = [np.eye(4)]
    for _ in range(frames - 1):
        poses.append(poses[-1] @ se3_from_vec6([0.0, 0.0, 1.5, rng.normal(0, 0.01), rng.normal(0, 0.04), 0.0]))
    return np.stack(poses)


def noisy(poses: np.ndarray, seed: int, scale: float = 1.0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    out = [poses[0].copy()]
    for a, b in zip(poses[:-1], poses[1:]):
        rel = np.linalg.inv(a) @ b @ se3_from_vec6(np.r_[rng.normal(0, 0.02, 3), rng.normal(0, 0.001, 3)])
        rel[:3, 3] *= scale
        out.append(out[-1] @ rel)
    return np.stack(out)


@pytest.fixture()
def odometry_files(tmp_path):
    gt = drive(300, seed=1)  # about 450 m
    est = noisy(gt, seed=2, scale=0.5)  # a monocular estimate at half scale
    return gt, est, write_kitti_poses(tmp_path / "gt.txt", gt), write_kitti_poses(tmp_path / "est.txt", est)


def run_json(capsys, argv: list[str]) -> dict:
    assert main(argv) == 0
    return json.loads(capsys.readouterr().out)


def test_odometry_json_default_se3_reports_the_devkit_metric(odometry_files, capsys):
    gt, est, gt_path, est_path = odometry_files
    report = run_json(capsys, ["eval", "odometry", "--gt", str(gt_path), "--est", str(est_path), "--json"])
    expected = kitti_odometry_error(gt, est)
    assert report["alignment"] == "se3" and report["kitti_alignment"] == "none"
    assert report["t_err_pct"] == pytest.approx(expected.t_err_pct, rel=1e-6)
    assert report["r_err_deg_per_100m"] == pytest.approx(expected.r_err_deg_per_100m, rel=1e-6)
    assert report["segments"] == expected.segments
    assert report["ate_m"] == pytest.approx(ate(gt, est, "se3").rmse_m, rel=1e-6)
    assert report["rpe"]["pairs"] == 299 and report["rpe"]["delta_unit"] == "frames"
    assert [row["length_m"] for row in report["per_length"]] == [100.0, 200.0, 300.0, 400.0]


def test_odometry_sim3_corrects_scale_before_the_kitti_metric(odometry_files, capsys, tmp_path):
    gt, est, gt_path, est_path = odometry_files
    argv = ["eval", "odometry", "--gt", str(gt_path), "--est", str(est_path), "--json"]
    plain = run_json(capsys, argv)
    sim3 = run_json(capsys, argv + ["--align", "sim3", "--plot", str(tmp_path / "plots")])
    assert sim3["alignment"] == "sim3" and sim3["kitti_alignment"] == "sim3"
    assert sim3["alignment_scale"] == pytest.approx(2.0, rel=0.05)
    assert plain["t_err_pct"] > 40  # half scale: about 50 % of every segment is missing
    assert sim3["t_err_pct"] < 5 and sim3["ate_m"] < plain["ate_m"]
    for name in ("trajectory.png", "trajectory.json", "per_length_errors.png", "est_aligned.txt", "odometry.json"):
        assert (tmp_path / "plots" / name).is_file()


def test_odometry_table_output(odometry_files, capsys):
    _, _, gt_path, est_path = odometry_files
    assert main(["eval", "odometry", "--gt", str(gt_path), "--est", str(est_path), "--align", "none"]) == 0
    out = capsys.readouterr().out
    assert "alignment none" in out and "KITTI t_err" in out and "ATE rmse" in out and "per length" in out


def test_odometry_short_trajectory_reports_no_kitti_segments(tmp_path, capsys):
    gt = drive(40, seed=3)  # 58.5 m
    gt_path, est_path = write_kitti_poses(tmp_path / "gt.txt", gt), write_kitti_poses(tmp_path / "est.txt", noisy(gt, 4))
    report = run_json(capsys, ["eval", "odometry", "--gt", str(gt_path), "--est", str(est_path), "--json"])
    assert report["t_err_pct"] is None and report["segments"] == 0
    assert "shorter than the shortest segment" in report["kitti_note"]
    assert report["ate_m"] >= 0


def test_odometry_tum_and_indexed_kitti_inputs(tmp_path, capsys):
    gt = drive(200, seed=5)
    times = np.arange(200) * 0.1
    gt_tum = write_tum(tmp_path / "gt.tum", gt, times)
    est_tum = write_tum(tmp_path / "est.tum", gt[20:180], times[20:180] + 0.002)
    report = run_json(capsys, ["eval", "odometry", "--gt", str(gt_tum), "--est", str(est_tum), "--json"])
    assert report["pairing"] == "timestamp" and report["poses"] == 160
    assert report["ate_m"] == pytest.approx(0.0, abs=1e-6)

    rows = np.arange(0, 200, 2)
    est_idx = write_kitti_poses(tmp_path / "est_idx.txt", gt[rows], frame_indices=rows)
    gt_kitti = write_kitti_poses(tmp_path / "gt.txt", gt)
    report = run_json(capsys, ["eval", "odometry", "--gt", str(gt_kitti), "--est", str(est_idx), "--json"])
    assert report["pairing"] == "frame_index" and report["poses"] == 100


def test_odometry_mismatched_lengths_is_a_one_line_error(odometry_files, tmp_path, capsys):
    gt, _, gt_path, _ = odometry_files
    short = write_kitti_poses(tmp_path / "short.txt", gt[:100])
    assert main(["eval", "odometry", "--gt", str(gt_path), "--est", str(short)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("dslam eval: error: ground truth has 300 poses and the estimate 100")
    assert main(["eval", "odometry", "--gt", str(tmp_path / "nope.txt"), "--est", str(short)]) == 2
    assert "trajectory file not found" in capsys.readouterr().err


@pytest.fixture()
def place_files(tmp_path):
    # Two passes along the same street; descriptors are noisy positions, every second frame.
    positions = np.zeros((400, 3))
    positions[:200, 2] = np.arange(200.0)
    positions[200:, 2] = np.arange(200.0)
    positions[200:, 0] = 1.0
    poses = np.tile(np.eye(4), (400, 1, 1))
    poses[:, :3, 3] = positions
    frames = np.arange(0, 400, 2)
    descriptors = (positions[frames] + np.random.default_rng(6).normal(0, 0.5, (200, 3))).astype(np.float32)
    np.save(tmp_path / "desc.npy", descriptors)
    np.save(tmp_path / "desc.frames.npy", frames.astype(np.int64))
    return tmp_path / "desc.npy", write_kitti_poses(tmp_path / "poses.txt", poses)


def test_place_json(place_files, capsys, tmp_path):
    desc, poses = place_files
    argv = ["eval", "place", "--descriptors", str(desc), "--poses", str(poses), "--json", "--metric", "l2"]
    report = run_json(capsys, argv + ["--plot", str(tmp_path / "plots")])
    assert report["positives"] == 100 and report["descriptor_count"] == 200
    assert report["recall_at_1"] > 0.9 and report["auc"] > 0.9
    for key in ("auc", "recall_at_100_precision", "max_f1", "recall_at_1"):
        assert 0.0 <= report[key] <= 1.0
    assert (tmp_path / "plots" / "pr_curve.png").is_file() and (tmp_path / "plots" / "pr_curve.json").is_file()

    pairs = tmp_path / "pairs.txt"
    pairs.write_text("".join(f"{200 + f} {f}\n" for f in range(0, 200, 2)))
    by_pairs = run_json(capsys, argv + ["--pairs", str(pairs)])
    assert by_pairs["positives"] == 100 and by_pairs["ground_truth"] == str(pairs)

    assert main(argv[:-3]) == 0
    assert "recall@1" in capsys.readouterr().out


def test_place_validation_errors(place_files, tmp_path, capsys):
    desc, poses = place_files
    argv = ["eval", "place", "--descriptors", str(desc), "--poses", str(poses)]

    frames = np.load(tmp_path / "desc.frames.npy")
    np.save(tmp_path / "desc.frames.npy", frames[:-1])
    assert main(argv) == 2
    assert "200 descriptors in desc.npy but frame indices of shape (199,)" in capsys.readouterr().err

    np.save(tmp_path / "desc.frames.npy", frames + 10)  # the last frames run past the 400 poses
    assert main(argv) == 2
    assert "frame 400 is not among the 400 poses" in capsys.readouterr().err

    np.save(tmp_path / "desc.frames.npy", frames)
    descriptors = np.load(desc)
    descriptors[7, 1] = np.nan
    np.save(desc, descriptors)
    assert main(argv) == 2
    assert "desc.npy: descriptor row 7 contains NaN" in capsys.readouterr().err
