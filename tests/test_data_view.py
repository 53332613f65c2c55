"""The networks' input (dslam.data.view): crop to the networks' view, resize, intrinsics to match."""
from __future__ import annotations

import numpy as np
import pytest

from dslam.data.view import NETWORK_PIXEL_ASPECT, network_view
from dslam.geometry import PinholeCamera

EUROC_RECTIFIED = PinholeCamera(436.2, 436.2, 364.4, 257.0, 752, 480)
KITTI_00 = PinholeCamera(718.856, 718.856, 607.1928, 185.2157, 1241, 376)


def _dots(camera: PinholeCamera, pixels: np.ndarray, sigma: float) -> np.ndarray:
    """A float image of Gaussian dots centred on ``pixels`` (pixel centres at integers)."""
    v, u = np.mgrid[0:camera.height, 0:camera.width].astype(float)
    image = np.zeros((camera.height, camera.width))
    for x, y in pixels:
        image += np.exp(-((u - x) ** 2 + (v - y) ** 2) / (2 * sigma**2))
    return image


def _centroid(image: np.ndarray, near: np.ndarray, radius: float) -> np.ndarray:
    v, u = np.mgrid[0:image.shape[0], 0:image.shape[1]].astype(float)
    mask = (u - near[0]) ** 2 + (v - near[1]) ** 2 <= radius**2
    weights = image * mask
    return np.array([(weights * u).sum(), (weights * v).sum()]) / weights.sum()


def test_a_projected_point_lands_on_the_same_pixel_after_crop_and_resize():
    view = network_view(EUROC_RECTIFIED, (608, 160))
    # EuRoC's square pixels: a band of 228 of the 480 rows around cy, the full width
    assert view.crop[2] == 752 and view.crop[3] == 228
    assert view.camera.width == 608 and view.camera.height == 160
    rng = np.random.default_rng(3)
    # points in front of the camera, 3 x 2 of them spread over the crop (apart, so dots do not mix)
    x0, y0, w, h = view.crop
    grid_u, grid_v = np.meshgrid(x0 + w * np.array([0.2, 0.5, 0.8]), y0 + h * np.array([0.3, 0.7]))
    pixels = np.stack([grid_u.ravel(), grid_v.ravel()], axis=1) + rng.uniform(-10, 10, (6, 2))
    points = EUROC_RECTIFIED.backproject(pixels, rng.uniform(2.0, 20.0, 6))
    image = _dots(EUROC_RECTIFIED, EUROC_RECTIFIED.project(points), sigma=4.0).astype(np.float32)
    small = view.apply(image)
    expected = view.camera.project(points)
    for point in expected:
        np.testing.assert_allclose(_centroid(small, point, 12.0), point, atol=0.02)


def test_the_networks_pixel_shape_is_kept_and_kitti_is_only_resized():
    euroc = network_view(EUROC_RECTIFIED, (608, 160))
    assert euroc.camera.fx / euroc.camera.fy == pytest.approx(NETWORK_PIXEL_ASPECT, rel=0.01)
    # the principal point stays near the centre of the crop
    assert abs(euroc.camera.cy - 79.5) < 2.0
    kitti = network_view(KITTI_00, (608, 160))
    assert kitti.crop == (0, 0, 1241, 376)
    assert kitti.camera == KITTI_00.scaled(608, 160)
    # a KITTI odometry size within 1 % of 1241x376 (sequence 06: 1226x370) is resized as it always was
    seq06 = PinholeCamera(707.09, 707.09, 601.89, 183.11, 1226, 370)
    assert network_view(seq06, (608, 160)).crop == (0, 0, 1226, 370)
    # pixel_aspect=1 crops to the plain 608:160 ratio (square pixels after the resize)
    square = network_view(EUROC_RECTIFIED, (608, 160), pixel_aspect=1.0)
    assert square.crop[3] == round(752 * 160 / 608)
    assert square.camera.fx == pytest.approx(square.camera.fy, rel=0.01)


def test_a_tall_crop_for_a_narrow_camera_and_the_identity_at_native_size():
    narrow = PinholeCamera(300.0, 300.0, 100.0, 300.0, 200, 600)
    view = network_view(narrow, (608, 160))
    assert view.crop[2] == 200 and view.crop[3] < 600
    camera = PinholeCamera(50.0, 50.0, 31.5, 11.5, 64, 24)
    same = network_view(camera, (64, 24), pixel_aspect=1.0, max_squash=1.0)
    assert same.is_identity and same.camera == camera
    image = np.arange(64 * 24, dtype=np.uint8).reshape(24, 64)
    np.testing.assert_array_equal(same.apply(image), image)
    with pytest.raises(ValueError, match="image is 10x10"):
        view.apply(np.zeros((10, 10), np.uint8))
    with pytest.raises(ValueError, match="size must be positive"):
        network_view(camera, (0, 10))
