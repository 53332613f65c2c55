"""The VO's metric scale from the road: the camera's known height above the ground plane.

The keyframe VO takes its metric scale from the depth net, whose scale depends on the scene
(1.5-3 % short on some simulated worlds, right on others, 10 % long on real KITTI frames:
``docs/vo.md``). A camera on a car rides at a known height above the road (KITTI's rig: 1.65 m).
Between two keyframes whose relative pose the VO has estimated, the road in front of the car is a
plane ``m . X = 1`` in the first camera's frame (``m = n / h``: its normal over the camera's
height above it); the road pixels of the first image map into the second by the homography
``K (R + t m^T) K^-1``. Fitting ``m`` by Gauss-Newton on the grey residuals of the road pixels
gives ``h`` in the VO's own units (the translation ``t`` is the VO's), so ``h_known / h`` is the
factor that makes the VO's translation metric: it does not involve the depth net at all.

:func:`fit_road_plane` does one pair; :class:`GroundScale` keeps the last samples of keyframe
pairs and gives the factor (their median), which the tracker applies to the depth of the next
keyframes (the alignment's translation scales with the depth exactly).

On the validation worlds, with the true relative poses (every 10th pair of frames 3 apart, 600
frames): median height 1.652 / 1.659 / 1.638 m against the true 1.65 m (KITTI 06 world 1306,
KITTI 05 world 1305, grid world 1201), so the factor is right to better than 1 %; single pairs
spread +-5-10 %, hence the median over a window.

Hand-written (about 150 lines): OpenCV has homography estimation from point matches and plane
decomposition (``cv2.decomposeHomographyMat``), but nothing that fits a plane's parameters
photometrically under a known motion.
"""
from __future__ import annotations

import functools
from collections import deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass

import cv2
import numba
import numpy as np

from dslam.geometry import PinholeCamera
from dslam.vo.direct import sample_planes

__all__ = ["GroundConfig", "GroundScale", "PlaneFit", "fit_road_plane"]

_MIN_POINTS = 50  # road pixels a level needs to take part in the fit


@dataclass(frozen=True)
class GroundConfig:
    """Settings of the road-plane fit and of :class:`GroundScale`.

    ``camera_height_m``: the camera's height above the road (the known quantity). The road region
    of the first image: pixels below the horizon whose ray meets a level road at the nominal height
    between ``min_distance_m`` and ``max_distance_m`` ahead and within ``half_width_m`` of the
    camera's line (the lane it drives in: parked cars, kerbs and pavements lie farther out).
    ``min_gradient``: road pixels flatter than this (grey per pixel) carry no information and are
    left out; ``max_points``: at most this many per level (evenly thinned). ``levels``: pyramid
    levels used (coarsest first), ``iterations`` Gauss-Newton steps per level, ``huber`` the Huber
    threshold on grey residuals. A pair is used when its baseline is at least ``min_baseline_m``
    (in the VO's units) and it turns less than ``max_rotation_deg``; a fit is kept when its plane's
    normal is within ``max_tilt_deg`` of the camera's vertical axis (a road that bends up or down
    ahead is not the plane under the car), its mean absolute grey residual at most ``max_error``
    (something else than road in the region: a car, a crossing, an intersection) and its height within
    ``[1 / max_factor, max_factor]`` of what the current factor predicts. ``window``: the samples kept (the median of
    their factors is the scale), ``min_samples`` before any factor other than 1 is given.
    ``pair``: which two frames the tracker fits: ``"keyframes"`` (each new keyframe against the
    previous one, under their both-ways relative pose; chosen on validation: the VO's path scale
    within 0.1-0.8 % of the truth on the three validation worlds, against 1.1-2.0 % for
    ``"near"``), or ``"near"`` (the keyframe against the first frame tracked at least
    ``min_baseline_m`` from it: a shorter baseline, more road seen in both when the camera is fast).
    """

    camera_height_m: float = 1.65
    min_distance_m: float = 4.0
    max_distance_m: float = 15.0
    half_width_m: float = 1.8
    min_gradient: float = 0.004
    max_points: int = 4000
    levels: int = 3
    iterations: int = 10
    huber: float = 0.03
    min_baseline_m: float = 1.0
    max_rotation_deg: float = 5.0
    max_tilt_deg: float = 3.0
    max_error: float = 0.008
    max_factor: float = 1.3
    window: int = 40
    min_samples: int = 10
    pair: str = "keyframes"

    def __post_init__(self) -> None:
        for name in ("camera_height_m", "min_distance_m", "half_width_m", "huber", "min_baseline_m",
                     "max_rotation_deg", "max_tilt_deg", "max_error"):
            if not getattr(self, name) > 0:
                raise ValueError(f"GroundConfig: {name} must be > 0, got {getattr(self, name)}")
        if not self.max_distance_m > self.min_distance_m:
            raise ValueError(f"GroundConfig: max_distance_m ({self.max_distance_m}) must exceed "
                             f"min_distance_m ({self.min_distance_m})")
        if not self.max_factor > 1:
            raise ValueError(f"GroundConfig: max_factor must be > 1, got {self.max_factor}")
        for name in ("max_points", "levels", "iterations", "window", "min_samples"):
            if getattr(self, name) < 1:
                raise ValueError(f"GroundConfig: {name} must be >= 1, got {getattr(self, name)}")
        if self.min_gradient < 0:
            raise ValueError(f"GroundConfig: min_gradient must be >= 0, got {self.min_gradient}")
        if self.pair not in ("near", "keyframes"):
            raise ValueError(f"GroundConfig: pair must be 'near' or 'keyframes', got {self.pair!r}")


