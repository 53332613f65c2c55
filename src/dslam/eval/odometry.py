"""The KITTI odometry metric, computed exactly as the official devkit (``evaluate_odometry.cpp``).

Algorithm (Geiger et al., KITTI odometry benchmark):

* ``dist[i]`` is the ground-truth path length up to frame ``i`` (sum of camera-centre steps).
* For every start frame ``f = 0, 10, 20, ...`` and every segment length ``L`` in
  100, 200, ..., 800 m, the segment ends at the first frame ``l`` with
  ``dist[l] > dist[f] + L``; when there is none the pair (f, L) is skipped.
* The error transform is ``E = inv(inv(P_f) @ P_l) @ (inv(G_f) @ G_l)`` (``P`` the estimate,
  ``G`` the ground truth, both ``world_from_cam``). Rotation error
  ``acos(clamp((trace(R_E) - 1) / 2, -1, 1))``, translation error ``||t_E||``, both divided by ``L``.
* The reported figures are the plain mean over all segments of all lengths pooled together:
  ``t_err`` x 100 in %, ``r_err`` x 180/pi x 100 in deg/100 m. Per-length means are for plots.

Two details follow the devkit to the bit rather than to the idea: ``dist`` is accumulated in
32-bit floats (the devkit stores it in ``std::vector<float>``), and poses are inverted with a
general 4x4 inverse (the devkit's ``Matrix::inv``), not a rigid-body one, so estimates whose
rotations are slightly off orthonormal (rounded files) give the devkit's numbers.

No alignment is applied: the metric compares relative motions, so a rigid transform of the whole
estimate leaves it unchanged, but a scale error does not. Align a monocular estimate first
(:func:`dslam.eval.trajectory.align_poses` with ``Alignment.SIM3``) and say so.

Example::

    result = kitti_odometry_error(gt_poses, est_poses)   # (N, 4, 4) each
    print(result.t_err_pct, result.r_err_deg_per_100m, result.segments)
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = [
    "KITTI_SEGMENT_LENGTHS_M",
    "KITTI_STEP_FRAMES",
    "KittiLengthError",
    "KittiOdometryResult",
    "NoSegmentsError",
    "kitti_odometry_error",
    "trajectory_distances",
]

#: The devkit's segment lengths in metres.
KITTI_SEGMENT_LENGTHS_M: tuple[float, ...] = (100.0, 200.0, 300.0, 400.0, 500.0, 600.0, 700.0, 800.0)
#: The devkit evaluates segments starting every this many frames.
KITTI_STEP_FRAMES = 10


class NoSegmentsError(ValueError):
    """The ground truth is too short for any segment: the KITTI metric is undefined."""


@dataclass(frozen=True)
class KittiLengthError:
    """Mean errors of the segments of one length (the devkit's per-length plot data)."""

    length_m: float
    segments: int
    t_err_pct: float
    r_err_deg_per_100m: float

    def to_dict(self) -> dict:
        return {
            "length_m": self.length_m,
            "segments": self.segments,
            "t_err_pct": self.t_err_pct,
            "r_err_deg_per_100m": self.r_err_deg_per_100m,
        }


@dataclass(frozen=True, eq=False)
class KittiOdometryResult:
    """The KITTI odometry errors of one estimate.

    ``t_err_pct`` and ``r_err_deg_per_100m`` are the devkit's figures (means over all ``segments``
    pooled). The per-segment arrays, all (S,), keep what the means were made of:
    ``segment_first_frame``, ``segment_last_frame`` (row indices), ``segment_length_m``,
    ``segment_t_err`` (metres per metre) and ``segment_r_err_rad_per_m``.
    """

    t_err_pct: float
    r_err_deg_per_100m: float
    segments: int
    per_length: tuple[KittiLengthError, ...]
    segment_first_frame: np.ndarray
    segment_last_frame: np.ndarray
    segment_length_m: np.ndarray
    segment_t_err: np.ndarray
    segment_r_err_rad_per_m: np.ndarray

    def to_dict(self) -> dict:
        """JSON-ready summary (no per-segment arrays)."""
        return {
            "t_err_pct": self.t_err_pct,
            "r_err_deg_per_100m": self.r_err_deg_per_100m,
            "segments": self.segments,
            "per_length": [row.to_dict() for row in self.per_length],
        }


def _check_poses(name: str, poses: np.ndarray) -> np.ndarray:
    poses = np.asarray(poses, dtype=float)
    if poses.ndim != 3 or poses.shape[1:] not in ((4, 4), (3, 4)):
        raise ValueError(f"{name} poses must be (N, 4, 4) or (N, 3, 4), got shape {poses.shape}")
    if not np.all(np.isfinite(poses)):
        raise ValueError(f"{name} poses contain NaN or inf")
    if poses.shape[1] == 3:
        full = np.tile(np.eye(4), (len(poses), 1, 1))
        full[:, :3, :] = poses
        poses = full
    return poses


def trajectory_distances(poses: np.ndarray) -> np.ndarray:
    """(N,) path length from frame 0 to each frame of (N, 4, 4) poses, as float32 like the devkit.

    Each step is computed as the devkit does: the coordinate differences rounded to float32,
    squared and summed in float32, then accumulated sequentially in float32.
    """
    centres = np.asarray(poses, dtype=float)[:, :3, 3]
    step = (centres[:-1] - centres[1:]).astype(np.float32)
    step_len = np.sqrt(step[:, 0] * step[:, 0] + step[:, 1] * step[:, 1] + step[:, 2] * step[:, 2])
    # add.accumulate is sequential (no pairwise summation), matching dist[i] = dist[i-1] + step.
    return np.concatenate([np.zeros(1, np.float32), np.cumsum(step_len, dtype=np.float32)])


def kitti_odometry_error(
    gt_poses: np.ndarray,
    est_poses: np.ndarray,
    lengths_m: tuple[float, ...] = KITTI_SEGMENT_LENGTHS_M,
    step_frames: int = KITTI_STEP_FRAMES,
) -> KittiOdometryResult:
    """KITTI t_err / r_err of ``est_poses`` against ``gt_poses``, both (N, 4, 4) ``world_from_cam``.

    Rows are frames in order (row i of both is the same frame). ``lengths_m`` and ``step_frames``
    default to the devkit's; change them only for sequences too short for the official metric,
    and never report such figures as KITTI's. Raises :class:`NoSegmentsError` when the ground
    truth path is shorter than every segment length, ``ValueError`` on mismatched inputs.
    """
    gt = _check_poses("ground-truth", gt_poses)
    est = _check_poses("estimated", est_poses)
    if len(gt) != len(est):
        raise ValueError(
            f"ground truth has {len(gt)} poses but the estimate has {len(est)}: the KITTI metric "
            "needs one estimated pose per ground-truth frame"
        )
    if step_frames < 1:
        raise ValueError(f"step_frames must be >= 1, got {step_frames}")
    lengths = np.asarray(lengths_m, dtype=np.float32)
    if lengths.ndim != 1 or lengths.size == 0 or np.any(lengths <= 0):
        raise ValueError(f"segment lengths must be positive, got {lengths_m}")

    dist = trajectory_distances(gt)
    first = np.arange(0, len(gt), step_frames)
    # (F, L): first frame whose path length exceeds dist[f] + L (float32 sum, like the devkit).
    targets = dist[first][:, None] + lengths[None, :]
    last = np.searchsorted(dist, targets, side="right")
    valid = last < len(gt)
    if not valid.any():
        raise NoSegmentsError(
            f"ground-truth path is {float(dist[-1]):.1f} m long, shorter than the shortest segment "
            f"length {float(lengths.min()):g} m: the KITTI metric has no segments"
        )
    seg_first = np.broadcast_to(first[:, None], last.shape)[valid]
    seg_last = last[valid]
    seg_len = np.broadcast_to(lengths[None, :], last.shape)[valid].astype(float)

    gt_inv = np.linalg.inv(gt)
    est_inv = np.linalg.inv(est)
    gt_delta = gt_inv[seg_first] @ gt[seg_last]
    est_delta = est_inv[seg_first] @ est[seg_last]
    error = np.linalg.inv(est_delta) @ gt_delta
    trace = error[:, 0, 0] + error[:, 1, 1] + error[:, 2, 2]
    r_err = np.arccos(np.clip(0.5 * (trace - 1.0), -1.0, 1.0)) / seg_len
    t_err = np.linalg.norm(error[:, :3, 3], axis=1) / seg_len

    per_length = []
    for length in lengths.astype(float):
        mask = seg_len == length
        if mask.any():
            per_length.append(
                KittiLengthError(
                    length_m=float(length),
                    segments=int(mask.sum()),
                    t_err_pct=float(t_err[mask].mean() * 100.0),
                    r_err_deg_per_100m=float(np.degrees(r_err[mask].mean()) * 100.0),
                )
            )
    return KittiOdometryResult(
        t_err_pct=float(t_err.mean() * 100.0),
        r_err_deg_per_100m=float(np.degrees(r_err.mean()) * 100.0),
        segments=int(t_err.size),
        per_length=tuple(per_length),
        segment_first_frame=seg_first.astype(np.int64),
        segment_last_frame=seg_last.astype(np.int64),
        segment_length_m=seg_len,
        segment_t_err=t_err,
        segment_r_err_rad_per_m=r_err,
    )
