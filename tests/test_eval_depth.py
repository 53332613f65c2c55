"""Depth evaluation (dslam.eval.depth, `dslam eval depth`): Eigen et al.'s metrics, native and median-scaled."""
from __future__ import annotations

import json

import numpy as np
import pytest

from dslam.cli import main as dslam
from dslam.data.kitti import KittiSequence, write_calib, write_depth_png, write_image, write_times
from dslam.data.view import network_view
from dslam.eval.depth import depth_metrics, evaluate_depth, garg_mask
from dslam.geometry import PinholeCamera

CAMERA = PinholeCamera(100.0, 100.0, 59.5, 29.5, 120, 60)  # square pixels, not the networks' shape


def _sequence(tmp_path, depth_of_column, frames: int = 2) -> KittiSequence:
    folder = tmp_path / "seq"
    P = np.c_[CAMERA.K, np.zeros(3)]  # noqa: N806
    right = P.copy()
    right[0, 3] = -0.5 * CAMERA.fx
    write_calib(folder / "calib.txt", {"P2": P, "P3": right})
    write_times(folder / "times.txt", np.arange(frames) * 0.1)
    rng = np.random.default_rng(0)
    depth = np.tile(depth_of_column(np.arange(CAMERA.width, dtype=float)), (CAMERA.height, 1))
    for index in range(frames):
        for side in ("image_2", "image_3"):
            write_image(folder / side / f"{index:06d}.png", rng.integers(0, 255, (60, 120, 3), dtype=np.uint8))
        write_depth_png(folder / "depth" / f"{index:06d}.png", depth)
    return KittiSequence.open(folder, load_right=False, load_depth=True)


def test_metrics_of_known_errors():
    truth = np.array([10.0, 20.0, 40.0, 5.0])
    predicted = np.array([12.0, 20.0, 30.0, 5.0])
    metrics = depth_metrics(predicted, truth)
    assert metrics["abs_rel"] == pytest.approx((0.2 + 0 + 0.25 + 0) / 4)
    assert metrics["sq_rel"] == pytest.approx((4 / 10 + 100 / 40) / 4)
    assert metrics["rmse_m"] == pytest.approx(np.sqrt((4 + 100) / 4))
    assert metrics["rmse_log"] == pytest.approx(np.sqrt((np.log(1.2) ** 2 + np.log(0.75) ** 2) / 4))
    assert metrics["delta1"] == pytest.approx(0.75)  # ratios 1.2, 1, 1.333, 1: one at or above 1.25
    with pytest.raises(ValueError, match="positive"):
        depth_metrics(np.array([0.0]), np.array([1.0]))


def test_metrics_delta_thresholds():
    truth = np.ones(4) * 10.0
    predicted = np.array([10.0, 13.0, 17.0, 30.0])  # ratios 1, 1.3, 1.7, 3
    metrics = depth_metrics(predicted, truth)
    assert (metrics["delta1"], metrics["delta2"], metrics["delta3"]) == (0.25, 0.5, 0.75)


def test_a_net_twice_too_far_is_wrong_natively_and_right_median_scaled(tmp_path):
    sequence = _sequence(tmp_path, lambda u: 10.0 + 0.0 * u)
    result = evaluate_depth(sequence, lambda image: np.full((32, 104), 20.0, np.float32), (608, 160), garg_crop=False)
    assert result.native.frames == 2
    assert result.native.abs_rel == pytest.approx(1.0, abs=2e-3)
    assert result.native.delta3 == 0.0
    assert result.median_scaled.abs_rel == pytest.approx(0.0, abs=2e-3)
    assert result.median_scaled.delta1 == 1.0
    np.testing.assert_allclose(result.scale_ratios, 0.5, atol=1e-3)


def test_the_nets_depth_is_put_back_where_its_pixels_came_from(tmp_path):
    """The ground truth grows along the columns; a 'net' that answers exactly in its own view's
    pixels (dslam.data.view) scores nearly perfectly only if the depth is resized back onto the
    right crop box; a shifted answer does not."""
    column_depth = lambda u: 5.0 + 0.25 * u  # noqa: E731
    sequence = _sequence(tmp_path, column_depth)
    view = network_view(CAMERA, (608, 160))
    assert view.crop[3] < CAMERA.height  # a real crop: rows are cut
    x0, _, width, _ = view.crop

    def net(image: np.ndarray, shift_px: float = 0.0) -> np.ndarray:
        columns = (np.arange(image.shape[1]) + 0.5) * width / image.shape[1] - 0.5 + x0 + shift_px
        return np.tile(column_depth(columns), (image.shape[0], 1)).astype(np.float32)

    exact = evaluate_depth(sequence, net, (608, 160), garg_crop=False)
    assert exact.native.abs_rel < 1e-3 and exact.native.delta1 == 1.0
    shifted = evaluate_depth(sequence, lambda image: net(image, shift_px=8.0), (608, 160), garg_crop=False)
    assert shifted.native.abs_rel > 0.03


def test_garg_box_and_errors(tmp_path):
    mask = garg_mask(375, 1242)
    assert mask.sum() == (int(0.99189189 * 375) - int(0.40810811 * 375)) * (int(0.96405229 * 1242) - int(0.03594771 * 1242))
    sequence = _sequence(tmp_path, lambda u: 200.0 + 0.0 * u)  # all beyond 80 m
    with pytest.raises(ValueError, match="no frame with a ground-truth depth"):
        evaluate_depth(sequence, lambda image: np.ones((8, 8), np.float32), (608, 160))
    resized = KittiSequence.open(tmp_path / "seq", load_right=False, load_depth=True, size=(60, 30))
    with pytest.raises(ValueError, match="native size"):
        evaluate_depth(resized, lambda image: image, (608, 160))


def test_cli_scores_the_shipped_net(tmp_path, capsys):
    _sequence(tmp_path, lambda u: 8.0 + 0.05 * u)
    assert dslam(["eval", "depth", "--sequence", str(tmp_path / "seq"), "--json", "--no-garg-crop"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["native"]["frames"] == 2 and report["median_scaled"]["pixels"] > 0
    assert 0.0 <= report["median_scaled"]["delta1"] <= 1.0 and report["garg_crop"] is False
    assert report["calibration"] == "curve of 11 knots"  # the shipped card's (docs/vo.md)
    assert dslam(["eval", "depth", "--sequence", str(tmp_path / "seq"), "--json", "--no-garg-crop", "--no-calibration"]) == 0
    raw = json.loads(capsys.readouterr().out)
    assert raw["calibration"] == "none" and raw["native"]["abs_rel"] != report["native"]["abs_rel"]
    # median scaling divides a constant factor out, not a curve: both change, the pixels do not
    assert raw["native"]["pixels"] == report["native"]["pixels"]


def test_real_kitti_raw_lidar(shared_data, capsys):
    drive = shared_data / "kitti_raw_0023_tiny"
    if not drive.is_dir():
        pytest.skip("kitti_raw_0023_tiny not in the shared data")
    assert dslam(["eval", "depth", "--sequence", str(drive), "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["layout"] == "kitti-raw" and report["native"]["frames"] == 7
    # a sane net on real street images: errors of tens of per cent, not of orders of magnitude
    assert 0.05 < report["native"]["abs_rel"] < 0.6 and report["native"]["delta3"] > 0.7