@dataclass(frozen=True)
class PlaneFit:
    """One pair's road plane: ``height`` (the camera's height above it, in the units of the pose
    given), ``tilt_deg`` (its normal against the camera's vertical axis), ``error`` (mean absolute
    grey residual of the road pixels after the fit), ``points`` (road pixels used at the finest level)."""

    height: float
    tilt_deg: float
    error: float
    points: int


def _intrinsics_at(camera: PinholeCamera, width: int, height: int) -> np.ndarray:
    sx, sy = width / camera.width, height / camera.height
    return np.array([[camera.fx * sx, 0.0, (camera.cx + 0.5) * sx - 0.5],
                     [0.0, camera.fy * sy, (camera.cy + 0.5) * sy - 0.5],
                     [0.0, 0.0, 1.0]])


@functools.lru_cache(maxsize=32)
def _road_region(width: int, height: int, fx: float, fy: float, cx: float, cy: float, camera_height_m: float,
                 min_distance_m: float, max_distance_m: float, half_width_m: float) -> tuple[np.ndarray, np.ndarray]:
    """``(v, u)`` int arrays of the pixels whose ray meets a level road at the nominal height in the
    region (module docstring); the same for every frame of a camera, so computed once."""
    v, u = np.mgrid[2:height - 2, 2:width - 2]
    below = v - cy
    ahead = fy * camera_height_m / np.maximum(below, 1e-6)
    lateral = (u - cx) / fx * ahead
    keep = (below > 0.5) & (ahead >= min_distance_m) & (ahead <= max_distance_m) & (np.abs(lateral) <= half_width_m)
    v, u = v[keep], u[keep]
    v.setflags(write=False)
    u.setflags(write=False)
    return v, u


def _road_pixels(planes_a: np.ndarray, K: np.ndarray, config: GroundConfig) -> tuple[np.ndarray, np.ndarray]:
    """Road pixels ``(u, v)`` of one level of the first image with some texture (module docstring)."""
    height, width = planes_a.shape[:2]
    v, u = _road_region(width, height, float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]),
                        config.camera_height_m, config.min_distance_m, config.max_distance_m, config.half_width_m)
    keep = np.hypot(planes_a[v, u, 1], planes_a[v, u, 2]) >= config.min_gradient
    u, v = u[keep], v[keep]
    if len(u) > config.max_points:
        step = len(u) / config.max_points
        pick = (np.arange(config.max_points) * step).astype(int)
        u, v = u[pick], v[pick]
    return u.astype(np.float64), v.astype(np.float64)


