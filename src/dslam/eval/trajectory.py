"""Absolute and relative trajectory errors (ATE, RPE), computed by evo.

This module converts our (N, 4, 4) ``world_from_cam`` stacks into
``evo.core.trajectory.PosePath3D``, aligns with evo's ``align`` / ``align_origin`` and evaluates
``evo.core.metrics.APE`` / ``RPE``; it adds no metric of its own. Every result states the
alignment that was applied to the estimate before the errors were computed:

* ``none``: the estimate as given.
* ``origin``: the first estimated pose moved onto the first ground-truth pose (evo ``align_origin``).
* ``se3``: Umeyama alignment of the camera centres without scale (rotation + translation).
* ``sim3``: Umeyama alignment with scale (``correct_scale=True``), the usual choice for monocular
  estimates whose scale is unobservable.

ATE is the RMSE (with mean, median, max, std) of the camera-centre distances after alignment, in
metres. RPE follows evo: ``E_i = inv(inv(Q_i) Q_j) (inv(P_i) P_j)`` over pairs (i, j) a fixed
``delta`` apart, in frames or in metres of ground-truth path (pairs are chosen on the ground truth,
so a wrongly scaled estimate cannot change which pairs are compared); its translation part is in
metres and its rotation angle in degrees.

:func:`match_trajectories` pairs the poses of two trajectory files: by frame index when the
estimate carries one (KITTI files with a leading index column), by timestamp when both are TUM
files (evo's ``matching_time_indices``), else row by row (equal lengths required).
"""
from __future__ import annotations

import copy
from dataclasses import dataclass
from enum import Enum

import numpy as np
from scipy.spatial.transform import Rotation

from dslam.data.trajectory import Trajectory

__all__ = [
    "Alignment",
    "AlignmentResult",
    "AteResult",
    "ErrorStats",
    "MatchedPoses",
    "RpeResult",
    "align_poses",
    "ate",
    "match_trajectories",
    "rpe",
]


class Alignment(str, Enum):
    """What is done to the estimate before errors are computed."""

    NONE = "none"
    ORIGIN = "origin"
    SE3 = "se3"
    SIM3 = "sim3"


@dataclass(frozen=True, eq=False)
class AlignmentResult:
    """The alignment applied to the estimate.

    ``ref_from_est`` (4, 4) is the rigid part ``[R | t]`` and ``scale`` the factor applied to the
    estimated translations first (1 unless Sim(3)), as evo does: ``t_aligned = R @ (scale * t_est) + t``
    and ``R_aligned = R @ R_est``. ``est_poses_aligned`` (N, 4, 4) is the result.
    """

    alignment: Alignment
    ref_from_est: np.ndarray
    scale: float
    est_poses_aligned: np.ndarray

    def to_dict(self) -> dict:
        return {
            "alignment": self.alignment.value,
            "scale": self.scale,
            "ref_from_est": self.ref_from_est.tolist(),
        }


@dataclass(frozen=True)
class ErrorStats:
    """Summary statistics of an error array, in the unit named by the caller's field."""

    rmse: float
    mean: float
    median: float
    std: float
    min: float
    max: float

    @classmethod
    def of(cls, error: np.ndarray) -> "ErrorStats":
        error = np.asarray(error, dtype=float)
        return cls(
            rmse=float(np.sqrt(np.mean(error**2))),
            mean=float(error.mean()),
            median=float(np.median(error)),
            std=float(error.std()),
            min=float(error.min()),
            max=float(error.max()),
        )

    def to_dict(self, suffix: str) -> dict:
        return {f"{key}{suffix}": getattr(self, key) for key in ("rmse", "mean", "median", "std", "min", "max")}


@dataclass(frozen=True, eq=False)
class AteResult:
    """Absolute trajectory error: camera-centre distances after ``alignment``.

    ``errors_m`` (N,) per pose; ``stats_m`` summarises them; ``rmse_m`` is the ATE.
    """

    alignment: AlignmentResult
    errors_m: np.ndarray
    stats_m: ErrorStats

    @property
    def rmse_m(self) -> float:
        return self.stats_m.rmse

    def to_dict(self) -> dict:
        return {
            "alignment": self.alignment.alignment.value,
            "scale": self.alignment.scale,
            "poses": int(self.errors_m.size),
            **self.stats_m.to_dict("_m"),
        }


