"""Sequence layouts besides KITTI odometry: EuRoC / ASL, KITTI raw, and the layout detection."""
from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from dslam.data.euroc import EurocFormatError, EurocSequence, interpolate_poses
from dslam.data.images import write_image
from dslam.data.kitti import KittiFormatError
from dslam.data.kitti_raw import EARTH_RADIUS_M, KittiRawSequence
from dslam.data.sequence import UnknownLayoutError, detect_layout, open_sequence
from dslam.geometry import se3, se3_inverse

SIZE = (320, 240)
K0 = np.array([[260.0, 0.0, 158.0], [0.0, 258.0, 122.0], [0.0, 0.0, 1.0]])
K1 = np.array([[262.0, 0.0, 163.0], [0.0, 259.0, 118.0], [0.0, 0.0, 1.0]])
D0 = np.array([-0.28, 0.07, 2e-4, 2e-5])
D1 = np.array([-0.27, 0.075, -1e-4, -3e-5])
BODY_FROM_CAM0 = se3(Rotation.from_euler("xyz", [0.02, -0.01, 1.55]).as_matrix(), [-0.02, -0.06, 0.01])
CAM0_FROM_CAM1 = se3(Rotation.from_euler("xyz", [0.004, -0.006, 0.003]).as_matrix(), [0.11, 0.002, -0.001])
T0_NS = 1_403_715_273_262_142_976
IMAGE_STEP_NS = 50_000_000
GT_STEP_NS = 40_000_000


def _yaml_camera(path: Path, body_from_cam: np.ndarray, K: np.ndarray, D: np.ndarray) -> None:  # noqa: N803
    numbers = ", ".join(f"{v:.12g}" for v in body_from_cam.reshape(-1))
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(
        "%YAML:1.0\nsensor_type: camera\nT_BS:\n  cols: 4\n  rows: 4\n"
        f"  data: [{numbers}]\nrate_hz: 20\nresolution: [{SIZE[0]}, {SIZE[1]}]\ncamera_model: pinhole\n"
        f"intrinsics: [{K[0, 0]}, {K[1, 1]}, {K[0, 2]}, {K[1, 2]}]\ndistortion_model: radial-tangential\n"
        f"distortion_coefficients: [{', '.join(str(v) for v in D)}]\n"
    )


def _dots(pixels: np.ndarray, sigma: float = 1.6) -> np.ndarray:
    v, u = np.mgrid[0:SIZE[1], 0:SIZE[0]].astype(float)
    image = np.zeros((SIZE[1], SIZE[0]))
    for x, y in pixels:
        image += np.exp(-((u - x) ** 2 + (v - y) ** 2) / (2 * sigma**2))
    return np.clip(image * 250, 0, 255).round().astype(np.uint8)


#: points in camera 0's frame, spread over the view and in depth
POINTS_CAM0 = np.array([[x, y, z] for x, y, z in [(-1.2, -0.7, 4.0), (0.0, -0.8, 6.0), (1.3, -0.6, 5.0),
                                                  (-1.5, 0.6, 7.0), (0.2, 0.5, 3.0), (1.6, 0.8, 8.0)]])


def _body_pose(t_s: float) -> np.ndarray:
    """A body moving at constant velocity and turning at a constant rate about a fixed axis."""
    rotation = Rotation.from_rotvec(np.array([0.1, 0.2, 0.9]) * 0.3 * t_s) * Rotation.from_euler("z", 0.4)
    return se3(rotation.as_matrix(), np.array([1.0, 2.0, 0.9]) + np.array([0.4, -0.2, 0.1]) * t_s)


