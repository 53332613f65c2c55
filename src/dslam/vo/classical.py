"""Classical feature-based visual odometry: the stand-in for ORB-SLAM in the paper's comparison.

Each step relates the previous left image to the current one:

1. ORB features (OpenCV) in both images of the current stereo pair.
2. Temporal matches: previous left <-> current left, Hamming distance with Lowe's ratio test.
3. Rotation and translation *direction*: the essential matrix by robust sampling
   (``cv2.findEssentialMat``, USAC "accurate" by default) and its decomposition with the
   cheirality test (``cv2.recoverPose``). Monocular geometry cannot give the translation's length.
4. **The scale comes from stereo triangulation.** Every left feature of a frame is matched to a
   right feature on the same rectified row; block matching refines the disparity to sub-pixel,
   giving a metric point ``Z = fx * baseline / disparity``. The scale ``s`` of the unit
   translation is the one at which the stereo points of the previous frame, moved by
   ``(R, s t)``, land on their matches in the current image: each point gives its own ``s_i`` in
   closed form, the robust estimate is their weighted median (weights: how well a point
   constrains ``s``; points near the epipole barely do), refined by least squares over the points
   within ``scale_inlier_px``. ``scale_method="depth_ratio"`` instead takes the median of
   ``Z_stereo / z_mono`` over the points triangulated from the monocular pair (with a parallax
   threshold), the textbook recipe; on KITTI 06 it made the path about 1 % longer
   (``benchmarks/bench_vo_classical.py``).
5. The same reprojection check verifies the motion: if too few stereo points agree with it
   (``min_agreement``), the essential matrix is taken to be wrong and a second estimator
   (``retry_essential_method``, LMedS) is tried.

When a step fails, the motion falls back to constant velocity: without a usable essential matrix
(or one the stereo points contradict) the previous step's motion is repeated; with a good motion
but no usable scale, the direction is kept and the previous step's length is used. Both are
counted (:attr:`ClassicalVO.n_failures`, :class:`StepInfo` per step).

No loop closure, no bundle adjustment, no keyframes: pure frame-to-frame odometry, whose drift
grows with distance.
"""
from __future__ import annotations

import enum
import time
from dataclasses import dataclass, field

import cv2
import numpy as np

from dslam.data.kitti import KittiSequence
from dslam.geometry import PinholeCamera, se3, se3_inverse

__all__ = [
    "ClassicalVO",
    "ClassicalVOConfig",
    "ClassicalVOResult",
    "ESSENTIAL_METHODS",
    "SCALE_METHODS",
    "EssentialMotion",
    "StepInfo",
    "StepStatus",
    "Features",
    "essential_motion",
    "match_descriptors",
    "run_classical_vo",
    "refine_disparities",
    "reprojection_errors_px",
    "scale_from_depth_ratio",
    "scale_from_reprojection",
    "stereo_depths",
]


#: ``ClassicalVOConfig.essential_method`` names and the OpenCV flags they stand for.
ESSENTIAL_METHODS = {
    "usac_accurate": cv2.USAC_ACCURATE,
    "magsac": cv2.USAC_MAGSAC,
    "ransac": cv2.RANSAC,
    "lmeds": cv2.LMEDS,
}
SCALE_METHODS = ("reprojection", "depth_ratio")


