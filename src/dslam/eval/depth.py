"""Depth against a ground truth: Eigen et al.'s metrics, at the net's own scale and median-scaled.

The protocol is the usual one of the KITTI Eigen split (Eigen et al., NIPS 2014; as Monodepth2
evaluates it), on the frames of any sequence with depth (:func:`dslam.data.sequence.open_sequence`
with ``load_depth=True``: KITTI raw's projected lidar, the simulator's depth maps):

* the image enters the net as the robots feed it (:func:`dslam.data.view.network_view`: cropped
  to the networks' view, resized); the net's depth is resized back (bilinear) onto the crop box at
  the ground truth's full resolution, and compared there;
* pixels with a ground truth in ``(min_depth_m, max_depth_m]`` (1e-3, 80 m) count; with
  ``garg_crop`` only those inside Garg et al.'s box (rows 40.8-99.2 %, columns 3.6-96.4 % of the
  image; the Eigen split's standard, meant for KITTI's lidar);
* **native**: the net's depth as it is (metric: the robots take their scale from it);
  **median-scaled**: multiplied per frame by ``median(truth) / median(net)``, as monocular methods
  are reported; predictions are clamped to ``[min_depth_m, max_depth_m]`` after scaling;
* per frame: ``abs_rel`` = mean |d - d*| / d*, ``sq_rel`` = mean (d - d*)^2 / d*, ``rmse_m`` =
  sqrt mean (d - d*)^2, ``rmse_log`` = sqrt mean (ln d - ln d*)^2, ``delta1/2/3`` = share with
  max(d / d*, d* / d) < 1.25, 1.25^2, 1.25^3; the reported figure is the **mean over frames**.

Example::

    sequence = open_sequence("2011_09_26_drive_0023_sync", load_depth=True)
    result = evaluate_depth(sequence, DirectRefiner.load(camera).depth, (608, 160))
    result.native.abs_rel, result.median_scaled.abs_rel
"""
from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass

import cv2
import numpy as np

from dslam.data.view import network_view

__all__ = ["DepthEvaluation", "DepthMetrics", "depth_metrics", "evaluate_depth", "garg_mask"]

#: Garg et al.'s crop, as fractions of the image height (rows) and width (columns).
GARG_ROWS = (0.40810811, 0.99189189)
GARG_COLS = (0.03594771, 0.96405229)
METRICS = ("abs_rel", "sq_rel", "rmse_m", "rmse_log", "delta1", "delta2", "delta3")


@dataclass(frozen=True)
class DepthMetrics:
    """Eigen et al.'s depth errors (see the module docstring); lower is better for the first
    four, higher for the ``delta`` shares. ``frames`` and ``pixels`` say what was compared."""

    abs_rel: float
    sq_rel: float
    rmse_m: float
    rmse_log: float
    delta1: float
    delta2: float
    delta3: float
    frames: int
    pixels: int

    def to_dict(self) -> dict:
        return asdict(self)


def depth_metrics(predicted: np.ndarray, truth: np.ndarray) -> dict[str, float]:
    """The seven metrics of one frame from paired valid depths ``predicted`` and ``truth`` (K,)."""
    predicted = np.asarray(predicted, dtype=np.float64)
    truth = np.asarray(truth, dtype=np.float64)
    if predicted.shape != truth.shape or predicted.size == 0:
        raise ValueError(f"depth_metrics: need equal non-empty arrays, got {predicted.shape} and {truth.shape}")
    if np.any(predicted <= 0) or np.any(truth <= 0):
        raise ValueError("depth_metrics: depths must be positive")
    ratio = np.maximum(predicted / truth, truth / predicted)
    diff = predicted - truth
    return {
        "abs_rel": float(np.mean(np.abs(diff) / truth)),
        "sq_rel": float(np.mean(diff**2 / truth)),
        "rmse_m": float(np.sqrt(np.mean(diff**2))),
        "rmse_log": float(np.sqrt(np.mean((np.log(predicted) - np.log(truth)) ** 2))),
        "delta1": float(np.mean(ratio < 1.25)),
        "delta2": float(np.mean(ratio < 1.25**2)),
        "delta3": float(np.mean(ratio < 1.25**3)),
    }