def _write_euroc(root: Path, frames: int = 6, gt_until_frame: float = 4.5) -> Path:
    mav0 = root / "mav0"
    _yaml_camera(mav0 / "cam0" / "sensor.yaml", BODY_FROM_CAM0, K0, D0)
    _yaml_camera(mav0 / "cam1" / "sensor.yaml", BODY_FROM_CAM0 @ CAM0_FROM_CAM1, K1, D1)
    points_cam1 = (se3_inverse(CAM0_FROM_CAM1) @ np.c_[POINTS_CAM0, np.ones(len(POINTS_CAM0))].T).T[:, :3]
    left, _ = cv2.projectPoints(POINTS_CAM0, np.zeros(3), np.zeros(3), K0, D0)
    right, _ = cv2.projectPoints(points_cam1, np.zeros(3), np.zeros(3), K1, D1)
    for cam, pixels in (("cam0", left[:, 0]), ("cam1", right[:, 0])):
        lines = ["#timestamp [ns],filename"]
        for index in range(frames):
            stamp = T0_NS + index * IMAGE_STEP_NS
            write_image(mav0 / cam / "data" / f"{stamp}.png", _dots(pixels))
            lines.append(f"{stamp},{stamp}.png")
        (mav0 / cam / "data.csv").write_text("\n".join(lines) + "\n")
    # ground truth from 30 ms before the first image to frame gt_until_frame, every 40 ms
    rows = ["#time(ns),px,py,pz,qw,qx,qy,qz,vx,vy,vz"]
    stamp = T0_NS - 30_000_000
    while stamp <= T0_NS + gt_until_frame * IMAGE_STEP_NS:
        pose = _body_pose((stamp - T0_NS) * 1e-9)
        qx, qy, qz, qw = Rotation.from_matrix(pose[:3, :3]).as_quat()
        rows.append(f"{stamp},{pose[0, 3]:.9f},{pose[1, 3]:.9f},{pose[2, 3]:.9f},{qw:.12f},{qx:.12f},{qy:.12f},{qz:.12f},0,0,0")
        stamp += GT_STEP_NS
    (mav0 / "state_groundtruth_estimate0").mkdir(parents=True)
    (mav0 / "state_groundtruth_estimate0" / "data.csv").write_text("\n".join(rows) + "\n")
    return root


def _centroid(image: np.ndarray, near: np.ndarray, radius: float = 5.0) -> np.ndarray:
    grey = image[..., 0].astype(float) if image.ndim == 3 else image.astype(float)
    v, u = np.mgrid[0:grey.shape[0], 0:grey.shape[1]].astype(float)
    weights = grey * (((u - near[0]) ** 2 + (v - near[1]) ** 2) <= radius**2)
    return np.array([(weights * u).sum(), (weights * v).sum()]) / weights.sum()


def test_euroc_pair_is_undistorted_and_rectified_onto_common_rows(tmp_path):
    seq = EurocSequence.open(_write_euroc(tmp_path / "asl"))
    assert seq.layout == "euroc" and detect_layout(tmp_path / "asl") == "euroc"
    assert seq.baseline_m == pytest.approx(np.linalg.norm(CAM0_FROM_CAM1[:3, 3]), rel=1e-6)
    rect = seq.rectification
    frame = seq.frame(0)
    for point in POINTS_CAM0:
        in_rect = rect.rect_from_left @ point
        left = rect.P1 @ np.r_[in_rect, 1.0]
        right = rect.P2 @ np.r_[in_rect, 1.0]
        left, right = left[:2] / left[2], right[:2] / right[2]
        found_left, found_right = _centroid(frame.left, left), _centroid(frame.right, right)
        np.testing.assert_allclose(found_left, left, atol=0.15)
        np.testing.assert_allclose(found_right, right, atol=0.15)
        # same row, and the disparity gives the point's depth back: Z = f B / d
        assert abs(found_left[1] - found_right[1]) < 0.2
        depth = seq.camera.fx * seq.baseline_m / (found_left[0] - found_right[0])
        assert depth == pytest.approx(in_rect[2], rel=0.03)


def test_euroc_ground_truth_is_the_rectified_camera_at_image_times_and_late_frames_are_dropped(tmp_path):
    seq = EurocSequence.open(_write_euroc(tmp_path / "asl", frames=6, gt_until_frame=4.5))
    # frame 5 (250 ms) lies after the last ground-truth sample (250 - 30 = 220 ms from the first)
    assert len(seq) == 5 and any("dropped" in note for note in seq.notes)
    stamps = T0_NS + np.arange(5) * IMAGE_STEP_NS
    np.testing.assert_array_equal(seq.timestamps_ns, stamps)
    cam0_from_rect = se3(seq.rectification.rect_from_left.T)
    world_from_cam = np.stack([_body_pose((s - T0_NS) * 1e-9) @ BODY_FROM_CAM0 @ cam0_from_rect for s in stamps])
    expected = se3_inverse(world_from_cam[0]) @ world_from_cam
    np.testing.assert_allclose(seq.poses, expected, atol=2e-6)
    # image times 0, 50, 100, ... ms against samples at -30, 10, 50, 90, ...: only frame 1 hits one
    np.testing.assert_array_equal(seq.interpolated, [True, False, True, True, True])
    assert seq.frame(0).left.shape == (SIZE[1], SIZE[0], 3)
    small = EurocSequence.open(tmp_path / "asl", size=(64, 24))
    assert small.frame(1).left.shape == (24, 64, 3) and small.camera.width == 64