@dataclass(frozen=True)
class ClassicalVOConfig:
    """Parameters of :class:`ClassicalVO` (pixel figures are at the image size the VO is fed).

    Attributes
    ----------
    n_features : ORB features per image.
    ratio : Lowe's ratio test (best distance < ratio * second best) for temporal and stereo matches.
    max_hamming : largest accepted Hamming distance of a match (ORB descriptors have 256 bits).
    essential_method : robust estimator of the essential matrix, a key of :data:`ESSENTIAL_METHODS`
        (plain RANSAC gave 4x larger rotation errors on KITTI 06 than USAC "accurate").
    retry_essential_method : estimator tried when the stereo points contradict the first one's
        motion, or ``None``. On KITTI 06 USAC twice preferred a wrong motion (5 degrees of
        rotation, translation sideways) that explained more matches than the true one, the
        ambiguity of forward motion among distant points; LMedS found the true one.
    ransac_threshold_px : epipolar distance of an inlier for the essential matrix.
    ransac_confidence : confidence of the robust estimator.
    min_inliers : fewest essential-matrix inliers (after the cheirality test) for a usable motion.
    stereo_row_tolerance_px : largest row difference of a left/right match (rectified pair).
    min_disparity_px, max_disparity_px : disparity range searched (``min`` bounds the depth).
    stereo_refine_half_window : half size of the block-matching window that refines disparities
        to sub-pixel (0: keep the ORB keypoints' disparities, which are whole pixels at their
        pyramid level and made the scale 2 % long on KITTI 06).
    stereo_refine_search_px : whole-pixel search range around the ORB disparity when refining.
    scale_method : ``"reprojection"`` or ``"depth_ratio"`` (see the module docstring).
    scale_inlier_px : reprojection error under which a stereo point agrees with a motion.
    min_parallax_deg : (depth_ratio only) smallest angle between the two viewing rays of a point.
    min_scale_points : fewest stereo points for the scale to be trusted.
    min_agreement : smallest fraction of the stereo points that must agree with the motion.
    still_flow_px : median feature motion below which the camera is taken to stand still.
    max_step_m : longest plausible translation in one step; longer scales are rejected.
    """

    n_features: int = 2000
    ratio: float = 0.8
    max_hamming: int = 64
    essential_method: str = "usac_accurate"
    retry_essential_method: str | None = "lmeds"
    ransac_threshold_px: float = 1.0
    ransac_confidence: float = 0.999
    min_inliers: int = 30
    stereo_row_tolerance_px: float = 2.0
    min_disparity_px: float = 1.0
    max_disparity_px: float = 200.0
    stereo_refine_half_window: int = 5
    stereo_refine_search_px: int = 2
    scale_method: str = "reprojection"
    scale_inlier_px: float = 2.0
    min_parallax_deg: float = 0.2
    min_scale_points: int = 10
    min_agreement: float = 0.5
    still_flow_px: float = 0.3
    max_step_m: float = 5.0

    def __post_init__(self) -> None:
        if self.retry_essential_method is not None and self.retry_essential_method not in ESSENTIAL_METHODS:
            raise ValueError(
                f"retry_essential_method must be None or one of {sorted(ESSENTIAL_METHODS)}, "
                f"got {self.retry_essential_method!r}"
            )
        if self.essential_method not in ESSENTIAL_METHODS:
            raise ValueError(
                f"essential_method must be one of {sorted(ESSENTIAL_METHODS)}, got {self.essential_method!r}"
            )
        if self.scale_method not in SCALE_METHODS:
            raise ValueError(f"scale_method must be one of {SCALE_METHODS}, got {self.scale_method!r}")


class StepStatus(enum.Enum):
    """How the motion of one step was obtained."""

    FIRST = "first"  # the first frame: identity, nothing to relate to
    OK = "ok"  # essential matrix + stereo scale
    STILL = "still"  # features did not move: identity
    SCALE_FALLBACK = "scale_fallback"  # direction from the essential matrix, previous step's length
    MOTION_FALLBACK = "motion_fallback"  # the previous step's motion repeated (constant velocity)

    @property
    def is_failure(self) -> bool:
        return self in (StepStatus.SCALE_FALLBACK, StepStatus.MOTION_FALLBACK)


@dataclass(frozen=True)
class StepInfo:
    """What one :meth:`ClassicalVO.step` did: status, match counts, the scale it chose (m), the
    fraction of stereo points that agree with the motion, and whether the motion came from
    ``retry_essential_method`` after the first estimator's was rejected."""

    status: StepStatus
    n_matches: int = 0
    n_inliers: int = 0
    n_scale_points: int = 0
    scale_m: float = float("nan")
    agreement: float = float("nan")
    retried: bool = False


@dataclass(frozen=True, eq=False)
class Features:
    """ORB features of one image: ``points_px`` (N, 2) float32 ``(u, v)``, ``descriptors`` (N, 32) uint8."""

    points_px: np.ndarray
    descriptors: np.ndarray

    def __len__(self) -> int:
        return len(self.points_px)


