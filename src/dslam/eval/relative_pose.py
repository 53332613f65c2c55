"""Relative-pose accuracy against displacement: how well a two-frame estimator does on wide baselines.

The server estimates the pose between two robots' frames at a place match, up to the place radius
(6-8 m) apart, with the same pose CNN that runs frame to frame. This module measures that: frame
pairs ``(i, j)`` of one sequence are drawn so that their camera centres lie a chosen distance apart,
the estimator predicts ``cam_i_from_cam_j``, and it is compared with the ground truth.

Errors of one pair, with ``E = gt_cam_i_from_cam_j^-1 @ est_cam_i_from_cam_j``:

* ``translation_error_m`` = ``|t_est - t_gt|`` (the translation parts of the two relative poses, in
  camera i's frame); ``relative_translation_error`` = that over the true displacement ``|t_gt|``;
* ``rotation_error_deg`` = the angle of ``E``'s rotation.

Pairs are drawn both ways round (``j`` after ``i``: the camera moved forward; ``j`` before ``i``:
backward), since two robots at a shared place meet in either order. Only pairs whose viewing
directions differ by at most ``max_heading_deg`` are kept (both robots must see the same scene).
"""
from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from dslam.geometry import relative_se3, rotation_angle

__all__ = [
    "DisplacementBin",
    "RelativePoseErrors",
    "pairs_by_displacement",
    "relative_pose_errors",
    "summarise_by_displacement",
]


@dataclass(frozen=True)
class RelativePoseErrors:
    """Per-pair errors of :func:`relative_pose_errors` (arrays of one length, one entry a pair)."""

    first: np.ndarray
    second: np.ndarray
    displacement_m: np.ndarray
    translation_error_m: np.ndarray
    rotation_error_deg: np.ndarray

    @property
    def relative_translation_error(self) -> np.ndarray:
        return self.translation_error_m / np.maximum(self.displacement_m, 1e-9)


@dataclass(frozen=True)
class DisplacementBin:
    """Median (and 90th percentile) errors of the pairs whose displacement lies in ``[low_m, high_m)``."""

    low_m: float
    high_m: float
    pairs: int
    median_translation_error_m: float
    median_relative_translation_error: float
    p90_relative_translation_error: float
    median_rotation_error_deg: float
    p90_rotation_error_deg: float

    def to_dict(self) -> dict:
        return dict(self.__dict__)


def pairs_by_displacement(
    world_from_cam: np.ndarray,
    distances_m: Sequence[float],
    per_distance: int,
    tolerance_m: float = 0.25,
    max_heading_deg: float = 15.0,
    seed: int = 0,
) -> np.ndarray:
    """``(P, 2)`` frame pairs ``(i, j)`` whose camera centres are ``d ± tolerance_m`` apart, for each ``d``.

    Up to ``per_distance`` pairs per distance, drawn with ``seed`` among all qualifying pairs, half
    with ``j > i`` and half with ``j < i`` where both exist. Pairs whose optical axes differ by
    more than ``max_heading_deg`` are left out.
    """
    poses = np.asarray(world_from_cam, dtype=float)
    if poses.ndim != 3 or poses.shape[1:] != (4, 4):
        raise ValueError(f"world_from_cam must be (N, 4, 4), got {poses.shape}")
    if per_distance < 1:
        raise ValueError(f"per_distance must be >= 1, got {per_distance}")
    centres = poses[:, :3, 3]
    axes = poses[:, :3, 2]
    rng = np.random.default_rng(seed)
    chosen: list[tuple[int, int]] = []
    # The nearest frames in time at distance d are all we need: scan forward from every frame.
    steps = np.linalg.norm(np.diff(centres, axis=0), axis=1)
    travelled = np.concatenate([[0.0], np.cumsum(steps)])
    for distance in distances_m:
        forward = []
        for i in range(len(poses)):
            # candidate j: travelled distance close to d (a straight-enough path) and Euclidean check
            low, high = np.searchsorted(travelled, [travelled[i] + distance - 3 * tolerance_m,
                                                    travelled[i] + distance + 3 * tolerance_m])
            for j in range(max(low, i + 1), min(high, len(poses))):
                gap = np.linalg.norm(centres[j] - centres[i])
                cos = float(np.clip(axes[i] @ axes[j], -1.0, 1.0))
                if abs(gap - distance) <= tolerance_m and np.degrees(np.arccos(cos)) <= max_heading_deg:
                    forward.append((i, j))
                    break
        if not forward:
            continue
        picks = rng.permutation(len(forward))[:per_distance]
        for rank, k in enumerate(picks):
            i, j = forward[k]
            chosen.append((i, j) if rank % 2 == 0 else (j, i))
    return np.asarray(chosen, dtype=int).reshape(-1, 2)


def relative_pose_errors(
    world_from_cam: np.ndarray,
    pairs: np.ndarray,
    estimate: Callable[[int, int], np.ndarray],
) -> RelativePoseErrors:
    """Errors of ``estimate(i, j) -> cam_i_from_cam_j`` (4x4) on each pair against ``world_from_cam``."""
    poses = np.asarray(world_from_cam, dtype=float)
    pairs = np.asarray(pairs, dtype=int).reshape(-1, 2)
    displacement, translation, rotation = [], [], []
    for i, j in pairs:
        truth = relative_se3(poses[i], poses[j])
        guess = np.asarray(estimate(int(i), int(j)), dtype=float)
        if guess.shape != (4, 4) or not np.all(np.isfinite(guess)):
            raise ValueError(f"estimate({i}, {j}) returned {guess.shape} values that are not a finite 4x4 pose")
        displacement.append(np.linalg.norm(truth[:3, 3]))
        translation.append(np.linalg.norm(guess[:3, 3] - truth[:3, 3]))
        rotation.append(np.degrees(rotation_angle(truth[:3, :3].T @ guess[:3, :3])))
    return RelativePoseErrors(
        pairs[:, 0].copy(), pairs[:, 1].copy(), np.asarray(displacement), np.asarray(translation), np.asarray(rotation)
    )


DIRECTIONS = ("both", "forward", "backward")


def summarise_by_displacement(
    errors: RelativePoseErrors, edges_m: Sequence[float], direction: str = "both"
) -> list[DisplacementBin]:
    """One :class:`DisplacementBin` per interval of ``edges_m`` holding at least one pair.

    ``direction``: ``"both"``, or only the ``"forward"`` pairs (the second frame later in time,
    the order VO feeds) or the ``"backward"`` ones (the second frame earlier).
    """
    if direction not in DIRECTIONS:
        raise ValueError(f"summarise_by_displacement: direction must be one of {DIRECTIONS}, got {direction!r}")
    keep = {"both": np.ones(len(errors.first), dtype=bool), "forward": errors.second > errors.first,
            "backward": errors.second < errors.first}[direction]
    bins = []
    for low, high in zip(edges_m[:-1], edges_m[1:]):
        mask = (errors.displacement_m >= low) & (errors.displacement_m < high) & keep
        if not mask.any():
            continue
        relative = errors.relative_translation_error[mask]
        rotation = errors.rotation_error_deg[mask]
        bins.append(DisplacementBin(
            float(low), float(high), int(mask.sum()),
            float(np.median(errors.translation_error_m[mask])),
            float(np.median(relative)), float(np.percentile(relative, 90)),
            float(np.median(rotation)), float(np.percentile(rotation, 90)),
        ))
    return bins