def test_interpolation_is_linear_in_translation_and_slerp_in_rotation():
    times = np.array([0, 100, 200], dtype=np.int64) * 1_000_000
    poses = np.stack([se3(Rotation.from_rotvec([0, 0, 0.2 * k]).as_matrix(), [k, 2.0 * k, 0]) for k in range(3)])
    query = np.array([50, 100, 150, 250, -10], dtype=np.int64) * 1_000_000
    out, valid, exact = interpolate_poses(times, poses, query)
    np.testing.assert_array_equal(valid, [True, True, True, False, False])
    np.testing.assert_array_equal(exact, [False, True, False, False, False])
    np.testing.assert_allclose(out[0, :3, 3], [0.5, 1.0, 0.0])
    assert Rotation.from_matrix(out[2, :3, :3]).as_rotvec()[2] == pytest.approx(0.3)
    # a gap wider than max_gap_s is not interpolated across
    _, valid, _ = interpolate_poses(times, poses, query[:1], max_gap_s=0.05)
    assert not valid[0]


def test_euroc_malformed_files_are_named(tmp_path):
    root = _write_euroc(tmp_path / "asl", frames=3)
    yaml_path = root / "mav0" / "cam1" / "sensor.yaml"
    good_yaml = yaml_path.read_text()
    yaml_path.write_text(good_yaml.replace("intrinsics: [262.0, 259.0, 163.0, 118.0]", "intrinsics: [262.0, 259.0, 163.0]"))
    with pytest.raises(EurocFormatError, match=r"cam1/sensor.yaml: 'intrinsics' must hold 4 numbers"):
        EurocSequence.open(root)
    yaml_path.write_text(good_yaml.replace("camera_model: pinhole", "camera_model: [pinhole"))
    with pytest.raises(EurocFormatError, match=r"cam1/sensor.yaml:\d+: not valid YAML"):
        EurocSequence.open(root)
    yaml_path.write_text(good_yaml.replace("radial-tangential", "equidistant"))
    with pytest.raises(EurocFormatError, match="equidistant"):
        EurocSequence.open(root)
    yaml_path.write_text(good_yaml)
    csv_path = root / "mav0" / "cam0" / "data.csv"
    lines = csv_path.read_text().splitlines()
    csv_path.write_text("\n".join(lines[:2] + ["12x4,foo.png"] + lines[2:]) + "\n")
    with pytest.raises(EurocFormatError, match=r"cam0/data.csv:3: timestamp '12x4' is not an integer"):
        EurocSequence.open(root)
    csv_path.write_text("\n".join(lines) + "\n")
    gt_path = root / "mav0" / "state_groundtruth_estimate0" / "data.csv"
    gt_lines = gt_path.read_text().splitlines()
    gt_path.write_text("\n".join(gt_lines[:3] + ["1403715273262142976,1,2,3"] + gt_lines[3:]) + "\n")
    with pytest.raises(EurocFormatError, match=r"state_groundtruth_estimate0/data.csv:4: expected at least 8 columns"):
        EurocSequence.open(root)


