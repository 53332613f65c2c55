"""Direct (photometric) refinement of a pose-net answer with the depth net's depth.

The pose net gives ``a_from_b`` for two frames in one shot; it underestimates sharp turns and its
errors accumulate. The depth net, trained jointly, gives metric depth of frame ``a``. With both,
the classical direct image alignment of dense visual odometry (Steinbruecker, Sturm & Cremers,
ICCVW 2011; Kerl et al., ICRA 2013, "DVO") refines the pose: minimise over ``b_from_a``

    sum_p  rho( I_b(pi(b_from_a * X_a(p))) - I_a(p) ),      X_a(p) = D_a(p) K^-1 [p, 1]

on grey images, over the pixels of ``a`` with a strong image gradient and a valid depth, by
Gauss-Newton with Huber weights (iteratively reweighted), coarse to fine over an image pyramid,
starting from the pose net's answer. Forward compositional: each step ``b_from_a <- exp(d)
b_from_a`` with the Jacobian from ``I_b``'s gradient at the warped points. Metric scale still
comes from the networks (here through the depth), never from the images alone.

A refinement is kept only if it lowers the photometric error of the pose net's answer over the
same pixels and moves it by a bounded amount (``max_change_m``, ``max_change_deg``); otherwise
the pose net's answer is returned unchanged (:class:`DirectResult` says which and why). Over a
sequence, the previous pair's motion (constant velocity) is a second start, aligned too when it
differs from the pose net's answer, and the better-explaining refinement is kept: this catches
the pairs where the pose net is wrong by more than the bound (on the validation route KITTI 06,
in a slow stretch, the net's answers were 1-3 m off for a few pairs).

Written by hand (about 300 lines of numpy, OpenCV and compiled numba loops: the Gauss-Newton of a level runs as
one compiled call): OpenCV 5's ``cv2.Odometry`` (RGB type)
implements the same alignment but takes no initial pose, so it cannot start from the pose net's
answer; kornia offers the warps, not the solver.
"""
from __future__ import annotations

import dataclasses
import json
import math
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numba
import numpy as np

from dslam.geometry import PinholeCamera, se3_inverse
from dslam.vo.depth_calibration import DepthCalibration, calibration_of_card

__all__ = [
    "DEFAULT_DEPTH_SIZE",
    "DEPTH_BACKENDS",
    "DEPTH_PRECISIONS",
    "SHIPPED_DEPTH_INT8",
    "SHIPPED_DEPTH_WEIGHTS",
    "DirectConfig",
    "DirectRefiner",
    "DirectResult",
    "Pyramid",
    "Reference",
    "align",
    "align_to",
    "depth_calibration_of",
    "depth_inference",
    "grey",
    "int8_depth_file",
    "load_depth_net",
    "pyramid",
    "reference",
]

_EXPORT_LOCK = threading.Lock()

#: The shipped depth net (trained with the shipped pose net, ``docs/training.md``).
SHIPPED_DEPTH_WEIGHTS = Path(__file__).resolve().parent.parent / "weights" / "depthnet.pt"
#: ``(width, height)`` the depth net runs at for the refinement (its training size in stages 1-2).
DEFAULT_DEPTH_SIZE = (416, 128)
#: The shipped depth net in 8-bit fixed point at its card's size (``dslam quantize depth``, ``docs/quant.md``).
SHIPPED_DEPTH_INT8 = SHIPPED_DEPTH_WEIGHTS.with_name("depthnet.int8.onnx")
#: ``DirectRefiner.load(precision=...)``: the float net (exported in memory) or an int8 ONNX file.
DEPTH_PRECISIONS = ("fp32", "int8")


@dataclass(frozen=True)
class DirectConfig:
    """Settings of :func:`align`.

    ``levels``: pyramid levels (each halves the image; the finest is the input size);
    ``finest_level``: the finest level used (0 = full size, 1 = half; cheaper). ``iterations``:
    Gauss-Newton steps per level at most. ``huber``: Huber threshold on grey residuals in [0, 1].
    ``min_gradient``: pixels of ``a`` whose grey gradient magnitude (per pixel, [0, 1] units) is
    below this are not used; ``max_points``: at most this many per level (the strongest
    gradients). ``min_depth_m`` / ``max_depth_m``: depths outside are not used.
    ``max_change_m`` / ``max_change_deg``: a refinement moving the initial pose by more is
    rejected. ``min_points``: fewer valid pixels at the finest level and the initial pose is kept.
    ``same_start_m`` / ``same_start_deg``: when :func:`align_to` has two starts and their
    coarsest-level refinements lie within this of each other, they have found the same minimum and
    only the pose net's start is refined on the finer levels (the alternative's too if that
    refinement is rejected); 0 refines both always.
    """

    levels: int = 3
    finest_level: int = 0
    iterations: int = 10
    huber: float = 0.04
    min_gradient: float = 0.02
    max_points: int = 6000
    min_depth_m: float = 0.5
    max_depth_m: float = 80.0
    max_change_m: float = 2.0
    max_change_deg: float = 5.0
    min_points: int = 200
    tolerance: float = 1e-6
    same_start_m: float = 0.01
    same_start_deg: float = 0.05

    def __post_init__(self) -> None:
        if self.levels < 1 or not 0 <= self.finest_level < self.levels:
            raise ValueError(f"DirectConfig: need levels >= 1 and 0 <= finest_level < levels, "
                             f"got levels={self.levels}, finest_level={self.finest_level}")
        for name in ("iterations", "max_points", "min_points"):
            if getattr(self, name) < 1:
                raise ValueError(f"DirectConfig: {name} must be >= 1, got {getattr(self, name)}")
        for name in ("same_start_m", "same_start_deg"):
            if getattr(self, name) < 0:
                raise ValueError(f"DirectConfig: {name} must be >= 0, got {getattr(self, name)}")
        for name in ("huber", "max_change_m", "max_change_deg", "min_depth_m", "tolerance"):
            if not getattr(self, name) > 0:
                raise ValueError(f"DirectConfig: {name} must be > 0, got {getattr(self, name)}")
        if not self.max_depth_m > self.min_depth_m:
            raise ValueError(f"DirectConfig: max_depth_m ({self.max_depth_m}) must exceed min_depth_m ({self.min_depth_m})")
        if self.min_gradient < 0:
            raise ValueError(f"DirectConfig: min_gradient must be >= 0, got {self.min_gradient}")