def _sample(planes: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """``(N, 3)`` grey and gradients of ``planes`` at ``(u, v)``, bilinear."""
    map_u = u.astype(np.float32).reshape(1, -1)
    map_v = v.astype(np.float32).reshape(1, -1)
    return cv2.remap(planes, map_u, map_v, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)[0].astype(np.float64)


@numba.njit(cache=True, error_model="numpy", nogil=True)
def _plane_equations(rays, values, turned, moved, planes_b, huber, m):
    """Gauss-Newton normal equations of the plane ``m`` (3,) for the Huber-weighted grey residuals
    of the road pixels: their rays ``(3, N)`` (``K^-1 (u, v, 1)``), grey values ``(N,)``, ``K R r``
    ``(3, N)``, ``K t`` (3,), ``planes_b`` the second image's level (grey and gradients). Each pixel
    goes to ``K (R r + t (m . r))``; ``d residual / d m = (gradient . d pixel / d (K t)) r``.
    Returns ``(H 3x3, g 3, pixels inside, sum of |residual|)``. Compiled (numba) like the
    alignment's loop: numpy spent most of its time in temporaries of a few thousand pixels."""
    height, width = planes_b.shape[0], planes_b.shape[1]
    h00 = h01 = h02 = h11 = h12 = h22 = 0.0
    g0 = g1 = g2 = 0.0
    count = 0
    abs_sum = 0.0
    for k in range(rays.shape[1]):
        rx, ry, rz = rays[0, k], rays[1, k], rays[2, k]
        scale = m[0] * rx + m[1] * ry + m[2] * rz
        qx = turned[0, k] + moved[0] * scale
        qy = turned[1, k] + moved[1] * scale
        qz = turned[2, k] + moved[2] * scale
        if qz <= 1e-6:
            continue
        u = qx / qz
        v = qy / qz
        if not (u >= 0.0 and u < width - 1 and v >= 0.0 and v < height - 1):
            continue
        sample, du, dv = sample_planes(planes_b, u, v)
        r = sample - values[k]
        a = abs(r)
        weight = 1.0 if a <= huber else huber / a
        count += 1
        abs_sum += a
        g = (du * (moved[0] - u * moved[2]) + dv * (moved[1] - v * moved[2])) / qz
        j0, j1, j2 = g * rx, g * ry, g * rz
        e0, e1, e2 = weight * j0, weight * j1, weight * j2
        h00 += e0 * j0
        h01 += e0 * j1
        h02 += e0 * j2
        h11 += e1 * j1
        h12 += e1 * j2
        h22 += e2 * j2
        g0 += e0 * r
        g1 += e1 * r
        g2 += e2 * r
    hessian = np.empty((3, 3))
    hessian[0, 0], hessian[0, 1], hessian[0, 2] = h00, h01, h02
    hessian[1, 0], hessian[1, 1], hessian[1, 2] = h01, h11, h12
    hessian[2, 0], hessian[2, 1], hessian[2, 2] = h02, h12, h22
    gradient = np.empty(3)
    gradient[0], gradient[1], gradient[2] = g0, g1, g2
    return hessian, gradient, count, abs_sum


def fit_road_plane(planes_a: tuple, planes_b: tuple, camera: PinholeCamera, b_from_a: np.ndarray,
                   config: GroundConfig = GroundConfig(), start_height: float | None = None) -> PlaneFit | None:
    """The road plane of the first image of a pair (module docstring), or ``None`` when too few
    road pixels are seen in both. ``planes_a`` / ``planes_b``: the two images'
    :class:`~dslam.vo.direct.Pyramid` ``planes`` (finest first: grey and gradients per level);
    ``b_from_a``: their relative pose, its translation in the units the height comes out in;
    ``start_height``: the first guess (default the known height)."""
    rotation, translation = b_from_a[:3, :3], b_from_a[:3, 3]
    m = np.array([0.0, 1.0 / (start_height or config.camera_height_m), 0.0])
    levels = min(config.levels, len(planes_a), len(planes_b))
    fit = None
    for level in range(levels - 1, -1, -1):
        pa, pb = planes_a[level], planes_b[level]
        K = _intrinsics_at(camera, pa.shape[1], pa.shape[0])
        u, v = _road_pixels(pa, K, config)
        if len(u) < _MIN_POINTS:
            if level == 0:
                return None
            continue  # a small image's coarse levels hold too little road: start finer
        values = _sample(pa, u, v)[:, 0]
        rays = np.ascontiguousarray(np.linalg.inv(K) @ np.stack([u, v, np.ones_like(u)]))  # (3, N)
        turned = np.ascontiguousarray(K @ rotation @ rays)                                # K R r
        moved = K @ translation                                                           # K t
        for _ in range(config.iterations):
            hessian, gradient, count, abs_sum = _plane_equations(rays, values, turned, moved, pb, config.huber, m)
            if count < _MIN_POINTS:
                break  # too little road seen in both: a coarse level is skipped, the finest ends the fit
            if level > 0:
                # the coarse levels see little road: only the height moves there, the normal stays
                # (a free normal there ran away on real KITTI frames; the simulator's fits are unchanged)
                step = np.zeros(3)
                step[1] = -gradient[1] / max(hessian[1, 1], 1e-12)
            else:
                step = -np.linalg.solve(hessian + 1e-12 * np.eye(3), gradient)
            m = m + step
            if np.linalg.norm(step) < 1e-6 * np.linalg.norm(m):
                break
        hessian, gradient, count, abs_sum = _plane_equations(rays, values, turned, moved, pb, config.huber, m)
        if count < _MIN_POINTS:
            if level == 0:
                return None
            continue
        fit = (abs_sum / count, int(count))
    norm = float(np.linalg.norm(m))
    if not np.isfinite(norm) or norm <= 0 or fit is None:
        return None
    tilt = float(np.degrees(np.arccos(min(1.0, abs(m[1]) / norm))))
    return PlaneFit(1.0 / norm, tilt, fit[0], fit[1])


class GroundScale:
    """The factor that makes the VO metric, from the road planes of keyframe pairs.

    :meth:`add` a pair (the two keyframes' pyramid planes, their VO relative pose and the factor
    their depth was scaled with); :attr:`factor` is the median of the last ``window`` pairs'
    factors (``used_factor * known height / fitted height``), 1 until ``min_samples`` were kept.
    ``samples`` counts the pairs kept, ``rejected`` those refused, by reason."""

    def __init__(self, camera: PinholeCamera, config: GroundConfig = GroundConfig()) -> None:
        self.camera = camera
        self.config = config
        self._factors: deque[float] = deque(maxlen=config.window)
        self.samples = 0
        self.rejected: dict[str, int] = {}
        self.last: PlaneFit | None = None
        #: called with each sample's factor as it is kept (a robot logs them to resume with them)
        self.on_sample: Callable[[float], None] | None = None

    def restore(self, factors: Iterable[float]) -> None:
        """Take the samples of an earlier run of the same robot (oldest first, as :attr:`on_sample`
        gave them): a restarted robot goes on with the scale it had, not from 1."""
        for factor in factors:
            factor = float(factor)
            if not (np.isfinite(factor) and factor > 0):
                raise ValueError(f"GroundScale.restore: a factor must be a positive number, got {factor!r}")
            self._factors.append(factor)

    @property
    def factor(self) -> float:
        if len(self._factors) < self.config.min_samples:
            return 1.0
        return float(np.median(self._factors))

    def summary(self) -> dict:
        """``factor``, ``camera_height_m``, ``samples`` kept and ``rejected`` pairs by reason (for reports)."""
        return {"factor": self.factor, "camera_height_m": self.config.camera_height_m,
                "samples": self.samples, "rejected": dict(self.rejected)}

    def _reject(self, reason: str) -> None:
        self.rejected[reason] = self.rejected.get(reason, 0) + 1

    def add(self, planes_a: tuple, planes_b: tuple, b_from_a: np.ndarray, used_factor: float = 1.0) -> PlaneFit | None:
        config = self.config
        baseline = float(np.linalg.norm(b_from_a[:3, 3]))
        cos = (np.trace(b_from_a[:3, :3]) - 1.0) / 2.0
        turned = float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))
        if baseline < config.min_baseline_m:
            self._reject("baseline")
            return None
        if turned > config.max_rotation_deg:
            self._reject("turning")
            return None
        start = config.camera_height_m / used_factor
        fit = fit_road_plane(planes_a, planes_b, self.camera, b_from_a, config, start_height=start)
        self.last = fit
        if fit is None:
            self._reject("no road")
            return None
        if fit.tilt_deg > config.max_tilt_deg:
            self._reject("tilt")
            return None
        if fit.error > config.max_error:
            self._reject("residual")
            return None
        factor = used_factor * config.camera_height_m / fit.height
        if not 1.0 / config.max_factor <= factor / max(self.factor, 1e-9) <= config.max_factor:
            self._reject("far from the scale")
            return None
        self._factors.append(factor)
        self.samples += 1
        if self.on_sample is not None:
            self.on_sample(factor)
        return fit