def _write_kitti_raw(root: Path, frames: int = 3, step_m: float = 1.5, lat_deg: float = 49.0) -> Path:
    date = root / "2011_09_26"
    drive = date / "2011_09_26_drive_0001_sync"
    fx, cx, cy = 200.0, 100.0, 30.0
    p2 = [fx, 0, cx, 0.06 * fx, 0, fx, cy, 0, 0, 0, 1, 0]
    p3 = [fx, 0, cx, -0.47 * fx, 0, fx, cy, 0, 0, 0, 1, 0]
    date.mkdir(parents=True)
    (date / "calib_cam_to_cam.txt").write_text(
        "calib_time: 09-Jan-2012 13:57:47\ncorner_dist: 9.95e-02\nR_rect_00: 1 0 0 0 1 0 0 0 1\n"
        f"P_rect_02: {' '.join(map(str, p2))}\nP_rect_03: {' '.join(map(str, p3))}\n")
    # velodyne x forward, y left, z up -> camera x right, y down, z forward
    (date / "calib_velo_to_cam.txt").write_text("calib_time: x\nR: 0 -1 0 0 0 -1 1 0 0\nT: 0 0 0\n")
    (date / "calib_imu_to_velo.txt").write_text("calib_time: x\nR: 1 0 0 0 1 0 0 0 1\nT: 0 0 0\n")
    rng = np.random.default_rng(0)
    for side in ("image_02", "image_03"):
        for index in range(frames):
            write_image(drive / side / "data" / f"{index:010d}.png", rng.integers(0, 255, (62, 205, 3), dtype=np.uint8))
    (drive / "image_02" / "timestamps.txt").write_text(
        "".join(f"2011-09-26 13:17:59.{287203584 + 103765000 * k:09d}\n" for k in range(frames + 2)))
    (drive / "oxts" / "data").mkdir(parents=True)
    dlon_deg = np.rad2deg(step_m / (EARTH_RADIUS_M * np.cos(np.deg2rad(lat_deg))))
    for index in range(frames):  # heading east (yaw 0), level
        values = [lat_deg, 8.0 + index * dlon_deg, 110.0, 0.0, 0.0, 0.0] + [0.0] * 24
        (drive / "oxts" / "data" / f"{index:010d}.txt").write_text(" ".join(f"{v:.14f}" for v in values) + "\n")
    (drive / "proj_depth" / "velodyne" / "image_02").mkdir(parents=True)
    depth = np.zeros((62, 205), np.float32)
    depth[40, 50] = 12.5
    np.savez(drive / "proj_depth" / "velodyne" / "image_02" / "0000000001.npz", velodyne_depth=depth)
    return drive


def test_kitti_raw_camera_times_oxts_poses_and_lidar_depth(tmp_path):
    drive = _write_kitti_raw(tmp_path / "raw")
    assert detect_layout(drive) == "kitti-raw" and detect_layout(drive.parent) == "kitti-raw"
    seq = open_sequence(tmp_path / "raw", load_depth=True)
    assert isinstance(seq, KittiRawSequence) and seq.layout == "kitti-raw" and len(seq) == 3
    assert seq.camera.fx == 200.0 and seq.camera.cx == 100.0
    assert seq.baseline_m == pytest.approx(0.53)
    np.testing.assert_allclose(seq.cam0_from_left[:3, 3], [-0.06, 0, 0])
    np.testing.assert_allclose(np.diff(seq.timestamps_s), 0.103765, atol=1e-6)
    # 1.5 m east a frame, heading east: camera 0 moves 1.5 m along its z (forward)
    np.testing.assert_allclose(seq.poses[:, :3, 3], [[0, 0, 0], [0, 0, 1.5], [0, 0, 3.0]], atol=1e-6)
    np.testing.assert_allclose(seq.poses[:, :3, :3], np.tile(np.eye(3), (3, 1, 1)), atol=1e-9)
    assert seq.frame(0).depth_m is None  # no lidar file for frame 0
    assert seq.frame(1).depth_m[40, 50] == pytest.approx(12.5)
    (drive / "image_02" / "timestamps.txt").write_text("2011-09-26 13:17:59.2\n2011-09-26 noon\n")
    with pytest.raises(KittiFormatError, match=r"image_02/timestamps.txt:2: not a 'YYYY-MM-DD"):
        KittiRawSequence.open(drive)


def test_kitti_raw_calibration_errors_name_file_and_line(tmp_path):
    drive = _write_kitti_raw(tmp_path / "raw")
    calib = drive.parent / "calib_cam_to_cam.txt"
    calib.write_text(calib.read_text().replace("P_rect_03: 200.0", "P_rect_03: two"))
    with pytest.raises(KittiFormatError, match=r"calib_cam_to_cam.txt:5: not a number"):
        KittiRawSequence.open(drive)


def test_an_unknown_folder_is_refused_saying_what_was_looked_for(tmp_path):
    (tmp_path / "photos").mkdir()
    with pytest.raises(UnknownLayoutError, match="calib.txt.*mav0.*calib_cam_to_cam.txt"):
        open_sequence(tmp_path / "photos")
    with pytest.raises(FileNotFoundError, match="sequence folder not found"):
        detect_layout(tmp_path / "absent")
    with pytest.raises(ValueError, match="unknown layout"):
        open_sequence(tmp_path / "photos", layout="tum")