@dataclass(frozen=True, eq=False)
class EssentialMotion:
    """Relative motion up to scale from two views.

    ``curr_from_prev_rotation`` (3, 3) and ``curr_from_prev_direction`` (3,) unit vector, so that
    ``X_curr = R @ X_prev + s * t`` for an unknown scale ``s > 0``; ``inliers`` (M,) bool over the
    input matches; ``depth_prev`` (M,) z-depth of each match in the previous camera for ``s = 1``
    (NaN for outliers); ``parallax_deg`` (M,) angle between the two viewing rays.
    """

    curr_from_prev_rotation: np.ndarray
    curr_from_prev_direction: np.ndarray
    inliers: np.ndarray
    depth_prev: np.ndarray
    parallax_deg: np.ndarray


def _gray(image: np.ndarray) -> np.ndarray:
    if image.ndim == 2:
        return image
    if image.ndim == 3 and image.shape[2] == 3:
        return cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
    raise ValueError(f"expected an (H, W) or (H, W, 3) uint8 image, got shape {image.shape}")


def match_descriptors(query: np.ndarray, train: np.ndarray, ratio: float, max_hamming: int) -> np.ndarray:
    """(M, 2) int index pairs ``(query_i, train_j)`` of ORB descriptors that pass the ratio test.

    ``query`` (Nq, 32) and ``train`` (Nt, 32) uint8, compared exhaustively (OpenCV's brute-force
    matcher); the best match must be within ``max_hamming`` and below ``ratio`` times the second.
    """
    if len(query) == 0 or len(train) == 0:
        return np.zeros((0, 2), dtype=np.int64)
    matcher = cv2.BFMatcher(cv2.NORM_HAMMING)
    candidates = matcher.knnMatch(query, train, k=2)
    pairs = []
    for found in candidates:
        if not found or found[0].distance > max_hamming:
            continue
        if len(found) > 1 and found[0].distance >= ratio * found[1].distance:
            continue
        pairs.append((found[0].queryIdx, found[0].trainIdx))
    return np.array(pairs, dtype=np.int64).reshape(-1, 2)