@dataclass(frozen=True, eq=False)
class DirectResult:
    """``a_from_b`` (4x4): the refined pose, or the initial one when ``accepted`` is False
    (``reason`` says why). ``error_initial`` / ``error_final``: mean absolute grey residual at the
    finest level over the pixels valid under both poses; ``points``: pixels used there;
    ``iterations``: Gauss-Newton steps taken over all levels; ``start``: ``"pose net"`` or
    ``"alternative"``, the start the returned refinement came from (:func:`align`)."""

    a_from_b: np.ndarray
    accepted: bool
    reason: str
    error_initial: float
    error_final: float
    points: int
    iterations: int
    per_level: list = field(default_factory=list)
    start: str = "pose net"


def grey(image: np.ndarray) -> np.ndarray:
    """``(H, W)`` float32 grey in [0, 1] of an ``(H, W, 3) uint8`` RGB image (or a grey one)."""
    image = np.asarray(image)
    if image.ndim == 3:
        image = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
    if image.dtype == np.uint8:
        return image.astype(np.float32) / 255.0
    return image.astype(np.float32)


def _pyramid(image: np.ndarray, levels: int) -> list[np.ndarray]:
    out = [image]
    for _ in range(levels - 1):
        out.append(cv2.pyrDown(out[-1]))
    return out


@dataclass(frozen=True, eq=False)
class Pyramid:
    """An image prepared once for the alignment (:func:`pyramid`), as a reference (:func:`reference`)
    or as the image aligned (:func:`align_to`): per pyramid level (finest first), ``greys[level]``
    ``(h, w)`` float32 grey in [0, 1] and ``planes[level]`` ``(h, w, 3)`` float32, the grey image and
    its horizontal and vertical gradients (Sobel / 8) side by side. ``size``: ``(width, height)``
    of the finest level."""

    greys: tuple
    planes: tuple

    @property
    def size(self) -> tuple[int, int]:
        height, width = self.planes[0].shape[:2]
        return width, height


def pyramid(image: np.ndarray, config: "DirectConfig") -> Pyramid:
    """``image`` (``(H, W, 3) uint8`` RGB or grey) as a :class:`Pyramid` of ``config.levels`` levels.
    A tracked frame that becomes the keyframe is prepared once for both uses."""
    greys = _pyramid(grey(image), config.levels)
    return Pyramid(tuple(greys), tuple(_planes(level) for level in greys))


def _prepared(image, config: "DirectConfig") -> Pyramid:
    if isinstance(image, Pyramid):
        if len(image.planes) < config.levels:
            raise ValueError(f"align: the prepared image has {len(image.planes)} levels, the configuration {config.levels}")
        return image
    return pyramid(image, config)


def _camera_at(camera: PinholeCamera, width: int, height: int) -> np.ndarray:
    sx, sy = width / camera.width, height / camera.height
    # pixel centres: u' + 0.5 = (u + 0.5) * s
    return np.array([camera.fx * sx, camera.fy * sy, (camera.cx + 0.5) * sx - 0.5, (camera.cy + 0.5) * sy - 0.5])


def _select(planes_a: np.ndarray, depth_a: np.ndarray, intrinsics: np.ndarray,
            config: DirectConfig) -> tuple[np.ndarray, np.ndarray]:
    """``(N, 3)`` points of ``a`` (camera frame) at its strongest-gradient pixels, and their grey
    values; ``planes_a``: one level of :class:`Pyramid`."""
    grey_a = planes_a[:, :, 0]
    magnitude = np.hypot(planes_a[:, :, 1], planes_a[:, :, 2])
    valid = (magnitude >= config.min_gradient) & (depth_a >= config.min_depth_m) & (depth_a <= config.max_depth_m)
    valid[:2], valid[-2:], valid[:, :2], valid[:, -2:] = False, False, False, False
    v, u = np.nonzero(valid)
    if len(u) > config.max_points:
        keep = np.argpartition(-magnitude[v, u], config.max_points - 1)[: config.max_points]
        v, u = v[keep], u[keep]
    z = depth_a[v, u].astype(np.float64)
    fx, fy, cx, cy = intrinsics
    points = np.stack([(u - cx) / fx * z, (v - cy) / fy * z, z], axis=1)
    return points, grey_a[v, u].astype(np.float64)


def _warp(points: np.ndarray, b_from_a: np.ndarray, intrinsics: np.ndarray, shape: tuple[int, int]):
    fx, fy, cx, cy = intrinsics
    moved = points @ b_from_a[:3, :3].T + b_from_a[:3, 3]
    z = moved[:, 2]
    in_front = z > 1e-3
    safe_z = np.where(in_front, z, 1.0)
    u = fx * moved[:, 0] / safe_z + cx
    v = fy * moved[:, 1] / safe_z + cy
    height, width = shape
    inside = in_front & (u >= 1) & (u <= width - 2) & (v >= 1) & (v <= height - 2)
    return moved, u, v, inside