def test_real_euroc_clip_reads_rectified_with_its_ground_truth(shared_data):
    root = shared_data / "euroc_v1_01_micro"
    if not root.is_dir():
        pytest.skip("euroc_v1_01_micro not in the shared data")
    seq = open_sequence(root, size=(608, 160))
    assert seq.layout == "euroc" and len(seq) == 95 and seq.poses is not None
    assert seq.baseline_m == pytest.approx(0.110, abs=0.002)
    assert int((~seq.interpolated).sum()) == 77  # as the data's README says
    frame = seq.frame(20)
    assert frame.left.shape == (160, 608, 3) and frame.right.shape == (160, 608, 3)
    native = open_sequence(root).frame(20)
    orb = cv2.ORB_create(1500)
    kl, dl = orb.detectAndCompute(native.left[..., 0], None)
    kr, dr = orb.detectAndCompute(native.right[..., 0], None)
    matches = cv2.BFMatcher(cv2.NORM_HAMMING, crossCheck=True).match(dl, dr)
    dy = np.array([kl[m.queryIdx].pt[1] - kr[m.trainIdx].pt[1] for m in matches])
    assert np.median(np.abs(dy)) < 0.5  # rectified: matches share their rows


def test_real_kitti_raw_drive_reads_with_oxts_poses_and_lidar(shared_data):
    root = shared_data / "kitti_raw_0023_tiny"
    if not root.is_dir():
        pytest.skip("kitti_raw_0023_tiny not in the shared data")
    seq = open_sequence(root, load_depth=True)
    assert seq.layout == "kitti-raw" and len(seq) == 7 and seq.oxts
    assert seq.camera.fx == pytest.approx(721.5377) and seq.baseline_m == pytest.approx(0.532, abs=0.002)
    # the car drives about 9 m/s: 0.9 m a frame, forward (camera z)
    steps = np.diff(seq.poses[:, :3, 3], axis=0)
    assert np.all((steps[:, 2] > 0.8) & (steps[:, 2] < 1.05))
    assert (seq.frame(0).depth_m > 0).mean() > 0.02


def test_vo_run_and_eval_odometry_on_an_asl_folder(tmp_path, capsys):
    from dslam.cli import main as dslam

    root = _write_euroc(tmp_path / "asl", frames=6, gt_until_frame=4.5)
    out = tmp_path / "vo.txt"
    assert dslam(["vo", "run", "--sequence", str(root), "--out", str(out), "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["layout"] == "euroc" and report["frames"] == 5 and report["image_size"] == [608, 160]
    assert any("dropped" in note for note in report["notes"])
    assert report["ground"] is None  # an ASL folder states no camera height: no road-plane scale
    # a given height turns it on (this drive's six frames hold no keyframe pair far enough apart)
    assert dslam(["vo", "run", "--sequence", str(root), "--out", str(tmp_path / "vo_h.txt"), "--json",
                  "--camera-height", "1.2"]) == 0
    ground = json.loads(capsys.readouterr().out)["ground"]
    assert ground["camera_height_m"] == 1.2 and ground["factor"] == 1.0
    for bad, message in ((["--camera-height", "-1"], "camera height"),
                         (["--camera-height", "1.2", "--vo", "posenet"], "--camera-height applies")):
        assert dslam(["vo", "run", "--sequence", str(root), "--out", str(tmp_path / "x.txt")] + bad) == 2
        assert message in capsys.readouterr().err
    # (the synthetic drive is a straight line: origin alignment, se3 / sim3 would be degenerate)
    assert dslam(["eval", "odometry", "--gt", str(root), "--est", str(out), "--align", "origin", "--json"]) == 0
    scored = json.loads(capsys.readouterr().out)
    assert scored["poses"] == 5 and scored["pairing"] == "rows" and scored["alignment"] == "origin"
    assert scored["ground_truth"]["layout"] == "euroc" and scored["ate_m"] >= 0.0
    # an estimate of the first frames only (vo run --max-frames) pairs with the first poses
    truncated = tmp_path / "vo3.txt"
    truncated.write_text("".join(out.read_text().splitlines(keepends=True)[:3]))
    assert dslam(["eval", "odometry", "--gt", str(root), "--est", str(truncated), "--align", "origin", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["poses"] == 3


def test_vo_run_refuses_an_unknown_folder_in_one_line(tmp_path, capsys):
    from dslam.cli import main as dslam

    (tmp_path / "holiday").mkdir()
    assert dslam(["vo", "run", "--sequence", str(tmp_path / "holiday"), "--out", str(tmp_path / "x.txt")]) == 2
    assert "not a sequence folder of a known layout" in capsys.readouterr().err
    assert dslam(["vo", "run", "--sequence", str(tmp_path / "holiday"), "--layout", "euroc",
                  "--out", str(tmp_path / "x.txt")]) == 2
    assert "no mav0/cam0/data.csv" in capsys.readouterr().err