def _best_two(query_index: np.ndarray, distance: np.ndarray, n_query: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per query: position (into the candidate arrays) of the best candidate, its distance and the
    second-best distance (``inf`` when alone); ``-1`` positions for queries without candidates."""
    order = np.lexsort((distance, query_index))
    sorted_query = query_index[order]
    first = np.ones(len(order), dtype=bool)
    first[1:] = sorted_query[1:] != sorted_query[:-1]
    best_pos = np.full(n_query, -1, dtype=np.int64)
    best_pos[sorted_query[first]] = order[first]
    best = np.full(n_query, np.inf)
    best[sorted_query[first]] = distance[order[first]]
    second = np.full(n_query, np.inf)
    is_second = np.zeros(len(order), dtype=bool)
    is_second[1:] = first[:-1] & ~first[1:]
    second[sorted_query[is_second]] = distance[order[is_second]]
    return best_pos, best, second


def refine_disparities(
    left_gray: np.ndarray,
    right_gray: np.ndarray,
    points_px: np.ndarray,
    disparity_px: np.ndarray,
    half_window: int,
    search_px: int,
) -> np.ndarray:
    """Sub-pixel disparities by block matching around coarse ones (the refinement ORB-SLAM2 uses).

    For each left point (M, 2) the ``(2 half_window + 1)^2`` patch at its rounded position is
    compared, by the sum of absolute differences, with right patches at the rounded disparity
    ``+- search_px`` (whole pixels); a parabola through the best cost and its neighbours gives the
    sub-pixel offset. Returns (M,) disparities, NaN where a patch leaves the image or the best
    cost lies at the edge of the search (the coarse match was off by more than ``search_px``).
    """
    height, width = left_gray.shape
    u = np.rint(points_px[:, 0]).astype(np.int64)
    v = np.rint(points_px[:, 1]).astype(np.int64)
    d0 = np.rint(disparity_px).astype(np.int64)
    reach = half_window + search_px
    inside = (
        (v - half_window >= 0) & (v + half_window < height) & (u - half_window >= 0) & (u + half_window < width)
        & (u - d0 - reach >= 0) & (u - d0 + reach < width)
    )
    refined = np.full(len(points_px), np.nan)
    if not inside.any():
        return refined
    u, v, d0 = u[inside], v[inside], d0[inside]
    offsets = np.arange(-half_window, half_window + 1)
    rows = (v[:, None] + offsets)[:, :, None]  # (M, w, 1)
    cols = (u[:, None] + offsets)[:, None, :]  # (M, 1, w)
    left_patch = left_gray[rows, cols].astype(np.int32)
    shifts = np.arange(-search_px, search_px + 1)
    costs = np.stack(
        [
            np.abs(left_patch - right_gray[rows, cols - (d0 + shift)[:, None, None]]).sum(axis=(1, 2))
            for shift in shifts
        ],
        axis=1,
    ).astype(np.float64)  # (M, 2 search + 1), cost of disparity d0 + shift
    best = np.argmin(costs, axis=1)
    interior = (best > 0) & (best < len(shifts) - 1)
    index = np.flatnonzero(interior)
    c_minus, c_best, c_plus = (costs[index, best[index] + k] for k in (-1, 0, 1))
    curvature = c_minus - 2.0 * c_best + c_plus
    offset = np.where(curvature > 0, 0.5 * (c_minus - c_plus) / np.where(curvature > 0, curvature, 1.0), 0.0)
    out = np.full(len(d0), np.nan)
    out[index] = d0[index] + shifts[best[index]] + offset
    refined[inside] = out
    return refined


def stereo_depths(
    left: Features,
    right: Features,
    camera: PinholeCamera,
    baseline_m: float,
    config: ClassicalVOConfig,
    images: tuple[np.ndarray, np.ndarray] | None = None,
) -> np.ndarray:
    """(N,) metric z-depth of each left feature from a rectified stereo pair, NaN where unmatched.

    A left feature is matched to the right features on its row (within
    ``stereo_row_tolerance_px``) at a disparity ``d = u_left - u_right`` in
    ``[min_disparity_px, max_disparity_px]``, by Hamming distance with the ratio test; the depth
    is ``fx * baseline_m / d``. With ``images`` (the (H, W) uint8 left and right gray images) the
    disparities are refined to sub-pixel by :func:`refine_disparities` when
    ``config.stereo_refine_half_window > 0``. Candidates are found by sorting the right features
    by row, so the cost grows with the features per row band rather than with N_left * N_right.
    """
    depths = np.full(len(left), np.nan)
    if len(left) == 0 or len(right) == 0:
        return depths
    by_row = np.argsort(right.points_px[:, 1], kind="stable")
    rows = right.points_px[by_row, 1]
    tol = config.stereo_row_tolerance_px
    lo = np.searchsorted(rows, left.points_px[:, 1] - tol, side="left")
    hi = np.searchsorted(rows, left.points_px[:, 1] + tol, side="right")
    counts = hi - lo
    query = np.repeat(np.arange(len(left)), counts)
    offsets = np.arange(counts.sum()) - np.repeat(np.cumsum(counts) - counts, counts)
    train = by_row[np.repeat(lo, counts) + offsets]
    disparity = left.points_px[query, 0] - right.points_px[train, 0]
    keep = (disparity >= config.min_disparity_px) & (disparity <= config.max_disparity_px)
    query, train, disparity = query[keep], train[keep], disparity[keep]
    if len(query) == 0:
        return depths
    hamming = np.bitwise_count(left.descriptors[query] ^ right.descriptors[train]).sum(axis=1, dtype=np.int32)
    best_pos, best, second = _best_two(query, hamming.astype(np.float64), len(left))
    accepted = np.flatnonzero((best_pos >= 0) & (best <= config.max_hamming) & (best < config.ratio * second))
    matched = disparity[best_pos[accepted]].astype(np.float64)
    if images is not None and config.stereo_refine_half_window > 0:
        matched = refine_disparities(
            images[0],
            images[1],
            left.points_px[accepted],
            matched,
            config.stereo_refine_half_window,
            config.stereo_refine_search_px,
        )
    usable = matched >= config.min_disparity_px  # False for NaN
    depths[accepted[usable]] = camera.fx * baseline_m / matched[usable]
    return depths


def essential_motion(
    points_prev: np.ndarray,
    points_curr: np.ndarray,
    camera: PinholeCamera,
    config: ClassicalVOConfig,
    method: str | None = None,
) -> EssentialMotion | None:
    """Rotation and translation direction from (M, 2) matched pixels, or ``None`` if it fails.

    ``method`` is a key of :data:`ESSENTIAL_METHODS` (default ``config.essential_method``). Fails
    when there are fewer than ``config.min_inliers`` matches or inliers that pass the cheirality
    test.
    """
    if len(points_prev) < max(config.min_inliers, 5):
        return None
    K = camera.K  # noqa: N806 - the usual name
    prev = np.ascontiguousarray(points_prev, dtype=np.float64)
    curr = np.ascontiguousarray(points_curr, dtype=np.float64)
    try:
        essential, ransac_mask = cv2.findEssentialMat(
            prev,
            curr,
            K,
            method=ESSENTIAL_METHODS[method or config.essential_method],
            prob=config.ransac_confidence,
            threshold=config.ransac_threshold_px,
        )
    except cv2.error:
        # Degenerate samples (e.g. all matches on one plane far away) can make the five-point
        # solver's polynomial vanish; OpenCV then raises instead of returning no solution.
        return None
    if essential is None:
        return None
    essential = essential[:3]  # with several solutions OpenCV stacks them (3k, 3): take the best
    n_good, rotation, direction, pose_mask = cv2.recoverPose(essential, prev, curr, K, mask=ransac_mask.copy())
    inliers = pose_mask.ravel() > 0
    if n_good < config.min_inliers:
        return None
    direction = direction.ravel() / np.linalg.norm(direction)
    # Triangulate with the unit translation: depths in the previous camera for scale s = 1.
    proj_prev = K @ np.hstack([np.eye(3), np.zeros((3, 1))])
    proj_curr = K @ np.hstack([rotation, direction[:, None]])
    homogeneous = cv2.triangulatePoints(proj_prev, proj_curr, prev.T, curr.T)
    points_prev_cam = (homogeneous[:3] / homogeneous[3]).T
    depth = np.where(inliers, points_prev_cam[:, 2], np.nan)
    # Angle between the rays to the point from the two camera centres (prev frame coordinates).
    centre_curr_in_prev = -rotation.T @ direction
    ray_a = points_prev_cam
    ray_b = points_prev_cam - centre_curr_in_prev
    cosine = np.sum(ray_a * ray_b, axis=1) / (np.linalg.norm(ray_a, axis=1) * np.linalg.norm(ray_b, axis=1))
    parallax_deg = np.degrees(np.arccos(np.clip(cosine, -1.0, 1.0)))
    return EssentialMotion(rotation, direction, inliers, depth, parallax_deg)


def reprojection_errors_px(
    points_prev_cam: np.ndarray,
    points_curr_px: np.ndarray,
    curr_from_prev_rotation: np.ndarray,
    translation: np.ndarray,
    camera: PinholeCamera,
) -> np.ndarray:
    """(M,) pixel distance between ``points_curr_px`` (M, 2) and the projection of ``R X + t``.

    ``points_prev_cam`` (M, 3) are points in the previous camera; points that land behind the
    current camera get ``inf``.
    """
    moved = points_prev_cam @ curr_from_prev_rotation.T + translation
    errors = np.full(len(moved), np.inf)
    ahead = moved[:, 2] > 1e-6
    errors[ahead] = np.linalg.norm(camera.project(moved[ahead]) - points_curr_px[ahead], axis=1)
    return errors


def _weighted_median(values: np.ndarray, weights: np.ndarray) -> float:
    order = np.argsort(values)
    cumulative = np.cumsum(weights[order])
    return float(values[order][np.searchsorted(cumulative, 0.5 * cumulative[-1])])


def scale_from_reprojection(
    points_prev_cam: np.ndarray,
    points_curr_px: np.ndarray,
    curr_from_prev_rotation: np.ndarray,
    curr_from_prev_direction: np.ndarray,
    camera: PinholeCamera,
    config: ClassicalVOConfig,
) -> tuple[float, int]:
    """Scale ``s`` (m) of a unit translation ``t`` that moves stereo points onto their matches.

    ``points_prev_cam`` (M, 3) are stereo-triangulated points in the previous camera and
    ``points_curr_px`` (M, 2) their matches in the current image. For a point ``Y = R X`` and the
    current normalised image point ``(x, y)``, ``Y + s t`` projects onto it when
    ``s (t_x - x t_z) = x Y_z - Y_x`` and ``s (t_y - y t_z) = y Y_z - Y_y``: per point, ``s_i`` is
    the least-squares solution ``a.b / a.a`` and ``a.a / Z^2`` its weight (the inverse variance of
    ``s_i`` per unit of image noise). The estimate is the weighted median of the ``s_i``, refined
    by weighted least squares over the points that then reproject within ``scale_inlier_px``.
    Returns ``(scale_m, n_points)`` with ``nan`` when fewer than ``min_scale_points`` are usable.
    """
    t = np.asarray(curr_from_prev_direction, dtype=float)
    rotated = points_prev_cam @ curr_from_prev_rotation.T
    x = (points_curr_px[:, 0] - camera.cx) / camera.fx
    y = (points_curr_px[:, 1] - camera.cy) / camera.fy
    a = np.stack([t[0] - x * t[2], t[1] - y * t[2]], axis=1)
    b = np.stack([x * rotated[:, 2] - rotated[:, 0], y * rotated[:, 2] - rotated[:, 1]], axis=1)
    aa = np.sum(a * a, axis=1)
    weight = aa / points_prev_cam[:, 2] ** 2
    usable = (aa > 1e-12) & (points_prev_cam[:, 2] > 0)
    if usable.sum() < config.min_scale_points:
        return float("nan"), int(usable.sum())
    per_point = np.sum(a * b, axis=1)[usable] / aa[usable]
    scale = _weighted_median(per_point, weight[usable])
    count = 0
    for _ in range(2):  # least squares over the points that agree with the current estimate
        errors = reprojection_errors_px(points_prev_cam, points_curr_px, curr_from_prev_rotation, scale * t, camera)
        agree = usable & (errors < config.scale_inlier_px)
        count = int(agree.sum())
        if count < config.min_scale_points:
            return float("nan"), count
        depth2 = points_prev_cam[agree, 2] ** 2
        scale = float(np.sum(np.sum(a[agree] * b[agree], axis=1) / depth2) / np.sum(aa[agree] / depth2))
    return scale, count


def scale_from_depth_ratio(
    depth_stereo: np.ndarray, depth_mono: np.ndarray, parallax_deg: np.ndarray, config: ClassicalVOConfig
) -> tuple[float, int]:
    """Scale (m) of a unit translation as the median of ``depth_stereo / depth_mono``.

    Inputs are (M,) per match, the monocular depths triangulated with the unit translation;
    points without a stereo depth (NaN), behind the camera or with a parallax under
    ``config.min_parallax_deg`` are left out. Returns ``(scale_m, n_points)``, ``nan`` when fewer
    than ``config.min_scale_points`` remain.
    """
    usable = (
        np.isfinite(depth_stereo)
        & np.isfinite(depth_mono)
        & (depth_mono > 0)
        & (parallax_deg >= config.min_parallax_deg)
    )
    count = int(usable.sum())
    if count < config.min_scale_points:
        return float("nan"), count
    return float(np.median(depth_stereo[usable] / depth_mono[usable])), count


class ClassicalVO:
    """Frame-to-frame stereo-scaled monocular VO (see the module docstring for the method).

    ``step(left, right)`` takes the next rectified stereo pair, (H, W, 3) RGB or (H, W) gray uint8,
    and returns ``prev_from_curr`` (4, 4): the pose of the current left camera in the previous
    left camera's frame (identity for the first pair). Positions are metric: the scale of each
    translation comes from stereo triangulation with ``baseline_m``.

    ``camera`` are the intrinsics at the size of the images passed to :meth:`step`.
    """

    def __init__(self, camera: PinholeCamera, baseline_m: float, config: ClassicalVOConfig | None = None) -> None:
        if not baseline_m > 0:
            raise ValueError(f"baseline_m must be positive, got {baseline_m}")
        self.camera = camera
        self.baseline_m = float(baseline_m)
        self.config = config or ClassicalVOConfig()
        self._orb = cv2.ORB_create(nfeatures=self.config.n_features)
        self._prev: Features | None = None
        self._prev_depths: np.ndarray | None = None
        self._last_prev_from_curr = np.eye(4)
        self.history: list[StepInfo] = []

    @property
    def n_failures(self) -> int:
        """Steps that fell back to constant velocity (scale or whole motion)."""
        return sum(info.status.is_failure for info in self.history)

    def _features(self, gray: np.ndarray) -> Features:
        if gray.shape != (self.camera.height, self.camera.width):
            raise ValueError(
                f"image is {gray.shape[1]}x{gray.shape[0]} but the camera is {self.camera.width}x{self.camera.height}"
            )
        keypoints, descriptors = self._orb.detectAndCompute(gray, None)
        if descriptors is None:
            return Features(np.zeros((0, 2), np.float32), np.zeros((0, 32), np.uint8))
        points = np.array([kp.pt for kp in keypoints], dtype=np.float32)
        # OpenCV reports a keypoint found at pyramid level L as its level-L pixel times the level's
        # scale s; with pixel centres at integers that pixel's centre sits at (x_L + 0.5) s - 0.5
        # in the full image, i.e. 0.5 (s - 1) further right and down (1.3 px at level 7).
        level_scale = self._orb.getScaleFactor() ** np.array([kp.octave for kp in keypoints], dtype=np.float32)
        return Features(points + 0.5 * (level_scale[:, None] - 1.0), descriptors)

    def step(self, left: np.ndarray, right: np.ndarray) -> np.ndarray:
        """Add the next stereo pair; returns ``prev_from_curr`` (4, 4) and appends a :class:`StepInfo`."""
        left_gray, right_gray = _gray(left), _gray(right)
        curr = self._features(left_gray)
        curr_depths = stereo_depths(
            curr, self._features(right_gray), self.camera, self.baseline_m, self.config, (left_gray, right_gray)
        )
        prev, prev_depths = self._prev, self._prev_depths
        self._prev, self._prev_depths = curr, curr_depths
        if prev is None:
            self.history.append(StepInfo(StepStatus.FIRST))
            return np.eye(4)
        prev_from_curr, info = self._relate(prev, prev_depths, curr)
        self.history.append(info)
        self._last_prev_from_curr = prev_from_curr
        return prev_from_curr

    def _relate(self, prev: Features, prev_depths: np.ndarray, curr: Features) -> tuple[np.ndarray, StepInfo]:
        config = self.config
        pairs = match_descriptors(prev.descriptors, curr.descriptors, config.ratio, config.max_hamming)
        points_prev = prev.points_px[pairs[:, 0]]
        points_curr = curr.points_px[pairs[:, 1]]
        n_matches = len(pairs)
        if n_matches >= config.min_inliers:
            flow = np.median(np.linalg.norm(points_curr - points_prev, axis=1))
            if flow < config.still_flow_px:
                return np.eye(4), StepInfo(StepStatus.STILL, n_matches)
        depth_stereo = prev_depths[pairs[:, 0]]
        methods = [config.essential_method]
        if config.retry_essential_method not in (None, config.essential_method):
            methods.append(config.retry_essential_method)
        info = StepInfo(StepStatus.MOTION_FALLBACK, n_matches)
        for attempt, method in enumerate(methods):
            motion = essential_motion(points_prev, points_curr, self.camera, config, method)
            if motion is None:
                continue
            scale, n_points, agreement = self._scale(motion, points_prev, points_curr, depth_stereo)
            n_inliers = int(motion.inliers.sum())
            if agreement < config.min_agreement:  # the stereo points contradict this motion
                info = StepInfo(StepStatus.MOTION_FALLBACK, n_matches, n_inliers, n_points, scale, agreement)
                continue
            status = StepStatus.OK
            if not 0.0 < scale <= config.max_step_m:  # also catches nan
                status = StepStatus.SCALE_FALLBACK
                scale = float(np.linalg.norm(self._last_prev_from_curr[:3, 3]))
            curr_from_prev = se3(motion.curr_from_prev_rotation, scale * motion.curr_from_prev_direction)
            info = StepInfo(status, n_matches, n_inliers, n_points, scale, agreement, retried=attempt > 0)
            return se3_inverse(curr_from_prev), info
        return self._last_prev_from_curr, info  # constant velocity

    def _scale(
        self, motion: EssentialMotion, points_prev: np.ndarray, points_curr: np.ndarray, depth_stereo: np.ndarray
    ) -> tuple[float, int, float]:
        """``(scale_m, n_points, agreement)`` of a motion from the previous frame's stereo depths.

        ``agreement`` is the fraction of the stereo points among the inliers that reproject within
        ``scale_inlier_px`` at that scale; ``nan`` (with the scale) when there is no scale.
        """
        config = self.config
        stereo = motion.inliers & np.isfinite(depth_stereo)
        points_prev_cam = self.camera.backproject(points_prev[stereo], depth_stereo[stereo])
        rotation, direction = motion.curr_from_prev_rotation, motion.curr_from_prev_direction
        if config.scale_method == "reprojection":
            scale, n_points = scale_from_reprojection(
                points_prev_cam, points_curr[stereo], rotation, direction, self.camera, config
            )
        else:
            scale, n_points = scale_from_depth_ratio(depth_stereo, motion.depth_prev, motion.parallax_deg, config)
        if not np.isfinite(scale):
            return scale, n_points, float("nan")
        errors = reprojection_errors_px(points_prev_cam, points_curr[stereo], rotation, scale * direction, self.camera)
        return scale, n_points, float(np.mean(errors < config.scale_inlier_px))


@dataclass(frozen=True, eq=False)
class ClassicalVOResult:
    """Output of :func:`run_classical_vo`.

    ``world_from_cam`` (N, 4, 4): estimated poses of camera 0 (KITTI's convention), the first the
    identity; ``step_time_ms`` (N,): wall time of each :meth:`ClassicalVO.step` (image reading
    excluded); ``steps``: one :class:`StepInfo` per frame; ``n_failures``: fallback steps.
    """

    world_from_cam: np.ndarray
    step_time_ms: np.ndarray
    steps: tuple[StepInfo, ...] = field(default=())

    @property
    def n_failures(self) -> int:
        return sum(info.status.is_failure for info in self.steps)


def run_classical_vo(
    sequence: KittiSequence,
    config: ClassicalVOConfig | None = None,
    max_frames: int | None = None,
    progress: bool = False,
) -> ClassicalVOResult:
    """Run :class:`ClassicalVO` over a sequence opened with its right images (``load_right=True``).

    The VO tracks the sequence's left camera; its poses are converted to camera 0 with
    ``sequence.cam0_from_left`` so that they compare with ``sequence.poses``. ``max_frames`` limits
    the run to the first frames; ``progress`` shows a tqdm bar.
    """
    if sequence.right_files is None:
        raise ValueError(f"{sequence.path}: classical VO needs the right images (open with load_right=True)")
    count = len(sequence) if max_frames is None else min(int(max_frames), len(sequence))
    vo = ClassicalVO(sequence.camera, sequence.baseline_m, config)
    left_world_from_cam = np.tile(np.eye(4), (count, 1, 1))
    step_time_ms = np.zeros(count)
    indices = range(count)
    if progress:
        from tqdm import tqdm

        indices = tqdm(indices, desc=f"classical VO {sequence.name}", unit="frame")
    for index in indices:
        frame = sequence.frame(index)
        start = time.perf_counter()
        prev_from_curr = vo.step(frame.left, frame.right)
        step_time_ms[index] = (time.perf_counter() - start) * 1e3
        if index > 0:
            left_world_from_cam[index] = left_world_from_cam[index - 1] @ prev_from_curr
    cam0_from_left = sequence.cam0_from_left
    world_from_cam0 = cam0_from_left @ left_world_from_cam @ se3_inverse(cam0_from_left)
    return ClassicalVOResult(world_from_cam0, step_time_ms, tuple(vo.history))
