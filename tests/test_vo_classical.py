"""Classical stereo-scaled monocular VO: geometry on synthetic data, accuracy on real KITTI."""
from __future__ import annotations

import cv2
import numpy as np
import pytest

from dslam.geometry import PinholeCamera, relative_se3, rotation_angle, se3, se3_inverse, so3_exp
from dslam.vo.classical import (
    ClassicalVO,
    ClassicalVOConfig,
    Features,
    StepStatus,
    essential_motion,
    refine_disparities,
    reprojection_errors_px,
    run_classical_vo,
    scale_from_depth_ratio,
    scale_from_reprojection,
    stereo_depths,
)

CAMERA = PinholeCamera(fx=400.0, fy=400.0, cx=319.5, cy=119.5, width=640, height=240)
CONFIG = ClassicalVOConfig()


@pytest.fixture(autouse=True)
def _one_opencv_thread():
    previous = cv2.getNumThreads()
    cv2.setNumThreads(1)
    yield
    cv2.setNumThreads(previous)


def _scene(seed: int, count: int = 400) -> np.ndarray:
    """(count, 3) points in front of the previous camera, spread over its field of view."""
    rng = np.random.default_rng(seed)
    depth = rng.uniform(4.0, 40.0, count)
    pixels = np.stack([rng.uniform(0, CAMERA.width, count), rng.uniform(0, CAMERA.height, count)], axis=1)
    return CAMERA.backproject(pixels, depth)


# A car-like step: 1.2 m forward, a little sideways and down, 2 degrees of yaw.
PREV_FROM_CURR = se3(so3_exp([0.002, np.radians(2.0), -0.003]), [0.15, 0.03, 1.2])


def _two_views(seed: int, noise_px: float):
    rng = np.random.default_rng(seed + 1)
    points_prev = _scene(seed)
    points_curr = (se3_inverse(PREV_FROM_CURR) @ np.c_[points_prev, np.ones(len(points_prev))].T).T[:, :3]
    px_prev = CAMERA.project(points_prev) + rng.normal(scale=noise_px, size=(len(points_prev), 2))
    px_curr = CAMERA.project(points_curr) + rng.normal(scale=noise_px, size=(len(points_prev), 2))
    visible = (
        (points_curr[:, 2] > 1.0)
        & (px_curr[:, 0] >= 0) & (px_curr[:, 0] < CAMERA.width) & (px_curr[:, 1] >= 0) & (px_curr[:, 1] < CAMERA.height)
    )
    return points_prev[visible], px_prev[visible], px_curr[visible]