@dataclass(frozen=True, eq=False)
class RpeResult:
    """Relative pose error over ``pairs`` pose pairs ``delta`` ``delta_unit`` apart.

    ``trans_errors_m`` and ``rot_errors_deg`` are (pairs,) arrays; ``trans_m`` / ``rot_deg``
    their statistics.
    """

    alignment: Alignment
    scale: float
    delta: float
    delta_unit: str
    pairs: int
    trans_errors_m: np.ndarray
    rot_errors_deg: np.ndarray
    trans_m: ErrorStats
    rot_deg: ErrorStats

    def to_dict(self) -> dict:
        return {
            "alignment": self.alignment.value,
            "delta": self.delta,
            "delta_unit": self.delta_unit,
            "pairs": self.pairs,
            **{f"trans_{k}": v for k, v in self.trans_m.to_dict("_m").items()},
            **{f"rot_{k}": v for k, v in self.rot_deg.to_dict("_deg").items()},
        }


@dataclass(frozen=True, eq=False)
class MatchedPoses:
    """Ground-truth and estimated poses paired row by row: both (N, 4, 4).

    ``gt_rows`` / ``est_rows`` (N,) are the rows of the input trajectories that were kept;
    ``method`` says how they were paired (``rows``, ``frame_index`` or ``timestamp``).
    """

    gt_poses: np.ndarray
    est_poses: np.ndarray
    gt_rows: np.ndarray
    est_rows: np.ndarray
    method: str