def garg_mask(height: int, width: int) -> np.ndarray:
    """``(height, width)`` bool: Garg et al.'s evaluation box."""
    mask = np.zeros((height, width), dtype=bool)
    rows = (int(GARG_ROWS[0] * height), int(GARG_ROWS[1] * height))
    cols = (int(GARG_COLS[0] * width), int(GARG_COLS[1] * width))
    mask[rows[0]:rows[1], cols[0]:cols[1]] = True
    return mask


@dataclass(frozen=True)
class DepthEvaluation:
    """``native`` and ``median_scaled`` :class:`DepthMetrics`; ``scale_ratios`` (F,): the per-frame
    ``median(truth) / median(net)`` (1 for a net of the right scale; above 1: the net is too near);
    the protocol's settings."""

    native: DepthMetrics
    median_scaled: DepthMetrics
    scale_ratios: np.ndarray
    min_depth_m: float
    max_depth_m: float
    garg_crop: bool
    net_input: tuple[int, int]
    crop: tuple[int, int, int, int]

    def to_dict(self) -> dict:
        ratios = self.scale_ratios
        return {"native": self.native.to_dict(), "median_scaled": self.median_scaled.to_dict(),
                "scale_ratio_median": float(np.median(ratios)), "scale_ratio_mean": float(np.mean(ratios)),
                "scale_ratio_std": float(np.std(ratios)), "min_depth_m": self.min_depth_m,
                "max_depth_m": self.max_depth_m, "garg_crop": self.garg_crop, "net_input": list(self.net_input),
                "crop": list(self.crop), "averaging": "per frame, then the mean over frames"}


def _mean(rows: list[dict[str, float]], pixels: int) -> DepthMetrics:
    return DepthMetrics(**{name: float(np.mean([row[name] for row in rows])) for name in METRICS},
                        frames=len(rows), pixels=pixels)


def evaluate_depth(sequence, depth_of: Callable[[np.ndarray], np.ndarray], net_input: tuple[int, int],
                   min_depth_m: float = 1e-3, max_depth_m: float = 80.0, garg_crop: bool = True,
                   max_frames: int | None = None) -> DepthEvaluation:
    """Score ``depth_of`` (an ``(h, w, 3) uint8`` image at ``net_input`` -> its ``(h', w')`` depth
    in metres, any size) on the frames of ``sequence`` (opened at its native size with its depth)
    that have a ground truth (see the module docstring)."""
    if sequence.depth_files is None:
        raise ValueError(f"{sequence.path}: open the sequence with load_depth=True")
    if sequence.view is not None:
        raise ValueError(f"{sequence.path}: open the sequence at its native size (the evaluation makes the net's view)")
    native = sequence.native_camera
    view = network_view(native, net_input)
    x0, y0, width, height = view.crop
    region = np.zeros((native.height, native.width), dtype=bool)
    region[y0:y0 + height, x0:x0 + width] = True
    if garg_crop:
        region &= garg_mask(native.height, native.width)
    region = view.cut(region)
    native_rows, scaled_rows, ratios = [], [], []
    pixels = 0
    count = len(sequence) if max_frames is None else min(len(sequence), int(max_frames))
    for index in range(count):
        frame = sequence.frame(index)
        if frame.depth_m is None:
            continue
        truth = view.cut(frame.depth_m)
        valid = region & (truth > min_depth_m) & (truth <= max_depth_m)
        if not valid.any():
            continue
        small = np.asarray(depth_of(view.apply(frame.left)), dtype=np.float32)
        predicted = cv2.resize(small, (width, height), interpolation=cv2.INTER_LINEAR)[valid].astype(np.float64)
        gt = truth[valid].astype(np.float64)
        ratio = float(np.median(gt) / np.median(predicted))
        ratios.append(ratio)
        native_rows.append(depth_metrics(np.clip(predicted, min_depth_m, max_depth_m), gt))
        scaled_rows.append(depth_metrics(np.clip(predicted * ratio, min_depth_m, max_depth_m), gt))
        pixels += int(valid.sum())
    if not native_rows:
        raise ValueError(f"{sequence.path}: no frame with a ground-truth depth in ({min_depth_m}, {max_depth_m}] m")
    return DepthEvaluation(_mean(native_rows, pixels), _mean(scaled_rows, pixels), np.array(ratios), min_depth_m,
                           max_depth_m, garg_crop, tuple(net_input), view.crop)