def test_essential_motion_recovers_rotation_and_direction():
    points_prev, px_prev, px_curr = _two_views(seed=0, noise_px=0.3)
    # 15 % of the matches are wrong: RANSAC must reject them.
    rng = np.random.default_rng(7)
    wrong = rng.choice(len(px_curr), size=len(px_curr) * 15 // 100, replace=False)
    px_curr = px_curr.copy()
    px_curr[wrong] = rng.uniform([0, 0], [CAMERA.width, CAMERA.height], size=(len(wrong), 2))
    motion = essential_motion(px_prev, px_curr, CAMERA, CONFIG)
    curr_from_prev = se3_inverse(PREV_FROM_CURR)
    assert np.degrees(rotation_angle(motion.curr_from_prev_rotation.T @ curr_from_prev[:3, :3])) < 0.05
    true_direction = curr_from_prev[:3, 3] / np.linalg.norm(curr_from_prev[:3, 3])
    assert np.degrees(np.arccos(np.clip(motion.curr_from_prev_direction @ true_direction, -1, 1))) < 1.0
    assert np.linalg.norm(motion.curr_from_prev_direction) == pytest.approx(1.0)
    assert motion.inliers[wrong].mean() < 0.1 and motion.inliers.sum() > 0.7 * len(px_curr)
    # With the true length, the unit-scale monocular depths are metric depths / |t|.
    good = motion.inliers & (motion.parallax_deg > 1.0)
    ratio = points_prev[good, 2] / motion.depth_prev[good]
    assert np.median(ratio) == pytest.approx(np.linalg.norm(PREV_FROM_CURR[:3, 3]), rel=0.03)


def test_too_few_matches_is_a_failure_not_a_guess():
    _, px_prev, px_curr = _two_views(seed=1, noise_px=0.3)
    assert essential_motion(px_prev[:10], px_curr[:10], CAMERA, CONFIG) is None


@pytest.mark.parametrize("method", ["reprojection", "depth_ratio"])
def test_stereo_scale_recovers_the_step_length(method):
    points_prev, px_prev, px_curr = _two_views(seed=2, noise_px=0.3)
    motion = essential_motion(px_prev, px_curr, CAMERA, CONFIG)
    rng = np.random.default_rng(3)
    # Stereo depths with 1 % noise, and 10 % of them grossly wrong (stereo mismatches).
    depth_stereo = points_prev[:, 2] * (1.0 + rng.normal(scale=0.01, size=len(points_prev)))
    outliers = rng.choice(len(depth_stereo), size=len(depth_stereo) // 10, replace=False)
    depth_stereo[outliers] *= rng.uniform(0.3, 3.0, size=len(outliers))
    inl = motion.inliers
    if method == "reprojection":
        stereo_points = CAMERA.backproject(px_prev[inl], depth_stereo[inl])
        scale, count = scale_from_reprojection(
            stereo_points, px_curr[inl], motion.curr_from_prev_rotation, motion.curr_from_prev_direction, CAMERA, CONFIG
        )
    else:
        scale, count = scale_from_depth_ratio(
            np.where(inl, depth_stereo, np.nan), motion.depth_prev, motion.parallax_deg, CONFIG
        )
    assert count >= CONFIG.min_scale_points
    assert scale == pytest.approx(np.linalg.norm(PREV_FROM_CURR[:3, 3]), rel=0.02)
    # Too few points: no scale rather than a bad one.
    few = scale_from_depth_ratio(depth_stereo[:5], motion.depth_prev[:5], motion.parallax_deg[:5], CONFIG)
    assert np.isnan(few[0])


def test_reprojection_errors_vanish_at_the_true_motion():
    points_prev, _, px_curr = _two_views(seed=4, noise_px=0.0)
    curr_from_prev = se3_inverse(PREV_FROM_CURR)
    errors = reprojection_errors_px(points_prev, px_curr, curr_from_prev[:3, :3], curr_from_prev[:3, 3], CAMERA)
    assert np.max(errors) < 1e-6
    shifted = reprojection_errors_px(points_prev, px_curr, curr_from_prev[:3, :3], 1.2 * curr_from_prev[:3, 3], CAMERA)
    assert np.median(shifted) > 1.0


def test_stereo_depths_from_row_matches():
    rng = np.random.default_rng(5)
    count, baseline = 300, 0.5
    depth = rng.uniform(3.0, 60.0, count)
    left_px = np.stack([rng.uniform(100, 640, count), rng.uniform(0, 240, count)], axis=1).astype(np.float32)
    right_px = left_px - np.stack([CAMERA.fx * baseline / depth, np.zeros(count)], axis=1).astype(np.float32)
    descriptors = rng.integers(0, 256, size=(count, 32), dtype=np.uint8)
    order = rng.permutation(count)  # the right image lists its features in another order
    left = Features(left_px, descriptors)
    right = Features(right_px[order], descriptors[order])
    found = stereo_depths(left, right, CAMERA, baseline, CONFIG)
    np.testing.assert_allclose(found, depth, rtol=1e-4)
    # A right feature on another row is not a match.
    moved = right_px.copy()
    moved[:, 1] += 5.0
    assert np.isnan(stereo_depths(left, Features(moved, descriptors), CAMERA, baseline, CONFIG)).all()


def test_refine_disparities_finds_sub_pixel_shifts():
    rng = np.random.default_rng(6)
    texture = cv2.GaussianBlur(rng.uniform(0, 255, size=(240, 640)).astype(np.float32), (0, 0), 2.0)
    true_disparity = 12.3
    shift = np.float32([[1, 0, -true_disparity], [0, 1, 0]])  # right(u) = left(u + d)
    right = cv2.warpAffine(texture, shift, (640, 240), flags=cv2.INTER_CUBIC, borderMode=cv2.BORDER_REFLECT)
    points = np.stack([rng.uniform(60, 600, 50), rng.uniform(20, 220, 50)], axis=1)
    coarse = np.full(50, 12.0)
    left_gray, right_gray = texture.astype(np.uint8), np.clip(right, 0, 255).astype(np.uint8)
    refined = refine_disparities(left_gray, right_gray, points, coarse, half_window=5, search_px=2)
    assert np.all(np.isfinite(refined))
    assert np.median(np.abs(refined - true_disparity)) < 0.15


BASELINE_M = 0.5


def _renderer(seed: int):
    """Images of textured patches at random 3-D points: ``render(cam_from_prev) -> (H, W) uint8``."""
    points_prev = _scene(seed=seed, count=200)
    rng = np.random.default_rng(seed + 1)
    half = 8  # 17x17 patches: big enough for ORB's descriptors to see mostly one patch
    patches = rng.integers(0, 256, size=(len(points_prev), 2 * half + 1, 2 * half + 1), dtype=np.uint8)

    def render(cam_from_prev: np.ndarray) -> np.ndarray:
        image = np.full((CAMERA.height, CAMERA.width), 128, dtype=np.uint8)
        points = (cam_from_prev @ np.c_[points_prev, np.ones(len(points_prev))].T).T[:, :3]
        pixels = np.rint(CAMERA.project(points)).astype(int)
        for index in np.argsort(-points[:, 2]):  # far first, near ones painted over them
            u, v = pixels[index]
            if points[index, 2] > 1.0 and half <= u < CAMERA.width - half and half <= v < CAMERA.height - half:
                image[v - half : v + half + 1, u - half : u + half + 1] = patches[index]
        return image

    return render


RIGHT_FROM_LEFT = se3(translation=[-BASELINE_M, 0.0, 0.0])


def test_classical_vo_step_on_rendered_views():
    """Whole step on images: textured patches at random 3-D points seen by a stereo pair twice."""
    render = _renderer(seed=8)
    right_from_left = RIGHT_FROM_LEFT
    curr_from_prev = se3_inverse(PREV_FROM_CURR)
    vo = ClassicalVO(CAMERA, BASELINE_M, ClassicalVOConfig())
    first = vo.step(render(np.eye(4)), render(right_from_left))
    np.testing.assert_array_equal(first, np.eye(4))
    estimate = vo.step(render(curr_from_prev), render(right_from_left @ curr_from_prev))
    assert vo.history[-1].status is StepStatus.OK and vo.n_failures == 0
    error = relative_se3(PREV_FROM_CURR, estimate)
    assert np.degrees(rotation_angle(error)) < 0.2
    assert np.linalg.norm(error[:3, 3]) < 0.03 * np.linalg.norm(PREV_FROM_CURR[:3, 3])


def test_failed_step_repeats_the_previous_motion():
    render = _renderer(seed=8)
    curr_from_prev = se3_inverse(PREV_FROM_CURR)
    vo = ClassicalVO(CAMERA, BASELINE_M, ClassicalVOConfig())
    vo.step(render(np.eye(4)), render(RIGHT_FROM_LEFT))
    good = vo.step(render(curr_from_prev), render(RIGHT_FROM_LEFT @ curr_from_prev))
    blank = np.full((CAMERA.height, CAMERA.width), 128, dtype=np.uint8)  # nothing to match
    repeated = vo.step(blank, blank)
    np.testing.assert_array_equal(repeated, good)
    assert vo.history[-1].status is StepStatus.MOTION_FALLBACK and vo.n_failures == 1
    vo.step(render(np.eye(4)), render(RIGHT_FROM_LEFT))  # from a blank image: a second failure
    assert vo.n_failures == 2
    # The same view again: standing still, identity, not a failure.
    still = vo.step(render(np.eye(4)), render(RIGHT_FROM_LEFT))
    np.testing.assert_array_equal(still, np.eye(4))
    assert vo.history[-1].status is StepStatus.STILL and vo.n_failures == 2


def test_config_refuses_unknown_methods():
    with pytest.raises(ValueError, match="essential_method"):
        ClassicalVOConfig(essential_method="eight_point")
    with pytest.raises(ValueError, match="retry_essential_method"):
        ClassicalVOConfig(retry_essential_method="guess")
    with pytest.raises(ValueError, match="scale_method"):
        ClassicalVOConfig(scale_method="guess")
    with pytest.raises(ValueError, match="baseline"):
        ClassicalVO(CAMERA, 0.0)


def test_real_kitti_snippet_tracks_ground_truth():
    from dslam.data.kitti import KittiSequence
    from dslam.data.reference import shared_data_dir

    root = shared_data_dir()
    if root is None or not (root / "kitti_real_stereo/seq06_000-050").is_dir():
        pytest.skip("real KITTI snippet kitti_real_stereo/seq06_000-050 not found (shared data folder absent)")
    sequence = KittiSequence.open(root / "kitti_real_stereo/seq06_000-050")
    result = run_classical_vo(sequence)
    truth = sequence.poses
    assert result.world_from_cam.shape == (51, 4, 4) and result.step_time_ms.shape == (51,)
    np.testing.assert_array_equal(result.world_from_cam[0], np.eye(4))
    path_length = np.linalg.norm(np.diff(truth[:, :3, 3], axis=0), axis=1).sum()
    est_length = np.linalg.norm(np.diff(result.world_from_cam[:, :3, 3], axis=0), axis=1).sum()
    assert est_length == pytest.approx(path_length, rel=0.10)
    final_error = np.linalg.norm(result.world_from_cam[-1, :3, 3] - truth[-1, :3, 3])
    assert final_error < 0.05 * path_length
    assert result.n_failures <= 3
    assert np.all(result.step_time_ms[1:] > 0)