def _check_pair(gt_poses: np.ndarray, est_poses: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    gt = np.asarray(gt_poses, dtype=float)
    est = np.asarray(est_poses, dtype=float)
    for name, poses in (("ground-truth", gt), ("estimated", est)):
        if poses.ndim != 3 or poses.shape[1:] != (4, 4):
            raise ValueError(f"{name} poses must be (N, 4, 4), got shape {poses.shape}")
        if not np.all(np.isfinite(poses)):
            raise ValueError(f"{name} poses contain NaN or inf")
    if len(gt) != len(est):
        raise ValueError(f"ground truth has {len(gt)} poses but the estimate has {len(est)}")
    if len(gt) < 2:
        raise ValueError(f"need at least 2 poses to compare trajectories, got {len(gt)}")
    return gt, est


def _path(poses: np.ndarray):
    from evo.core.trajectory import PosePath3D

    return PosePath3D(poses_se3=[p.copy() for p in poses])


def _poses_of(path) -> np.ndarray:
    return np.stack(path.poses_se3)


def align_poses(gt_poses: np.ndarray, est_poses: np.ndarray, alignment: Alignment | str) -> AlignmentResult:
    """Align (N, 4, 4) ``est_poses`` to ``gt_poses`` with evo (see the module docstring)."""
    alignment = Alignment(alignment)
    gt, est = _check_pair(gt_poses, est_poses)
    if alignment is Alignment.NONE:
        return AlignmentResult(alignment, np.eye(4), 1.0, est.copy())
    gt_path, est_path = _path(gt), _path(est)
    from evo.core.geometry import GeometryException

    if alignment is Alignment.ORIGIN:
        ref_from_est = np.asarray(est_path.align_origin(gt_path), dtype=float)
        return AlignmentResult(alignment, ref_from_est, 1.0, _poses_of(est_path))
    try:
        rotation, translation, scale = est_path.align(gt_path, correct_scale=alignment is Alignment.SIM3)
    except GeometryException:
        raise ValueError(
            f"{alignment.value} alignment is degenerate: the camera centres are (nearly) collinear or "
            "identical, so the rotation about them is undetermined (use 'origin' or 'none')"
        ) from None
    ref_from_est = np.eye(4)
    ref_from_est[:3, :3] = rotation
    ref_from_est[:3, 3] = translation
    return AlignmentResult(alignment, ref_from_est, float(scale), _poses_of(est_path))


def ate(gt_poses: np.ndarray, est_poses: np.ndarray, alignment: Alignment | str = Alignment.SE3) -> AteResult:
    """ATE (evo ``APE`` on the translation part) of (N, 4, 4) ``est_poses`` after ``alignment``."""
    from evo.core.metrics import APE, PoseRelation

    aligned = align_poses(gt_poses, est_poses, alignment)
    metric = APE(PoseRelation.translation_part)
    metric.process_data((_path(np.asarray(gt_poses, dtype=float)), _path(aligned.est_poses_aligned)))
    errors = np.asarray(metric.error, dtype=float)
    return AteResult(alignment=aligned, errors_m=errors, stats_m=ErrorStats.of(errors))


def rpe(
    gt_poses: np.ndarray,
    est_poses: np.ndarray,
    delta: float = 1,
    delta_unit: str = "frames",
    alignment: Alignment | str = Alignment.SE3,
) -> RpeResult:
    """RPE (evo ``RPE``) over consecutive pairs ``delta`` frames or metres (``delta_unit='m'``) apart.

    Only the Sim(3) scale of the alignment changes the RPE (a rigid transform of the whole
    estimate leaves relative motions as they are); it is applied for consistency with :func:`ate`.
    """
    from evo.core.filters import FilterException
    from evo.core.metrics import RPE, PoseRelation, Unit

    units = {"frames": Unit.frames, "m": Unit.meters}
    if delta_unit not in units:
        raise ValueError(f"unknown RPE delta unit {delta_unit!r} (expected 'frames' or 'm')")
    if delta <= 0 or (delta_unit == "frames" and float(delta) != int(delta)):
        raise ValueError(f"RPE delta must be a positive {'integer' if delta_unit == 'frames' else 'number'}, got {delta}")
    aligned = align_poses(gt_poses, est_poses, alignment)
    gt_path = _path(np.asarray(gt_poses, dtype=float))
    est_path = _path(aligned.est_poses_aligned)
    metric = RPE(
        PoseRelation.translation_part,
        delta=delta,
        delta_unit=units[delta_unit],
        all_pairs=False,
        pairs_from_reference=True,
    )
    try:
        metric.process_data((gt_path, est_path))
    except FilterException as err:
        raise ValueError(f"RPE: {err}") from None
    trans = np.asarray(metric.error, dtype=float)
    # evo's rotation_angle_deg relation takes |log(R_E)| of the same E_i one matrix at a time
    # through scipy (about 1 ms each); the same scipy call on the whole stack is 100x faster.
    rot = np.degrees(Rotation.from_matrix(np.stack(metric.E)[:, :3, :3]).magnitude())
    return RpeResult(
        alignment=aligned.alignment,
        scale=aligned.scale,
        delta=float(delta) if delta_unit == "m" else int(delta),
        delta_unit=delta_unit,
        pairs=int(trans.size),
        trans_errors_m=trans,
        rot_errors_deg=rot,
        trans_m=ErrorStats.of(trans),
        rot_deg=ErrorStats.of(rot),
    )


def match_trajectories(gt: Trajectory, est: Trajectory, max_time_diff_s: float = 0.01) -> MatchedPoses:
    """Pair the poses of two trajectories (see the module docstring for the rules).

    Raises ``ValueError`` when they cannot be paired: a frame index outside the ground truth,
    repeated indices, no matching timestamps, or different lengths without indices or times.
    """
    if est.frame_indices is not None:
        rows = np.asarray(est.frame_indices, dtype=np.int64)
        if gt.frame_indices is not None:
            lookup = {int(f): i for i, f in enumerate(gt.frame_indices)}
            missing = [int(f) for f in rows if int(f) not in lookup]
            if missing:
                raise ValueError(f"estimate frame index {missing[0]} is not in the ground truth")
            gt_rows = np.array([lookup[int(f)] for f in rows], dtype=np.int64)
        else:
            bad = np.flatnonzero((rows < 0) | (rows >= len(gt)))
            if bad.size:
                raise ValueError(
                    f"estimate frame index {rows[bad[0]]} is outside the ground truth's {len(gt)} poses"
                )
            gt_rows = rows
        if np.unique(rows).size != rows.size:
            raise ValueError("estimate frame indices repeat")
        est_rows = np.arange(len(est))
        return MatchedPoses(gt.poses[gt_rows], est.poses, gt_rows, est_rows, "frame_index")
    if gt.timestamps is not None and est.timestamps is not None:
        from evo.core.sync import matching_time_indices

        est_rows, gt_rows = matching_time_indices(est.timestamps, copy.copy(gt.timestamps), max_time_diff_s)
        if len(est_rows) == 0:
            raise ValueError(f"no estimated timestamp lies within {max_time_diff_s} s of a ground-truth one")
        gt_rows = np.asarray(gt_rows, dtype=np.int64)
        est_rows = np.asarray(est_rows, dtype=np.int64)
        return MatchedPoses(gt.poses[gt_rows], est.poses[est_rows], gt_rows, est_rows, "timestamp")
    if len(gt) != len(est):
        raise ValueError(
            f"ground truth has {len(gt)} poses and the estimate {len(est)}, and neither frame indices "
            "(a 13-column KITTI file) nor timestamps on both sides (TUM files) say how to pair them"
        )
    rows = np.arange(len(gt))
    return MatchedPoses(gt.poses, est.poses, rows, rows, "rows")