def _sample(image: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    map_x = u.astype(np.float32).reshape(1, -1)
    map_y = v.astype(np.float32).reshape(1, -1)
    return cv2.remap(image, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)[0].astype(np.float64)


def _residuals(points, values, b_from_a, grey_b, intrinsics):
    moved, u, v, inside = _warp(points, b_from_a, intrinsics, grey_b.shape)
    residual = _sample(grey_b, u, v) - values
    return residual, inside, moved, u, v


@numba.njit(cache=True, error_model="numpy", nogil=True)
def _exp_se3(delta: np.ndarray) -> np.ndarray:
    """4x4 of the twist ``delta = [v, w]`` (translation part first): Rodrigues' formula for the
    rotation, the translation to first order (exact enough for Gauss-Newton steps)."""
    out = np.eye(4)
    wx, wy, wz = delta[3], delta[4], delta[5]
    theta = math.sqrt(wx * wx + wy * wy + wz * wz)
    if theta > 1e-15:
        kx, ky, kz = wx / theta, wy / theta, wz / theta
        c, s = math.cos(theta), math.sin(theta)
        c1 = 1.0 - c
        out[0, 0], out[0, 1], out[0, 2] = c + c1 * kx * kx, c1 * kx * ky - s * kz, c1 * kx * kz + s * ky
        out[1, 0], out[1, 1], out[1, 2] = c1 * ky * kx + s * kz, c + c1 * ky * ky, c1 * ky * kz - s * kx
        out[2, 0], out[2, 1], out[2, 2] = c1 * kz * kx - s * ky, c1 * kz * ky + s * kx, c + c1 * kz * kz
    out[0, 3], out[1, 3], out[2, 3] = delta[0], delta[1], delta[2]
    return out


@numba.njit(cache=True, error_model="numpy", nogil=True)
def _solve(matrix: np.ndarray, rhs: np.ndarray):
    """``(x, ok)``: the solution of ``matrix x = rhs`` (a small square system) by Gaussian
    elimination with partial pivoting; ``ok`` False when a pivot is zero or not finite."""
    n = rhs.shape[0]
    a = matrix.copy()
    x = rhs.copy()
    for col in range(n):
        pivot = col
        for row in range(col + 1, n):
            if abs(a[row, col]) > abs(a[pivot, col]):
                pivot = row
        if not (abs(a[pivot, col]) > 0.0 and math.isfinite(a[pivot, col])):
            return x, False
        if pivot != col:
            for k in range(n):
                a[col, k], a[pivot, k] = a[pivot, k], a[col, k]
            x[col], x[pivot] = x[pivot], x[col]
        for row in range(col + 1, n):
            factor = a[row, col] / a[col, col]
            for k in range(col, n):
                a[row, k] -= factor * a[col, k]
            x[row] -= factor * x[col]
    for row in range(n - 1, -1, -1):
        total = x[row]
        for k in range(row + 1, n):
            total -= a[row, k] * x[k]
        x[row] = total / a[row, row]
    return x, True


@numba.njit(cache=True, error_model="numpy", nogil=True, inline="always")
def sample_planes(planes, u, v):
    """Bilinear sample at ``(u, v)`` (inside, one pixel from the right and bottom edges) of a
    :class:`Pyramid` level's ``(H, W, 3)`` planes: the grey value and its two gradients. Used by
    the compiled loops of the alignment and of the road-plane fit (:mod:`dslam.vo.ground`)."""
    u0, v0 = int(u), int(v)
    au, av = u - u0, v - v0
    w00, w01, w10, w11 = (1 - au) * (1 - av), au * (1 - av), (1 - au) * av, au * av
    p00, p01 = planes[v0, u0], planes[v0, u0 + 1]
    p10, p11 = planes[v0 + 1, u0], planes[v0 + 1, u0 + 1]
    sample = w00 * p00[0] + w01 * p01[0] + w10 * p10[0] + w11 * p11[0]
    du = w00 * p00[1] + w01 * p01[1] + w10 * p10[1] + w11 * p11[1]
    dv = w00 * p00[2] + w01 * p01[2] + w10 * p10[2] + w11 * p11[2]
    return sample, du, dv


@numba.njit(cache=True, error_model="numpy", nogil=True)
def _normal_equations(points, values, b_from_a, fx, fy, cx, cy, planes_b, huber):
    """Gauss-Newton normal equations of the Huber-weighted grey residuals at ``b_from_a`` (4x4).

    ``planes_b``: ``(H, W, 3)`` float32, ``I_b`` and its two gradients per pixel (:func:`_planes`:
    the three values a bilinear sample needs lie side by side in memory). One pass over the points:
    warp, bilinear samples of ``I_b`` and its gradients, the Jacobian row ``d r / d twist``
    (translation first) and its weighted products. Returns ``(H 6x6, g 6, Huber cost, points
    inside)``. A compiled loop (numba), because numpy spent most of its time in the temporaries of
    a few thousand points per iteration; the 27 sums are scalars (registers), each accumulated in
    the same order as an array would be, so the result is the same to the last bit.
    """
    height, width = planes_b.shape[0], planes_b.shape[1]
    r00, r01, r02, t0 = b_from_a[0, 0], b_from_a[0, 1], b_from_a[0, 2], b_from_a[0, 3]
    r10, r11, r12, t1 = b_from_a[1, 0], b_from_a[1, 1], b_from_a[1, 2], b_from_a[1, 3]
    r20, r21, r22, t2 = b_from_a[2, 0], b_from_a[2, 1], b_from_a[2, 2], b_from_a[2, 3]
    h00 = h01 = h02 = h03 = h04 = h05 = 0.0
    h11 = h12 = h13 = h14 = h15 = 0.0
    h22 = h23 = h24 = h25 = 0.0
    h33 = h34 = h35 = 0.0
    h44 = h45 = 0.0
    h55 = 0.0
    b0 = b1 = b2 = b3 = b4 = b5 = 0.0
    cost = 0.0
    count = 0
    for k in range(points.shape[0]):
        px, py, pz = points[k, 0], points[k, 1], points[k, 2]
        x = r00 * px + r01 * py + r02 * pz + t0
        y = r10 * px + r11 * py + r12 * pz + t1
        z = r20 * px + r21 * py + r22 * pz + t2
        if z <= 1e-3:
            continue
        inv_z = 1.0 / z
        u = fx * x * inv_z + cx
        v = fy * y * inv_z + cy
        if not (u >= 1.0 and u <= width - 2 and v >= 1.0 and v <= height - 2):
            continue
        sample, du, dv = sample_planes(planes_b, u, v)
        r = sample - values[k]
        a = abs(r)
        weight = 1.0 if a <= huber else huber / a
        cost += 0.5 * a * a if a <= huber else huber * (a - 0.5 * huber)
        count += 1
        # d(pixel)/d(point in b) times the image gradient; rotation columns: point x gradient
        j0 = du * fx * inv_z
        j1 = dv * fy * inv_z
        j2 = -(du * fx * x + dv * fy * y) * inv_z * inv_z
        j3 = y * j2 - z * j1
        j4 = z * j0 - x * j2
        j5 = x * j1 - y * j0
        e0, e1, e2, e3, e4, e5 = weight * j0, weight * j1, weight * j2, weight * j3, weight * j4, weight * j5
        b0 += e0 * r
        h00 += e0 * j0
        h01 += e0 * j1
        h02 += e0 * j2
        h03 += e0 * j3
        h04 += e0 * j4
        h05 += e0 * j5
        b1 += e1 * r
        h11 += e1 * j1
        h12 += e1 * j2
        h13 += e1 * j3
        h14 += e1 * j4
        h15 += e1 * j5
        b2 += e2 * r
        h22 += e2 * j2
        h23 += e2 * j3
        h24 += e2 * j4
        h25 += e2 * j5
        b3 += e3 * r
        h33 += e3 * j3
        h34 += e3 * j4
        h35 += e3 * j5
        b4 += e4 * r
        h44 += e4 * j4
        h45 += e4 * j5
        b5 += e5 * r
        h55 += e5 * j5
    hessian = np.empty((6, 6))
    hessian[0, 0], hessian[0, 1], hessian[0, 2], hessian[0, 3], hessian[0, 4], hessian[0, 5] = h00, h01, h02, h03, h04, h05
    hessian[1, 1], hessian[1, 2], hessian[1, 3], hessian[1, 4], hessian[1, 5] = h11, h12, h13, h14, h15
    hessian[2, 2], hessian[2, 3], hessian[2, 4], hessian[2, 5] = h22, h23, h24, h25
    hessian[3, 3], hessian[3, 4], hessian[3, 5] = h33, h34, h35
    hessian[4, 4], hessian[4, 5] = h44, h45
    hessian[5, 5] = h55
    for i in range(6):
        for j in range(i):
            hessian[i, j] = hessian[j, i]
    gradient = np.empty(6)
    gradient[0], gradient[1], gradient[2], gradient[3], gradient[4], gradient[5] = b0, b1, b2, b3, b4, b5
    return hessian, gradient, cost, count


def _planes(grey_b: np.ndarray) -> np.ndarray:
    """``(H, W, 3)`` float32: ``grey_b`` and its horizontal and vertical gradients (:func:`_gradients`)."""
    return np.dstack((grey_b, *_gradients(grey_b)))


def _gradients(image: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Horizontal and vertical grey gradients per pixel (Sobel / 8)."""
    return (cv2.Sobel(image, cv2.CV_32F, 1, 0, ksize=3) / 8.0, cv2.Sobel(image, cv2.CV_32F, 0, 1, ksize=3) / 8.0)


@numba.njit(cache=True, error_model="numpy", nogil=True)
def _gauss_newton(points, values, b_from_a, fx, fy, cx, cy, planes_b, huber, iterations, tolerance):
    """Gauss-Newton on one level from ``b_from_a``: each step solves the normal equations
    (regularised by 1e-9), ``b_from_a <- exp(delta) b_from_a``, and is kept only when it lowers the
    mean Huber cost; stops after ``iterations`` steps, at a step below ``tolerance`` or one that
    does not lower the cost. Returns ``(b_from_a, steps tried)``. Compiled as a whole: the Python
    loop around the compiled equations cost as much as the equations at the coarse levels."""
    pose = b_from_a.copy()
    hessian, rhs, cost, inside = _normal_equations(points, values, pose, fx, fy, cx, cy, planes_b, huber)
    cost /= max(inside, 1)
    steps = 0
    for _ in range(iterations):
        if inside < 6:
            break
        for i in range(6):
            hessian[i, i] += 1e-9
        step, ok = _solve(hessian, rhs)
        if not ok:
            break
        delta = -step
        candidate = _exp_se3(delta) @ pose
        new_hessian, new_rhs, new_cost, new_inside = _normal_equations(points, values, candidate, fx, fy, cx, cy,
                                                                      planes_b, huber)
        new_cost /= max(new_inside, 1)
        steps += 1
        if not new_cost < cost:
            break
        pose, cost, hessian, rhs, inside = candidate, new_cost, new_hessian, new_rhs, new_inside
        if math.sqrt(np.sum(delta * delta)) < tolerance:
            break
    return pose, steps


def _level(points, values, planes_b, intrinsics, b_from_a, config: DirectConfig):
    fx, fy, cx, cy = (float(value) for value in intrinsics)
    return _gauss_newton(points, values, np.ascontiguousarray(b_from_a, dtype=np.float64), fx, fy, cx, cy,
                         planes_b, config.huber, config.iterations, config.tolerance)


def _mean_abs(points, values, grey_b, intrinsics, poses) -> tuple[list[float], int]:
    """Mean absolute residual under each pose, over the pixels valid under all of them."""
    results = [_residuals(points, values, pose, grey_b, intrinsics) for pose in poses]
    common = np.logical_and.reduce([inside for _, inside, *_ in results])
    count = int(common.sum())
    if count == 0:
        return [float("inf")] * len(poses), 0
    return [float(np.mean(np.abs(r[common]))) for r, *_ in results], count


@dataclass(frozen=True, eq=False)
class Reference:
    """Frame ``a`` prepared once for aligning any number of frames ``b`` to it (:func:`align_to`):
    per pyramid level (coarsest first), its strongest-gradient points with valid depth (camera
    frame, metres), their grey values and the level's intrinsics. A keyframe is one of these.
    ``size``: ``(width, height)`` of the images it takes; ``finest_points``: points at the finest
    level used (the denominator of a tracked frame's overlap)."""

    levels: tuple
    size: tuple[int, int]

    @property
    def finest_points(self) -> int:
        return len(self.levels[-1][1]) if self.levels else 0


def reference(image_a: np.ndarray, depth_a: np.ndarray, camera: PinholeCamera,
              config: DirectConfig = DirectConfig()) -> Reference:
    """``image_a`` (``(H, W, 3) uint8`` RGB or grey, at ``camera``'s size, or its :class:`Pyramid`)
    and its depth ``depth_a`` (``(h, w)`` metres, any size: resized to each level) as a :class:`Reference`."""
    size = image_a.size if isinstance(image_a, Pyramid) else (np.shape(image_a)[1], np.shape(image_a)[0])
    if tuple(size) != (camera.width, camera.height):
        raise ValueError(f"reference: the image is {size[0]}x{size[1]}, the camera {camera.width}x{camera.height}")
    depth_a = np.asarray(depth_a, dtype=np.float32)
    if depth_a.ndim != 2:
        raise ValueError(f"reference: depth_a must be (H, W), got shape {depth_a.shape}")
    planes_a = _prepared(image_a, config).planes
    levels = []
    for level in range(config.levels - 1, config.finest_level - 1, -1):
        height, width = planes_a[level].shape[:2]
        depth = cv2.resize(depth_a, (width, height), interpolation=cv2.INTER_NEAREST)
        intrinsics = _camera_at(camera, width, height)
        points, values = _select(planes_a[level], depth, intrinsics, config)
        levels.append((level, points, values, intrinsics))
    return Reference(tuple(levels), (camera.width, camera.height))


def align_to(ref: Reference, image_b: np.ndarray, a_from_b: np.ndarray, config: DirectConfig = DirectConfig(),
             alternative: np.ndarray | None = None) -> DirectResult:
    """:func:`align` of ``image_b`` to a prepared frame ``a`` (``ref``, made with the same ``config``):
    refine ``a_from_b`` starting from it and, when given and different by more than 0.1 m or 1
    degree, from ``alternative``; of the refinements accepted, the one with the lower photometric
    error is returned (``DirectResult.start`` says which). ``image_b``: ``(H, W, 3) uint8`` RGB or
    grey, or its :class:`Pyramid` (:func:`pyramid`, made with ``config``)."""
    size = image_b.size if isinstance(image_b, Pyramid) else (np.shape(image_b)[1], np.shape(image_b)[0])
    if tuple(size) != tuple(ref.size):
        raise ValueError(f"align: image_b is {size[0]}x{size[1]}, the reference {ref.size[0]}x{ref.size[1]}")
    starts = [("pose net", a_from_b)] + ([] if alternative is None else [("alternative", alternative)])
    for name, pose in starts:
        pose = np.asarray(pose, dtype=float)
        if pose.shape != (4, 4) or not np.all(np.isfinite(pose)):
            raise ValueError(f"align: the {name}'s a_from_b must be a finite 4x4 pose, got shape {pose.shape}")
    prepared = _prepared(image_b, config)
    levels = [(level, points, values, prepared.greys[level], prepared.planes[level], intrinsics)
              for level, points, values, intrinsics in ref.levels]
    a_from_b = np.asarray(a_from_b, dtype=float)
    two_starts, coarse, coarse_other, one_minimum = False, None, None, False
    if alternative is not None:
        alternative = np.asarray(alternative, dtype=float)
        moved_m, turned_deg = _difference(se3_inverse(a_from_b), se3_inverse(alternative))
        two_starts = moved_m > 0.1 or turned_deg > 1.0
    if two_starts:
        coarse, coarse_other = _coarsest(levels, a_from_b, config), _coarsest(levels, alternative, config)
        if coarse is not None and coarse_other is not None:
            apart_m, apart_deg = _difference(coarse[0], coarse_other[0])
            one_minimum = apart_m <= config.same_start_m and apart_deg <= config.same_start_deg
    result = _align_from(levels, a_from_b, config, coarse)
    if two_starts and not (one_minimum and result.accepted):
        # (two starts that met at the coarsest level end in the same minimum: the alternative's finer
        # levels are skipped, unless the pose net's refinement failed a check against its own start)
        other = _align_from(levels, alternative, config, coarse_other)
        if other.accepted and (not result.accepted or other.error_final < result.error_final):
            if not result.accepted:
                # the alternative's checks were against its own start: say so
                other = dataclasses.replace(other, reason=f"refined from the alternative start ({result.reason} "
                                                          "from the pose net's)")
            result = dataclasses.replace(other, start="alternative")
    return result


def align(image_a: np.ndarray, image_b: np.ndarray, depth_a: np.ndarray, camera: PinholeCamera,
          a_from_b: np.ndarray, config: DirectConfig = DirectConfig(),
          alternative: np.ndarray | None = None) -> DirectResult:
    """Refine ``a_from_b`` (4x4, the pose net's answer) by direct alignment (module docstring).

    ``image_a``, ``image_b``: ``(H, W, 3) uint8`` RGB (or grey) at ``camera``'s size; ``depth_a``:
    ``(H, W)`` metres of ``image_a`` (any size: resized to the image's). ``alternative``: a second
    start (in a sequence, the previous pair's motion: a constant-velocity guess), aligned too when
    it differs from ``a_from_b`` by more than 0.1 m or 1 degree; of the refinements accepted, the one
    with the lower photometric error is returned (``DirectResult.start`` says which). The same as
    :func:`align_to` on :func:`reference` of ``image_a``.
    """
    image_b = np.asarray(image_b)
    if image_b.shape[:2] != (camera.height, camera.width) or np.asarray(image_a).shape[:2] != (camera.height, camera.width):
        image_a = np.asarray(image_a)
        raise ValueError(f"align: images are {image_a.shape[1]}x{image_a.shape[0]} and "
                         f"{image_b.shape[1]}x{image_b.shape[0]}, the camera {camera.width}x{camera.height}")
    return align_to(reference(image_a, depth_a, camera, config), image_b, a_from_b, config, alternative)


def _difference(first: np.ndarray, second: np.ndarray) -> tuple[float, float]:
    """Translation (m) and rotation (deg) of ``first^-1 second``."""
    from dslam.vo.cnn import rotation_angle_deg

    change = se3_inverse(first) @ second
    return float(np.linalg.norm(change[:3, 3])), rotation_angle_deg(change)


def _coarsest(levels, a_from_b: np.ndarray, config: DirectConfig):
    """``(b_from_a, steps)`` of the coarsest level's refinement from ``a_from_b``, or None when that
    level has too few points to be refined (:func:`_align_from` then starts at the next)."""
    _, points, values, _, planes_b, intrinsics = levels[0]
    if len(points) < 6:
        return None
    return _level(points, values, planes_b, intrinsics, se3_inverse(a_from_b), config)


def _align_from(levels, a_from_b: np.ndarray, config: DirectConfig, coarsest=None) -> DirectResult:
    """Coarse to fine from ``a_from_b``; ``coarsest``: :func:`_coarsest` of the same start, already run."""
    initial = se3_inverse(a_from_b)
    b_from_a, total_steps, per_level = initial.copy(), 0, []
    finest = None
    for index, (level, points, values, grey_b, planes_b, intrinsics) in enumerate(levels):
        if len(points) < 6:
            per_level.append((level, len(points), 0))
            continue
        if index == 0 and coarsest is not None:
            b_from_a, steps = coarsest
        else:
            b_from_a, steps = _level(points, values, planes_b, intrinsics, b_from_a, config)
        total_steps += steps
        per_level.append((level, len(points), steps))
        finest = (points, values, grey_b, intrinsics)
    if finest is None or len(finest[0]) < config.min_points:
        count = 0 if finest is None else len(finest[0])
        return DirectResult(a_from_b, False, f"{count} valid pixels, fewer than {config.min_points}",
                            float("nan"), float("nan"), count, total_steps, per_level)
    (error_initial, error_final), count = _mean_abs(*finest, (initial, b_from_a))
    moved_m, turned_deg = _difference(initial, b_from_a)
    if count < config.min_points:
        reason, accepted = f"{count} pixels valid under both poses, fewer than {config.min_points}", False
    elif not error_final < error_initial:
        reason, accepted = f"no lower photometric error ({error_final:.4f} >= {error_initial:.4f})", False
    elif moved_m > config.max_change_m or turned_deg > config.max_change_deg:
        reason, accepted = (f"moved the pose by {moved_m:.2f} m / {turned_deg:.2f} deg, more than "
                            f"{config.max_change_m} m / {config.max_change_deg} deg"), False
    else:
        reason, accepted = "refined", True
    result = se3_inverse(b_from_a) if accepted else a_from_b
    return DirectResult(result, accepted, reason, error_initial, error_final, count, total_steps, per_level)


def load_depth_net(path: str | Path | None = None, size: tuple[int, int] | None = None):
    """The depth net of a training checkpoint or exported file (``"depth_net"`` + ``"depth_config"``
    entries), in eval mode; ``None``: the shipped one. ``size``: ``(width, height)`` to run it at
    (multiples of 32; the net is fully convolutional, so the weights fit any such size)."""
    from dslam.models import DepthNet, DepthNetConfig
    from dslam.models.files import read_model_file

    path = SHIPPED_DEPTH_WEIGHTS if path is None else Path(path)
    content = read_model_file(path, "depth-net checkpoint", ("depth_net", "depth_config"))
    values = {k: tuple(v) if isinstance(v, list) else v for k, v in content["depth_config"].items()}
    if size is not None:
        values["width"], values["height"] = int(size[0]), int(size[1])
    try:
        net = DepthNet(DepthNetConfig(**values))
        net.load_state_dict(content["depth_net"])
    except (TypeError, ValueError, RuntimeError) as err:
        raise ValueError(f"{path}: depth-net weights do not fit their configuration ({err})") from None
    return net.eval()


#: How the depth net runs: ``"onnxruntime"`` (exported in memory from the weights, fp32, one
#: thread: the accelerator's runtime, 22 against 29 ms in torch at 416x128) or ``"torch"``.
DEPTH_BACKENDS = ("onnxruntime", "torch")


def depth_inference(depth_net, backend: str = "onnxruntime", threads: int = 1):
    """``infer((1, 3, h, w) float32 in [0, 1]) -> (h, w) inverse depth`` of ``depth_net``'s finest output.

    ``depth_net`` may also be the path of an ONNX file taking ``(1, 3, h, w)`` images and giving
    ``(1, 1, h, w)`` inverse depth (``depthnet.int8.onnx`` of ``dslam quantize depth``), run by ONNX
    Runtime; ``infer.size`` is then its ``(w, h)``."""
    import torch

    if backend not in DEPTH_BACKENDS:
        raise ValueError(f"depth backend must be one of {DEPTH_BACKENDS}, got {backend!r}")
    if isinstance(depth_net, (str, Path)):
        return _onnx_file_inference(Path(depth_net), backend, threads)
    if backend == "torch":
        def infer(batch: np.ndarray) -> np.ndarray:
            with torch.inference_mode():
                return depth_net(torch.from_numpy(batch)).inv_depths[0][0, 0].numpy()

        return infer
    import io
    import warnings

    from dslam.onnx_session import make_session

    class Finest(torch.nn.Module):
        def __init__(self, net) -> None:
            super().__init__()
            self.net = net

        def forward(self, images: torch.Tensor) -> torch.Tensor:
            return self.net(images).inv_depths[0]

    example = torch.zeros(1, 3, depth_net.config.height, depth_net.config.width)
    buffer = io.BytesIO()
    # torch's ONNX exporter keeps global state: two robots of one process (threads) must take turns
    with _EXPORT_LOCK, warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(Finest(depth_net).eval(), (example,), buffer, dynamo=False, opset_version=17,
                          input_names=["images"], output_names=["inv_depth"])
    session = make_session(buffer.getvalue(), threads=threads)

    def infer(batch: np.ndarray) -> np.ndarray:
        return session.run(None, {"images": batch})[0][0, 0]

    return infer


def _onnx_file_inference(path: Path, backend: str, threads: int):
    from dslam.onnx_session import make_session

    if backend != "onnxruntime":
        raise ValueError(f"{path}: an ONNX depth file runs in ONNX Runtime, not with backend {backend!r}")
    session = make_session(path, threads=threads)
    inputs, outputs = session.get_inputs(), session.get_outputs()
    shape = inputs[0].shape if len(inputs) == 1 and len(outputs) == 1 else None
    if shape is None or len(shape) != 4 or shape[1] != 3 or not all(isinstance(d, int) for d in shape[2:]):
        raise ValueError(f"{path}: not a depth-net file (one (B, 3, H, W) input, one output; got "
                         f"{[i.shape for i in inputs]} -> {[o.shape for o in outputs]})")
    name = inputs[0].name

    def infer(batch: np.ndarray) -> np.ndarray:
        return session.run(None, {name: batch})[0][0, 0]

    infer.size = (int(shape[3]), int(shape[2]))
    return infer


def int8_depth_file(depth_model: str | Path | None = None, size: tuple[int, int] = DEFAULT_DEPTH_SIZE) -> Path:
    """The int8 depth file for ``depth_model`` at ``size``: the file itself when it is an ``.onnx``,
    else :data:`SHIPPED_DEPTH_INT8`, whose card must be for ``size`` and, when ``depth_model`` names
    float weights, for those weights (``float_weights_sha256``). ``ValueError`` / ``FileNotFoundError``
    say how to make a fitting file otherwise."""
    import json

    make = "make one with `dslam quantize depth [--model WEIGHTS] --size WxH --data SEQ ... --out DIR`"
    if depth_model is not None and Path(depth_model).suffix == ".onnx":
        path = Path(depth_model)
        if not path.is_file():
            raise FileNotFoundError(f"int8 depth file not found: {path}")
    else:
        path = SHIPPED_DEPTH_INT8
        if not path.is_file():
            raise FileNotFoundError(f"no shipped int8 depth net {path}: {make}")
    card_file = path.with_name(path.name.removesuffix(".onnx") + ".json")
    card = json.loads(card_file.read_text()) if card_file.is_file() else {}
    if "size" in card and tuple(card["size"]) != tuple(size):
        raise ValueError(f"{path} is the depth net at {card['size'][0]}x{card['size'][1]} (its card), not "
                         f"{size[0]}x{size[1]}: {make}, or use precision='fp32'")
    if depth_model is not None and path == SHIPPED_DEPTH_INT8:
        from dslam.runtime.models import weights_fingerprint

        if weights_fingerprint(load_depth_net(depth_model)) != card.get("float_weights_sha256"):
            raise ValueError(f"{path} was not made from the weights of {depth_model}: {make} with "
                             f"--model {depth_model}, or use precision='fp32'")
    return path


def depth_calibration_of(depth_model: str | Path | None = None) -> DepthCalibration:
    """The metric calibration of a depth net, from its card (the model file with ``.json``; for
    ``None`` or the shipped int8 file, the shipped ``depthnet.json``): ``depth_scale`` and the
    ``depth_calibration`` curve (:mod:`dslam.vo.depth_calibration`); none without a card."""
    if depth_model is None or Path(depth_model).resolve() == SHIPPED_DEPTH_INT8.resolve():
        card = SHIPPED_DEPTH_WEIGHTS.with_suffix(".json")
    else:
        card = Path(depth_model).with_suffix(".json")
    if not card.is_file():
        return DepthCalibration()
    try:
        content = json.loads(card.read_text())
        if not isinstance(content, dict):
            raise ValueError("not a JSON object")
    except (OSError, ValueError) as err:
        raise ValueError(f"{card}: not a readable model card ({err})") from None
    return calibration_of_card(content, card)


class DirectRefiner:
    """The depth net plus :func:`align`: ``refiner(image_a, image_b, a_from_b)`` refines a pose-net
    answer for two frames at ``camera``'s size.

    ``depth(image)`` runs the depth net at its configured size (``load_depth_net(size=...)``) on the
    image resized to it and returns metres at that size (:func:`align` resizes it); ``backend``:
    :data:`DEPTH_BACKENDS`. ``depth_ms`` / ``align_ms``: the times of the last call's two parts
    (``depth_ms`` 0 when the call was given the depth). ``depth_net`` may also be the path of an
    ONNX depth file (``depthnet.int8.onnx``, :func:`depth_inference`); ``depth_net`` is then ``None``
    and ``depth_file`` that path. ``calibration``: the net's metric calibration, applied to every
    depth it gives (:func:`depth_calibration_of`; scaling the depth scales the aligned translation alike).
    """

    def __init__(self, depth_net, camera: PinholeCamera, config: DirectConfig = DirectConfig(),
                 backend: str = "onnxruntime", threads: int = 1,
                 calibration: DepthCalibration = DepthCalibration()) -> None:
        if not isinstance(calibration, DepthCalibration):
            raise ValueError(f"DirectRefiner: calibration must be a DepthCalibration, got {type(calibration).__name__}")
        self.calibration = calibration
        self.depth_file = Path(depth_net) if isinstance(depth_net, (str, Path)) else None
        self.depth_net = None if self.depth_file is not None else depth_net.eval()
        self.camera = camera
        self.config = config
        self.backend = backend
        self._infer = depth_inference(self.depth_file or self.depth_net, backend, threads)
        self.depth_ms = 0.0
        self.align_ms = 0.0

    @classmethod
    def load(cls, camera: PinholeCamera, depth_model: str | Path | None = None,
             size: tuple[int, int] = DEFAULT_DEPTH_SIZE, precision: str = "fp32", **options) -> "DirectRefiner":
        """A refiner with the depth net of ``depth_model`` (default: the shipped one) run at ``size``;
        ``precision``: ``"fp32"`` (the float net, exported in memory) or ``"int8"`` (:func:`int8_depth_file`:
        ``depth_model`` itself when an ``.onnx``, else the shipped int8 file, which must fit ``size``
        and those weights); ``options``: the other constructor arguments (``calibration``
        defaults to the model's, :func:`depth_calibration_of`)."""
        if precision not in DEPTH_PRECISIONS:
            raise ValueError(f"depth precision must be one of {DEPTH_PRECISIONS}, got {precision!r}")
        if "calibration" not in options:
            options["calibration"] = depth_calibration_of(depth_model)
        if depth_model is not None and Path(depth_model).suffix == ".onnx":
            precision = "int8"  # an exported file runs as it is, whatever it holds
        if precision == "fp32":
            return cls(load_depth_net(depth_model, size=size), camera, **options)
        refiner = cls(int8_depth_file(depth_model, size), camera, **options)
        if refiner.depth_size != tuple(size):
            raise ValueError(f"{refiner.depth_file} takes {refiner.depth_size[0]}x{refiner.depth_size[1]} images, "
                             f"not {size[0]}x{size[1]}")
        return refiner

    @property
    def depth_size(self) -> tuple[int, int]:
        if self.depth_net is None:
            return self._infer.size
        return self.depth_net.config.width, self.depth_net.config.height

    def depth(self, image: np.ndarray) -> np.ndarray:
        """``(h, w)`` float32 metres of an ``(H, W, 3) uint8`` RGB image, ``(w, h)`` the depth net's size."""
        image = np.asarray(image)
        if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
            raise ValueError(f"DirectRefiner.depth: expected an (H, W, 3) uint8 RGB image, got {image.shape} {image.dtype}")
        if (image.shape[1], image.shape[0]) != self.depth_size:
            image = cv2.resize(image, self.depth_size, interpolation=cv2.INTER_AREA)
        batch = np.ascontiguousarray(image.transpose(2, 0, 1)[None], dtype=np.float32) / np.float32(255.0)
        return self.calibration(np.float32(1.0) / self._infer(batch))

    def __call__(self, image_a: np.ndarray, image_b: np.ndarray, a_from_b: np.ndarray,
                 depth_a: np.ndarray | None = None, alternative: np.ndarray | None = None) -> DirectResult:
        """Refine ``a_from_b``; ``depth_a``: ``image_a``'s depth if already computed (else the depth net
        runs); ``alternative``: a second start (:func:`align`)."""
        tick = time.perf_counter()
        if depth_a is None:
            depth_a = self.depth(image_a)
        self.depth_ms = (time.perf_counter() - tick) * 1e3
        tick = time.perf_counter()
        result = align(image_a, image_b, depth_a, self.camera, a_from_b, self.config, alternative)
        self.align_ms = (time.perf_counter() - tick) * 1e3
        return result
